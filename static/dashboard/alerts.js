// The alerts page: a filterable, sortable, paged table over GET /api/alerts, with acknowledge
// (and a comment). The filters live in the URL (shareable); the live feed reloads the page of
// results on a change. Sorting by the statistic sorts by its strength |statistic| (a falling
// alert's statistic is negative: signed, the strongest falling alert came last): the API sorts
// by the signed value, so for that sort the page loads up to STRENGTH_SORT_MAX matching alerts
// and sorts and pages them itself.
"use strict";
(() => {
  if (!HW.requireSignIn()) return;
  const { el } = HW;
  const status = HW.header("alerts");
  const form = document.getElementById("filters");
  const table = document.getElementById("alerts");
  const PAGE = 50;
  const STRENGTH_SORT_MAX = 1000;
  // Columns the API sorts by (sort=started_at|last_seen_at|severity|statistic|id).
  const SORTABLE = { severity: "severity", started: "started_at", "|statistic| / threshold": "statistic" };
  let sort = "started_at", order = "desc", offset = 0, deviceNames = {}, loading = null;

  function readUrl() {
    const params = new URLSearchParams(location.search);
    if (params.has("state")) form.querySelectorAll('[name="state"]').forEach((box) => { box.checked = params.getAll("state").includes(box.value); });
    for (const name of ["device_id", "kind", "severity", "sensor", "start", "end"]) if (params.has(name)) form.elements[name].value = params.get(name);
    sort = params.get("sort") || sort; order = params.get("order") || order; offset = Number(params.get("offset") || 0);
  }

  function filters() {
    const states = [...form.querySelectorAll('[name="state"]:checked')].map((box) => box.value);
    const iso = (value) => (value ? new Date(value).toISOString() : null);
    return { device_id: form.elements.device_id.value, state: states, kind: form.elements.kind.value,
             severity: form.elements.severity.value, sensor: form.elements.sensor.value.trim(),
             start: iso(form.elements.start.value), end: iso(form.elements.end.value) };
  }

  function header() {
    table.tHead.replaceChildren(el("tr", {}, HW.alertHeaderCells(true).map((name) => {
      const key = SORTABLE[name];
      if (!key) return el("th", {}, name);
      const ariaSort = sort === key ? (order === "asc" ? "ascending" : "descending") : null;
      return el("th", {}, el("button", { type: "button", class: "sort", "aria-sort": ariaSort, dataset: { sort: key },
        onclick: () => { order = sort === key && order === "desc" ? "asc" : "desc"; sort = key; offset = 0; load(); } }, name));
    })));
  }

  async function load() {
    const f = filters();
    const url = { ...f, start: form.elements.start.value, end: form.elements.end.value, sort, order, offset: offset || null };
    history.replaceState(null, "", location.pathname + HW.query(url));
    header();
    const byStrength = sort === "statistic";
    const request = HW.apiOptional("/api/alerts" + HW.query({ ...f, sort, order,
      limit: byStrength ? STRENGTH_SORT_MAX : PAGE, offset: byStrength ? 0 : offset }));
    loading = request;
    let page;
    try {
      page = await request;
      if (page && byStrength) page = strengthPage(page);
    } catch (error) {
      if (error.status !== 401) table.tBodies[0].replaceChildren(el("tr", {}, el("td", { colspan: 9, class: "error" }, error.detail || String(error))));
      return;
    }
    if (loading !== request) return;  // a newer load is on its way
    if (page === null) {
      table.tBodies[0].replaceChildren(el("tr", {}, el("td", { colspan: 9, class: "empty" }, "Alerts are not available on this server yet.")));
      return;
    }
    table.tBodies[0].replaceChildren(...(page.items.length ? page.items.map((alert) => HW.alertRow(alert, {
      deviceNames, onAcknowledge: async (a, comment) => { await HW.acknowledge(a.id, comment); await Promise.all([load(), loadCounts()]); },
    })) : [el("tr", {}, el("td", { colspan: 9, class: "empty" }, "No alerts match these filters."))]));
    const lastShown = Math.min(page.total, offset + page.items.length);
    document.getElementById("page-info").textContent = (page.total ? `${offset + 1}–${lastShown} of ${page.total}` : "0 alerts") +
      (page.partial ? ` (sorted by strength among the first ${STRENGTH_SORT_MAX.toLocaleString()} by signed statistic)` : "");
    document.getElementById("previous").disabled = offset === 0;
    document.getElementById("next").disabled = lastShown >= page.total;
  }

  /** One page of alerts sorted by |statistic| (ties: newest first), from up to STRENGTH_SORT_MAX. */
  function strengthPage(all) {
    const sign = order === "asc" ? 1 : -1;
    const items = [...all.items].sort((a, b) => sign * (Math.abs(a.statistic) - Math.abs(b.statistic)) || b.id - a.id);
    return { total: all.total, items: items.slice(offset, offset + PAGE), limit: PAGE, offset,
             partial: all.total > all.items.length };
  }

  async function loadCounts() {
    const counts = await HW.apiOptional("/api/alerts/counts" + HW.query({ device_id: form.elements.device_id.value }));
    const box = document.getElementById("alert-counts");
    if (!counts) { box.replaceChildren(el("span", { class: "muted" }, "Alert counts are not available on this server yet.")); return; }
    box.replaceChildren(
      el("span", { class: "badge state-firing" }, `${counts.firing} firing`),
      el("span", { class: "badge state-pending" }, `${counts.pending} pending`),
      el("span", { class: "badge critical" }, `${counts.by_severity?.critical ?? 0} critical open`),
      el("span", { class: "badge warning" }, `${counts.by_severity?.warning ?? 0} warning open`),
      el("span", { class: "badge" }, `${counts.acknowledged_open} open acknowledged`),
      el("span", { class: "badge state-resolved" }, `${counts.resolved} resolved`));
  }

  function fillDevices(devices) {
    const select = form.elements.device_id;
    const chosen = select.value || new URLSearchParams(location.search).get("device_id") || "";
    deviceNames = Object.fromEntries(devices.map((d) => [d.id, d.name]));
    select.replaceChildren(el("option", { value: "" }, "all"),
      ...devices.map((d) => el("option", { value: d.id, selected: String(d.id) === chosen }, d.name)));
  }

  let debounce = null;
  const reload = () => { clearTimeout(debounce); debounce = setTimeout(() => { offset = 0; load(); loadCounts(); }, 250); };
  form.addEventListener("input", reload);
  form.addEventListener("change", reload);
  form.addEventListener("submit", (event) => event.preventDefault());
  document.getElementById("previous").addEventListener("click", () => { offset = Math.max(0, offset - PAGE); load(); });
  document.getElementById("next").addEventListener("click", () => { offset += PAGE; load(); });

  readUrl();
  HW.api("/api/dashboard/fleet").then((devices) => { fillDevices(devices); readUrl(); load(); loadCounts(); })
    .catch((error) => { if (error.status !== 401) HW.alertMessage(error.detail || String(error)); });
  let liveReload = null;
  new HW.LiveFeed({
    statusElement: status,
    view: () => ({ device_id: null }),
    onMessage: (message) => {
      if (message.type === "alerts") { clearTimeout(liveReload); liveReload = setTimeout(() => { load(); loadCounts(); }, 200); }
      if (message.type === "fleet" && Object.keys(deviceNames).length !== message.devices.length) fillDevices(message.devices);
    },
  }).connect();
})();
