// What every part of the label page shares: the boot data, the page's elements (ui), its state
// (S), and the status line, notice and buttons that show that state.

import { $, clear } from "../dom.js";

export const boot = JSON.parse($("#boot").textContent);
export const stream = boot.stream || undefined;

export const ui = {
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

export const S = {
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

export function setButtons() {
  const has = Boolean(S.current);
  ui.answerBtn.disabled = !has;
  ui.skipBtn.disabled = !has;
  ui.undoBtn.disabled = S.undo.length === 0 && !S.history.some((a) => a.state === "holds");
}

export function setPending(n) {
  ui.pending.textContent = String(n);
}

export function showNotice(text) {
  ui.notice.textContent = text;
  ui.notice.hidden = false;
  clearTimeout(S.noticeTimer);
  S.noticeTimer = setTimeout(() => {
    ui.notice.hidden = true;
  }, 8000);
}

export function say(...parts) {
  clear(ui.outcome);
  ui.outcome.append(...parts);
}
