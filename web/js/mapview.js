// The map canvas: occupancy grid, robot and footprint, lidar points, planned
// path, goal and objects, in the `map` frame (x right, y up, metres).
//
// Pan with a drag, zoom with the wheel or a pinch. Clicking an object asks to
// go to it; with the goal tool on (or Shift held) pressing on free space and
// dragging picks a goal pose and its heading, as RViz's "2D Goal Pose" does.
// Drawing happens in one requestAnimationFrame when something changed.

const DRAG_PX = 5;
const OBJECT_HIT_PX = 14;
const SIGHTING_MS = 4000;

export class MapView extends EventTarget {
  constructor(canvas) {
    super();
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.view = { cx: 0, cy: 0, scale: 120 }; // world point at the canvas centre; CSS px per metre
    this.follow = true;
    this.userMoved = false; // the user panned or zoomed: never re-frame the view under them
    this.goalTool = false;
    this.robotRadius = 0.105;
    this.pose = null; // {x, y, theta}
    this.scanWorld = new Float32Array(0); // x0, y0, x1, y1 … in map
    this.grid = null; // {image: canvas, resolution, origin, width, height, cells: Uint8Array (0 free,1 occ,2 unknown), known}
    this.path = [];
    this.goal = null;
    this.objects = [];
    this.sightings = []; // recent detections in map coordinates
    this.pointers = new Map();
    this.gesture = null;
    this.dpr = 1;
    this._drawMs = [];
    this.gridMs = [];
    this._draws = 0;
    this._dirty = true;
    this._wire();
    new ResizeObserver(() => this._resize()).observe(canvas);
    this._resize();
  }

  // ------------------------------------------------------------------ data

  setPose(p) {
    this.pose = p;
    this.invalidate();
  }

  /** A scan in the laser frame → points in the map frame, using the current pose. */
  setScan(msg) {
    if (!this.pose) return;
    const { angle_min: a0, angle_increment: da, ranges_mm: rr, laser } = msg;
    const p = this.pose;
    const lx = laser?.x ?? 0, ly = laser?.y ?? 0, lt = laser?.theta ?? 0;
    const c = Math.cos(p.theta), s = Math.sin(p.theta);
    const out = new Float32Array(rr.length * 2);
    let n = 0;
    for (let i = 0; i < rr.length; i++) {
      const r = rr[i];
      if (!r) continue; // 0 = no return
      const a = a0 + i * da + lt;
      const bx = lx + (r / 1000) * Math.cos(a); // base_link
      const by = ly + (r / 1000) * Math.sin(a);
      out[n++] = p.x + c * bx - s * by;
      out[n++] = p.y + s * bx + c * by;
    }
    this.scanWorld = out.subarray(0, n);
    this.invalidate();
  }

  /**
   * An occupancy grid. `pixels` is either ROS-map grey levels (an image, top row = highest y:
   * 0 occupied … 254 free, 205 unknown) or ROS OccupancyGrid data (row 0 = lowest y: -1 unknown,
   * 0..100 percent).
   */
  setGrid({ width, height, resolution, origin, grey = null, occupancy = null }) {
    const t0 = performance.now();
    const img = document.createElement("canvas");
    img.width = width;
    img.height = height;
    const g = img.getContext("2d");
    const id = g.createImageData(width, height);
    const cells = new Uint8Array(width * height); // image order (top row first)
    let known = 0;
    let r0 = height, r1 = -1, c0 = width, c1 = -1; // bounding box of the known cells (image rows)
    const wall = matchMedia("(prefers-color-scheme: dark)").matches ? [236, 240, 245, 255] : [26, 32, 44, 255];
    for (let row = 0; row < height; row++) {
      for (let col = 0; col < width; col++) {
        const i = row * width + col;
        let occ; // 0..1, or -1 unknown
        if (grey) {
          const v = grey[i];
          occ = v === 205 ? -1 : 1 - v / 254;
        } else {
          const v = occupancy[(height - 1 - row) * width + col];
          occ = v < 0 ? -1 : v / 100;
        }
        const o = i * 4;
        if (occ < 0) {
          cells[i] = 2;
          id.data[o + 3] = 0;
          continue;
        }
        known++;
        if (row < r0) r0 = row;
        if (row > r1) r1 = row;
        if (col < c0) c0 = col;
        if (col > c1) c1 = col;
        if (occ >= 0.65) {
          cells[i] = 1;
          id.data.set(wall, o);
        } else {
          // free space as a translucent tint, so the metric grid lines show through on either theme
          cells[i] = occ < 0.196 ? 0 : 2; // map_server's free threshold
          id.data.set([96, 140, 200, Math.round(60 + 60 * (1 - occ))], o);
        }
      }
    }
    g.putImageData(id, 0, 0);
    const first = !this.grid;
    const o = origin || { x: 0, y: 0, theta: 0 };
    // known extent in the map frame (ignoring the rare rotated origin), for "fit"
    const bounds = known ? { x0: o.x + c0 * resolution, x1: o.x + (c1 + 1) * resolution,
                             y0: o.y + (height - 1 - r1) * resolution, y1: o.y + (height - r0) * resolution } : null;
    this.grid = { image: img, width, height, resolution, origin: o, cells, known, bounds };
    this.canvas.dataset.gridKnown = String(known);
    this.gridMs.push(performance.now() - t0); // for bench/dashboard.py
    if (this.gridMs.length > 100) this.gridMs.shift();
    if (first && !this.follow && !this.userMoved) this.fit();
    this.invalidate();
  }

  clearGrid() {
    this.grid = null;
    this.canvas.dataset.gridKnown = "0";
    this.invalidate();
  }

  setPath(points) {
    this.path = (points || []).map((p) => (Array.isArray(p) ? { x: p[0], y: p[1] } : p)).filter((p) => Number.isFinite(p?.x));
    this.invalidate();
  }

  setGoal(g) {
    this.goal = g && Number.isFinite(g.x) ? g : null;
    this.invalidate();
  }

  /** Fresh detections placed in the map (they fade out over a few seconds). */
  setDetections(list) {
    const now = performance.now();
    for (const d of list) {
      if (d.map_position && Number.isFinite(d.map_position.x)) this.sightings.push({ ...d.map_position, cls: d.class, t: now });
    }
    this.sightings = this.sightings.filter((s) => now - s.t < SIGHTING_MS).slice(-200);
    this.invalidate();
  }

  setObjects(list) {
    this.objects = list.filter((o) => Number.isFinite(o.x) && Number.isFinite(o.y));
    this.canvas.dataset.objects = String(this.objects.length);
    this.invalidate();
  }

  /** Cell class at a map point: "free" | "occupied" | "unknown" | null (no grid). */
  cellAt(x, y) {
    const g = this.grid;
    if (!g) return null;
    const dx = x - g.origin.x, dy = y - g.origin.y;
    const c = Math.cos(-g.origin.theta || 0), s = Math.sin(-g.origin.theta || 0);
    const col = Math.floor((c * dx - s * dy) / g.resolution);
    const rowUp = Math.floor((s * dx + c * dy) / g.resolution);
    if (col < 0 || rowUp < 0 || col >= g.width || rowUp >= g.height) return "unknown";
    const v = g.cells[(g.height - 1 - rowUp) * g.width + col];
    return v === 0 ? "free" : v === 1 ? "occupied" : "unknown";
  }

  // ------------------------------------------------------------------ view

  setFollow(on) {
    this.follow = on;
    this.invalidate();
  }

  fit() {
    const W = this.canvas.clientWidth || 1, H = this.canvas.clientHeight || 1;
    let x0, y0, x1, y1;
    if (this.grid?.bounds) {
      ({ x0, y0, x1, y1 } = this.grid.bounds);
      if (this.pose) { // keep the robot in view too
        x0 = Math.min(x0, this.pose.x - 0.5); x1 = Math.max(x1, this.pose.x + 0.5);
        y0 = Math.min(y0, this.pose.y - 0.5); y1 = Math.max(y1, this.pose.y + 0.5);
      }
    } else {
      const p = this.pose || { x: 0, y: 0 };
      x0 = p.x - 2.5; x1 = p.x + 2.5; y0 = p.y - 2.5; y1 = p.y + 2.5;
    }
    this.view.cx = (x0 + x1) / 2;
    this.view.cy = (y0 + y1) / 2;
    this.view.scale = Math.max(10, Math.min(2000, 0.92 * Math.min(W / (x1 - x0), H / (y1 - y0))));
    this.invalidate();
  }

  toScreen(x, y) {
    const v = this.view;
    return [this.canvas.clientWidth / 2 + (x - v.cx) * v.scale, this.canvas.clientHeight / 2 - (y - v.cy) * v.scale];
  }

  toWorld(px, py) {
    const v = this.view;
    return [v.cx + (px - this.canvas.clientWidth / 2) / v.scale, v.cy - (py - this.canvas.clientHeight / 2) / v.scale];
  }

  zoomAt(px, py, factor) {
    this.userMoved = true;
    const [wx, wy] = this.toWorld(px, py);
    this.view.scale = Math.max(10, Math.min(2000, this.view.scale * factor));
    const [nx, ny] = this.toWorld(px, py);
    if (!this.follow) {
      this.view.cx += wx - nx;
      this.view.cy += wy - ny;
    }
    this.invalidate();
  }

  _stopFollowing() {
    this.userMoved = true;
    if (!this.follow) return;
    this.follow = false;
    this.dispatchEvent(new CustomEvent("follow", { detail: false }));
  }

  // ------------------------------------------------------------------ input

  _local(e) {
    const r = this.canvas.getBoundingClientRect();
    return [e.clientX - r.left, e.clientY - r.top];
  }

  _wire() {
    const cv = this.canvas;
    cv.addEventListener("wheel", (e) => {
      e.preventDefault();
      const [px, py] = this._local(e);
      this.zoomAt(px, py, Math.exp(-e.deltaY * (e.deltaMode === 1 ? 0.05 : 0.0015)));
    }, { passive: false });

    cv.addEventListener("pointerdown", (e) => {
      cv.setPointerCapture(e.pointerId);
      const [px, py] = this._local(e);
      this.pointers.set(e.pointerId, { x: px, y: py });
      if (this.pointers.size === 2) {
        this.gesture = { kind: "pinch", ...this._pinchState() };
      } else if (this.pointers.size === 1) {
        const goal = this.goalTool || e.shiftKey;
        this.gesture = { kind: goal ? "goal" : "pan", x0: px, y0: py, lastX: px, lastY: py, moved: false, world: this.toWorld(px, py) };
      }
    });

    cv.addEventListener("pointermove", (e) => {
      const [px, py] = this._local(e);
      const [wx, wy] = this.toWorld(px, py);
      this.dispatchEvent(new CustomEvent("cursor", { detail: { x: wx, y: wy } }));
      const p = this.pointers.get(e.pointerId);
      if (!p) return;
      p.x = px; p.y = py;
      const g = this.gesture;
      if (!g) return;
      if (g.kind === "pinch" && this.pointers.size >= 2) {
        const now = this._pinchState();
        const [wx0, wy0] = this.toWorld(g.mx, g.my);
        this.view.scale = Math.max(10, Math.min(2000, this.view.scale * (now.d / g.d)));
        const [wx1, wy1] = this.toWorld(now.mx, now.my);
        this._stopFollowing();
        this.view.cx += wx0 - wx1;
        this.view.cy += wy0 - wy1;
        Object.assign(g, now);
        this.invalidate();
        return;
      }
      if (Math.hypot(px - g.x0, py - g.y0) > DRAG_PX) g.moved = true;
      if (g.kind === "pan" && g.moved) {
        this._stopFollowing();
        this.view.cx -= (px - g.lastX) / this.view.scale;
        this.view.cy += (py - g.lastY) / this.view.scale;
        cv.style.cursor = "grabbing";
        this.invalidate();
      } else if (g.kind === "goal") {
        this.preview = { x: g.world[0], y: g.world[1], theta: g.moved ? Math.atan2(wy - g.world[1], wx - g.world[0]) : null };
        this.invalidate();
      }
      g.lastX = px; g.lastY = py;
    });

    const end = (e) => {
      if (!this.pointers.delete(e.pointerId)) return;
      const g = this.gesture;
      cv.style.cursor = "";
      if (this.pointers.size > 0) {
        // pinch → one finger left: carry on panning from there without a jump
        const [[, q]] = this.pointers;
        this.gesture = { kind: "pan", x0: q.x, y0: q.y, lastX: q.x, lastY: q.y, moved: true, world: this.toWorld(q.x, q.y) };
        return;
      }
      this.gesture = null;
      if (!g || e.type === "pointercancel") { this.preview = null; this.invalidate(); return; }
      if (g.kind === "goal") {
        const pv = this.preview || { x: g.world[0], y: g.world[1], theta: null };
        this.preview = null;
        this.invalidate();
        this.dispatchEvent(new CustomEvent("goal", { detail: pv }));
      } else if (g.kind === "pan" && !g.moved) {
        const hit = this.objectAt(g.x0, g.y0);
        if (hit) this.dispatchEvent(new CustomEvent("object", { detail: hit }));
      }
    };
    cv.addEventListener("pointerup", end);
    cv.addEventListener("pointercancel", end);
    cv.addEventListener("pointerleave", () => this.dispatchEvent(new CustomEvent("cursor", { detail: null })));
  }

  _pinchState() {
    const [a, b] = [...this.pointers.values()];
    return { d: Math.max(1, Math.hypot(a.x - b.x, a.y - b.y)), mx: (a.x + b.x) / 2, my: (a.y + b.y) / 2 };
  }

  objectAt(px, py) {
    let best = null, bestD = OBJECT_HIT_PX;
    for (const o of this.objects) {
      const [sx, sy] = this.toScreen(o.x, o.y);
      const d = Math.hypot(sx - px, sy - py);
      if (d < bestD) { best = o; bestD = d; }
    }
    return best;
  }

  // ------------------------------------------------------------------ drawing

  _resize() {
    this.dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(this.canvas.clientWidth * this.dpr));
    const h = Math.max(1, Math.round(this.canvas.clientHeight * this.dpr));
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    this.invalidate();
  }

  invalidate() {
    if (this._dirty && this._raf) return;
    this._dirty = true;
    this._raf = requestAnimationFrame(() => { this._raf = 0; this._draw(); });
  }

  /** Draw-time statistics (ms) over the last few hundred frames, for bench/dashboard.py. */
  stats() {
    const s = [...this._drawMs].sort((a, b) => a - b);
    const q = (f) => (s.length ? s[Math.min(s.length - 1, Math.floor(f * s.length))] : 0);
    return { draws: this._draws, p50_ms: q(0.5), p99_ms: q(0.99), max_ms: s.length ? s[s.length - 1] : 0 };
  }

  _draw() {
    const t0 = performance.now();
    try {
      this._drawFrame();
    } finally {
      this._draws++;
      this._drawMs.push(performance.now() - t0);
      if (this._drawMs.length > 600) this._drawMs.shift();
    }
  }

  _drawFrame() {
    this._dirty = false;
    const ctx = this.ctx, cv = this.canvas;
    const W = cv.clientWidth, H = cv.clientHeight, v = this.view;
    if (this.follow && this.pose) { v.cx = this.pose.x; v.cy = this.pose.y; }
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    this._drawMetricGrid(W, H);

    // world transform: map metres → CSS px, y up
    const world = () => ctx.setTransform(this.dpr * v.scale, 0, 0, -this.dpr * v.scale, this.dpr * (W / 2 - v.cx * v.scale), this.dpr * (H / 2 + v.cy * v.scale));

    if (this.grid) {
      const g = this.grid;
      world();
      ctx.translate(g.origin.x, g.origin.y);
      if (g.origin.theta) ctx.rotate(g.origin.theta);
      // image rows run downwards from the top (highest y): flip back
      ctx.translate(0, g.height * g.resolution);
      ctx.scale(g.resolution, -g.resolution);
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(g.image, 0, 0);
    }
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);

    if (this.path.length > 1) {
      ctx.strokeStyle = "#3b82f6";
      ctx.lineWidth = 3;
      ctx.lineJoin = "round";
      ctx.beginPath();
      this.path.forEach((p, i) => { const [x, y] = this.toScreen(p.x, p.y); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
      ctx.stroke();
    }
    if (this.goal) this._drawPoseMarker(this.goal, "#3b82f6");
    if (this.preview) this._drawPoseMarker(this.preview, "#f59e0b");

    // lidar points
    const pts = this.scanWorld;
    let drawn = 0;
    ctx.fillStyle = "#f43f5e";
    const sz = Math.max(2, Math.min(4, v.scale * 0.02));
    for (let i = 0; i < pts.length; i += 2) {
      const [x, y] = this.toScreen(pts[i], pts[i + 1]);
      if (x < -sz || y < -sz || x > W + sz || y > H + sz) continue;
      ctx.fillRect(x - sz / 2, y - sz / 2, sz, sz);
      drawn++;
    }
    cv.dataset.scanPoints = String(drawn);

    this._drawSightings();
    for (const o of this.objects) this._drawObject(o);
    if (this.pose) this._drawRobot(this.pose);
  }

  _drawMetricGrid(W, H) {
    // 1 m lines (0.5 m when zoomed in) so distances can be read off the map
    const ctx = this.ctx;
    const step = this.view.scale > 250 ? 0.5 : this.view.scale < 30 ? 5 : 1;
    const [x0, y1] = this.toWorld(0, 0), [x1, y0] = this.toWorld(W, H);
    ctx.strokeStyle = "rgba(128,140,160,0.14)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) { const [sx] = this.toScreen(x, 0); ctx.moveTo(Math.round(sx) + 0.5, 0); ctx.lineTo(Math.round(sx) + 0.5, H); }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) { const [, sy] = this.toScreen(0, y); ctx.moveTo(0, Math.round(sy) + 0.5); ctx.lineTo(W, Math.round(sy) + 0.5); }
    ctx.stroke();
  }

  _drawRobot(p) {
    const ctx = this.ctx;
    const [x, y] = this.toScreen(p.x, p.y);
    const r = Math.max(4, this.robotRadius * this.view.scale);
    ctx.fillStyle = "rgba(59,130,246,0.30)";
    ctx.strokeStyle = "#60a5fa";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.arc(x, y, r, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(x, y);
    ctx.lineTo(x + Math.cos(p.theta) * r * 1.4, y - Math.sin(p.theta) * r * 1.4);
    ctx.stroke();
  }

  _drawPoseMarker(g, colour) {
    const ctx = this.ctx;
    const [x, y] = this.toScreen(g.x, g.y);
    ctx.strokeStyle = colour;
    ctx.fillStyle = colour;
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.arc(x, y, 6, 0, 2 * Math.PI);
    ctx.stroke();
    if (g.theta !== null && g.theta !== undefined && Number.isFinite(g.theta)) {
      const ex = x + Math.cos(g.theta) * 26, ey = y - Math.sin(g.theta) * 26;
      ctx.beginPath();
      ctx.moveTo(x, y);
      ctx.lineTo(ex, ey);
      ctx.stroke();
      const a = Math.atan2(ey - y, ex - x);
      ctx.beginPath();
      ctx.moveTo(ex, ey);
      ctx.lineTo(ex - 8 * Math.cos(a - 0.5), ey - 8 * Math.sin(a - 0.5));
      ctx.lineTo(ex - 8 * Math.cos(a + 0.5), ey - 8 * Math.sin(a + 0.5));
      ctx.fill();
    }
  }

  _drawSightings() {
    if (!this.sightings.length) return;
    const ctx = this.ctx, now = performance.now();
    let fresh = false;
    for (const s of this.sightings) {
      const age = now - s.t;
      if (age > SIGHTING_MS) continue;
      fresh = true;
      const [x, y] = this.toScreen(s.x, s.y);
      ctx.strokeStyle = `rgba(16,185,129,${(1 - age / SIGHTING_MS).toFixed(2)})`;
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(x, y - 6); ctx.lineTo(x + 6, y); ctx.lineTo(x, y + 6); ctx.lineTo(x - 6, y); ctx.closePath();
      ctx.stroke();
    }
    if (fresh) setTimeout(() => this.invalidate(), 250); // keep fading when nothing else redraws
  }

  _drawObject(o) {
    const ctx = this.ctx;
    const [x, y] = this.toScreen(o.x, o.y);
    const conf = Math.max(0.15, Math.min(1, o.confidence ?? 1));
    const colour = o.missing ? "150,150,150" : "250,204,21";
    ctx.fillStyle = `rgba(${colour},${o.missing ? 0.35 : conf})`;
    ctx.strokeStyle = `rgba(${colour},0.95)`;
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.arc(x, y, 7, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
    ctx.font = "12px system-ui, sans-serif";
    ctx.textBaseline = "middle";
    const name = o.label || o.name;
    const label = o.missing ? `${name} (missing)` : name;
    const dark = matchMedia("(prefers-color-scheme: dark)").matches;
    ctx.lineWidth = 3;
    ctx.lineJoin = "round";
    ctx.strokeStyle = dark ? "rgba(0,0,0,0.7)" : "rgba(255,255,255,0.85)";
    ctx.strokeText(label, x + 10, y);
    ctx.fillStyle = o.missing ? "#6b7280" : dark ? "#fde68a" : "#92400e";
    ctx.fillText(label, x + 10, y);
  }
}
