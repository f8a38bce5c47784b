// Accounts and robot keys over the admin API. Destructive buttons ask twice, in place
// (no native dialog): the first press arms them, the second within 4 s acts.

import { api, describe } from "./api.js";
import "./common.js";
import { $, clear, el } from "./dom.js";

const me = JSON.parse($("#page-data").textContent).me;
const outcome = $("#outcome");

function say(text) {
  outcome.textContent = text;
}

function day(iso) {
  return iso ? iso.slice(0, 10) : "";
}

function badge(on, onText, offText) {
  return el("span", { class: `badge ${on ? "on" : "off"}` }, on ? onText : offText);
}

function armed(button, text, act) {
  if (button.classList.contains("confirming")) {
    button.classList.remove("confirming");
    act();
    return;
  }
  const original = button.textContent;
  button.classList.add("confirming");
  button.textContent = text;
  setTimeout(() => {
    button.classList.remove("confirming");
    button.textContent = original;
  }, 4000);
}

async function loadUsers() {
  const res = await api.get("/api/v1/users");
  const body = clear($("#users-body"));
  for (const u of res.data) {
    const action =
      !u.disabled && u.id !== me
        ? el(
            "button",
            {
              type: "button",
              class: "small danger disable-user",
              dataset: { id: u.id },
              "aria-label": `Disable ${u.name}`,
            },
            "Disable",
          )
        : null;
    body.append(
      el(
        "tr",
        { dataset: { id: u.id } },
        el("td", {}, u.name),
        el("td", {}, u.role),
        el("td", {}, badge(!u.disabled, "active", "disabled")),
        el("td", {}, el("time", { datetime: u.created_at }, day(u.created_at))),
        el("td", {}, action),
      ),
    );
  }
}

async function loadKeys() {
  const res = await api.get("/api/v1/keys");
  const body = clear($("#keys-body"));
  for (const k of res.data) {
    const action = !k.revoked_at
      ? el(
          "button",
          {
            type: "button",
            class: "small danger revoke-key",
            dataset: { id: k.id },
            "aria-label": `Revoke key ${k.name}`,
          },
          "Revoke",
        )
      : null;
    body.append(
      el(
        "tr",
        { dataset: { id: k.id } },
        el("td", {}, k.name),
        el("td", {}, el("code", {}, `${k.prefix}…`)),
        el("td", {}, badge(!k.revoked_at, "active", "revoked")),
        el("td", {}, el("time", { datetime: k.created_at }, day(k.created_at))),
        el("td", {}, action),
      ),
    );
  }
}

$("#users-body").addEventListener("click", (ev) => {
  const b = ev.target instanceof Element ? ev.target.closest(".disable-user") : null;
  if (!b) return;
  armed(b, "Confirm disable", async () => {
    try {
      await api.post(`/api/v1/users/${b.dataset.id}/disable`);
      say("Account disabled; its sessions are signed out.");
      await loadUsers();
    } catch (err) {
      say(`Not disabled: ${describe(err)}`);
    }
  });
});

$("#keys-body").addEventListener("click", (ev) => {
  const b = ev.target instanceof Element ? ev.target.closest(".revoke-key") : null;
  if (!b) return;
  armed(b, "Confirm revoke", async () => {
    try {
      await api.del(`/api/v1/keys/${b.dataset.id}`);
      say("Key revoked: the robot using it is refused from now on.");
      await loadKeys();
    } catch (err) {
      say(`Not revoked: ${describe(err)}`);
    }
  });
});

$("#user-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const form = ev.currentTarget;
  if (!form.reportValidity()) return;
  const body = {
    name: $("#new-user-name").value.trim(),
    role: $("#new-user-role").value,
    password: $("#new-user-password").value,
  };
  try {
    const u = await api.post("/api/v1/users", body);
    say(`Account ${u.name} (${u.role}) created.`);
    form.reset();
    await loadUsers();
  } catch (err) {
    say(`Not created: ${describe(err)}`);
  }
});

$("#key-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const form = ev.currentTarget;
  if (!form.reportValidity()) return;
  try {
    const k = await api.post("/api/v1/keys", { name: $("#new-key-name").value.trim() });
    $("#new-key-value").textContent = k.key;
    $("#new-key").hidden = false;
    say(`Key for ${k.name} created. Copy it now: it is not shown again.`);
    form.reset();
    await loadKeys();
  } catch (err) {
    say(`Not created: ${describe(err)}`);
  }
});

$("#copy-key").addEventListener("click", async () => {
  const text = $("#new-key-value").textContent;
  try {
    await navigator.clipboard.writeText(text);
    say("Key copied to the clipboard.");
  } catch {
    const range = document.createRange();
    range.selectNodeContents($("#new-key-value"));
    const sel = window.getSelection();
    sel.removeAllRanges();
    sel.addRange(range);
    say("Select-all done: press Ctrl+C to copy.");
  }
});
