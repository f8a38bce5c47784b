// The label field's type-ahead: matching labels, ↓/↑ to pick, Tab to complete, Enter to answer.

import { clear, el } from "../dom.js";
import { answer } from "./answers.js";
import { S, ui } from "./state.js";

let active = -1;
let shown = []; // the labels offered now, in order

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
  shown = list;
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

/**
 * The labels changed (the server's counts arrived, an answer was counted): while the field
 * is in use, offer the matches as they are now, the one picked with ↓/↑ still picked.
 */
export function refreshOptions() {
  if (document.activeElement !== ui.input) return;
  const picked = active >= 0 ? shown[active] : undefined;
  active = picked === undefined ? -1 : matches().indexOf(picked);
  renderOptions();
}

export function closeOptions() {
  active = -1;
  ui.options.hidden = true;
  ui.input.setAttribute("aria-expanded", "false");
  ui.input.removeAttribute("aria-activedescendant");
}

export function focusInput() {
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
