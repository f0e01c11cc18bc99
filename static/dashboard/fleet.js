"use strict";
(() => {
  if (!HW.requireSignIn()) return;
  const { el } = HW;
  const status = HW.header("fleet");
  const body = document.getElementById("fleet-body");
  let devices = [];
  let feed = null;
  let loaded = false;

  function baselineText(baseline) {
    if (!baseline) return "–";
    if (baseline.state === "active") return `active v${baseline.version}`;
    if (baseline.state === "warming up" && baseline.capture_at_step != null)
      return `warming up (${Math.max(0, baseline.capture_at_step - baseline.steps).toLocaleString()} steps to go)`;
    return baseline.state;
  }

  function alertsCell(counts) {
    if (!counts) return el("span", { class: "muted" }, "–");
    const parts = [];
    if (counts.critical) parts.push(el("span", { class: "badge critical" }, `${counts.critical} critical`));
    if (counts.warning) parts.push(el("span", { class: "badge warning" }, `${counts.warning} warning`));
    return parts.length ? el("span", { class: "counts" }, parts) : el("span", { class: "muted" }, "none");
  }

  /** While this page's own feed is down, what it shows is stale: a row must not say "streaming". */
  function stateBadge(device) {
    if (feed && !feed.live && feed.state !== "connecting") {
      return el("span", { class: "badge state-reconnecting", dataset: { testid: "device-state" },
                          title: `last known: ${device.state}; this page is reconnecting to the server` }, "reconnecting");
    }
    return el("span", { class: `badge state-${device.state.replace(" ", "-")}`, dataset: { testid: "device-state" } },
              device.state);
  }

  function render() {
    if (!loaded) return;
    if (!devices.length) {
      body.replaceChildren(el("tr", {}, el("td", { colspan: 6, class: "empty" },
        "No devices yet. Register one with POST /api/devices, or run `hordewatch demo`.")));
      return;
    }
    body.replaceChildren(...devices.map((device) => {
      const last = device.last_reading;
      return el("tr", { dataset: { deviceId: device.id } },
        el("td", { class: "name", "data-label": "device" },
           el("a", { href: `/dashboard/devices/${device.id}` }, device.name),
           el("span", { class: "muted" }, ` · ${device.n_sensors} sensors`)),
        el("td", { "data-label": "state" }, stateBadge(device),
           device.status.connections ? ` ${device.status.connections} socket${device.status.connections > 1 ? "s" : ""}` : ""),
        el("td", { class: "num", "data-label": "steps learned", dataset: { testid: "steps" } },
           device.status.steps.toLocaleString(),
           device.status.learner_state !== "learning" ? el("span", { class: "muted" }, ` (${device.status.learner_state})`) : null),
        el("td", { "data-label": "last reading", title: last ? HW.dateTime(last.received_at) : "" },
           last ? `${HW.ago(last.received_at)} · t = ${HW.number(last.t, 1)} s` : "never"),
        el("td", { "data-label": "baseline" }, baselineText(device.baseline)),
        el("td", { "data-label": "open alerts" }, alertsCell(device.open_alerts)));
    }));
  }

  HW.api("/api/dashboard/fleet").then((list) => { devices = list; loaded = true; render(); })
    .catch((error) => {
      if (error.status !== 401) body.replaceChildren(el("tr", {}, el("td", { colspan: 6, class: "error" }, error.detail || String(error))));
    });
  feed = new HW.LiveFeed({
    statusElement: status,
    view: () => ({ device_id: null }),
    onStatus: () => render(),
    onMessage: (message) => { if (message.type === "fleet") { devices = message.devices; loaded = true; render(); } },
  });
  feed.connect();
  setInterval(render, 5000);  // keeps "x s ago" current between pushes
})();
