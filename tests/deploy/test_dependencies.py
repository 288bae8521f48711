"""The product runs on its runtime dependencies alone, and the locks agree with pyproject.toml.

Every module of ``shared``, ``gateway``, ``services`` and ``field`` is imported in a fresh
interpreter in which the packages that only the ``bench`` and ``dev`` extras bring (those
of ``requirements/dev.txt`` that ``requirements/runtime.txt`` lacks) cannot be imported;
there, ``parkwise`` has no ``bench`` command, and with them it has one.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PRODUCT = ("shared", "gateway", "services", "field")
# the filterpy reference of the IMM, kept beside the engine for the tests and benchmarks
NOT_PRODUCT = ("services.tracking.filters.reference",)


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _locked(path: Path) -> set[str]:
    pins = re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==", path.read_text(), re.MULTILINE)
    return {_norm(p) for p in pins}


def _extras_only_imports() -> list[str]:
    runtime = _locked(ROOT / "requirements" / "runtime.txt")
    dev = _locked(ROOT / "requirements" / "dev.txt")
    only = dev - runtime
    return sorted(
        name
        for name, dists in packages_distributions().items()
        if name.isidentifier() and all(_norm(d) in only for d in dists)
    )


def test_the_runtime_lock_is_the_dev_lock_without_the_extras() -> None:
    runtime = _locked(ROOT / "requirements" / "runtime.txt")
    dev = _locked(ROOT / "requirements" / "dev.txt")
    assert runtime < dev
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    for extra in ("bench", "dev"):
        for req in extras[extra]:
            name = _norm(re.split(r"[<>=!\[; ]", req, maxsplit=1)[0])
            if name != "parkwise":
                assert name in dev, f"{req} ({extra}) is not in requirements/dev.txt"
    for req in project["dependencies"]:
        name = _norm(re.split(r"[<>=!\[; ]", req, maxsplit=1)[0])
        assert name in runtime, f"{req} is not in requirements/runtime.txt"
    for heavy in ("matplotlib", "httpx", "filterpy", "xmlschema", "aiohttp"):
        assert heavy not in runtime, heavy


def test_the_product_imports_without_the_bench_and_dev_extras() -> None:
    blocked = _extras_only_imports()
    assert {"matplotlib", "httpx", "filterpy", "xmlschema", "hypothesis"} <= set(blocked)
    script = textwrap.dedent(
        f"""
        import importlib, importlib.abc, pkgutil, sys

        BLOCKED = set({blocked!r})

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError(f"{{name}} is not a runtime dependency")
                return None

        sys.meta_path.insert(0, Block())
        for top in {PRODUCT!r}:
            pkg = importlib.import_module(top)
            for info in pkgutil.walk_packages(pkg.__path__, top + "."):
                name = info.name
                if name.endswith("__main__") or ".migrations" in name:
                    continue  # they run on import
                if name in {NOT_PRODUCT!r}:
                    continue
                importlib.import_module(name)
        from services.cli import app
        names = [g.name for g in app.registered_groups]
        assert "bench" not in names, names
        print("ok")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-3000:]


def test_with_the_bench_extra_parkwise_has_a_bench_command() -> None:
    from services.cli import app

    assert "bench" in [g.name for g in app.registered_groups]
