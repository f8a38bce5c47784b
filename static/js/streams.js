// Streams (admins): list with counts, create with settings, archive, edit a label set,
// rename and merge labels. A rename or merge made anywhere reaches this page live
// (labels.changed): the editor shows the new set, or says so if it holds unsaved edits.

import { api, describe, request } from "./api.js";
import { live } from "./common.js";
import { $, $$, clear, coalesce, el, plural } from "./dom.js";

const data = JSON.parse($("#page-data").textContent);
const outcome = $("#outcome");
const S = {
  streams: [],
  selected: data.selected || null,
  stream: null, // the selected stream as the API last gave it
  dirty: false, // the editor holds edits not saved yet
  own: null, // {stream, cause, until}: the rename or merge this page just asked for
};
const KEYS = [1, 2, 3, 4, 5, 6, 7, 8, 9];
const GREY = "#7f7f7f";

function say(text) {
  outcome.textContent = text;
}

function path(name) {
  return `/api/v1/streams/${encodeURIComponent(name)}`;
}

/** Destructive buttons act on a second press within 4 s (no native dialog). */
function armed(button, text, act) {
  const restore = () => {
    button.classList.remove("confirming");
    button.textContent = button.dataset.text;
    if (button.dataset.aria) button.setAttribute("aria-label", button.dataset.aria);
  };
  if (button.classList.contains("confirming")) {
    restore();
    act();
    return;
  }
  button.dataset.text = button.textContent;
  button.dataset.aria = button.getAttribute("aria-label") || "";
  button.classList.add("confirming");
  button.textContent = text;
  if (button.dataset.aria) button.setAttribute("aria-label", text);
  setTimeout(() => {
    if (button.classList.contains("confirming")) restore();
  }, 4000);
}

// --------------------------------------------------------------- the list
function renderStreams() {
  const show = $("#show-archived").checked;
  const rows = S.streams.filter((s) => show || !s.archived || s.name === S.selected);
  const body = clear($("#streams-body"));
  for (const s of rows) {
    const learner = s.learner === "active" ? `active · ${s.budget}` : s.learner;
    body.append(
      el(
        "tr",
        { dataset: { name: s.name }, "aria-current": s.name === S.selected ? "true" : null },
        el(
          "td",
          {},
          el(
            "a",
            {
              href: `/streams?stream=${encodeURIComponent(s.name)}`,
              class: "stream-link",
              "aria-label": `${s.name}: edit its labels`,
            },
            s.name,
          ),
          s.archived ? [" ", el("span", { class: "badge off" }, "archived")] : null,
        ),
        el("td", {}, learner),
        el("td", { class: "num" }, String(s.objects)),
        el("td", { class: "num col-human" }, String(s.human)),
        el("td", { class: "num" }, String(s.pending_queries)),
        el("td", { class: "num" }, String(s.label_set.labels.length)),
      ),
    );
  }
  $("#streams-empty").hidden = rows.length > 0;
}

async function loadStreams() {
  const res = await api.get("/api/v1/streams", { include_archived: true });
  S.streams = res.data;
  renderStreams();
}

const refreshStreams = coalesce(loadStreams, 1000);

$("#streams-body").addEventListener("click", (ev) => {
  const target = ev.target instanceof Element ? ev.target.closest(".stream-link") : null;
  if (!target) return;
  ev.preventDefault();
  select(target.closest("tr").dataset.name);
});
$("#show-archived").addEventListener("change", renderStreams);

// ------------------------------------------------------------- the editor
function keySelect(key, name) {
  const sel = el("select", { class: "label-key", "aria-label": `Key of ${name || "the new label"}` });
  sel.append(el("option", { value: "" }, "–"));
  for (const k of KEYS) sel.append(el("option", { value: String(k), selected: k === key }, String(k)));
  return sel;
}

function labelRow(d) {
  const name = d.name || "";
  return el(
    "tr",
    { class: "label-row", dataset: { original: name } },
    el(
      "td",
      {},
      el("input", {
        class: "label-name",
        value: name,
        required: true,
        maxlength: 200,
        spellcheck: "false",
        "aria-label": name ? `Name of ${name}` : "Name of the new label",
      }),
    ),
    el(
      "td",
      {},
      el("input", {
        class: "label-aliases",
        value: (d.aliases || []).join(", "),
        spellcheck: "false",
        placeholder: "other spellings, comma-separated",
        "aria-label": `Aliases of ${name || "the new label"}`,
      }),
    ),
    el("td", {}, keySelect(d.key ?? null, name)),
    el(
      "td",
      {},
      el("input", {
        type: "color",
        class: "label-colour",
        value: d.colour || GREY,
        "aria-label": `Colour of ${name || "the new label"}`,
      }),
    ),
    el("td", { class: "num" }, d.objects === undefined || d.objects === null ? "" : String(d.objects)),
    el(
      "td",
      {},
      el(
        "button",
        {
          type: "button",
          class: "small danger remove-label",
          "aria-label": `Remove ${name || "the new label"}`,
          disabled: d.objects ? true : null,
          title: d.objects ? "In use: merge it into another label instead" : null,
        },
        "Remove",
      ),
    ),
  );
}

function renderEditor() {
  const s = S.stream;
  $("#editor").hidden = s === null;
  if (s === null) return;
  $("#editor-stream").textContent = s.name;
  $("#editor-stale").hidden = true;
  const body = clear($("#labels-body"));
  for (const d of s.label_set.labels) body.append(labelRow(d));
  $("#labels-empty").hidden = s.label_set.labels.length > 0;
  $("#labels-closed").checked = s.label_set.closed;
  const from = clear($("#rename-from"));
  const options = clear($("#rename-options"));
  for (const d of s.label_set.labels) {
    from.append(el("option", { value: d.name }, d.name));
    options.append(el("option", { value: d.name }));
  }
  $("#budget-form").hidden = s.learner !== "active";
  if (s.learner === "active") $("#edit-budget").value = String(s.budget);
  const toggle = $("#archive-toggle");
  toggle.textContent = s.archived ? "Un-archive" : "Archive";
  toggle.classList.toggle("danger", !s.archived);
  toggle.setAttribute("aria-label", `${s.archived ? "Un-archive" : "Archive"} stream ${s.name}`);
  S.dirty = false;
}

async function loadEditor() {
  if (!S.selected) return;
  try {
    S.stream = await api.get(path(S.selected));
  } catch (err) {
    S.stream = null;
    say(`Could not open stream ${S.selected}: ${describe(err)}`);
  }
  renderEditor();
}

function select(name) {
  S.selected = name;
  const url = new URL(location.href);
  url.searchParams.set("stream", name);
  history.replaceState(null, "", url);
  renderStreams();
  return loadEditor().then(() => {
    // One column (a tablet): the editor is below the list; bring it into view.
    const box = $("#editor");
    if (!box.hidden && box.getBoundingClientRect().top > innerHeight) box.scrollIntoView();
  });
}

function collect() {
  return {
    closed: $("#labels-closed").checked,
    labels: $$("#labels-body tr.label-row").map((tr) => ({
      name: $(".label-name", tr).value.trim(),
      aliases: $(".label-aliases", tr)
        .value.split(",")
        .map((a) => a.trim())
        .filter(Boolean),
      key: $(".label-key", tr).value ? Number($(".label-key", tr).value) : null,
      colour: $(".label-colour", tr).value,
    })),
  };
}

$("#labels-form").addEventListener("input", () => {
  S.dirty = true;
});
$("#add-label").addEventListener("click", () => {
  const row = labelRow({ name: "", aliases: [], key: null, colour: GREY });
  $("#labels-body").append(row);
  $("#labels-empty").hidden = true;
  S.dirty = true;
  $(".label-name", row).focus();
});
$("#labels-body").addEventListener("click", (ev) => {
  const b = ev.target instanceof Element ? ev.target.closest(".remove-label") : null;
  if (!b) return;
  b.closest("tr").remove();
  S.dirty = true;
});
$("#labels-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  if (!ev.currentTarget.reportValidity()) return;
  const name = S.selected;
  try {
    await request("PUT", `${path(name)}/labels`, { body: collect() });
    await loadEditor();
    say(`Labels of ${name} saved.`);
    refreshStreams();
  } catch (err) {
    say(`Not saved: ${describe(err)}`);
  }
});
$("#editor-reload").addEventListener("click", () => loadEditor());

async function rename(merge) {
  const name = S.selected;
  const label = $("#rename-from").value;
  const to = $("#rename-to").value.trim();
  if (!label || !to) {
    say("Choose a label and what it becomes.");
    return;
  }
  const verb = merge ? "merge" : "rename";
  S.own = { stream: name, cause: verb, until: Date.now() + 10000 };
  try {
    const res = await api.post(`${path(name)}/labels:${verb}`, { label, to });
    $("#rename-to").value = "";
    await loadEditor();
    say(
      `${merge ? `Merged ${label} into ${to}` : `Renamed ${label} to ${to}`}: ` +
        `${plural(res.changed, "object")} relabelled.`,
    );
    refreshStreams();
  } catch (err) {
    say(`Not ${merge ? "merged" : "renamed"}: ${describe(err)}`);
  }
}

$("#rename-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  rename(false);
});
$("#merge-go").addEventListener("click", (ev) => {
  armed(ev.currentTarget, "Confirm merge", () => rename(true));
});
$("#archive-toggle").addEventListener("click", (ev) => {
  const s = S.stream;
  if (!s) return;
  const act = async () => {
    try {
      await request("PATCH", path(s.name), { body: { archived: !s.archived } });
      await Promise.all([loadEditor(), loadStreams()]);
      say(
        s.archived
          ? `Stream ${s.name} un-archived: it takes objects again.`
          : `Stream ${s.name} archived: it refuses new objects and is hidden from lists.`,
      );
    } catch (err) {
      say(`Not changed: ${describe(err)}`);
    }
  };
  if (s.archived) act();
  else armed(ev.currentTarget, "Confirm archive", act);
});

$("#budget-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  if (!ev.currentTarget.reportValidity()) return;
  const name = S.selected;
  try {
    const s = await request("PATCH", path(name), { body: { budget: Number($("#edit-budget").value) } });
    say(`Stream ${name} now asks about ${Math.round(s.budget * 1000) / 10} % of its objects.`);
    refreshStreams();
  } catch (err) {
    say(`Budget not set: ${describe(err)}`);
  }
});

// ----------------------------------------------------------------- create
function parseLabels(text) {
  return text
    .split("\n")
    .map((line) => line.split(",").map((x) => x.trim()).filter(Boolean))
    .filter((parts) => parts.length > 0)
    .map(([name, ...aliases]) => ({ name, aliases }));
}

$("#create-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const form = ev.currentTarget;
  if (!form.reportValidity()) return;
  const name = $("#new-name").value.trim();
  const body = { name };
  if ($("#new-learner").value) body.learner = $("#new-learner").value;
  if ($("#new-budget").value) body.budget = Number($("#new-budget").value);
  const labels = parseLabels($("#new-labels").value);
  // The first nine labels get keys 1–9 in the order given.
  labels.forEach((d, i) => {
    if (i < 9) d.key = i + 1;
  });
  body.label_set = { labels, closed: $("#new-closed").checked };
  try {
    await api.post("/api/v1/streams", body);
    form.reset();
    await loadStreams();
    await select(name);
    say(`Stream ${name} created.`);
  } catch (err) {
    say(`Not created: ${describe(err)}`);
  }
});

// ------------------------------------------------------------------- live
function describeChange(e) {
  const renamed = Object.entries(e.data.renamed || {});
  const what = renamed.map(([a, b]) => `${a} → ${b}`).join(", ");
  const n = plural((e.data.changes || []).length, "object");
  if (e.data.cause === "merge") return `Labels of ${e.stream} merged elsewhere (${what}); ${n} relabelled.`;
  if (e.data.cause === "rename") return `A label of ${e.stream} was renamed elsewhere (${what}); ${n} relabelled.`;
  return `The labels of ${e.stream} changed (${what || "set edited"}).`;
}

live.on("labels.changed", (e) => {
  refreshStreams();
  if (!S.selected || e.stream !== S.selected || !e.data.label_set) return;
  if (S.dirty) {
    $("#editor-stale").hidden = false;
  } else {
    loadEditor();
  }
  const own = S.own && S.own.stream === e.stream && S.own.cause === e.data.cause && Date.now() < S.own.until;
  if (own) S.own = null;
  else if (e.data.cause === "merge" || e.data.cause === "rename") say(describeChange(e));
});
for (const type of ["object.created", "stream.archived", "stream.unarchived", "query.answered"]) {
  live.on(type, () => refreshStreams());
}

// ------------------------------------------------------------------ start
loadStreams().catch((err) => say(`Could not list the streams: ${describe(err)}`));
if (S.selected) loadEditor();
