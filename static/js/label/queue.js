// The query queue: claiming (leases) and loading cards, the runner-up prefetched, moving on.

import { ApiError, api, describe } from "../api.js";
import { coalesce } from "../dom.js";
import { refreshQuery, show, showEmpty, showLoading } from "./card.js";
import { S, boot, setPending, showNotice, stream, ui } from "./state.js";

const SAMPLE = 12;
const PRELOAD_WAIT_MS = 1500;
const SWAP_LOCK_MS = 500;
const MAX_SKIPS = 200;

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

export function loadCard(queryId, { fresh = false } = {}) {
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

export const prefetch = coalesce(async () => {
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
export async function lease() {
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
export function isTaken(err) {
  return err instanceof ApiError && (err.status === 409 || err.status === 404);
}

/** Why a query cannot be answered here, in words (the server's text names a timestamp). */
export function takenText(err) {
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

export function advance() {
  const n = S.next;
  S.next = null;
  if (n && usable(n.query)) {
    show(n);
    leaseOf(n); // asked for now, so that an answer given at once waits for it
  } else showLoading();
  lease();
}
