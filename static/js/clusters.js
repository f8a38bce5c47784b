// The clusters list: filters apply as they change; live changes offer a refresh
// (the table does not reorder under the pointer by itself).

import { live } from "./common.js";
import { $ } from "./dom.js";

const form = $("#filters");
if (form) {
  for (const select of form.querySelectorAll("select")) {
    select.addEventListener("change", () => form.requestSubmit());
  }
}

const banner = $("#changed-banner");
const link = $("#refresh-link");
link.setAttribute("href", location.pathname + location.search);
const changed = () => {
  banner.hidden = false;
};
for (const type of ["object.created", "cluster.changed", "labels.changed", "query.answered"]) {
  live.on(type, changed);
}
