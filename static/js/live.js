// The event stream (WS /api/v1/events): replay from the last id seen, then live events.
//
// Ids only grow, so reconnecting with ?after=<last id seen> misses nothing and sees
// nothing twice. The socket reconnects by itself with a growing, jittered delay
// (0.5 s … 15 s), at once when the browser comes back online or the tab is shown.
// Events are dispatched by type ("query.created", …); "state" reports the connection.

import { request } from "./api.js";

const MIN_DELAY_MS = 500;
const MAX_DELAY_MS = 15000;

export class Live extends EventTarget {
  constructor({ after = null, stream = null } = {}) {
    super();
    this.last = after;
    this.stream = stream;
    this.ws = null;
    this.state = "connecting";
    this.delay = MIN_DELAY_MS;
    this.timer = null;
    this.retryAt = null;
    this.attempts = 0;
    // Signing out closes this socket from the server (1008) while the sign-out form's own
    // redirect is on its way: leave it to the form, without a check or a reconnect.
    this.leaving = false;
    document.addEventListener("submit", (e) => {
      if (e.target instanceof HTMLFormElement && e.target.matches("form.logout, form[action='/logout']")) {
        this.leaving = true;
      }
    });
    window.addEventListener("online", () => this.now());
    document.addEventListener("visibilitychange", () => {
      if (document.visibilityState === "visible") this.now();
    });
  }

  url() {
    const u = new URL("/api/v1/events", location.href);
    u.protocol = location.protocol === "https:" ? "wss:" : "ws:";
    if (this.last !== null && this.last !== undefined) u.searchParams.set("after", this.last);
    if (this.stream) u.searchParams.set("stream", this.stream);
    return u.toString();
  }

  setState(state, detail = {}) {
    this.state = state;
    this.dispatchEvent(new CustomEvent("state", { detail: { state, ...detail } }));
  }

  connect() {
    clearTimeout(this.timer);
    this.timer = null;
    this.retryAt = null;
    this.attempts += 1;
    this.setState(this.attempts > 1 ? "reconnecting" : "connecting");
    const ws = new WebSocket(this.url());
    this.ws = ws;
    ws.addEventListener("message", (m) => this.onMessage(m));
    ws.addEventListener("close", (ev) => this.onClose(ws, ev));
  }

  onMessage(m) {
    let e;
    try {
      e = JSON.parse(m.data);
    } catch {
      return;
    }
    if (e.type === "ready") {
      this.delay = MIN_DELAY_MS;
      if (e.reset) {
        // The server's log is another one (reset or restored): what this page shows is
        // from the old one, so start over.
        window.location.reload();
        return;
      }
      if (typeof e.last_event_id === "number")
        this.last = Math.max(this.last ?? 0, e.last_event_id);
      this.setState("live");
      this.dispatchEvent(new CustomEvent("ready", { detail: e }));
      return;
    }
    if (typeof e.id === "number") {
      if (this.last !== null && e.id <= this.last) return;
      this.last = e.id;
    }
    this.dispatchEvent(new CustomEvent(e.type, { detail: e }));
    this.dispatchEvent(new CustomEvent("event", { detail: e }));
  }

  async onClose(ws, ev) {
    if (ws !== this.ws) return;
    this.ws = null;
    if (this.leaving) return;
    if (ev.code === 1008) {
      // Refused at the handshake: most likely the session ended (api.js then goes to sign-in).
      try {
        await request("GET", "/api/v1/auth/me");
      } catch {
        return;
      }
    }
    const wait = ev.code === 1013 ? MIN_DELAY_MS : this.delay * (0.75 + Math.random() * 0.5);
    this.delay = Math.min(this.delay * 2, MAX_DELAY_MS);
    this.retryAt = Date.now() + wait;
    this.setState("offline", { retryAt: this.retryAt });
    this.timer = setTimeout(() => this.connect(), wait);
  }

  /** Reconnect now if the socket is down (a click on the indicator, back online). */
  now() {
    if (this.ws === null && this.timer !== null) this.connect();
  }

  on(type, fn) {
    this.addEventListener(type, (ev) => fn(ev.detail));
  }
}
