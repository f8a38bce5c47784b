// One cluster: relabel all of it or one member (a human correction); changes arrive live.

import { api, describe } from "./api.js";
import { live } from "./common.js";
import { $, $$, clear, el, isUnsure, labelText, localTimes, plural, sourceBadge, throttle } from "./dom.js";

const data = JSON.parse($("#page-data").textContent);
const center = data.center;
let after = data.after;
const members = $("#members");
const outcome = $("#outcome");

function say(...parts) {
  clear(outcome);
  outcome.append(...parts);
}

// Known labels for the inputs' suggestions (a <datalist>; text only).
async function loadLabels() {
  try {
    const res = await api.get("/api/v1/labels");
    const list = clear($("#known-labels"));
    for (const x of res.data) list.append(el("option", { value: x.label }));
  } catch {
    /* suggestions are a convenience */
  }
}

// The bar's segments from the left; pending is what is left of it.
const SEGMENTS = ["human", "propagated", "predicted"];

function setMember(li, label, source, confidence) {
  li.dataset.source = source;
  li.toggleAttribute("data-unsure", isUnsure(source, confidence));
  clear(li.querySelector(".member-label")).append(labelText(label));
  clear(li.querySelector(".member-source")).append(sourceBadge(source, confidence));
  li.querySelector(".undo-one").hidden = source !== "human";
  li.classList.remove("changed");
  void li.offsetWidth; // restart the highlight
  li.classList.add("changed");
}

const refreshCounts = throttle(async () => {
  try {
    const c = await api.get(`/api/v1/clusters/${center}`);
    $("#cluster-size").textContent = String(c.size);
    for (const k of [...SEGMENTS, "pending"]) $(`#count-${k}`).textContent = String(c.by_source[k] || 0);
    clear($("#center-label")).append(labelText(c.label));
    clear($("#center-source")).append(sourceBadge(c.label_source, c.label_confidence));
    const svg = $("#breakdown svg");
    if (svg && c.size) {
      let x = 0;
      for (const k of SEGMENTS) {
        const w = (100 * (c.by_source[k] || 0)) / c.size;
        const seg = svg.querySelector(`.seg-${k}`);
        seg.setAttribute("x", x.toFixed(2));
        seg.setAttribute("width", w.toFixed(2));
        x += w;
      }
      svg.setAttribute(
        "aria-label",
        [...SEGMENTS, "pending"].map((k) => `${c.by_source[k] || 0} ${k}`).join(", "),
      );
    }
  } catch (err) {
    if (err.status === 404) say("This object is no longer a center: its cluster was merged.");
  }
}, 500);

$("#relabel-cluster").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const input = $("#cluster-label-input");
  const label = input.value.trim();
  if (!label) return input.focus();
  try {
    const res = await api.post(`/api/v1/objects/${center}/label`, { label });
    say(
      "Relabelled the cluster as ",
      el("strong", { class: "label-text" }, label),
      `: 1 + ${plural(Math.max(0, res.changed - 1), "satellite")} changed.`,
    );
    refreshCounts();
    loadLabels();
  } catch (err) {
    say(`Not relabelled: ${describe(err)}`);
  }
});

function memberForm(li) {
  if (li.querySelector("form")) return li.querySelector("input").focus();
  const form = $("#relabel-template").content.firstElementChild.cloneNode(true);
  const input = form.querySelector("input");
  const id = Number(li.dataset.id);
  input.id = `relabel-${id}`;
  form.querySelector("label").setAttribute("for", input.id);
  form.querySelector("label").textContent = `New label for object ${id}`;
  const current = li.querySelector(".member-label .label-text");
  input.value = current ? current.textContent : "";
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const label = input.value.trim();
    if (!label) return;
    try {
      const res = await api.post(`/api/v1/objects/${id}/label`, { label });
      setMember(li, res.object.label, res.object.label_source, res.object.label_confidence);
      say("Object ", `#${id}`, " is now ", el("strong", { class: "label-text" }, label), ".");
      form.remove();
      li.querySelector(".relabel-one").focus();
      refreshCounts();
    } catch (err) {
      say(`Not relabelled: ${describe(err)}`);
    }
  });
  form.querySelector(".cancel").addEventListener("click", () => {
    form.remove();
    li.querySelector(".relabel-one").focus();
  });
  form.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape") {
      form.remove();
      li.querySelector(".relabel-one").focus();
    }
  });
  li.querySelector(".member-body").append(form);
  input.focus();
  input.select();
}

members.addEventListener("click", async (ev) => {
  const t = ev.target instanceof Element ? ev.target : null;
  const li = t && t.closest(".member");
  if (!li) return;
  if (t.closest(".relabel-one")) memberForm(li);
  if (t.closest(".undo-one")) {
    const id = Number(li.dataset.id);
    try {
      const res = await api.del(`/api/v1/objects/${id}/label`);
      setMember(li, res.object.label, res.object.label_source, res.object.label_confidence);
      say(`Removed the human label of object #${id}; it follows its center again.`);
      refreshCounts();
    } catch (err) {
      say(`Not changed: ${describe(err)}`);
    }
  }
});

function memberItem(m) {
  return el(
    "li",
    {
      class: "member",
      id: `object-${m.id}`,
      dataset: { id: m.id, source: m.label_source },
      "data-unsure": isUnsure(m.label_source, m.label_confidence),
    },
    el("img", {
      class: "thumb",
      src: `/api/v1/objects/${m.id}/views/preview.png`,
      alt: `Object ${m.id}`,
      width: 72,
      height: 72,
      loading: "lazy",
    }),
    el(
      "div",
      { class: "member-body" },
      el("span", { class: "member-id" }, `#${m.id}`),
      el("span", { class: "member-label" }, labelText(m.label)),
      el("span", { class: "member-source" }, sourceBadge(m.label_source, m.label_confidence)),
      el(
        "div",
        { class: "member-actions" },
        el("button", { type: "button", class: "small relabel-one", "aria-label": `Relabel object ${m.id}` }, "Relabel"),
        el(
          "button",
          {
            type: "button",
            class: "small undo-one",
            "aria-label": `Remove the human label of object ${m.id}`,
            hidden: m.label_source !== "human",
          },
          "Remove label",
        ),
      ),
    ),
  );
}

const more = $("#more-btn");
more.addEventListener("click", async () => {
  try {
    const res = await api.get(`/api/v1/objects/${center}/cluster`, { after, limit: 100 });
    const rows = res.data.filter((m) => m.id !== center);
    for (const m of rows) members.append(memberItem(m));
    if (rows.length) after = rows[rows.length - 1].id;
    more.hidden = res.data.length < 100;
  } catch (err) {
    say(`Could not load more: ${describe(err)}`);
  }
});

// Live: label changes of the members shown, and the counts.
live.on("labels.changed", (e) => {
  let touched = false;
  for (const c of e.data.changes || []) {
    const li = document.getElementById(`object-${Number(c.object_id)}`);
    if (li && li.classList.contains("member")) {
      setMember(li, c.label, c.source, c.confidence);
      touched = true;
    }
    if (Number(c.object_id) === center) touched = true;
  }
  if (touched) refreshCounts();
});
live.on("cluster.changed", (e) => {
  const d = e.data;
  const mine = (d.moves || []).some((m) => m.from === center || m.to === center);
  const dissolved = (d.dissolved || []).some((x) => x.object_id === center || x.into === center);
  if (mine || dissolved) refreshCounts();
});

$$(".member").forEach((li) => li.classList.remove("changed"));
localTimes();
loadLabels();
