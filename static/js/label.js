// The labelling page: one query at a time, the next one already loaded.
//
// Flow: lease the most valuable free query (POST /queries/next), show its card
// (GET /queries/{id}/card), and prefetch the runner-up (its card and pictures) so
// that after an answer it appears at once. The answer is sent in the background;
// the lease then follows to whatever is shown (POST /queries/{id}/lease); if another
// supervisor got it first, the page moves on to the best free one and says so. Live
// events drop queries that someone else answered or the clusterer withdrew.
//
// Keys (outside the text field): Enter answers with the field's label (the
// suggestion), 1–9 answer with a frequent label, / enters the field, s skips,
// u undoes the last answer. In the field: Enter answers, ↓/↑ pick, Tab completes,
// Esc leaves. Held keys do not repeat answers.

import { ApiError, api, describe } from "./api.js";
import { live } from "./common.js";
import { $, announce, clear, coalesce, confidenceText, el, isUnsure, plural, sourceBadge } from "./dom.js";
import { createViewer } from "./pointviewer.js";

const boot = JSON.parse($("#boot").textContent);
const stream = boot.stream || undefined;
const SAMPLE = 12;
const PRELOAD_WAIT_MS = 1500;
const SUGGESTION_GRACE_MS = 600;
const SWAP_LOCK_MS = 500;
const MAX_SKIPS = 200;
// Said when a key lands just after the card was swapped (it was meant for the one before).
const CHANGED = "The card changed just before that key: nothing was done. Press it again for this one.";

const ui = {
  stage: $("#stage"),
  meta: $("#query-meta"),
  current: $("#current-label"),
  views: $("#views"),
  empty: $("#empty"),
  emptyTitle: $("#empty-title"),
  emptyText: $("#empty-text"),
  revisit: $("#revisit-btn"),
  sats: $("#satellites"),
  satTitle: $("#sat-title"),
  satNote: $("#sat-note"),
  strip: $("#strip"),
  mix: $("#sat-mix"),
  splitForm: $("#split-form"),
  splitInput: $("#split-input"),
  splitCount: $("#split-count"),
  splitLabels: $("#split-labels"),
  splitClear: $("#split-clear"),
  form: $("#answer-form"),
  input: $("#label-input"),
  options: $("#label-options"),
  note: $("#suggestion-note"),
  answerBtn: $("#answer-btn"),
  skipBtn: $("#skip-btn"),
  undoBtn: $("#undo-btn"),
  outcome: $("#outcome"),
  notice: $("#notice"),
  shortcuts: $("#shortcuts"),
  shortcutsEmpty: $("#shortcuts-empty"),
  pending: $("#pending-count"),
  mine: $("#mine"),
  mineEmpty: $("#mine-empty"),
  session: $("#session-count"),
};

const S = {
  current: null, // the card shown
  next: null, // the prefetched card
  cards: new Map(), // query id → Promise<card>
  skipped: [], // query ids skipped on this page
  inflight: new Map(), // query id → Promise of its answer
  undo: [], // {queryId, objectId, label, done}
  mine: new Set(), // query ids answered from this page
  gone: new Set(), // query ids answered or withdrawn (by anyone)
  labels: boot.labels || [], // [{label, count}] most frequent first
  slots: [], // labels on keys 1–9, stable while they stay frequent
  pristine: true, // the field still holds what we put there
  shownAt: 0, // when the current card appeared
  lockedUntil: 0, // keys are ignored until then (the card was just swapped)
  leaseSeq: 0,
  leasing: false, // a lease request is in flight
  lease: null, // {id, promise}: the lease of the card shown, started when it appeared
  emptyAt: 0, // when the server last said no query is free
  answered: 0,
  noticeTimer: null,
  selected: new Set(), // member ids selected in the mosaic (to label them differently)
  history: [], // my recent answers as the server has them (GET /me/answers)
};

// ------------------------------------------------------------------ loading
function preload(urls) {
  const waits = urls.map((u) => {
    const img = new Image();
    img.decoding = "async";
    img.src = u;
    return img.decode().catch(() => undefined);
  });
  const timeout = new Promise((resolve) => setTimeout(resolve, PRELOAD_WAIT_MS));
  return Promise.race([Promise.all(waits), timeout]);
}

function loadCard(queryId, { fresh = false } = {}) {
  if (fresh) S.cards.delete(queryId);
  let p = S.cards.get(queryId);
  if (!p) {
    p = api.get(`/api/v1/queries/${queryId}/card`, { sample: SAMPLE }).then(async (card) => {
      await preload([
        ...card.center.views.map((v) => v.url),
        ...(card.members.best ? [card.members.best.views[0].url] : []),
        ...card.members.sample.map((m) => m.preview),
      ]);
      return card;
    });
    p.catch(() => S.cards.delete(queryId));
    S.cards.set(queryId, p);
    // Keep the cache small: only what is shown, prefetched or just undone matters.
    if (S.cards.size > 12) S.cards.delete(S.cards.keys().next().value);
  }
  return p;
}

function usable(q) {
  return (
    !S.gone.has(q.id) &&
    !S.skipped.includes(q.id) &&
    !S.inflight.has(q.id) &&
    (!q.leased_by || q.leased_by === boot.user)
  );
}

const prefetch = coalesce(async () => {
  const cur = S.current ? S.current.query.id : null;
  let list;
  try {
    list = await api.get("/api/v1/queries", { status: "pending", limit: 25, stream });
  } catch {
    return;
  }
  setPending(list.total);
  if ((S.current ? S.current.query.id : null) !== cur) {
    prefetch(); // the page moved on meanwhile: this runner-up may be the one shown now
    return;
  }
  const cand = list.data.find((q) => q.id !== cur && usable(q));
  if (!S.current) {
    // Idle: lease what just became free, but not in a tight loop if the server disagrees.
    const wait = S.emptyAt + 2000 - Date.now();
    if (cand && !S.leasing && wait <= 0) lease();
    else if (cand && wait > 0) setTimeout(prefetch, wait);
    return;
  }
  if (!cand) {
    S.next = null;
    return;
  }
  if (S.next && S.next.query.id === cand.id) return;
  try {
    const card = await loadCard(cand.id);
    if (!S.gone.has(cand.id) && S.current && S.current.query.id === cur) S.next = card;
  } catch {
    /* it vanished meanwhile: the next prefetch finds another */
  }
}, 250);

/**
 * Lease what is shown, or the best free query when nothing is. A card on screen is
 * never swapped for another under the supervisor's eyes (a key press meant for one
 * object would label the other), except when another supervisor holds it or it was
 * answered or withdrawn meanwhile: then the page moves on, says so, and ignores keys
 * for a moment so that a key already on its way does not land on the new object.
 */
async function lease() {
  const seq = ++S.leaseSeq;
  S.leasing = true;
  try {
    // Claim after our answers have landed, so the queue (and suggestions) include them.
    await Promise.allSettled([...S.inflight.values()]);
    if (seq !== S.leaseSeq) return;
    const shown = S.current;
    let taken = null;
    if (shown) {
      taken = await leaseShown(shown, seq);
      if (seq !== S.leaseSeq || S.current !== shown) return;
      if (taken === null) {
        prefetch();
        return;
      }
    }
    let q;
    try {
      q = await api.post("/api/v1/queries/next", undefined, {
        stream,
        // The most recent skips only: the URL stays short after hours of skipping.
        skip: [...new Set([...S.skipped.slice(-MAX_SKIPS), ...S.inflight.keys()])],
      });
    } catch (err) {
      showNotice(`Could not get the next query: ${describe(err)}`);
      if (!S.current) showEmpty();
      return;
    }
    if (q) leased(q);
    if (seq !== S.leaseSeq || S.current !== shown) return;
    if (!q || S.gone.has(q.id)) {
      S.emptyAt = Date.now();
      if (shown) {
        showNotice(`${taken} — no other query is free.`);
        ui.outcome.append(` ${taken}: query #${shown.query.id}. No other query is free.`);
      }
      showEmpty();
      return;
    }
    try {
      const card = await loadCard(q.id);
      if (seq !== S.leaseSeq || S.current !== shown || S.gone.has(q.id)) return;
      if (shown) S.lockedUntil = Date.now() + SWAP_LOCK_MS;
      // The claim is newer than a card loaded earlier (the suggestion may have changed).
      show({ ...card, query: q });
      if (shown) {
        showNotice(`${taken} — showing the next card.`);
        ui.outcome.append(` ${taken}: query #${shown.query.id}; showing the next card.`);
      }
    } catch (err) {
      showNotice(`Could not load query ${q.id}: ${describe(err)}`);
    }
  } finally {
    if (seq === S.leaseSeq) S.leasing = false;
  }
  prefetch();
}

/**
 * The lease of a card shown from the prefetch, asked for once, when the card appears
 * (after the answers already sent, so that the queue includes them). An answer given
 * on that card waits for it: a card another supervisor took is never answered here,
 * and the key press that tried says so instead of vanishing.
 * Resolves to {ok: true, q} or {ok: false, err}.
 */
function leaseOf(card) {
  const id = card.query.id;
  if (S.lease && S.lease.id === id) return S.lease.promise;
  const before = [...S.inflight.values()];
  const promise = Promise.allSettled(before)
    .then(() => api.post(`/api/v1/queries/${id}/lease`))
    .then(
      (q) => ({ ok: true, q }),
      (err) => ({ ok: false, err }),
    );
  S.lease = { id, promise };
  return promise;
}

/** A card that came from a claim is leased already. */
function leased(q) {
  S.lease = { id: q.id, promise: Promise.resolve({ ok: true, q }) };
}

/** Another supervisor holds it, or it is no longer pending: the page cannot answer it. */
function isTaken(err) {
  return err instanceof ApiError && (err.status === 409 || err.status === 404);
}

/** Why a query cannot be answered here, in words (the server's text names a timestamp). */
function takenText(err) {
  const detail = describe(err);
  if (err instanceof ApiError && err.status === 404) return "Gone (it no longer exists)";
  if (/leased by another/.test(detail)) return "Taken by another supervisor";
  if (/already answered/.test(detail)) return "Already answered by another supervisor";
  if (/withdrawn/.test(detail)) return "Withdrawn (its center joined another cluster)";
  return detail;
}

/**
 * Lease the query on screen. Returns null if it is ours now (or the server could not
 * say: the answer will tell), else why it cannot be answered here.
 */
async function leaseShown(shown, seq) {
  const id = shown.query.id;
  const got = await leaseOf(shown);
  if (got.ok) {
    if (seq === S.leaseSeq && S.current === shown) refreshQuery(got.q);
    return null;
  }
  if (isTaken(got.err)) return takenText(got.err);
  showNotice(`Could not lease query ${id}: ${describe(got.err)}`);
  return null;
}

// ----------------------------------------------------------------- showing
const CAPTIONS = {
  rgb: "RGB",
  depth: "Depth · near bright, far dark",
  top: "Top · looking down",
  side: "Side · from its right",
  front: "Front · from ahead",
  features: "Feature vector (no picture sent)",
};

// One viewer for the page (a WebGL context each card would soon hit the browser's limit).
const viewerRoot = el("div", { class: "viewer", id: "viewer" });
const viewer = createViewer(viewerRoot);
const viewerPick = el("div", { class: "viewer-pick", role: "group", "aria-label": "Show in 3D" });

/** The similarity in words, against the cluster's own (the median member's). */
export function closeness(similarity, typical) {
  if (similarity === null || similarity === undefined || !typical) return null;
  const ratio = similarity / typical;
  if (ratio >= 0.8) return "close";
  if (ratio >= 0.5) return "fairly close";
  return "far";
}

function num(x) {
  return Number(x).toPrecision(3);
}

function figure(v, extra = "") {
  return el(
    "figure",
    { class: `view view-${v.name}${extra}` },
    el("img", { src: v.url, alt: v.alt, width: 240, height: 240, decoding: "async" }),
    el("figcaption", {}, CAPTIONS[v.name] || v.name),
  );
}

function show3d(kind, url, title, button) {
  for (const b of viewerPick.querySelectorAll("button")) b.setAttribute("aria-pressed", String(b === button));
  viewer.show(url, kind, title);
}

function renderViews(card) {
  const c = card.center;
  const best = card.members.best;
  clear(ui.views);
  ui.views.dataset.kind = c.kind;
  if (c.cloud) {
    clear(viewerPick);
    const own = el("button", { type: "button", class: "small", "aria-pressed": "true" }, `Center #${c.id}`);
    own.addEventListener("click", () => show3d(c.kind, c.cloud, `Object ${c.id} in 3D`, own));
    viewerPick.append(own);
    if (best && best.views.length && c.kind === best.kind) {
      const url = c.kind === "points" ? `/api/v1/objects/${best.id}/media/points` : `/api/v1/objects/${best.id}/cloud.npy`;
      const b = el("button", { type: "button", class: "small", "aria-pressed": "false" }, `Member #${best.id}`);
      b.addEventListener("click", () => show3d(c.kind, url, `Object ${best.id} in 3D`, b));
      viewerPick.append(b);
    }
    ui.views.append(
      el("figure", { class: "view view-3d" }, viewerRoot, el("figcaption", {}, "3D · ", viewerPick)),
    );
    viewer.show(c.cloud, c.kind, `Object ${c.id} in 3D`);
  }
  for (const v of c.views) ui.views.append(figure(v));
  if (best && best.views.length) {
    const v = best.views[0];
    const words = closeness(best.similarity, card.members.typical_similarity);
    const bits = [`Most informative member #${best.id}`];
    if (best.points !== null && best.points !== undefined) bits.push(plural(best.points, "point"));
    if (best.similarity !== null) bits.push(`similarity ${num(best.similarity)}${words ? ` (${words})` : ""}`);
    ui.views.append(
      el(
        "figure",
        { class: `view view-${v.name} view-best`, dataset: { id: best.id } },
        el("img", { src: v.url, alt: `${v.alt}: the cluster's most informative member`, width: 240, height: 240, decoding: "async" }),
        el("figcaption", {}, bits.join(" · "), el("span", { class: "why" }, ` — ${best.why}`)),
      ),
    );
  }
  const facts = [];
  if (c.points !== null && c.points !== undefined) facts.push(`The center has ${plural(c.points, "point")}`);
  if (c.extent) {
    const [x, y, z] = c.extent.map((d) => d.toFixed(2));
    facts.push(`size (x × y × z) ${x} × ${y} × ${z} m`);
  }
  if (facts.length) ui.views.append(el("p", { class: "extent" }, facts.join(" · ")));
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

function toggleMember(id, tile) {
  if (S.selected.has(id)) S.selected.delete(id);
  else S.selected.add(id);
  tile.setAttribute("aria-pressed", String(S.selected.has(id)));
  setSplit();
}

function setSplit() {
  const n = S.selected.size;
  ui.splitForm.hidden = n === 0;
  ui.splitCount.textContent = `${plural(n, "member")} selected`;
  clear(ui.splitLabels);
  for (const x of S.labels.slice(0, 30)) ui.splitLabels.append(el("option", { value: x.label }));
}

/** Label the selected members (one action, all or none); the card stays for the rest. */
async function split() {
  const label = ui.splitInput.value.trim();
  const ids = [...S.selected];
  if (!S.current || !ids.length) return;
  if (!label) {
    ui.splitInput.focus();
    say("Type the label for the selected members first.");
    return;
  }
  const card = S.current;
  say("Saving ", el("strong", { class: "label-text" }, label), ` for ${plural(ids.length, "member")}…`);
  let res;
  try {
    res = await api.post("/api/v1/objects/labels", { labels: ids.map((id) => ({ object_id: id, label })) });
  } catch (err) {
    say(`Not saved: ${describe(err)}.`);
    showNotice(`The selected members were not labelled: ${describe(err)}`);
    return;
  }
  S.selected.clear();
  ui.splitInput.value = "";
  bumpLabel(label, ids.length);
  say(
    `Labelled ${plural(ids.length, "member")} as `,
    el("strong", { class: "label-text" }, label),
    `. Now answer for the rest of the cluster.`,
  );
  refreshMine();
  if (S.current !== card) return;
  try {
    const fresh = await loadCard(card.query.id, { fresh: true });
    if (S.current && S.current.query.id === fresh.query.id) {
      const keep = ui.input.value;
      const pristine = S.pristine;
      show({ ...fresh, query: { ...fresh.query, leased_by: card.query.leased_by } });
      if (!pristine) {
        ui.input.value = keep;
        S.pristine = false;
      }
    }
  } catch {
    /* the live events keep the captions right */
  }
  void res;
}

/** A satellite's caption: its label, and how it got it ("predicted 34 %"), unsure flagged. */
function setSat(item, label, source, confidence) {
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
function setCurrent(label, source, confidence) {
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

function renderSuggestion(q) {
  const s = q.suggested;
  clear(ui.note);
  if (s) {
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

function show(card) {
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

function showLoading() {
  S.current = null;
  ui.stage.setAttribute("aria-busy", "true");
  delete ui.stage.dataset.queryId;
  ui.meta.textContent = "Loading the next query…";
  setButtons();
}

function showEmpty() {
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

function refreshQuery(q) {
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
    ui.note.append(" Now suggested: ", el("strong", { class: "label-text" }, now), ".");
  }
  ui.satTitle.textContent = `This answer labels ${plural(q.cluster_size, "object")}`;
}

function setButtons() {
  const has = Boolean(S.current);
  ui.answerBtn.disabled = !has;
  ui.skipBtn.disabled = !has;
  ui.undoBtn.disabled = S.undo.length === 0 && !S.history.some((a) => a.state === "holds");
}

function setPending(n) {
  ui.pending.textContent = String(n);
}

function showNotice(text) {
  ui.notice.textContent = text;
  ui.notice.hidden = false;
  clearTimeout(S.noticeTimer);
  S.noticeTimer = setTimeout(() => {
    ui.notice.hidden = true;
  }, 8000);
}

function say(...parts) {
  clear(ui.outcome);
  ui.outcome.append(...parts);
}

// ------------------------------------------------------------------ acting
function advance() {
  const n = S.next;
  S.next = null;
  if (n && usable(n.query)) {
    show(n);
    leaseOf(n); // asked for now, so that an answer given at once waits for it
  } else showLoading();
  lease();
}

function answer(raw) {
  const label = (raw || "").trim();
  if (!S.current) return;
  if (Date.now() < S.lockedUntil) {
    // The card changed under the key: it was meant for the one before. Say so.
    say(CHANGED);
    return;
  }
  if (!label) {
    focusInput();
    return;
  }
  const card = S.current;
  const qid = card.query.id;
  S.mine.add(qid);
  S.gone.add(qid);
  bumpLabel(label, 1);
  const entry = { queryId: qid, objectId: card.center.id, label, done: null };
  // On a card shown from the prefetch, the answer waits for its lease (a round trip).
  const lease = S.lease && S.lease.id === qid ? S.lease.promise : Promise.resolve({ ok: true });
  entry.done = lease
    .then((got) => {
      if (!got.ok && isTaken(got.err)) throw got.err;
      return api.post(`/api/v1/queries/${qid}/answer`, { label });
    })
    .then(
    (res) => {
      S.inflight.delete(qid);
      S.answered += 1;
      ui.session.textContent = String(S.answered);
      const sats = Math.max(0, res.changed - 1);
      // The default learner's answers relabel the nearest objects anywhere in the stream,
      // not a center's satellites: say so when the object was a satellite or predicted.
      const near = card.center.role !== "center" || card.center.label_source === "predicted";
      say(
        `Labelled 1 + ${plural(sats, near ? "other object" : "satellite")} as `,
        el("strong", { class: "label-text" }, label),
        ". ",
        el("kbd", {}, "u"),
        " undoes it.",
      );
      refreshMine();
      return res;
    },
    (err) => {
      S.inflight.delete(qid);
      S.mine.delete(qid);
      S.undo = S.undo.filter((e) => e !== entry);
      bumpLabel(label, -1);
      setButtons();
      // The status line always ends: the label said, why it was not saved, what is shown.
      const why = isTaken(err) ? `${takenText(err)}: query #${qid}` : `Not saved: ${describe(err)}`;
      const here = S.current ? "showing the next card" : "looking for the next card";
      say(`${why}. `, el("strong", { class: "label-text" }, label), ` was not saved; ${here}.`);
      showNotice(`${why} — ${label} was not saved.`);
      throw err;
    },
  );
  entry.done.catch(() => undefined);
  S.inflight.set(qid, entry.done);
  S.undo.push(entry);
  say("Saving ", el("strong", { class: "label-text" }, label), "…");
  advance();
}

function skip() {
  if (!S.current) return;
  if (Date.now() < S.lockedUntil) {
    say(CHANGED);
    return;
  }
  const qid = S.current.query.id;
  S.skipped.push(qid);
  say(`Skipped query #${qid}.`);
  advance();
}

/** Undo the last answer given here, else (after a reload) the newest one that holds. */
async function undo() {
  let entry = S.undo.pop();
  setButtons();
  if (!entry) {
    const last = S.history.find((a) => a.state === "holds");
    if (!last) {
      say("Nothing to undo.");
      return;
    }
    entry = fromHistory(last);
  }
  await undoEntry(entry);
}

function fromHistory(a) {
  return { queryId: a.query_id, objectId: a.object_id, label: a.label, done: Promise.resolve() };
}

async function undoEntry(entry) {
  try {
    await entry.done;
  } catch {
    say(`Nothing to undo: ${entry.label} was never saved.`);
    return;
  }
  S.undo = S.undo.filter((e) => e.objectId !== entry.objectId);
  setButtons();
  let res;
  try {
    res = await api.del(`/api/v1/objects/${entry.objectId}/label`);
  } catch (err) {
    say(`Not undone: ${describe(err)}.`);
    showNotice(`Could not undo: ${describe(err)}`);
    refreshMine();
    return;
  }
  refreshMine();
  S.mine.delete(entry.queryId);
  S.answered = Math.max(0, S.answered - 1);
  ui.session.textContent = String(S.answered);
  bumpLabel(entry.label, -1);
  const back = entry.queryId !== null && entry.queryId !== undefined;
  const said = [
    "Undid ",
    el("strong", { class: "label-text" }, entry.label),
    `: ${plural(res.changed, "label")} withdrawn`,
    back ? `; query #${entry.queryId} is back.` : ".",
  ];
  if (!back) {
    say(...said);
    return;
  }
  S.gone.delete(entry.queryId);
  try {
    const card = await loadCard(entry.queryId, { fresh: true });
    if (S.current && S.current.query.id !== entry.queryId) S.next = S.current;
    show(card);
  } catch (err) {
    showNotice(`Could not reload query ${entry.queryId}: ${describe(err)}`);
  }
  say(...said);
}

// ------------------------------------------------------------- my answers
const refreshMine = coalesce(async () => {
  let res;
  try {
    res = await api.get("/api/v1/me/answers", { stream, limit: 10 });
  } catch {
    return;
  }
  renderMine(res.data);
}, 400);

const STATES = { undone: "undone", changed: "changed since" };

function renderMine(list) {
  S.history = list;
  setButtons();
  clear(ui.mine);
  ui.mineEmpty.hidden = list.length > 0;
  for (const a of list) {
    const holds = a.state === "holds";
    const item = el(
      "li",
      { class: `mine-item state-${a.state}`, dataset: { id: a.id, object: a.object_id } },
      el("img", { src: a.preview, alt: "", width: 36, height: 36, decoding: "async" }),
      el(
        "span",
        { class: "mine-text" },
        el("strong", { class: "label-text" }, a.label),
        el("span", { class: "muted" }, ` · #${a.object_id}`),
        holds ? "" : el("span", { class: "mine-state" }, ` · ${STATES[a.state]}`),
        a.state === "changed" && a.label_now ? el("span", { class: "muted" }, ` (now ${a.label_now})`) : "",
      ),
    );
    if (holds) {
      const actions = el(
        "span",
        { class: "mine-actions" },
        el(
          "button",
          {
            type: "button",
            class: "small ghost",
            "aria-label": `Undo ${a.label} on object ${a.object_id}`,
            onclick: () => undoEntry(fromHistory(a)),
          },
          "Undo",
        ),
        el(
          "button",
          {
            type: "button",
            class: "small ghost",
            "aria-label": `Correct ${a.label} on object ${a.object_id}`,
            onclick: () => correctForm(item, a),
          },
          "Correct",
        ),
      );
      item.append(actions);
    }
    ui.mine.append(item);
  }
}

function correctForm(item, a) {
  if (item.querySelector("form")) return;
  const input = el("input", {
    type: "text",
    maxlength: 200,
    value: a.label,
    "aria-label": `New label for object ${a.object_id}`,
    list: "split-labels",
  });
  const form = el(
    "form",
    { class: "mine-correct", novalidate: true },
    input,
    el("button", { type: "submit", class: "small" }, "Save"),
  );
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const label = input.value.trim();
    if (!label) return;
    try {
      const res = await api.post(`/api/v1/objects/${a.object_id}/label`, { label });
      bumpLabel(label, 1);
      bumpLabel(a.label, -1);
      say(
        `Corrected object #${a.object_id} to `,
        el("strong", { class: "label-text" }, label),
        `: ${plural(res.changed, "label")} changed.`,
      );
    } catch (err) {
      say(`Not corrected: ${describe(err)}.`);
    }
    refreshMine();
    ui.stage.focus({ preventScroll: true });
  });
  item.append(form);
  input.focus();
  input.select();
}

// ------------------------------------------------------------------ labels
function bumpLabel(label, by) {
  const found = S.labels.find((x) => x.label === label);
  if (found) found.count += by;
  else if (by > 0) S.labels.push({ label, count: by });
  S.labels = S.labels.filter((x) => x.count > 0);
  S.labels.sort((a, b) => b.count - a.count || (a.label < b.label ? -1 : 1));
  renderShortcuts();
}

function renderShortcuts() {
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
}

const refreshLabels = coalesce(async () => {
  try {
    const res = await api.get("/api/v1/labels", { stream });
    S.labels = res.data;
    renderShortcuts();
  } catch {
    /* keep the local counts */
  }
}, 1500);

// ------------------------------------------------------------ type-ahead
let active = -1;

function matches() {
  const text = ui.input.value.trim().toLowerCase();
  const all = S.labels.map((x) => x.label);
  if (!text) return all.slice(0, 8);
  const starts = all.filter((l) => l.toLowerCase().startsWith(text));
  const inside = all.filter((l) => !l.toLowerCase().startsWith(text) && l.toLowerCase().includes(text));
  return [...starts, ...inside].slice(0, 8);
}

function renderOptions() {
  const list = matches();
  clear(ui.options);
  active = Math.min(active, list.length - 1);
  list.forEach((label, i) => {
    ui.options.append(
      el(
        "li",
        {
          id: `label-option-${i}`,
          role: "option",
          class: "option",
          "aria-selected": i === active ? "true" : "false",
          dataset: { label },
          onmousedown: (ev) => {
            ev.preventDefault(); // keep the focus in the field
            ui.input.value = label;
            S.pristine = false;
            closeOptions();
          },
        },
        label,
      ),
    );
  });
  const open = list.length > 0 && document.activeElement === ui.input;
  ui.options.hidden = !open;
  ui.input.setAttribute("aria-expanded", open ? "true" : "false");
  if (active >= 0 && open) ui.input.setAttribute("aria-activedescendant", `label-option-${active}`);
  else ui.input.removeAttribute("aria-activedescendant");
}

function closeOptions() {
  active = -1;
  ui.options.hidden = true;
  ui.input.setAttribute("aria-expanded", "false");
  ui.input.removeAttribute("aria-activedescendant");
}

function focusInput() {
  ui.input.focus();
  ui.input.select();
  renderOptions();
}

ui.input.addEventListener("input", () => {
  S.pristine = false;
  active = -1;
  renderOptions();
});
ui.input.addEventListener("focus", () => renderOptions());
ui.input.addEventListener("blur", () => closeOptions());
ui.input.addEventListener("keydown", (ev) => {
  const list = matches();
  if (ev.key === "ArrowDown" || ev.key === "ArrowUp") {
    ev.preventDefault();
    if (!list.length) return;
    const step = ev.key === "ArrowDown" ? 1 : -1;
    active = (active + step + list.length + 1) % (list.length + 1);
    if (active === list.length) active = -1;
    renderOptions();
  } else if (ev.key === "Enter") {
    ev.preventDefault();
    if (ev.repeat || ev.isComposing) return;
    const chosen = active >= 0 && list[active] ? list[active] : ui.input.value;
    closeOptions();
    ui.stage.focus({ preventScroll: true });
    answer(chosen);
  } else if (ev.key === "Escape") {
    ev.preventDefault();
    if (!ui.options.hidden) closeOptions();
    else ui.stage.focus({ preventScroll: true });
  } else if (ev.key === "Tab" && !ev.shiftKey) {
    const pick = active >= 0 ? list[active] : list[0];
    if (pick && pick !== ui.input.value && ui.input.value.trim()) {
      ev.preventDefault();
      ui.input.value = pick;
      S.pristine = false;
      renderOptions();
    }
  }
});

ui.form.addEventListener("submit", (ev) => {
  ev.preventDefault();
  answer(ui.input.value);
});
ui.skipBtn.addEventListener("click", () => skip());
ui.undoBtn.addEventListener("click", () => undo());
ui.revisit.addEventListener("click", () => revisit());
ui.splitForm.addEventListener("submit", (ev) => {
  ev.preventDefault();
  split();
});
ui.splitClear.addEventListener("click", () => {
  S.selected.clear();
  for (const b of ui.strip.querySelectorAll(".sat-pick")) b.setAttribute("aria-pressed", "false");
  setSplit();
});

function revisit() {
  S.skipped = [];
  ui.revisit.hidden = true;
  lease();
}

// --------------------------------------------------------------- keyboard
document.addEventListener("keydown", (ev) => {
  if (ev.defaultPrevented || ev.ctrlKey || ev.metaKey || ev.altKey || ev.isComposing) return;
  const t = ev.target;
  if (t instanceof Element && t.closest("input, textarea, select, [contenteditable]")) return;
  const onControl = t instanceof Element && t.closest("button, a, summary");
  const key = ev.key;
  if (key === "Enter") {
    if (onControl) return; // the focused button or link acts
    ev.preventDefault();
    if (!ev.repeat) answer(ui.input.value);
  } else if (key === "/") {
    ev.preventDefault();
    focusInput();
  } else if (key === "s" || key === "S") {
    ev.preventDefault();
    if (!ev.repeat) skip();
  } else if (key === "u" || key === "U") {
    ev.preventDefault();
    if (!ev.repeat) undo();
  } else if ((key === "r" || key === "R") && !ui.revisit.hidden) {
    ev.preventDefault();
    revisit();
  } else if (/^[1-9]$/.test(key)) {
    ev.preventDefault();
    const label = S.slots[Number(key) - 1];
    if (!ev.repeat && label) answer(label);
  }
});

// Which keys act now: the page's shortcuts, or typing in the field.
const HINTS = {
  keys: "Keys: Enter answers · 1–9 frequent labels · / to type · s skips · u undoes",
  typing: "Typing: Enter answers · ↓ ↑ choose · Tab completes · Esc leaves the field",
};
function setMode() {
  const mode = document.activeElement === ui.input ? "typing" : "keys";
  document.body.dataset.mode = mode;
  $("#input-hint").textContent = HINTS[mode];
}
document.addEventListener("focusin", setMode);
document.addEventListener("focusout", () => setTimeout(setMode, 0));
setMode();

// ------------------------------------------------------------------- live
function gone(id, why) {
  S.gone.add(id);
  S.cards.delete(id);
  if (S.next && S.next.query.id === id) S.next = null;
  if (S.current && S.current.query.id === id && !S.mine.has(id)) {
    showNotice(why);
    advance();
  }
  prefetch();
}

live.on("query.answered", (e) => {
  const d = e.data;
  if (S.mine.has(d.query_id)) return;
  gone(d.query_id, `Query #${d.query_id} was answered elsewhere (by another supervisor or window): ${d.label}.`);
});
live.on("query.withdrawn", (e) => {
  const d = e.data;
  gone(
    d.query_id,
    `Query #${d.query_id} was withdrawn: its center joined the cluster of object #${d.cluster}.`,
  );
});
live.on("query.created", () => prefetch());
live.on("query.reopened", (e) => {
  S.gone.delete(e.data.id);
  prefetch();
});
live.on("labels.changed", (e) => {
  refreshLabels();
  if (!S.current) return;
  for (const c of e.data.changes || []) {
    const id = Number(c.object_id);
    const li = ui.strip.querySelector(`li[data-id="${id}"]`);
    if (li) setSat(li, c.label, c.source, c.confidence);
    if (id === S.current.center.id) {
      S.current.center = { ...S.current.center, label: c.label, label_source: c.source, label_confidence: c.confidence };
      setCurrent(c.label, c.source, c.confidence);
    }
  }
});
live.on("cluster.changed", (e) => {
  for (const s of e.data.queries || []) {
    if (S.current && S.current.query.id === s.query_id) {
      refreshQuery({ ...S.current.query, cluster_size: s.cluster_size });
    }
    if (S.next && S.next.query.id === s.query_id) S.next.query.cluster_size = s.cluster_size;
  }
  if ((e.data.queries || []).length) prefetch();
});
live.on("ready", () => prefetch());

// Give the lease back when leaving, so another supervisor gets this query at once.
window.addEventListener("pagehide", () => {
  if (!S.current) return;
  const token = (document.cookie.match(/(?:^|;\s*)oscl_csrf=([^;]*)/) || [])[1] || "";
  fetch(`/api/v1/queries/${S.current.query.id}/lease`, {
    method: "DELETE",
    headers: { "X-CSRF-Token": decodeURIComponent(token) },
    credentials: "same-origin",
    keepalive: true,
  }).catch(() => undefined);
});

// ------------------------------------------------------------------ start
renderShortcuts();
refreshMine();
if (typeof boot.pending === "number") setPending(boot.pending);
showLoading();
lease();
