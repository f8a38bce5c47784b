// What every signed-in page shares: the live connection and its indicator in the top bar.

import { Live } from "./live.js";
import { announce } from "./dom.js";

const body = document.body;
const lastId = Number.parseInt(body.dataset.lastEventId || "0", 10);
// A page about one stream listens to that stream only.
export const live = new Live({
  after: Number.isFinite(lastId) ? lastId : 0,
  stream: body.dataset.stream || null,
});

const TEXT = {
  connecting: "Connecting…",
  reconnecting: "Reconnecting…",
  live: "Live",
  offline: "Offline",
};

const indicator = document.getElementById("live-state");
let countdown = null;

function show(state, retryAt) {
  if (!indicator) return;
  indicator.dataset.state = state;
  const text = indicator.querySelector(".live-text");
  clearInterval(countdown);
  const render = () => {
    let label = TEXT[state] || state;
    if (state === "offline" && retryAt) {
      const s = Math.max(0, Math.ceil((retryAt - Date.now()) / 1000));
      label = `Offline, retrying in ${s} s`;
    }
    text.textContent = label;
    indicator.setAttribute(
      "aria-label",
      `Live updates: ${label}${state === "offline" ? ". Activate to retry now" : ""}`,
    );
  };
  render();
  if (state === "offline" && retryAt) countdown = setInterval(render, 1000);
}

let wasLive = false;
live.on("state", ({ state, retryAt }) => {
  show(state, retryAt);
  if (state === "live" && !wasLive) announce("Live updates connected");
  if (state === "offline" && wasLive) announce("Live updates lost; reconnecting");
  wasLive = state === "live";
});
if (indicator) indicator.addEventListener("click", () => live.now());

// Pages add their listeners first (module order), then the socket opens.
queueMicrotask(() => live.connect());
