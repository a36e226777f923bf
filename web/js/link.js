// The WebSocket link to /ws: reconnects with exponential back-off and jitter,
// treats a silent socket as dead (the daemon sends pose at >= 10 Hz, so
// seconds of silence mean a half-open connection), and authenticates with the
// stored token when the daemon asks for one.

import { askToken, token } from "./api.js";

const SILENCE_MS = 4000;
const MIN_DELAY_MS = 300;
const MAX_DELAY_MS = 8000;

export class Link extends EventTarget {
  constructor(url) {
    super();
    this.url = url;
    this.ws = null;
    this.state = "connecting"; // connecting | connected | reconnecting
    this.authRequired = false;
    this.authed = false;
    this.hello = null;
    this.attempt = 0;
    this.lastMessage = 0;
    this.everConnected = false;
    this._timer = null;
    this._watchdog = setInterval(() => this._checkSilence(), 1000);
    // a token typed for a REST call authenticates the socket too
    window.addEventListener("robotd-token", (e) => { if (this.authRequired && !this.authed) this.send({ type: "auth", token: e.detail }); });
  }

  connect() {
    clearTimeout(this._timer);
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch {
      this._scheduleReconnect();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.lastMessage = performance.now();
    };
    ws.onmessage = (ev) => {
      this.lastMessage = performance.now();
      let msg;
      try { msg = JSON.parse(ev.data); } catch { return; }
      this._handle(msg);
    };
    ws.onclose = () => {
      if (this.ws !== ws) return;
      this.ws = null;
      this._setState("reconnecting");
      this._scheduleReconnect();
    };
    ws.onerror = () => { /* onclose follows and schedules the retry */ };
  }

  _handle(msg) {
    if (msg.type === "hello") {
      const wasReconnect = this.everConnected;
      this.hello = msg;
      this.attempt = 0;
      this.everConnected = true;
      this.authRequired = !!msg.auth_required;
      this.authed = !this.authRequired;
      this._setState("connected");
      if (this.authRequired) this._authenticate();
      this.dispatchEvent(new CustomEvent("hello", { detail: { ...msg, reconnect: wasReconnect } }));
      return;
    }
    if (msg.type === "auth") {
      this.authed = !!msg.ok;
      if (!msg.ok) {
        askToken({ wrong: true, force: true }).then((t) => { if (t) this.send({ type: "auth", token: t }); });
      }
    }
    this.dispatchEvent(new CustomEvent(msg.type, { detail: msg }));
  }

  async _authenticate() {
    let t = token();
    if (!t) t = await askToken();
    if (t) this.send({ type: "auth", token: t });
  }

  _setState(s) {
    if (this.state === s) return;
    this.state = s;
    this.dispatchEvent(new CustomEvent("state", { detail: s }));
  }

  _scheduleReconnect() {
    clearTimeout(this._timer);
    const base = Math.min(MAX_DELAY_MS, MIN_DELAY_MS * 2 ** this.attempt);
    const delay = base * (0.75 + Math.random() * 0.5);
    this.attempt += 1;
    this.nextRetryAt = Date.now() + delay;
    this._timer = setTimeout(() => this.connect(), delay);
  }

  _checkSilence() {
    if (this.ws && this.ws.readyState === WebSocket.OPEN && performance.now() - this.lastMessage > SILENCE_MS) {
      const ws = this.ws;
      this.ws = null;
      try { ws.close(); } catch { /* already gone */ }
      this._setState("reconnecting");
      this._scheduleReconnect();
    }
  }

  get open() {
    return !!this.ws && this.ws.readyState === WebSocket.OPEN && this.state === "connected";
  }

  send(obj) {
    if (!this.open) return false;
    try {
      this.ws.send(JSON.stringify(obj));
      return true;
    } catch {
      return false;
    }
  }
}
