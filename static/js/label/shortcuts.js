// The labels on keys 1–9 (a stream's label set, else the most frequent) and their counts.

import { api } from "../api.js";
import { clear, coalesce, el } from "../dom.js";
import { answer } from "./answers.js";
import { S, stream, ui } from "./state.js";
import { refreshOptions } from "./typeahead.js";

let bumps = 0; // local count changes so far (answers given, undone, corrected)

export function bumpLabel(label, by) {
  bumps += 1;
  const found = S.labels.find((x) => x.label === label);
  if (found) found.count += by;
  else if (by > 0) S.labels.push({ label, count: by });
  S.labels = S.labels.filter((x) => x.count > 0);
  S.labels.sort((a, b) => b.count - a.count || (a.label < b.label ? -1 : 1));
  renderShortcuts();
}

export function renderShortcuts() {
  // A stream with a label set (GET /labels?stream= gives each label's key and colour):
  // each label on its own key, in its colour. Otherwise the nine most frequent labels,
  // kept on their keys while they stay frequent. The set is kept while a local count
  // change drops one of its labels (an unused one), until the server says otherwise.
  const own = renderShortcuts;
  const told = S.labels.some((x) => "key" in x);
  const lost = (own.set || []).some((d) => !S.labels.some((x) => x.label === d.label));
  if (stream && (lost || !told) && !own.asking) {
    own.asking = true;
    refreshLabels();
  } else {
    own.asking = false;
    if (told) own.set = S.labels.filter((x) => x.key);
  }
  const set = stream ? own.set || [] : [];
  const top = S.labels.slice(0, 9).map((x) => x.label);
  const keep = [];
  for (let i = 0; i < 9; i += 1) keep.push(S.slots[i] && top.includes(S.slots[i]) ? S.slots[i] : null);
  const missing = top.filter((l) => !keep.includes(l));
  for (let i = 0; i < 9 && missing.length; i += 1) if (!keep[i]) keep[i] = missing.shift();
  if (set.length) keep.fill(null);
  for (const d of set) keep[d.key - 1] = d.label;
  S.slots = keep;
  clear(ui.shortcuts);
  const counts = new Map(S.labels.map((x) => [x.label, x.count]));
  const colours = new Map(set.map((d) => [d.label, d.colour]));
  keep.forEach((label, i) => {
    if (!label) return;
    const button = el(
      "button",
      {
        type: "button",
        class: "shortcut",
        dataset: { slot: i + 1 },
        "aria-label": `Answer ${label} (key ${i + 1})`,
        onclick: () => answer(label),
      },
      el("kbd", {}, String(i + 1)),
      el("span", { class: "label-text" }, label),
      el("span", { class: "shortcut-count" }, String(counts.get(label) || 0)),
    );
    // (Through the CSSOM: the Content-Security-Policy refuses style attributes.)
    if (colours.get(label)) button.style.borderLeft = `6px solid ${colours.get(label)}`;
    ui.shortcuts.append(el("li", {}, button));
  });
  ui.shortcutsEmpty.hidden = keep.some(Boolean);
  refreshOptions(); // the type-ahead open meanwhile offers the labels as they are now
}

export const refreshLabels = coalesce(async () => {
  // The server counts an answer once it has landed: a list read while one is on its way
  // (or given meanwhile) lacks its label, and would take it off the keys and out of the
  // type-ahead until the next refresh. So read after the answers in flight, and again
  // if the local counts moved during the read.
  for (;;) {
    await Promise.allSettled([...S.inflight.values()]);
    const seen = bumps;
    let res;
    try {
      res = await api.get("/api/v1/labels", { stream });
    } catch {
      return; /* keep the local counts */
    }
    if (seen !== bumps || S.inflight.size > 0) continue;
    S.labels = res.data;
    renderShortcuts();
    return;
  }
}, 1500);
