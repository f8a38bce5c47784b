// The card: the center's views, its cluster's members, its suggestion and current label.

import { announce, clear, confidenceText, el, isUnsure, plural, sourceBadge } from "../dom.js";
import { closeness, num, renderViews as drawViews } from "../objectviews.js";
import { setSplit, toggleMember } from "./split.js";
import { S, setButtons, ui } from "./state.js";
import { closeOptions } from "./typeahead.js";

export { closeness } from "../objectviews.js";

const SUGGESTION_GRACE_MS = 600;

function renderViews(card) {
  drawViews(ui.views, card);
}

function renderMembers(card) {
  const q = card.query;
  const m = card.members;
  ui.sats.hidden = false;
  ui.satTitle.textContent = `This answer labels ${plural(q.cluster_size, "object")}`;
  const own = m.by_source.human;
  let note =
    m.satellites === 0
      ? "The center alone: no satellites yet"
      : `The center and ${plural(m.satellites, "satellite")}, nearest first`;
  if (own > 0 && m.satellites > 0) note += `; ${own} already carry a human label and keep it`;
  const guessed = m.by_source.predicted || 0;
  if (guessed > 0 && m.satellites > 0) note += `; ${guessed} predicted by the learner`;
  ui.satNote.textContent = `${note}. Select members to label them differently.`;
  clear(ui.mix);
  const mixed = m.far > 0 || m.labels.length > 1;
  ui.mix.hidden = !mixed && m.labels.length === 0;
  if (mixed) ui.mix.append(el("strong", {}, "This cluster may be mixed: "));
  const parts = [];
  if (m.far > 0) parts.push(`${plural(m.far, "member")} far from the center (flagged)`);
  if (m.labels.length) parts.push(`labelled now ${m.labels.map((x) => `${x.label} ${x.count}`).join(" · ")}`);
  const text = parts.join("; ");
  ui.mix.append(mixed ? text : text.charAt(0).toUpperCase() + text.slice(1), parts.length ? "." : "");
  S.selected = new Set([...S.selected].filter((id) => m.sample.some((s) => s.id === id)));
  clear(ui.strip);
  m.sample.forEach((s, i) => {
    const rank =
      m.sample.length > 1 && i === 0
        ? "closest"
        : m.sample.length > 1 && i === m.sample.length - 1
          ? "farthest"
          : null;
    const words = closeness(s.similarity, m.typical_similarity);
    const tile = el(
      "button",
      {
        type: "button",
        class: "sat-pick",
        "aria-pressed": String(S.selected.has(s.id)),
        title: s.similarity === null ? `Object ${s.id}` : `Object ${s.id}: similarity ${num(s.similarity)}${words ? ` (${words})` : ""}`,
        onclick: (ev) => {
          toggleMember(s.id, tile);
          // A click leaves the keys to the page (Enter answers); Space on a focused tile keeps it.
          if (ev.detail > 0) ui.stage.focus({ preventScroll: true });
        },
      },
      el("img", {
        src: s.preview,
        alt: `Satellite ${s.id}${rank ? `, the ${rank}` : ""}${s.far ? ", far from the center" : ""}`,
        width: 72,
        height: 72,
        decoding: "async",
      }),
      s.far ? el("span", { class: "far-flag" }, "far") : null,
    );
    const item = el(
      "li",
      { class: `sat${s.far ? " far" : ""}`, dataset: { id: s.id, rank: rank || "" } },
      tile,
      el("span", { class: "sat-caption" }),
      el("span", { class: "sat-source" }),
    );
    setSat(item, s.label, s.label_source, s.label_confidence);
    ui.strip.append(item);
  });
  const more = m.satellites - m.sample.length;
  if (more > 0) {
    ui.strip.append(
      el(
        "li",
        { class: "sat more" },
        el(
          "a",
          { href: `/clusters/${card.center.cluster}`, "aria-label": `${more} more satellites` },
          `+${more}`,
        ),
      ),
    );
  }
  setSplit();
}

/** A satellite's caption: its label, and how it got it ("predicted 34 %"), unsure flagged. */
export function setSat(item, label, source, confidence) {
  const labelled = source !== "pending" && label !== null && label !== undefined;
  item.querySelector(".sat-caption").textContent = labelled ? label : item.dataset.rank || "";
  const conf = confidenceText(source, confidence);
  const unsure = isUnsure(source, confidence);
  const tag = item.querySelector(".sat-source");
  tag.className = `sat-source src-${labelled ? source : "pending"}`;
  tag.textContent = labelled ? `${source}${conf ? ` ${conf}` : ""}` : "";
  tag.title = unsure ? "low confidence" : "";
  item.toggleAttribute("data-unsure", unsure);
}

/** What the object on screen is labelled now (the learner's guess on an active stream). */
export function setCurrent(label, source, confidence) {
  clear(ui.current);
  // A pending object (the paper's queries always are) has nothing to say here.
  ui.current.hidden = source === "pending" || label === null || label === undefined;
  if (ui.current.hidden) return;
  ui.current.append(
    "Labelled now ",
    el("strong", { class: "label-text" }, label),
    " ",
    sourceBadge(source, confidence),
  );
}

function renderMeta(card) {
  const q = card.query;
  const c = card.center;
  const bits = [`Query #${q.id}`, `object #${c.id}`, `stream ${c.stream}`];
  if (c.source_ref) bits.push(`robot ref ${c.source_ref}`);
  ui.meta.textContent = bits.join(" · ");
}

function setInput(value) {
  ui.input.value = value;
  S.pristine = true;
  closeOptions();
}

/**
 * Whether a guess is a pre-annotation: the label a label import (``oscl import``, kind
 * suggestion) gave this very object, with no similarity measured; not a learner's guess.
 */
export function isPreannotation(s, center) {
  return Boolean(s && center) && s.from_object === center.id && (s.similarity === null || s.similarity === undefined);
}

function renderSuggestion(q) {
  const s = q.suggested;
  clear(ui.note);
  const pre = isPreannotation(s, S.current ? S.current.center : null);
  ui.note.dataset.source = s ? (pre ? "preannotation" : "learner") : "none";
  if (pre) {
    ui.note.append(
      "Pre-annotated as ",
      el("strong", { class: "label-text" }, s.label),
      " by a label import, not by the learner: nobody has confirmed it yet.",
      " Enter confirms it; / to correct it.",
    );
  } else if (s) {
    const typical = S.current ? S.current.members.typical_similarity : null;
    const words = closeness(s.similarity, typical);
    const how =
      s.similarity === null || s.similarity === undefined
        ? ""
        : ` similarity ${num(s.similarity)}${typical ? `, this cluster's members ${num(typical)}` : ""}`;
    ui.note.append(
      "Suggested ",
      el("strong", { class: "label-text" }, s.label),
      words ? " — " : "",
      words ? el("strong", { class: `closeness closeness-${words.replace(" ", "-")}` }, words) : "",
      how ? ` (${how.trim()})` : "",
      ` — the label of the most similar answered object (#${s.from_object}).`,
      words === "far" ? " Look before you accept it." : "",
      " Enter accepts it; / to type over.",
    );
  } else if (S.slots.some(Boolean)) {
    ui.note.textContent = "No suggestion. Press 1–9 for a frequent label, or / to type one.";
  } else {
    ui.note.textContent = "Nobody has answered yet: press / and type what this is.";
  }
}

export function show(card) {
  S.current = card;
  S.shownAt = Date.now();
  ui.empty.hidden = true;
  ui.views.hidden = false;
  ui.stage.setAttribute("aria-busy", "false");
  ui.stage.dataset.queryId = String(card.query.id);
  renderMeta(card);
  setCurrent(card.center.label, card.center.label_source, card.center.label_confidence);
  renderViews(card);
  renderMembers(card);
  setInput(card.query.suggested ? card.query.suggested.label : "");
  renderSuggestion(card.query);
  setButtons();
  if (document.activeElement !== ui.input) ui.stage.focus({ preventScroll: true });
  announce(`Query ${card.query.id}: ${plural(card.query.cluster_size, "object")} to label`);
}

export function showLoading() {
  S.current = null;
  ui.stage.setAttribute("aria-busy", "true");
  delete ui.stage.dataset.queryId;
  ui.meta.textContent = "Loading the next query…";
  setButtons();
}

export function showEmpty() {
  S.current = null;
  ui.stage.setAttribute("aria-busy", "false");
  delete ui.stage.dataset.queryId;
  ui.meta.textContent = "";
  ui.current.hidden = true;
  clear(ui.views);
  ui.views.hidden = true;
  ui.sats.hidden = true;
  ui.empty.hidden = false;
  const skipped = S.skipped.length;
  ui.emptyTitle.textContent = skipped ? "No other pending queries" : "No pending queries";
  ui.emptyText.textContent = skipped
    ? `You skipped ${plural(skipped, "query", "queries")}. New queries appear here by themselves.`
    : "New queries appear here by themselves as robots send objects.";
  ui.revisit.hidden = skipped === 0;
  setInput("");
  ui.note.textContent = "";
  setButtons();
}

export function refreshQuery(q) {
  if (!S.current || S.current.query.id !== q.id) return;
  const before = S.current.query.suggested ? S.current.query.suggested.label : null;
  S.current.query = q;
  const now = q.suggested ? q.suggested.label : null;
  // A fresher suggestion fills an empty field at any time, but replaces one shown only
  // right after the card appeared (the lease follows within a round trip): never while
  // the supervisor may be about to accept what they see.
  const safe = !ui.input.value || Date.now() - S.shownAt < SUGGESTION_GRACE_MS;
  if (now !== before && S.pristine && safe && document.activeElement !== ui.input) {
    setInput(now || "");
    renderSuggestion(q);
  } else if (now !== before && now) {
    const said = isPreannotation(q.suggested, S.current.center) ? " Now pre-annotated (a label import) as " : " Now suggested: ";
    ui.note.append(said, el("strong", { class: "label-text" }, now), ".");
  }
  ui.satTitle.textContent = `This answer labels ${plural(q.cluster_size, "object")}`;
}
