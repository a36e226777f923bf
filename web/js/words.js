// Messages → the shapes the panels draw, and navigation state → plain words.
// Tolerant of field names on purpose: the producers are written by different
// services and the dashboard should not break when one adds a field.

export const FINAL_STATES = new Set(["succeeded", "failed", "cancelled", "canceled", "aborted"]);

const human = (s) => String(s ?? "").replaceAll("_", " ");

function xy(p) {
  if (!p) return null;
  if (Array.isArray(p)) return { x: Number(p[0]), y: Number(p[1]), theta: p.length > 2 ? Number(p[2]) : null };
  if (typeof p === "object" && p.x !== undefined) return { x: Number(p.x), y: Number(p.y), theta: p.theta ?? null };
  return null;
}

export function normaliseDetections(m) {
  const list = m?.detections || m?.items || [];
  return list.map((d) => ({
    class: d.class ?? d.class_name ?? "?",
    score: Number(d.score ?? 0),
    distance: d.distance ?? null,
    map_position: xy(d.map_position),
  }));
}

export function normaliseObjects(m) {
  const list = Array.isArray(m) ? m : m?.objects || [];
  return list.map((o) => {
    const p = xy(o.position ?? o.map_position ?? o.pose ?? (o.x !== undefined ? o : null)) || { x: NaN, y: NaN };
    const state = o.state ?? o.status ?? null;
    return {
      name: String(o.name ?? o.id ?? o.class),
      label: objectLabel(o.name ?? o.id ?? o.class),
      class: o.class ?? o.class_name ?? null,
      x: p.x,
      y: p.y,
      confidence: o.confidence ?? o.score ?? null,
      missing: !!(o.missing || state === "missing" || state === "gone"),
      raw: o,
    };
  });
}

export function normaliseNav(m) {
  if (!m || typeof m !== "object") return null;
  const n = m.nav && typeof m.nav === "object" ? m.nav : m;
  const state = n.state ?? n.status ?? null;
  const goal = xy(n.goal_pose ?? n.goal ?? n.target_pose);
  const target = n.object ?? n.target ?? null;
  return {
    task_id: n.task_id ?? n.id ?? null,
    state,
    kind: n.kind ?? null,
    final: n.final ?? FINAL_STATES.has(state),
    target: typeof target === "string" ? target : null,
    cls: n.class ?? null,
    goal,
    path: n.path || [],
    distance_left: n.distance_left ?? n.remaining ?? null,
    reason: n.reason ?? n.detail ?? null,
    message: n.message ?? n.text ?? n.words ?? null,
  };
}

/** "trash_can#2" → "trash can #2"; a class alone → "the trash can". */
export function objectLabel(name) {
  return human(name).replace(/\s*#(\d+)$/, " #$1");
}

function what(nav) {
  if (nav.target) return objectLabel(nav.target);
  if (nav.cls) return `the ${human(nav.cls)}`;
  if (nav.goal) return `(${nav.goal.x.toFixed(2)}, ${nav.goal.y.toFixed(2)})`;
  return "the goal";
}

/** Object names inside a sentence, for people: "trash_can#1 is marked missing" → "trash can #1 is marked missing". */
export function humaniseText(text) {
  return String(text).replace(/\b([a-z][a-z0-9]*(?:_[a-z0-9]+)*)#(\d+)\b/g, (_, c, n) => `${c.replaceAll("_", " ")} #${n}`);
}

/** One sentence a user reads: "driving to the trash can, 1.2 m left", "arrived at trash can #1". */
export function navWords(nav) {
  return humaniseText(navSentence(nav));
}

function navSentence(nav) {
  if (nav.message) return nav.message;
  const left = Number.isFinite(nav.distance_left) ? `, ${nav.distance_left.toFixed(1)} m left` : "";
  const why = nav.reason ? `: ${nav.reason}` : "";
  switch (nav.state) {
    case "planning": return `planning a path to ${what(nav)}`;
    case "driving": return `driving to ${what(nav)}${left}`;
    case "recovering": return `recovering${why || " (blocked)"}`;
    case "verifying": return `checking that ${what(nav)} is there`;
    case "searching": return nav.reason || `looking for ${what(nav)}`;
    case "exploring": return nav.reason || "exploring the room";
    case "succeeded": return nav.kind === "explore" ? nav.reason || "explored the room" : `arrived at ${what(nav)}`;
    case "failed": return nav.reason || `could not reach ${what(nav)}`;
    case "cancelled":
    case "canceled": return nav.reason ? `cancelled: ${nav.reason}` : "cancelled";
    default: return nav.state ? `${human(nav.state)}${why}` : "";
  }
}

/** "trash", "go to the bottle", "stop", "explore" → {kind, object?}. The daemon's parser, if any, has the last word. */
export function parseCommand(text) {
  const t = text.trim().toLowerCase().replace(/[.!?]+$/, "");
  if (!t) return null;
  if (/^(stop|halt|abort|cancel)\b/.test(t)) return { kind: "stop" };
  if (/^(explore|map|start exploring|explore the room)\b/.test(t)) return { kind: "explore" };
  const m = t.match(/^(?:please\s+)?(?:go|drive|navigate|move)\s+(?:to\s+)?(?:the\s+|a\s+)?(.+)$/);
  const object = (m ? m[1] : t).replace(/^(the|a)\s+/, "").trim().replaceAll(" ", "_");
  return { kind: "goto", object };
}
