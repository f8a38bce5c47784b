// Small DOM helpers. Text always goes in through textContent: a label is never parsed as HTML.

export function $(sel, root = document) {
  return root.querySelector(sel);
}

export function $$(sel, root = document) {
  return Array.from(root.querySelectorAll(sel));
}

/** el("li", {class: "x", dataset: {id: 3}}, "text", child) */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

export function clear(node) {
  while (node.firstChild) node.removeChild(node.firstChild);
  return node;
}

export function toast(message, kind = "info", ms = 4000) {
  const box = document.getElementById("toasts");
  if (!box) return;
  const t = el("div", { class: `toast toast-${kind}` }, message);
  box.append(t);
  setTimeout(() => t.remove(), ms);
}

/** Say something to screen readers without moving focus. */
export function announce(message) {
  const node = document.getElementById("live-announce");
  if (node) node.textContent = message;
}

export function debounce(fn, ms) {
  let timer = null;
  return (...args) => {
    clearTimeout(timer);
    timer = setTimeout(() => fn(...args), ms);
  };
}

/** At most one call per `ms`; the last call in a burst always runs. */
export function throttle(fn, ms) {
  let last = 0;
  let timer = null;
  return (...args) => {
    const wait = last + ms - Date.now();
    clearTimeout(timer);
    if (wait <= 0) {
      last = Date.now();
      fn(...args);
    } else {
      timer = setTimeout(() => {
        last = Date.now();
        fn(...args);
      }, wait);
    }
  };
}

const SOURCES = ["human", "propagated", "predicted", "pending"];
/** Below this confidence a label is flagged as unsure (templates/_macros.html says the same). */
export const LOW_CONFIDENCE = 0.6;

/** "83 %" for a label a learner made with a confidence, else "" (a human label is sure). */
export function confidenceText(source, confidence) {
  if (confidence === null || confidence === undefined) return "";
  if (source !== "propagated" && source !== "predicted") return "";
  return `${Math.round(confidence * 100)} %`;
}

export function isUnsure(source, confidence) {
  return confidenceText(source, confidence) !== "" && confidence < LOW_CONFIDENCE;
}

/** The source as a badge ("predicted · 83 %"), flagged when the learner is unsure. */
export function sourceBadge(source, confidence = null) {
  const known = SOURCES.includes(source) ? source : "pending";
  const c = confidenceText(known, confidence);
  const unsure = isUnsure(known, confidence);
  const out = document.createDocumentFragment();
  out.append(
    el("span", { class: `badge src-${known}`, "data-unsure": unsure }, c ? `${known} · ${c}` : known),
  );
  if (unsure) out.append(" ", el("span", { class: "flag-unsure" }, "low confidence"));
  return out;
}

/** A label as text, or a muted "no label yet". */
export function labelText(label) {
  return label === null || label === undefined
    ? el("span", { class: "muted" }, "no label yet")
    : el("span", { class: "label-text" }, label);
}

export function plural(n, one, many = `${one}s`) {
  return `${n} ${n === 1 ? one : many}`;
}

/**
 * Run an async `fn` soon, at most once per `ms`, never twice at once, and once more
 * after the last request: a burst of live events costs a couple of calls, and a
 * steady stream of them cannot starve it (as a debounce would).
 */
export function coalesce(fn, ms) {
  let running = false;
  let again = false;
  let timer = null;
  let last = 0;
  const schedule = () => {
    if (timer !== null) return;
    timer = setTimeout(run, Math.max(0, last + ms - Date.now()));
  };
  async function run() {
    timer = null;
    if (running) {
      again = true;
      return;
    }
    running = true;
    last = Date.now();
    try {
      await fn();
    } catch {
      /* the next call tries again */
    } finally {
      running = false;
      if (again) {
        again = false;
        schedule();
      }
    }
  }
  return schedule;
}

// <time datetime data-local> elements in the reader's own time zone, to the second
// ("17 Dec 2026, 13:04:31"); the UTC instant stays in the title.
export function localTimes(root = document) {
  const fmt = new Intl.DateTimeFormat(undefined, { dateStyle: "medium", timeStyle: "medium" });
  for (const t of $$("time[datetime][data-local]", root)) {
    const at = new Date(t.dateTime);
    if (Number.isNaN(at.getTime())) continue;
    t.title = at.toISOString().replace(/\.\d+Z$/, "Z");
    t.textContent = fmt.format(at);
  }
}
