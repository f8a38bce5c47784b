// Answering and skipping the card shown (the answer is sent while the next card appears).

import { api, describe } from "../api.js";
import { el, plural } from "../dom.js";
import { refreshMine } from "./history.js";
import { advance, isTaken, lease, takenText } from "./queue.js";
import { bumpLabel } from "./shortcuts.js";
import { S, say, setButtons, showNotice, ui } from "./state.js";
import { focusInput } from "./typeahead.js";

// Said when a key lands just after the card was swapped (it was meant for the one before).
const CHANGED = "The card changed just before that key: nothing was done. Press it again for this one.";

export function answer(raw) {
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

export function skip() {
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

ui.form.addEventListener("submit", (ev) => {
  ev.preventDefault();
  answer(ui.input.value);
});
ui.skipBtn.addEventListener("click", () => skip());

ui.revisit.addEventListener("click", () => revisit());

export function revisit() {
  S.skipped = [];
  ui.revisit.hidden = true;
  lease();
}
