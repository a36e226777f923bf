// The dashboard: wires the WebSocket telemetry, the REST routes and the panels.
//
// Controls appear only when the daemon serves their route (read from
// /openapi.json on every (re)connect), so a build without the mapper or the
// navigator shows what exists and nothing dead.

import * as api from "./api.js";
import { Link } from "./link.js";
import { MapView } from "./mapview.js";
import { Teleop, isTyping } from "./teleop.js";
import { navWords, normaliseNav, normaliseObjects, normaliseDetections, parseCommand } from "./words.js";

const $ = (id) => document.getElementById(id);
const wsUrl = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`;

const link = new Link(wsUrl);
const map = new MapView($("map"));
const teleop = new Teleop(link, { onError: (e) => log(`drive: ${e.message}`, true) });
const ui = {
  routes: new Set(),
  hasCamera: null,
  detections: new Map(), // class → {det, seen}
  objects: [],
  nav: null,
  lastNavKey: null,
  mapVersion: null,
  mapFetching: false,
};
window.robotd = { link, map, ui, get video() { return video; } }; // for the console and the browser tests

// ------------------------------------------------------------------ log

function log(text, bad = false) {
  const el = $("log");
  const line = document.createElement("div");
  line.textContent = `${new Date().toLocaleTimeString()} ${text}`;
  if (bad) line.className = "bad";
  el.prepend(line);
  while (el.childElementCount > 30) el.lastElementChild.remove();
}

// ------------------------------------------------------------------ routes → controls

const has = (route) => ui.routes.has(route);

async function discoverRoutes() {
  let routes, state;
  try {
    [routes, state] = await Promise.all([api.routes(), api.call("GET", "/api/state")]);
  } catch {
    return; // not reachable right now; the next hello tries again
  }
  // A route whose service is off in this configuration (mapping.enabled = false …) answers 503:
  // count it as absent, so its controls stay hidden.
  const running = new Set(Object.keys(state?.services || {}));
  const needs = [["/api/map", "mapping"], ["/api/goto", "navigation"], ["/api/nav", "navigation"], ["/api/command", "navigation"],
    ["/api/explore", "navigation"], ["/api/objects", "objects"]];
  ui.routes = new Set([...routes].filter((r) => {
    const path = r.split(" ")[1];
    const need = needs.find(([prefix]) => path.startsWith(prefix));
    return !need || running.has(need[1]);
  }));
  const nav = has("POST /api/goto");
  const command = has("POST /api/command");
  const explore = has("POST /api/explore");
  $("command-form").hidden = !(nav || command || explore);
  $("goal-tool").hidden = !nav;
  if (!nav && map.goalTool) setGoalTool(false);
  $("detections-card").hidden = !has("GET /api/perception");
  $("objects-card").hidden = !has("GET /api/objects");
  $("map-save-row").hidden = !has("POST /api/map/save");
  $("map-load-row").hidden = !(has("GET /api/maps") && has("POST /api/map/load"));
  $("explore").hidden = !explore;
  $("map-new").hidden = !has("POST /api/map/new");
  $("maps-card").hidden = $("map-save-row").hidden && $("map-load-row").hidden && $("explore").hidden && $("map-new").hidden;
  if (has("GET /api/objects")) refreshObjects();
  if (has("GET /api/maps")) refreshMapList();
  if (has("GET /api/nav")) api.call("GET", "/api/nav").then(onNav).catch(() => {});
  renderObjects();
}

// ------------------------------------------------------------------ status bar

function pill(id, text, cls, title) {
  const el = $(id);
  el.textContent = text;
  el.className = `pill ${cls || ""}`;
  if (title !== undefined) el.title = title;
  el.hidden = false;
}

function showConnection() {
  const el = $("conn");
  el.dataset.state = link.state;
  if (link.state === "connected") {
    pill("conn", link.authRequired && !link.authed ? "connected (view only)" : "connected", link.authRequired && !link.authed ? "warn" : "ok");
  } else if (link.state === "reconnecting") {
    const s = Math.max(0, Math.round(((link.nextRetryAt || Date.now()) - Date.now()) / 1000));
    pill("conn", s > 0 ? `reconnecting in ${s} s…` : "reconnecting…", "bad");
  } else {
    pill("conn", "connecting…", "bad");
  }
}

const HEALTH_CLASS = { ok: "ok", degraded: "warn", stale: "warn", starting: "warn" };

function onStatus(s) {
  pill("mode", s.sim ? "sim" : `real · ${s.profile}`, s.sim ? "" : "ok");
  const names = { lidar: "lidar", camera: "camera", base: "motors" };
  for (const [dev, label] of Object.entries(names)) {
    const st = s.devices?.[dev];
    if (st === undefined) {
      pill(`dev-${dev}`, `${label} none`, "", `no ${label} in this configuration`);
    } else {
      pill(`dev-${dev}`, `${label} ${st}`, HEALTH_CLASS[st] || "bad", s.device_detail?.[dev] || `${label}: ${st}`);
    }
  }
  // the device board is empty for the first half second after start-up: decide once it is filled
  const cameraNow = s.devices && Object.keys(s.devices).length ? "camera" in s.devices : ui.hasCamera;
  if (cameraNow !== null && cameraNow !== ui.hasCamera) {
    ui.hasCamera = cameraNow;
    cameraNow ? video.start() : video.none("no camera in this configuration");
  }
  if (s.battery_voltage != null) pill("battery", `${s.battery_voltage.toFixed(1)} V`, s.battery_voltage < 11.0 ? "bad" : "ok");
  else $("battery").hidden = true;
  if (s.localisation) pill("loc", s.localisation, s.localisation === "lost" ? "bad" : "");
  const p = s.perception;
  $("detections-empty").textContent = p && p.enabled === false ? `perception is off: ${p.reason || "not running"}` : "nothing seen yet";
  if (p && p.enabled !== false && p.fps !== undefined) pill("detfps", `detector ${Number(p.fps).toFixed(1)} fps`, p.fps > 0 ? "ok" : "warn", p.reason || "detector frames per second");
  else if (p && p.enabled === false) pill("detfps", "detector off", "", p.reason || "perception is not running");
  const lag = s.loop_lag;
  if (lag) pill("lag", `lag ${lag.p50_ms.toFixed(1)}/${lag.p99_ms.toFixed(1)} ms`, lag.p99_ms > 50 ? "bad" : lag.p99_ms > 10 ? "warn" : "", "event-loop lag p50 / p99");
  if (s.stopped_reason) pill("stopped", `stopped: ${s.stopped_reason}`, "warn");
  else $("stopped").hidden = true;
}

// ------------------------------------------------------------------ video

// Exactly one <img> connection per page: browsers allow ~6 per host over HTTP/1.1.
const video = {
  img: $("camera"),
  attempt: 0,
  timer: null,
  start() {
    clearTimeout(this.timer);
    $("video-note").hidden = true;
    this.img.src = `/video.mjpg?t=${Date.now()}`;
  },
  none(text) {
    clearTimeout(this.timer);
    this.img.removeAttribute("src");
    $("video-note").textContent = text;
    $("video-note").hidden = false;
  },
  retry() {
    clearTimeout(this.timer);
    const delay = Math.min(8000, 500 * 2 ** this.attempt++);
    $("video-note").textContent = "video reconnecting…";
    $("video-note").hidden = false;
    this.timer = setTimeout(() => { if (ui.hasCamera !== false) this.start(); }, delay);
  },
};
video.img.addEventListener("load", () => { video.attempt = 0; video.loads = (video.loads || 0) + 1; $("video-note").hidden = true; });
video.img.addEventListener("error", () => { if (video.img.getAttribute("src")) video.retry(); });

// ------------------------------------------------------------------ map data

async function onMap(m) {
  // A `map` message carries the grid metadata; the cells come inline or from GET /api/map.
  if (m.version !== undefined && m.version === ui.mapVersion) return;
  if (m.data_b64 || m.occupancy) {
    const occ = m.occupancy ? Int8Array.from(m.occupancy) : new Int8Array(Uint8Array.from(atob(m.data_b64), (c) => c.charCodeAt(0)).buffer);
    map.setGrid({ width: m.width, height: m.height, resolution: m.resolution, origin: m.origin, occupancy: occ });
    ui.mapVersion = m.version;
    return;
  }
  if (ui.mapFetching) {
    ui.mapPending = m; // decoded as soon as the current one is done: the newest grid is never dropped
    return;
  }
  ui.mapFetching = true;
  try {
    const src = m.png_b64 ? `data:image/png;base64,${m.png_b64}` : `${m.url || "/api/map"}?v=${encodeURIComponent(m.version ?? Date.now())}`;
    const res = await fetch(src, { cache: "no-store" });
    if (!res.ok) return;
    const meta = { ...metaFromHeaders(res.headers), ...pick(m, ["width", "height", "resolution", "origin"]) };
    const bmp = await createImageBitmap(await res.blob());
    const c = new OffscreenCanvas(bmp.width, bmp.height);
    const g = c.getContext("2d");
    g.drawImage(bmp, 0, 0);
    const rgba = g.getImageData(0, 0, bmp.width, bmp.height).data;
    const grey = new Uint8Array(bmp.width * bmp.height);
    for (let i = 0; i < grey.length; i++) grey[i] = rgba[i * 4];
    map.setGrid({ width: bmp.width, height: bmp.height, resolution: meta.resolution || 0.05, origin: meta.origin, grey });
    ui.mapVersion = m.version;
  } catch (e) {
    log(`map: ${e.message}`, true);
  } finally {
    ui.mapFetching = false;
    const next = ui.mapPending;
    ui.mapPending = null;
    if (next) onMap(next);
  }
}

function metaFromHeaders(h) {
  const out = {};
  const res = parseFloat(h.get("X-Map-Resolution"));
  if (Number.isFinite(res)) out.resolution = res;
  const o = (h.get("X-Map-Origin") || "").split(",").map(Number);
  if (o.length >= 2 && o.every(Number.isFinite)) out.origin = { x: o[0], y: o[1], theta: o[2] || 0 };
  return out;
}

function pick(o, keys) {
  const out = {};
  for (const k of keys) if (o[k] !== undefined && o[k] !== null) out[k] = o[k];
  return out;
}

// ------------------------------------------------------------------ detections

function onDetections(m) {
  const now = performance.now();
  const dets = normaliseDetections(m);
  for (const d of dets) ui.detections.set(d.class, { det: d, seen: now });
  map.setDetections(dets);
  renderDetections();
}

function renderDetections() {
  const body = $("detections");
  const now = performance.now();
  const rows = [...ui.detections.values()].filter((r) => now - r.seen < 60_000).sort((a, b) => b.seen - a.seen);
  body.replaceChildren(...rows.map(({ det, seen }) => {
    const tr = document.createElement("tr");
    const age = (now - seen) / 1000;
    if (age > 2) tr.className = "stale";
    tr.append(td(det.class.replaceAll("_", " ")), td(det.score.toFixed(2)), td(det.distance == null ? "–" : `${det.distance.toFixed(2)} m`), td(age < 1 ? "now" : `${age.toFixed(0)} s`));
    return tr;
  }));
  $("detections-empty").hidden = rows.length > 0;
}

function td(text) {
  const el = document.createElement("td");
  el.textContent = text;
  return el;
}

// ------------------------------------------------------------------ objects

async function refreshObjects() {
  try {
    onObjects(await api.call("GET", "/api/objects"));
  } catch { /* shown on the next WS update */ }
}

function onObjects(m) {
  ui.objects = normaliseObjects(m);
  map.setObjects(ui.objects);
  renderObjects();
}

function renderObjects() {
  const body = $("objects");
  const canGo = has("POST /api/goto");
  const canForget = ui.routes.has("DELETE /api/objects/{name}");
  body.replaceChildren(...ui.objects.map((o) => {
    const tr = document.createElement("tr");
    if (o.missing) tr.className = "missing";
    tr.dataset.object = o.name;
    const where = Number.isFinite(o.x) ? `${o.x.toFixed(2)}, ${o.y.toFixed(2)}` : "–";
    tr.append(td(o.missing ? `${o.label} (missing)` : o.label), td(o.confidence == null ? "–" : o.confidence.toFixed(2)), td(where));
    const actions = document.createElement("td");
    if (canGo) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = "Go";
      b.setAttribute("aria-label", `Go to ${o.label}`);
      b.addEventListener("click", () => gotoObject(o.name));
      actions.append(b);
    }
    if (canForget) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = "✕";
      b.title = `Forget ${o.label}`;
      b.setAttribute("aria-label", `Forget ${o.label}`);
      b.addEventListener("click", async () => {
        try {
          await api.call("DELETE", `/api/objects/${encodeURIComponent(o.name)}`);
          log(`forgot ${o.label}`);
          refreshObjects();
        } catch (e) { log(`forget ${o.label}: ${e.message}`, true); }
      });
      actions.append(b);
    }
    tr.append(actions);
    return tr;
  }));
  $("objects-empty").hidden = ui.objects.length > 0;
}

// ------------------------------------------------------------------ navigation

function setNavText(text, cls = "") {
  const out = $("nav-state");
  out.textContent = text;
  out.className = cls;
  out.dataset.state = ui.nav?.state || "";
}

function onNav(m) {
  const nav = normaliseNav(m);
  if (!nav) return;
  ui.nav = nav;
  map.setPath(nav.path);
  map.setGoal(nav.final ? null : nav.goal);
  const key = `${nav.task_id}|${nav.state}`;
  if (key !== ui.lastNavKey && nav.state && nav.state !== "idle") {
    ui.lastNavKey = key;
    if (nav.final) log(navWords(nav), nav.state === "failed");
  }
  if (nav.state && nav.state !== "idle") setNavText(navWords(nav), nav.state === "succeeded" ? "ok" : nav.state === "failed" ? "bad" : "");
}

async function gotoObject(name) {
  setNavText(`asking to go to ${name.replaceAll("_", " ")}…`);
  try {
    const res = await api.call("POST", `/api/goto?object=${encodeURIComponent(name)}`);
    onNavAccepted(res);
  } catch (e) {
    setNavText(e.message, "bad");
  }
}

async function gotoPose({ x, y, theta }) {
  const kind = map.cellAt(x, y);
  if (kind === "occupied" || kind === "unknown") {
    setNavText(`(${x.toFixed(2)}, ${y.toFixed(2)}) is ${kind === "occupied" ? "an obstacle" : "not mapped yet"}: pick free space`, "bad");
    return;
  }
  let q = `x=${x.toFixed(3)}&y=${y.toFixed(3)}`;
  if (theta !== null && theta !== undefined) q += `&theta=${theta.toFixed(3)}`;
  setNavText(`asking to go to (${x.toFixed(2)}, ${y.toFixed(2)})…`);
  try {
    onNavAccepted(await api.call("POST", `/api/goto?${q}`));
  } catch (e) {
    setNavText(e.message, "bad");
  }
}

function onNavAccepted(res) {
  if (res && typeof res === "object") {
    if (res.state || res.nav) onNav(res.nav || res);
    else if (res.message) setNavText(res.message);
    else setNavText("accepted, planning…");
  }
  pollNav();
}

// Without WS `nav` messages (older builds) the state is polled while a task runs.
let navPoll = null;
function pollNav() {
  if (!has("GET /api/nav") || navPoll) return;
  const t0 = Date.now();
  navPoll = setInterval(async () => {
    try {
      const n = await api.call("GET", "/api/nav");
      onNav(n);
      if (ui.nav?.final || Date.now() - t0 > 300_000) { clearInterval(navPoll); navPoll = null; }
    } catch { clearInterval(navPoll); navPoll = null; }
  }, 1000);
}

async function runCommand(text) {
  const cmd = parseCommand(text);
  if (!cmd) return;
  if (cmd.kind === "stop") {
    stopNow();
    setNavText("stopped");
    return;
  }
  try {
    if (has("POST /api/command")) {
      setNavText(`“${text}”…`);
      const res = await api.call("POST", "/api/command", { text });
      onNavAccepted(res);
    } else if (cmd.kind === "explore" && has("POST /api/explore")) {
      onNavAccepted(await api.call("POST", "/api/explore"));
    } else if (cmd.kind === "goto" && has("POST /api/goto")) {
      await gotoObject(cmd.object);
    } else {
      setNavText(`this robot cannot do “${text}” yet`, "bad");
    }
  } catch (e) {
    setNavText(e.message, "bad");
  }
}

// ------------------------------------------------------------------ maps

async function refreshMapList() {
  try {
    const res = await api.call("GET", "/api/maps");
    const list = Array.isArray(res) ? res : res?.maps || [];
    const sel = $("map-list");
    const prev = sel.value;
    sel.replaceChildren(...list.map((m) => {
      const name = typeof m === "string" ? m : m.name;
      const o = document.createElement("option");
      o.value = name;
      o.textContent = m.valid === false ? `${name} (damaged)` : name;
      o.disabled = m.valid === false;
      if (m.error) o.title = m.error;
      return o;
    }));
    if (prev) sel.value = prev;
    $("map-load").disabled = !list.some((m) => m.valid !== false);
    if (res && !Array.isArray(res)) {
      $("map-current").textContent = res.current ? `current map: ${res.current}${res.mode ? ` (${res.mode})` : ""}` : res.mode ? `${res.mode} a new map` : "";
    }
  } catch { /* keep the old list */ }
}

async function saveMap() {
  const name = $("map-name").value.trim();
  if (!/^[A-Za-z0-9_-]{1,64}$/.test(name)) {
    $("maps-msg").textContent = "name the map with up to 64 letters, digits, _ or -";
    return;
  }
  try {
    await api.call("POST", `/api/map/save?name=${encodeURIComponent(name)}`);
    $("maps-msg").textContent = `saved “${name}”`;
    refreshMapList();
  } catch (e) { $("maps-msg").textContent = e.message; }
}

async function loadMap() {
  const name = $("map-list").value;
  if (!name) return;
  const mode = $("map-resume").checked ? "resume" : "localise";
  try {
    await api.call("POST", `/api/map/load?name=${encodeURIComponent(name)}&mode=${mode}`);
    $("maps-msg").textContent = mode === "resume" ? `loaded “${name}”, mapping on top of it` : `loaded “${name}”, localising on it`;
    ui.mapVersion = null;
    refreshMapList();
  } catch (e) { $("maps-msg").textContent = e.message; }
}

async function newMap() {
  if (!confirm("Forget the current map (unless saved) and start a new one from here?")) return;
  try {
    await api.call("POST", "/api/map/new");
    $("maps-msg").textContent = "started a new map";
    ui.mapVersion = null;
    map.clearGrid();
    refreshMapList();
  } catch (e) { $("maps-msg").textContent = e.message; }
}

// ------------------------------------------------------------------ stop

function stopNow() {
  teleop.halt();
  link.send({ type: "stop" });
  api.stop();
  map.setGoal(null);
}

// ------------------------------------------------------------------ goal tool

function setGoalTool(on) {
  map.goalTool = on;
  $("goal-tool").setAttribute("aria-pressed", String(on));
  $("map").classList.toggle("goal", on);
}

// ------------------------------------------------------------------ wiring

link.addEventListener("state", showConnection);
link.addEventListener("hello", (e) => {
  const h = e.detail;
  map.robotRadius = h.robot?.radius || map.robotRadius;
  teleop.setLimits(h.robot);
  showConnection();
  discoverRoutes();
  if (e.detail.reconnect) {
    log("reconnected");
    ui.mapVersion = null;
    if (ui.hasCamera) video.start(); // the old stream died with the old connection
  }
});
link.addEventListener("auth", (e) => { showConnection(); if (!e.detail.ok) log("the API token was not accepted", true); });
link.addEventListener("pose", (e) => map.setPose(e.detail.pose));
link.addEventListener("scan", (e) => map.setScan(e.detail));
link.addEventListener("status", (e) => onStatus(e.detail));
link.addEventListener("map", (e) => onMap(e.detail));
link.addEventListener("detections", (e) => onDetections(e.detail));
link.addEventListener("objects", (e) => onObjects(e.detail));
link.addEventListener("nav", (e) => onNav(e.detail));
link.addEventListener("error", (e) => log(e.detail.detail || "error from the daemon", true));

map.addEventListener("follow", (e) => { $("follow").checked = e.detail; });
map.addEventListener("object", (e) => { if (has("POST /api/goto")) gotoObject(e.detail.name); });
map.addEventListener("goal", (e) => { if (has("POST /api/goto")) gotoPose(e.detail); });
map.addEventListener("cursor", (e) => { $("cursor").textContent = e.detail ? `${e.detail.x.toFixed(2)}, ${e.detail.y.toFixed(2)} m` : ""; });

$("follow").addEventListener("change", (e) => map.setFollow(e.target.checked));
$("fit").addEventListener("click", () => { map.setFollow(false); $("follow").checked = false; map.fit(); });
$("goal-tool").addEventListener("click", () => setGoalTool(!map.goalTool));
$("stop").addEventListener("click", stopNow);
$("command-form").addEventListener("submit", (e) => {
  e.preventDefault();
  const text = $("command").value.trim();
  if (text) runCommand(text);
});
$("map-save").addEventListener("click", saveMap);
$("map-load").addEventListener("click", loadMap);
$("map-new").addEventListener("click", newMap);
$("explore").addEventListener("click", () => runCommand("explore"));

window.addEventListener("keydown", (e) => {
  if (e.code === "Space" && !isTyping(e.target)) {
    e.preventDefault(); // no page scroll, no "click" on a focused button
    stopNow();
  } else if (e.code === "Escape" && map.goalTool) {
    setGoalTool(false);
  }
});

setInterval(() => {
  renderDetections();
  if (link.state !== "connected") showConnection();
}, 1000);

showConnection();
link.connect();
