// The dashboard: tiles for now, plots over time (GET /metrics/timeline), refreshed live.

import { api } from "./api.js";
import { drawChart, drawXY } from "./charts.js";
import { live } from "./common.js";
import { $, plural, throttle } from "./dom.js";

function pct(v) {
  return v === null || v === undefined ? "–" : `${(v * 100).toFixed(1)}%`;
}

// The label sources, bottom to top of the share plot, and their colour classes (f1…f4).
const SOURCES = [
  ["human", 1],
  ["propagated", 2],
  ["predicted", 4],
  ["pending", 3],
];

function share(labels) {
  const total = SOURCES.reduce((a, [k]) => a + (labels[k] || 0), 0);
  return (k) => (total ? (labels[k] || 0) / total : 0);
}

function recentRate(t) {
  // Objects per minute over about the last 5 minutes (at least the newest bucket).
  const b = t.buckets;
  if (!b.length) return 0;
  const k = Math.max(1, Math.round(300 / t.bucket_s));
  const tail = b.slice(-k);
  const objects = tail.reduce((a, x) => a + x.objects, 0);
  const last = tail[tail.length - 1];
  const lastDur = last.objects_per_min > 0 ? (last.objects * 60) / last.objects_per_min : t.bucket_s;
  const seconds = (tail.length - 1) * t.bucket_s + lastDur;
  return seconds > 0 ? (objects * 60) / seconds : 0;
}

function render(t, stats) {
  const now = t.now;
  $("#t-objects").textContent = String(stats.objects);
  $("#t-rate").textContent = `${recentRate(t).toFixed(1)} per minute lately`;
  $("#t-clusters").textContent = String(stats.clusters);
  $("#t-asked").textContent = String(stats.queries.asked);
  $("#t-answered").textContent = `${stats.queries.answered} answered`;
  $("#t-pending").textContent = String(stats.queries.pending);
  $("#t-withdrawn").textContent = `${stats.queries.withdrawn} withdrawn`;
  const lab = stats.labels;
  const shareNow = share(lab);
  const pctOf = (k) => Math.round(100 * shareNow(k));
  const tiles = { human: "#t-human", propagated: "#t-propagated", predicted: "#t-predicted", pending: "#t-pendinglab" };
  for (const [k] of SOURCES) $(tiles[k]).textContent = `${lab[k] || 0} (${pctOf(k)}%)`;

  const times = t.buckets.map((b) => new Date(b.start));
  const last = t.buckets[t.buckets.length - 1];
  const bucketText = t.bucket_s >= 60 ? `${t.bucket_s / 60} min` : `${t.bucket_s} s`;
  drawChart($("#chart-objects"), {
    times,
    bucketS: t.bucket_s,
    kind: "bars",
    series: [{ name: "objects per minute", values: t.buckets.map((b) => b.objects_per_min), n: 1 }],
    summary: `Objects per minute, buckets of ${bucketText}; latest ${last ? last.objects_per_min.toFixed(1) : 0}`,
  });
  drawChart($("#chart-queries"), {
    times,
    bucketS: t.bucket_s,
    kind: "line",
    series: [
      { name: `asked per ${bucketText}`, values: t.buckets.map((b) => b.asked), n: 1 },
      { name: `answered per ${bucketText}`, values: t.buckets.map((b) => b.answered), n: 2 },
      { name: "pending", values: t.buckets.map((b) => b.pending), n: 3, dashed: true },
    ],
    summary: `Label queries: ${stats.queries.asked} asked, ${stats.queries.answered} answered, ${stats.queries.pending} pending`,
  });
  drawChart($("#chart-labels"), {
    times,
    bucketS: t.bucket_s,
    kind: "stacked",
    percent: true,
    yMax: 1,
    series: SOURCES.map(([k, n]) => ({
      name: k,
      n,
      values: t.buckets.map((b) => share(b.labels)(k)),
    })),
    summary: `Share of objects by label source now: ${SOURCES.map(([k]) => `${pctOf(k)}% ${k}`).join(", ")}`,
  });
  drawChart($("#chart-clusters"), {
    times,
    bucketS: t.bucket_s,
    kind: "line",
    series: [{ name: "clusters", values: t.buckets.map((b) => b.clusters), n: 1 }],
    summary: `Clusters over time; now ${now.clusters}`,
  });

  const curve = t.by_answers || [];
  const latest = curve[curve.length - 1];
  drawXY($("#chart-answers"), {
    points: curve.map((p) => ({ x: p.answers, y: p.accuracy })),
    xTitle: "human answers given",
    yMax: 1,
    percent: true,
    summary: latest
      ? `Accuracy on objects with ground truth (pending counts wrong) against answers given: ${pct(latest.accuracy)} after ${latest.answers} answers`
      : "Accuracy against answers given: no object has a ground truth",
    empty: ["No object has a ground truth, so accuracy is unknown.", "Robots may send ground_truth with each object."],
  });

  const quality = t.has_ground_truth;
  $("#tile-quality").hidden = !quality;
  $("#chart-quality").hidden = !quality;
  if (quality) {
    $("#t-accuracy").textContent = pct(now.accuracy);
    $("#t-vmeasure").textContent = `V-measure ${now.v_measure === null ? "–" : now.v_measure.toFixed(3)} · ${now.ground_truth} with truth`;
    drawChart($("#chart-quality"), {
      times,
      bucketS: t.bucket_s,
      kind: "line",
      yMax: 1,
      percent: true,
      series: [
        { name: "accuracy (pending counts wrong)", values: t.buckets.map((b) => b.accuracy), n: 1 },
        { name: "accuracy of labelled", values: t.buckets.map((b) => b.accuracy_labelled), n: 2, dashed: true },
        { name: "V-measure", values: t.buckets.map((b) => b.v_measure), n: 5 },
      ],
      summary: `Accuracy now ${pct(now.accuracy)}, of labelled objects ${pct(now.accuracy_labelled)}, V-measure ${now.v_measure === null ? "unknown" : now.v_measure.toFixed(3)}`,
    });
  }
  const when = new Date();
  $("#updated").textContent = `Updated ${when.toLocaleTimeString()} · buckets of ${bucketText}`;
}

// ?stream= shows one stream's counts and plots (its live connection listens to it only).
const stream = document.body.dataset.stream || "";
const only = stream ? `?stream=${encodeURIComponent(stream)}` : "";

async function refresh() {
  try {
    const [t, stats] = await Promise.all([
      api.get(`/api/v1/metrics/timeline${only}`),
      api.get(`/api/v1/stats${only}`),
    ]);
    render(t, stats);
    await refreshAgreement();
  } catch (err) {
    $("#updated").textContent = `Could not update: ${err.message || err}`;
  }
}

// The review queue's agreement rate (GET /review/stats): of the stream, or pooled over
// every stream with one line each; always with its number of reviews (1 of 1 is no 100 %).
function agreementText(r) {
  return r.reviews ? `${Math.round(r.rate * 100)} % of ${r.reviews}` : "no review yet";
}

async function refreshAgreement() {
  const stats = await api.get(`/api/v1/review/stats${only}`);
  const rows = stats.data;
  const agreed = rows.reduce((a, s) => a + s.overall.agreed, 0);
  const n = rows.reduce((a, s) => a + s.overall.reviews, 0);
  $("#t-agreement").textContent = n ? `${Math.round((100 * agreed) / n)} %` : "–";
  const one = rows.length === 1 ? rows[0] : null;
  const reviews = `${agreed} of ${plural(n, "review")} agreed`;
  $("#t-agreement-sub").textContent = !n
    ? "no review yet"
    : one
      ? `${reviews}; uncertain ${agreementText(one.by_reason.uncertain)}, sampled ${agreementText(one.by_reason.sampled)}`
      : `${reviews}, every stream`;
  const list = $("#t-agreement-streams");
  list.replaceChildren(
    ...(one ? [] : rows.filter((s) => s.overall.reviews || s.waiting)).map((s) => {
      const li = document.createElement("li");
      li.textContent = `${s.stream}: ${agreementText(s.overall)}`;
      return li;
    }),
  );
}

// Choosing a stream shows it at once (the button is there for keyboards without scripts).
const select = $("#stream-select");
if (select) select.addEventListener("change", () => select.form.submit());

const soon = throttle(refresh, 2000);
live.on("event", soon);
setInterval(refresh, 30000);
refresh();
