// Live events: queries answered or withdrawn elsewhere, labels and clusters changed; and the
// lease given back when the page is left.

import { live } from "../common.js";
import { refreshQuery, setCurrent, setSat } from "./card.js";
import { advance, prefetch } from "./queue.js";
import { refreshLabels } from "./shortcuts.js";
import { S, showNotice, ui } from "./state.js";

function gone(id, why) {
  S.gone.add(id);
  S.cards.delete(id);
  if (S.next && S.next.query.id === id) S.next = null;
  if (S.current && S.current.query.id === id && !S.mine.has(id)) {
    showNotice(why);
    advance();
  }
  prefetch();
}

live.on("query.answered", (e) => {
  const d = e.data;
  if (S.mine.has(d.query_id)) return;
  gone(d.query_id, `Query #${d.query_id} was answered elsewhere (by another supervisor or window): ${d.label}.`);
});
live.on("query.withdrawn", (e) => {
  const d = e.data;
  gone(
    d.query_id,
    `Query #${d.query_id} was withdrawn: its center joined the cluster of object #${d.cluster}.`,
  );
});
live.on("query.created", () => prefetch());
live.on("query.reopened", (e) => {
  S.gone.delete(e.data.id);
  prefetch();
});
live.on("labels.changed", (e) => {
  refreshLabels();
  if (!S.current) return;
  for (const c of e.data.changes || []) {
    const id = Number(c.object_id);
    const li = ui.strip.querySelector(`li[data-id="${id}"]`);
    if (li) setSat(li, c.label, c.source, c.confidence);
    if (id === S.current.center.id) {
      S.current.center = { ...S.current.center, label: c.label, label_source: c.source, label_confidence: c.confidence };
      setCurrent(c.label, c.source, c.confidence);
    }
  }
});
live.on("cluster.changed", (e) => {
  for (const s of e.data.queries || []) {
    if (S.current && S.current.query.id === s.query_id) {
      refreshQuery({ ...S.current.query, cluster_size: s.cluster_size });
    }
    if (S.next && S.next.query.id === s.query_id) S.next.query.cluster_size = s.cluster_size;
  }
  if ((e.data.queries || []).length) prefetch();
});
live.on("ready", () => prefetch());

// Give the lease back when leaving, so another supervisor gets this query at once.
window.addEventListener("pagehide", () => {
  if (!S.current) return;
  const token = (document.cookie.match(/(?:^|;\s*)oscl_csrf=([^;]*)/) || [])[1] || "";
  fetch(`/api/v1/queries/${S.current.query.id}/lease`, {
    method: "DELETE",
    headers: { "X-CSRF-Token": decodeURIComponent(token) },
    credentials: "same-origin",
    keepalive: true,
  }).catch(() => undefined);
});
