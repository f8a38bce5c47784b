// Plots as inline SVG, drawn with DOM calls (no library, no inline script or style).
// Colours come from CSS classes (s1…s5 strokes, f1…f4 fills), so the page's CSP holds.

import { clear, el } from "./dom.js";

const NS = "http://www.w3.org/2000/svg";
const W = 560;
const H = 190;
const M = { left: 46, right: 14, top: 10, bottom: 26 };

function s(tag, attrs = {}, text) {
  const node = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) node.setAttribute(k, String(v));
  if (text !== undefined) node.textContent = text;
  return node;
}

/** The smallest 1, 2, 5 × 10^k at or above `v` (an axis maximum people read easily). */
export function niceMax(v) {
  if (!(v > 0)) return 1;
  const p = 10 ** Math.floor(Math.log10(v));
  for (const m of [1, 2, 5, 10]) if (m * p >= v) return m * p;
  return 10 * p;
}

function fmtTime(d, withSeconds) {
  const pad = (n) => String(n).padStart(2, "0");
  const t = `${pad(d.getHours())}:${pad(d.getMinutes())}`;
  return withSeconds ? `${t}:${pad(d.getSeconds())}` : t;
}

function fmtNum(v, percent) {
  if (percent) return `${Math.round(v * 100)}%`;
  if (v >= 1000) return `${(v / 1000).toFixed(v >= 10000 ? 0 : 1)}k`;
  return Number.isInteger(v) ? String(v) : v.toFixed(1);
}

/**
 * Draw one chart into `figure` (its `.chart-body`).
 * spec: {times: Date[], bucketS, kind: "line" | "bars" | "stacked", percent?, yMax?,
 *        series: [{name, values: (number|null)[], n: 1..5, dashed?}], summary}
 */
export function drawChart(figure, spec) {
  const body = clear(figure.querySelector(".chart-body"));
  const n = spec.times.length;
  const svg = s("svg", {
    viewBox: `0 0 ${W} ${H}`,
    role: "img",
    "aria-label": spec.summary,
    preserveAspectRatio: "xMidYMid meet",
  });
  body.append(svg);
  const pw = W - M.left - M.right;
  const ph = H - M.top - M.bottom;
  if (n === 0) {
    svg.append(s("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "nodata" }, "No data yet"));
    return;
  }
  let yMax = spec.yMax;
  if (yMax === undefined) {
    let top = 0;
    for (const ser of spec.series) for (const v of ser.values) if (v !== null && v > top) top = v;
    yMax = niceMax(top);
  }
  const step = pw / n;
  const x = (i) => M.left + (i + 0.5) * step;
  const y = (v) => M.top + ph * (1 - Math.min(Math.max(v / yMax, 0), 1));

  for (const f of [0, 0.5, 1]) {
    const yy = y(f * yMax);
    svg.append(s("line", { x1: M.left, x2: W - M.right, y1: yy, y2: yy, class: f === 0 ? "axis" : "grid" }));
    svg.append(s("text", { x: M.left - 6, y: yy + 4, "text-anchor": "end", class: "tick" }, fmtNum(f * yMax, spec.percent)));
  }
  const marks = n === 1 ? [0] : n === 2 ? [0, 1] : [0, Math.floor((n - 1) / 2), n - 1];
  for (const i of marks) {
    // The end labels hang inwards so that they are never cut at the edges.
    const anchor = n > 1 && i === 0 ? "start" : n > 1 && i === n - 1 ? "end" : "middle";
    const xx = anchor === "start" ? M.left : anchor === "end" ? W - M.right : x(i);
    svg.append(
      s("text", { x: xx, y: H - 8, "text-anchor": anchor, class: "tick" }, fmtTime(spec.times[i], spec.bucketS < 60)),
    );
  }

  if (spec.kind === "bars") {
    const ser = spec.series[0];
    const bw = Math.max(1, step * 0.78);
    ser.values.forEach((v, i) => {
      if (v === null || v <= 0) return;
      svg.append(s("rect", { x: x(i) - bw / 2, y: y(v), width: bw, height: y(0) - y(v), class: "bar" }));
    });
  } else if (spec.kind === "stacked") {
    // Bottom to top in series order; each value is a share in [0, 1].
    const base = new Array(n).fill(0);
    spec.series.forEach((ser) => {
      const lower = base.slice();
      const upper = base.map((b, i) => b + (ser.values[i] || 0));
      const pts = [];
      const xs = (i) => (n === 1 ? [M.left, W - M.right] : [x(i)]);
      for (let i = 0; i < n; i += 1) for (const xx of xs(i)) pts.push(`${xx},${y(upper[i])}`);
      for (let i = n - 1; i >= 0; i -= 1) for (const xx of xs(i).reverse()) pts.push(`${xx},${y(lower[i])}`);
      svg.append(s("polygon", { points: pts.join(" "), class: `f${ser.n}` }));
      upper.forEach((u, i) => {
        base[i] = u;
      });
    });
  } else {
    for (const ser of spec.series) {
      let d = "";
      let pen = false;
      let lastPoint = null;
      ser.values.forEach((v, i) => {
        if (v === null || v === undefined) {
          pen = false;
          return;
        }
        d += `${pen ? "L" : "M"}${x(i).toFixed(1)},${y(v).toFixed(1)}`;
        pen = true;
        lastPoint = [x(i), y(v)];
      });
      if (d) svg.append(s("path", { d, class: `line s${ser.n}${ser.dashed ? " dashed" : ""}` }));
      if (lastPoint) svg.append(s("circle", { cx: lastPoint[0], cy: lastPoint[1], r: 3, class: `line s${ser.n}` }));
    }
  }

  if (spec.series.length > 1 || spec.legend) {
    const legend = el("ul", { class: "legend" });
    for (const ser of spec.series) {
      const key = spec.kind === "stacked" ? `a${ser.n}` : `k${ser.n}`;
      legend.append(el("li", {}, el("span", { class: `key ${key}`, "aria-hidden": "true" }), ser.name));
    }
    body.append(legend);
  }
}

/**
 * Draw y against a count (not time) into `figure`: a line through the points, each marked.
 * spec: {points: [{x, y}], xTitle, percent?, yMax?, summary, empty: string[] (lines said
 *        when there are no points)}
 */
export function drawXY(figure, spec) {
  const body = clear(figure.querySelector(".chart-body"));
  const svg = s("svg", {
    viewBox: `0 0 ${W} ${H}`,
    role: "img",
    "aria-label": spec.summary,
    preserveAspectRatio: "xMidYMid meet",
  });
  body.append(svg);
  const pts = spec.points;
  if (!pts.length) {
    const lines = spec.empty || ["No data yet"];
    lines.forEach((line, i) => {
      const yy = H / 2 + (i - (lines.length - 1) / 2) * 20;
      svg.append(s("text", { x: W / 2, y: yy, "text-anchor": "middle", class: "nodata" }, line));
    });
    return;
  }
  const bottom = M.bottom + 12; // room for the axis title
  const pw = W - M.left - M.right;
  const ph = H - M.top - bottom;
  let yMax = spec.yMax;
  if (yMax === undefined) yMax = niceMax(Math.max(...pts.map((p) => p.y)));
  const xMax = niceMax(Math.max(...pts.map((p) => p.x)));
  const x = (v) => M.left + pw * (v / xMax);
  const y = (v) => M.top + ph * (1 - Math.min(Math.max(v / yMax, 0), 1));
  for (const f of [0, 0.5, 1]) {
    const yy = y(f * yMax);
    svg.append(s("line", { x1: M.left, x2: W - M.right, y1: yy, y2: yy, class: f === 0 ? "axis" : "grid" }));
    svg.append(s("text", { x: M.left - 6, y: yy + 4, "text-anchor": "end", class: "tick" }, fmtNum(f * yMax, spec.percent)));
  }
  for (const f of [0, 0.5, 1]) {
    const v = f * xMax;
    if (!Number.isInteger(v)) continue; // counts have whole ticks
    const anchor = f === 0 ? "start" : f === 1 ? "end" : "middle";
    svg.append(s("text", { x: x(v), y: H - bottom + 16, "text-anchor": anchor, class: "tick" }, fmtNum(v, false)));
  }
  svg.append(s("text", { x: M.left + pw / 2, y: H - 4, "text-anchor": "middle", class: "axis-title" }, spec.xTitle));
  const d = pts.map((p, i) => `${i ? "L" : "M"}${x(p.x).toFixed(1)},${y(p.y).toFixed(1)}`).join("");
  svg.append(s("path", { d, class: "line s1" }));
  // Every point marked while they stay apart; a long curve marks its last one only.
  const marked = pts.length <= 120 ? pts : [pts[pts.length - 1]];
  for (const p of marked) {
    const dot = s("circle", { cx: x(p.x).toFixed(1), cy: y(p.y).toFixed(1), r: 3, class: "pt" });
    dot.append(s("title", {}, `${p.x} answers: ${fmtNum(p.y, spec.percent)}`));
    svg.append(dot);
  }
}
