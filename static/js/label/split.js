// Members selected in the mosaic and labelled differently from the rest of the cluster.

import { api, describe } from "../api.js";
import { clear, el, plural } from "../dom.js";
import { show } from "./card.js";
import { refreshMine } from "./history.js";
import { loadCard } from "./queue.js";
import { bumpLabel } from "./shortcuts.js";
import { S, say, showNotice, ui } from "./state.js";

export function toggleMember(id, tile) {
  if (S.selected.has(id)) S.selected.delete(id);
  else S.selected.add(id);
  tile.setAttribute("aria-pressed", String(S.selected.has(id)));
  setSplit();
}

export function setSplit() {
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

ui.splitForm.addEventListener("submit", (ev) => {
  ev.preventDefault();
  split();
});
ui.splitClear.addEventListener("click", () => {
  S.selected.clear();
  for (const b of ui.strip.querySelectorAll(".sat-pick")) b.setAttribute("aria-pressed", "false");
  setSplit();
});
