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
//
// The parts, in static/js/label/: state (the shared state and the status line), queue
// (leases, cards loaded and prefetched), card (rendering the card), split (members
// labelled differently), answers (answer, skip), history (my answers: undo, correct),
// shortcuts (keys 1–9), typeahead (the label field), keys (the page's keys) and updates
// (live events). This module starts the page.

import "./common.js";
import { showLoading } from "./label/card.js";
import { refreshMine } from "./label/history.js";
import "./label/keys.js";
import { lease } from "./label/queue.js";
import { renderShortcuts } from "./label/shortcuts.js";
import { boot, setPending } from "./label/state.js";
import "./label/updates.js";

export { closeness } from "./label/card.js";

renderShortcuts();
refreshMine();
if (typeof boot.pending === "number") setPending(boot.pending);
showLoading();
lease();
