// The review page: a second look at the labels no human gave, one object at a time.
//
// GET /review/next?stream= gives the object (least sure first; every fifth drawn at
// random, "sampled"); a verdict is POST /review/{id}: agree (the label becomes a human
// one), correct (a relabel, pushed live) or skip. The object's views are the label
// card's (objectviews.js). The agreement rates and the newest verdicts sit beside it.
//
// Keys (outside the text field): a agrees, s skips, c or / enters the field, 1–9
// correct with the label on that key of the stream's set. In the field: Enter corrects,
// Esc leaves.

import { ApiError, api, describe } from "./api.js";
import { live } from "./common.js";
import { $, announce, clear, coalesce, el, plural, sourceBadge } from "./dom.js";
import { closeness, figure, num, renderViews } from "./objectviews.js";

const boot = JSON.parse($("#boot").textContent);
const stream = boot.stream;

const ui = {
  stage: $("#stage"),
  meta: $("#review-meta"),
  shown: $("#review-shown"),
  views: $("#views"),
  context: $("#context"),
  contextNote: $("#context-note"),
  centerViews: $("#center-views"),
  empty: $("#empty"),
  emptyTitle: $("#empty-title"),
  emptyText: $("#empty-text"),
  form: $("#review-form"),
  agree: $("#agree-btn"),
  skip: $("#skip-btn"),
  input: $("#correct-input"),
  correct: $("#correct-btn"),
  datalist: $("#review-labels"),
  keys: $("#review-keys"),
  outcome: $("#outcome"),
  notice: $("#notice"),
  overall: $("#rate-overall"),
  uncertain: $("#rate-uncertain"),
  sampled: $("#rate-sampled"),
  rateNote: $("#rate-note"),
  recent: $("#recent"),
  recentEmpty: $("#recent-empty"),
};

const S = { item: null, busy: false, labels: [], noticeTimer: null, loadSeq: 0, done: new Set(), passed: new Set() };

const WHY = {
  uncertain: "shown as the least sure label of the queue",
  sampled: "drawn at random among the others, to check the confident labels too",
};

function setButtons() {
  const on = Boolean(S.item) && !S.busy;
  ui.agree.disabled = !on;
  ui.skip.disabled = !on;
  ui.correct.disabled = !on || !ui.input.value.trim();
}

function say(...parts) {
  clear(ui.outcome);
  ui.outcome.append(...parts);
}

function showNotice(text) {
  ui.notice.textContent = text;
  ui.notice.hidden = false;
  clearTimeout(S.noticeTimer);
  S.noticeTimer = setTimeout(() => {
    ui.notice.hidden = true;
  }, 8000);
}

function pct(x) {
  return `${Math.round(x * 100)} %`;
}

/** "80 % of 10" (95 % interval in the title); "–" before any review. */
function rateText(node, r) {
  clear(node);
  if (!r || !r.reviews) {
    node.textContent = "–";
    node.title = "no review yet";
    return;
  }
  node.append(pct(r.rate), el("span", { class: "rate-of" }, ` of ${r.reviews}`));
  node.title = `${r.agreed} agreed, ${r.corrected} corrected; 95 % interval ${pct(r.low)}–${pct(r.high)}`;
}

function renderLabels(set) {
  S.labels = set.labels || [];
  clear(ui.datalist);
  clear(ui.keys);
  for (const d of S.labels) {
    ui.datalist.append(el("option", { value: d.name }));
    if (d.key === null || d.key === undefined) continue;
    const swatch = el("span", { class: "swatch", "aria-hidden": "true" });
    swatch.style.background = d.colour; // (CSSOM: the CSP refuses style attributes)
    const b = el(
      "button",
      { type: "button", class: "shortcut", dataset: { label: d.name }, onclick: () => verdictFor(d.name) },
      el("kbd", {}, String(d.key)),
      swatch,
      el("span", { class: "label-text" }, d.name),
    );
    ui.keys.append(el("li", {}, b));
  }
}

function renderContext(item) {
  const c = item.cluster;
  const o = item.object;
  clear(ui.centerViews);
  ui.context.hidden = false;
  if (c.center === o.id) {
    ui.contextNote.textContent = `The center of a cluster of ${plural(c.size, "object")}: a correction relabels its satellites too.`;
    return;
  }
  const words = closeness(c.similarity, c.typical_similarity);
  const sim = c.similarity === null ? "" : `; similarity to it ${num(c.similarity)}${words ? ` (${words})` : ""}`;
  ui.contextNote.textContent = "";
  ui.contextNote.append(
    `A satellite of center #${c.center} (a cluster of ${plural(c.size, "object")}), labelled `,
    c.label === null ? "nothing yet" : el("strong", { class: "label-text" }, c.label),
    ` (${c.label_source})${sim}.`,
  );
  if (c.views.length) {
    const v = c.views[0];
    const f = figure(v, " view-center");
    f.querySelector("figcaption").textContent = `Center #${c.center} · ${f.querySelector("figcaption").textContent}`;
    ui.centerViews.append(f);
  }
  ui.centerViews.append(
    el("p", { class: "small" }, el("a", { href: `/clusters/${c.center}#object-${o.id}` }, "Open the cluster")),
  );
}

function show(item, waiting) {
  S.item = item;
  const o = item.object;
  ui.empty.hidden = true;
  ui.views.hidden = false;
  ui.stage.setAttribute("aria-busy", "false");
  ui.stage.dataset.objectId = String(o.id);
  ui.stage.dataset.reason = item.reason;
  const bits = [`Object #${o.id}`, `stream ${o.stream}`, `${o.role}`];
  if (o.source_ref) bits.push(`robot ref ${o.source_ref}`);
  bits.push(`${plural(waiting, "label")} to review`);
  ui.meta.textContent = bits.join(" · ");
  clear(ui.shown);
  ui.shown.hidden = false;
  ui.shown.append(
    "Labelled ",
    el("strong", { class: "label-text", id: "shown-label" }, o.label),
    " ",
    sourceBadge(o.label_source, o.label_confidence),
    " ",
    el("span", { class: `reason reason-${item.reason}` }, item.reason),
    el("span", { class: "why" }, ` — ${WHY[item.reason]}`),
  );
  renderViews(ui.views, { center: o, what: "Object", members: null });
  renderContext(item);
  ui.input.value = "";
  setButtons();
  if (document.activeElement !== ui.input) ui.stage.focus({ preventScroll: true });
  announce(`Object ${o.id}, labelled ${o.label}: agree, correct or skip`);
}

function showEmpty(text) {
  S.item = null;
  ui.stage.setAttribute("aria-busy", "false");
  delete ui.stage.dataset.objectId;
  ui.meta.textContent = "";
  ui.shown.hidden = true;
  clear(ui.views);
  ui.views.hidden = true;
  ui.context.hidden = true;
  ui.empty.hidden = false;
  if (text) ui.emptyText.textContent = text;
  setButtons();
}

async function load() {
  const seq = ++S.loadSeq;
  ui.stage.setAttribute("aria-busy", "true");
  try {
    const got = await api.get("/api/v1/review/next", { stream, skip: [...S.passed].slice(-100) });
    if (seq !== S.loadSeq) return;
    renderLabels(got.labels);
    if (got.item) show(got.item, got.waiting);
    else showEmpty();
  } catch (err) {
    if (seq !== S.loadSeq) return;
    showEmpty(`Could not load the next label: ${describe(err)}`);
  }
}

const refreshRates = coalesce(async () => {
  const [stats, recent] = await Promise.all([
    api.get("/api/v1/review/stats", { stream }),
    api.get("/api/v1/review", { stream, limit: 8 }),
  ]);
  const s = stats.data[0];
  rateText(ui.overall, s.overall);
  rateText(ui.uncertain, s.by_reason.uncertain);
  rateText(ui.sampled, s.by_reason.sampled);
  const n = s.overall.reviews;
  ui.rateNote.textContent = n
    ? `Reviewers agreed with ${s.overall.agreed} of ${plural(n, "reviewed label")}` +
      ` (95 % interval ${pct(s.overall.low)}–${pct(s.overall.high)}); ${s.skipped} skipped; ${s.waiting} labels no person gave.`
    : `No review yet; ${s.waiting} labels no person gave.`;
  clear(ui.recent);
  ui.recentEmpty.hidden = recent.count > 0;
  for (const r of recent.data) {
    const what =
      r.verdict === "correct"
        ? [`corrected `, el("span", { class: "label-text" }, r.shown_label), " → ", el("strong", { class: "label-text" }, r.label)]
        : [r.verdict === "agree" ? "agreed with " : "skipped ", el("span", { class: "label-text" }, r.shown_label)];
    ui.recent.append(
      el(
        "li",
        { class: `verdict verdict-${r.verdict}`, dataset: { id: r.object_id } },
        el("a", { href: `/clusters/${r.object_id}` }, `#${r.object_id}`),
        " ",
        ...what,
        el("span", { class: "muted small" }, ` · ${r.by || "?"} · ${r.reason}`),
      ),
    );
  }
}, 1000);

async function verdict(kind, label = null) {
  const item = S.item;
  if (!item || S.busy) return;
  const o = item.object;
  const body = { verdict: kind, shown_label: o.label, reason: item.reason };
  if (kind === "correct") body.label = label;
  S.busy = true;
  setButtons();
  say(kind === "correct" ? `Correcting #${o.id}…` : kind === "agree" ? `Agreeing with #${o.id}…` : `Skipping #${o.id}…`);
  try {
    const out = await api.post(`/api/v1/review/${o.id}`, body);
    S.done.add(o.id);
    if (kind === "agree") {
      say("Agreed: ", el("strong", { class: "label-text" }, o.label), ` is now a human label of #${o.id}.`);
    } else if (kind === "correct") {
      const more = out.changed > 1 ? ` (${plural(out.changed, "label")} changed)` : "";
      say(`Corrected #${o.id}: `, el("strong", { class: "label-text" }, out.label), more, ".");
    } else {
      say(`Skipped #${o.id}.`);
    }
    S.busy = false;
    refreshRates();
    await load();
  } catch (err) {
    S.busy = false;
    if (err instanceof ApiError && (err.status === 409 || err.status === 404)) {
      // (Refused for good, e.g. its center's query is leased to another supervisor: this
      // page passes over it, or the queue would show it again.)
      S.passed.add(o.id);
      showNotice(`${describe(err)}. Showing the next label.`);
      say("");
      await load();
    } else {
      showNotice(describe(err));
      say("");
      setButtons();
    }
  }
}

function verdictFor(name) {
  if (!S.item) return;
  if (name.toLowerCase() === String(S.item.object.label).toLowerCase()) verdict("agree");
  else verdict("correct", name);
}

ui.agree.addEventListener("click", () => verdict("agree"));
ui.skip.addEventListener("click", () => verdict("skip"));
ui.input.addEventListener("input", setButtons);
ui.form.addEventListener("submit", (ev) => {
  ev.preventDefault();
  const label = ui.input.value.trim();
  if (!label || !S.item) return;
  ui.input.blur();
  verdictFor(label);
});
ui.input.addEventListener("keydown", (ev) => {
  if (ev.key === "Escape") {
    ui.input.blur();
    ui.stage.focus({ preventScroll: true });
  }
});

document.addEventListener("keydown", (ev) => {
  if (ev.ctrlKey || ev.metaKey || ev.altKey || ev.repeat) return;
  const t = ev.target;
  if (t instanceof HTMLInputElement || t instanceof HTMLTextAreaElement || t instanceof HTMLSelectElement) return;
  if (t instanceof HTMLElement && t.closest("details")) {
    if (ev.key === "Enter" || ev.key === " ") return;
  }
  const k = ev.key;
  if (k === "a") {
    ev.preventDefault();
    verdict("agree");
  } else if (k === "s") {
    ev.preventDefault();
    verdict("skip");
  } else if (k === "c" || k === "/") {
    ev.preventDefault();
    ui.input.focus();
  } else if (/^[1-9]$/.test(k)) {
    const d = S.labels.find((x) => x.key === Number(k));
    if (d) {
      ev.preventDefault();
      verdictFor(d.name);
    }
  }
});

// Someone else labelled the object on screen meanwhile: say so and move on.
live.on("labels.changed", (e) => {
  refreshRates();
  if (!S.item || S.busy) return;
  const id = S.item.object.id;
  if (S.done.has(id)) return;
  const c = (e.data.changes || []).find((x) => Number(x.object_id) === id);
  if (c && (c.source === "human" || c.label !== S.item.object.label)) {
    showNotice(`Object #${id} was labelled ${c.label} (${c.source}) elsewhere meanwhile. Showing the next label.`);
    load();
  }
});

const select = $("#stream-select");
if (select) select.addEventListener("change", () => select.form.submit());

if (stream) {
  load();
  refreshRates();
} else {
  showEmpty("No stream yet: robots create one with their first object.");
  ui.rateNote.textContent = "";
}
