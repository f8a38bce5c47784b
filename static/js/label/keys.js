// The page's keys outside the text field, and the hint that says which keys act now.

import { $ } from "../dom.js";
import { answer, revisit, skip } from "./answers.js";
import { undo } from "./history.js";
import { S, ui } from "./state.js";
import { focusInput } from "./typeahead.js";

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
