// The Parkwise REST API (same origin) and the credentials the pages keep.
export const API = "/api/v1";

export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : `HTTP ${status}`);
    this.status = status;
  }
}

// A call to the API: JSON in and out; credentials are a bearer token or a panel key.
export async function api(path, { token, key, method = "GET", json, form, signal } = {}) {
  const headers = { Accept: "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  if (key) headers["X-API-Key"] = key;
  let body;
  if (json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  } else if (form !== undefined) {
    body = new URLSearchParams(form);
  }
  let res;
  try {
    res = await fetch(API + path, { method, headers, body, signal, cache: "no-store" });
  } catch (err) {
    if (err.name === "AbortError") throw err;
    throw new ApiError(0, "the server cannot be reached");
  }
  const type = res.headers.get("content-type") ?? "";
  const data = type.includes("json") ? await res.json() : await res.text();
  if (!res.ok) throw new ApiError(res.status, data?.detail ?? res.statusText);
  return data;
}

// The WebSocket URL with its query (token or key).
export function wsUrl(query) {
  const url = new URL(`${API}/ws`, location.href);
  url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  for (const [k, v] of Object.entries(query)) url.searchParams.set(k, v);
  return url.href;
}

// A token and who it is for, kept until it expires.
export class Credential {
  constructor(name, storage = localStorage) {
    this.name = `parkwise.${name}`;
    this.storage = storage;
  }

  load() {
    try {
      const item = JSON.parse(this.storage.getItem(this.name) ?? "null");
      if (item && item.expires_at_ms > Date.now() + 60_000) return item;
    } catch {
      /* unreadable: forget it */
    }
    this.clear();
    return null;
  }

  save(tokenOut) {
    const item = {
      token: tokenOut.access_token,
      subject: tokenOut.subject,
      expires_at_ms: tokenOut.expires_at_ms,
    };
    this.storage.setItem(this.name, JSON.stringify(item));
    return item;
  }

  clear() {
    this.storage.removeItem(this.name);
  }
}

// The one site this API serves (id, name, counts, tile URL) and its plan.
export async function loadSite(auth) {
  const [site] = await api("/sites", auth);
  const plan = await api(`/sites/${encodeURIComponent(site.site)}/plan`, auth);
  return { site, plan };
}
