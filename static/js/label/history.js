// My recent answers as the server has them: undo and correct them.

import { api, describe } from "../api.js";
import { clear, coalesce, el, plural } from "../dom.js";
import { show } from "./card.js";
import { loadCard } from "./queue.js";
import { bumpLabel } from "./shortcuts.js";
import { S, say, setButtons, showNotice, stream, ui } from "./state.js";

/** Undo the last answer given here, else (after a reload) the newest one that holds. */
export async function undo() {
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

export const refreshMine = coalesce(async () => {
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

ui.undoBtn.addEventListener("click", () => undo());
