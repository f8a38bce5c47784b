// An object's views as the label card shows them: the 3D viewer (LiDAR crops, RGB-D
// clouds), its pictures, the cluster's most informative member, and its size in words.
// Shared by the label page (static/js/label/card.js) and the review page (review.js).

import { clear, el, plural } from "./dom.js";
import { createViewer } from "./pointviewer.js";

export const CAPTIONS = {
  rgb: "RGB",
  depth: "Depth · near bright, far dark",
  top: "Top · looking down",
  side: "Side · from its right",
  front: "Front · from ahead",
  features: "Feature vector (no picture sent)",
};

// One viewer for the page (a WebGL context each card would soon hit the browser's limit).
const viewerRoot = el("div", { class: "viewer", id: "viewer" });
const viewer = createViewer(viewerRoot);
const viewerPick = el("div", { class: "viewer-pick", role: "group", "aria-label": "Show in 3D" });

/** The similarity in words, against the cluster's own (the median member's). */
export function closeness(similarity, typical) {
  if (similarity === null || similarity === undefined || !typical) return null;
  const ratio = similarity / typical;
  if (ratio >= 0.8) return "close";
  if (ratio >= 0.5) return "fairly close";
  return "far";
}

export function num(x) {
  return Number(x).toPrecision(3);
}

/** One picture with its caption (``extra``: more classes for the figure). */
export function figure(v, extra = "") {
  return el(
    "figure",
    { class: `view view-${v.name}${extra}` },
    el("img", { src: v.url, alt: v.alt, width: 240, height: 240, decoding: "async" }),
    el("figcaption", {}, CAPTIONS[v.name] || v.name),
  );
}

function show3d(kind, url, title, button) {
  for (const b of viewerPick.querySelectorAll("button")) b.setAttribute("aria-pressed", String(b === button));
  viewer.show(url, kind, title);
}

/**
 * Fill ``target`` with the views of ``card.center`` (an object with ``id``, ``kind``,
 * ``views``, ``cloud``, ``points``, ``extent``) and, when ``card.members.best`` is
 * given, the cluster's most informative member beside it.
 */
export function renderViews(target, card) {
  const c = card.center;
  const best = card.members ? card.members.best : null;
  const what = card.what || "Center";
  clear(target);
  target.dataset.kind = c.kind;
  if (c.cloud) {
    clear(viewerPick);
    const own = el("button", { type: "button", class: "small", "aria-pressed": "true" }, `${what} #${c.id}`);
    own.addEventListener("click", () => show3d(c.kind, c.cloud, `Object ${c.id} in 3D`, own));
    viewerPick.append(own);
    if (best && best.views.length && c.kind === best.kind) {
      const url = c.kind === "points" ? `/api/v1/objects/${best.id}/media/points` : `/api/v1/objects/${best.id}/cloud.npy`;
      const b = el("button", { type: "button", class: "small", "aria-pressed": "false" }, `Member #${best.id}`);
      b.addEventListener("click", () => show3d(c.kind, url, `Object ${best.id} in 3D`, b));
      viewerPick.append(b);
    }
    target.append(el("figure", { class: "view view-3d" }, viewerRoot, el("figcaption", {}, "3D · ", viewerPick)));
    viewer.show(c.cloud, c.kind, `Object ${c.id} in 3D`);
  }
  for (const v of c.views) target.append(figure(v));
  if (best && best.views.length) {
    const v = best.views[0];
    const words = closeness(best.similarity, card.members.typical_similarity);
    const bits = [`Most informative member #${best.id}`];
    if (best.points !== null && best.points !== undefined) bits.push(plural(best.points, "point"));
    if (best.similarity !== null) bits.push(`similarity ${num(best.similarity)}${words ? ` (${words})` : ""}`);
    target.append(
      el(
        "figure",
        { class: `view view-${v.name} view-best`, dataset: { id: best.id } },
        el("img", { src: v.url, alt: `${v.alt}: the cluster's most informative member`, width: 240, height: 240, decoding: "async" }),
        el("figcaption", {}, bits.join(" · "), el("span", { class: "why" }, ` — ${best.why}`)),
      ),
    );
  }
  const facts = [];
  if (c.points !== null && c.points !== undefined) facts.push(`The ${what.toLowerCase()} has ${plural(c.points, "point")}`);
  if (c.extent) {
    const [x, y, z] = c.extent.map((d) => d.toFixed(2));
    facts.push(`size (x × y × z) ${x} × ${y} × ${z} m`);
  }
  if (facts.length) target.append(el("p", { class: "extent" }, facts.join(" · ")));
}
