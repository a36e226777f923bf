// REST calls with the API token, and route discovery from the OpenAPI document.
//
// The token is asked for once (when a protected call answers 401, or the
// WebSocket hello says auth is required) and kept in localStorage. Routes are
// discovered from /openapi.json rather than probed, so a build without the
// mapper or the navigator shows no dead controls and logs no 404s.

const TOKEN_KEY = "robotd.token";

let tokenPrompt = null; // one dialog at a time; concurrent callers share it
let declined = false; // the user said "not now": do not nag on every call

export function token() {
  try { return localStorage.getItem(TOKEN_KEY) || ""; } catch { return ""; }
}

export function setToken(t) {
  try { t ? localStorage.setItem(TOKEN_KEY, t) : localStorage.removeItem(TOKEN_KEY); } catch { /* private mode */ }
  if (t) window.dispatchEvent(new CustomEvent("robotd-token", { detail: t }));
}

/** Ask the user for the token; resolves to the token or "" when they decline. */
export function askToken({ wrong = false, force = false } = {}) {
  if (tokenPrompt) return tokenPrompt;
  if (declined && !force) return Promise.resolve("");
  const dlg = document.getElementById("token-dialog");
  const input = document.getElementById("token-input");
  if (wrong) setToken("");
  input.value = "";
  dlg.querySelector("p").textContent = wrong
    ? "That API token was not accepted. Enter the robot's token:"
    : "This robot needs its API token to drive it.";
  tokenPrompt = new Promise((resolve) => {
    dlg.addEventListener("close", () => {
      tokenPrompt = null;
      if (dlg.returnValue === "ok" && input.value.trim()) {
        declined = false;
        setToken(input.value.trim());
        resolve(input.value.trim());
      } else {
        declined = true;
        resolve("");
      }
    }, { once: true });
    dlg.showModal();
    input.focus();
  });
  return tokenPrompt;
}

export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

/** fetch() a JSON route; adds the token, asks for it on 401/403 and retries once. */
export async function call(method, path, body = undefined, { retry = true } = {}) {
  const headers = {};
  const t = token();
  if (t) headers.Authorization = `Bearer ${t}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let res;
  try {
    res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body), cache: "no-store" });
  } catch (e) {
    throw new ApiError(0, `the daemon is not reachable (${e.message})`);
  }
  if ((res.status === 401 || res.status === 403) && retry) {
    const got = await askToken({ wrong: res.status === 403 && !!t, force: true });
    if (got) return call(method, path, body, { retry: false });
  }
  const text = await res.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = text; }
  if (!res.ok) {
    const detail = (data && typeof data === "object" && data.detail) || `${res.status} ${res.statusText}`;
    throw new ApiError(res.status, typeof detail === "string" ? detail : JSON.stringify(detail));
  }
  return data;
}

/** Stop never needs a token and must not wait on a dialog. */
export function stop() {
  return fetch("/api/stop", { method: "POST", cache: "no-store", keepalive: true }).catch(() => null);
}

/** The set of "METHOD /path" routes this daemon serves (paths with {params} as in OpenAPI). */
export async function routes() {
  const res = await fetch("/openapi.json", { cache: "no-store" });
  if (!res.ok) throw new ApiError(res.status, "no OpenAPI document");
  const doc = await res.json();
  const out = new Set();
  for (const [path, ops] of Object.entries(doc.paths || {})) {
    for (const m of Object.keys(ops)) out.add(`${m.toUpperCase()} ${path}`);
  }
  return out;
}
