// Teleop: a pad and W A S D, with a dead-man.
//
// While a direction is held the command is re-sent at 10 Hz (the daemon stops
// the wheels 0.5 s after the last one); releasing, losing focus or hiding the
// tab sends one zero command at once instead of waiting for the timeout.

import * as api from "./api.js";

const RESEND_MS = 100;
const KEYS = { KeyW: "forward", ArrowUp: "forward", KeyS: "back", ArrowDown: "back", KeyA: "left", ArrowLeft: "left", KeyD: "right", ArrowRight: "right" };

export class Teleop {
  constructor(link, { onError }) {
    this.link = link;
    this.onError = onError;
    this.maxLinear = 0.22;
    this.maxAngular = 2.84;
    this.held = new Set(); // "forward" | "back" | "left" | "right"
    this.timer = null;
    this.posting = false;
    this.speed = document.getElementById("speed");
    this.speedVal = document.getElementById("speed-val");
    this.buttons = [...document.querySelectorAll("[data-drive]")];
    this._wire();
    this._showSpeed();
  }

  setLimits(robot) {
    if (robot?.max_linear) this.maxLinear = robot.max_linear;
    if (robot?.max_angular) this.maxAngular = robot.max_angular;
    this._showSpeed();
  }

  _showSpeed() {
    const f = Number(this.speed.value);
    this.speedVal.textContent = `${(f * this.maxLinear).toFixed(2)} m/s`;
  }

  _wire() {
    this.speed.addEventListener("input", () => this._showSpeed());
    for (const b of this.buttons) {
      const dir = b.dataset.drive;
      if (dir === "stop") {
        b.addEventListener("click", () => this.halt());
        continue;
      }
      b.addEventListener("pointerdown", (e) => {
        e.preventDefault();
        b.setPointerCapture?.(e.pointerId);
        this.press(dir);
      });
      for (const ev of ["pointerup", "pointercancel", "lostpointercapture"]) b.addEventListener(ev, () => this.release(dir));
      b.addEventListener("contextmenu", (e) => e.preventDefault()); // long-press on phones
    }
    window.addEventListener("keydown", (e) => {
      if (isTyping(e.target) || e.ctrlKey || e.metaKey || e.altKey) return;
      const dir = KEYS[e.code];
      if (!dir) return;
      e.preventDefault();
      if (!e.repeat) this.press(dir);
    });
    window.addEventListener("keyup", (e) => {
      const dir = KEYS[e.code];
      if (dir) this.release(dir);
    });
    window.addEventListener("blur", () => this.releaseAll());
    document.addEventListener("visibilitychange", () => { if (document.hidden) this.releaseAll(); });
  }

  press(dir) {
    this.held.add(dir);
    this._mark();
    this._send();
    if (!this.timer) this.timer = setInterval(() => this._send(), RESEND_MS);
  }

  release(dir) {
    if (!this.held.delete(dir)) return;
    this._mark();
    if (this.held.size === 0) this._end();
    else this._send();
  }

  releaseAll() {
    if (this.held.size === 0) return;
    this.held.clear();
    this._mark();
    this._end();
  }

  /** The pad's ■: end teleop and send zero velocity (not the emergency STOP, which also cancels navigation). */
  halt() {
    this.held.clear();
    this._mark();
    this._end();
  }

  _end() {
    clearInterval(this.timer);
    this.timer = null;
    this._command(0, 0);
  }

  _mark() {
    for (const b of this.buttons) b.classList.toggle("held", this.held.has(b.dataset.drive));
  }

  twist() {
    const f = Number(this.speed.value);
    const fwd = (this.held.has("forward") ? 1 : 0) - (this.held.has("back") ? 1 : 0);
    const turn = (this.held.has("left") ? 1 : 0) - (this.held.has("right") ? 1 : 0);
    // turning in place wants more rate than a curve; both scale with the speed slider
    const angular = turn * this.maxAngular * f * (fwd ? 0.45 : 0.6);
    return { linear: fwd * this.maxLinear * f, angular };
  }

  _send() {
    const { linear, angular } = this.twist();
    this._command(linear, angular);
  }

  _command(linear, angular) {
    if (this.link.open && this.link.authed) {
      this.link.send({ type: "cmd_vel", linear, angular });
      return;
    }
    // no usable socket (or not authenticated yet): REST, one request in flight at a time
    if (this.posting) return;
    this.posting = true;
    api.call("POST", "/api/cmd_vel", { linear, angular })
      .catch((e) => { this.onError?.(e); if (e.status === 401 || e.status === 403) this.releaseAll(); })
      .finally(() => { this.posting = false; });
  }
}

export function isTyping(el) {
  if (!el) return false;
  const tag = el.tagName;
  if (tag === "INPUT") return !["range", "checkbox", "button", "submit", "radio"].includes(el.type);
  return tag === "TEXTAREA" || tag === "SELECT" || el.isContentEditable;
}
