// Builds the web clients into dist/: our sources as they are (plain ES modules) and the
// distribution files of the npm libraries they import (through each page's import map).
// No library code lives in the repository: it comes from node_modules (`npm ci`).
import { cpSync, existsSync, mkdirSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const root = dirname(fileURLToPath(import.meta.url));
const src = join(root, "src");
const out = join(root, process.argv[2] ?? "dist");
const modules = join(root, "node_modules");

// library -> the files of its distribution the pages use
const vendor = {
  leaflet: ["dist/leaflet-src.esm.js", "dist/leaflet.css", "dist/images"],
  uplot: ["dist/uPlot.esm.js", "dist/uPlot.min.css"],
};

rmSync(out, { recursive: true, force: true });
cpSync(src, out, { recursive: true });
const versions = {};
for (const [name, files] of Object.entries(vendor)) {
  const pkg = join(modules, name, "package.json");
  if (!existsSync(pkg)) {
    console.error(`build: ${name} is not installed: run \`npm ci\` in web/ (or \`make web\`)`);
    process.exit(1);
  }
  versions[name] = JSON.parse(readFileSync(pkg, "utf8")).version;
  for (const file of files) {
    const to = join(out, "vendor", name, file.replace(/^dist\//, ""));
    mkdirSync(dirname(to), { recursive: true });
    cpSync(join(modules, name, file), to, { recursive: true });
  }
}
writeFileSync(join(out, "vendor", "versions.json"), JSON.stringify(versions, null, 2) + "\n");
console.log(`build: web clients in ${out} (${Object.entries(versions).map(([n, v]) => `${n} ${v}`).join(", ")})`);
