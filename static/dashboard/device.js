// The device page: one sensor's reading, prediction and realised return (with other sensors
// overlaid on request); its GVF's step sizes against the baseline; every GVF's step sizes as
// small multiples; the divergence statistic; the device's alerts. All of it for a time range of
// device time: the last 10 min / 1 h / 6 h / 24 h (live: the live feed appends and the window
// slides) or any from-to (history: REST only), picked above the charts or by dragging across a
// chart. The URL holds the view (?sensor=&overlay=&range= or &from=&to=); an alert link adds
// ?sensor=&t=&alert=, which selects that sensor and zooms to the alert's time.
//
// Over 400 lines on purpose: one page's state (range, sensors, series, cursors) and everything
// that reads or changes it share this closure; the pure helpers are in device-charts.js.
"use strict";
(() => {
  if (!HW.requireSignIn()) return;
  const { el } = HW;
  const status = HW.header("fleet");
  const deviceId = Number(location.pathname.split("/").filter(Boolean).pop());

  const DEFAULT_SECONDS = 600;   // the live window when the page opens
  const FOCUS_SECONDS = 600;     // the window around an alert's time when following its link
  const MAX_POINTS = 20000;      // kept per series in live mode; older points are dropped
  const DRAW_POINTS = 4000;      // asked of the server per history load (downsampled when it can)
  const MAX_OVERLAY = 8;         // sensors added to the chart at most
  const PLOT_CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ["lasso2d", "select2d"] };
  const { COLOURS, emptySeries, appendPage, inWindow, alertAnnotations, lagOf, duration, binRange, drawTile,
          tileDirection, directionColour } = DeviceCharts;
  const samplePeriod = () => DeviceCharts.samplePeriod(state.series);
  /** "step sizes ✓ · residuals ✓ · checks –": each detector calibrated (✓), not yet (…, why in
   *  the title), or not enabled (absent). */
  const DETECTOR_NAMES = { step_size: "step sizes", residuals: "residuals", checks: "reading checks" };
  function detectorsText(detectors) {
    if (!detectors) return "–";
    return Object.entries(DETECTOR_NAMES).filter(([key]) => detectors[key])
      .map(([key, name]) => `${name} ${detectors[key].calibrated ? "✓" : "…"}`).join(" · ") || "–";
  }
  const realisedReturn = (series, sensor) => DeviceCharts.realisedReturn(series, sensor, gamma());
  const OVERLAY_COLOURS = ["#1b8a4b", "#8e44ad", "#c0392b", "#16a085", "#7f8c8d", "#d35400", "#2c3e50", "#b7950b"];

  const url = new URLSearchParams(location.search);
  const state = {
    device: null, fleet: null, sensor: null, overlay: [],
    range: { live: true, seconds: DEFAULT_SECONDS },  // or { live: false, start, end }
    series: emptySeries(), historyLoaded: false, downsampled: false, stride: 1, truncated: false, generation: 0,
    snapshot: null, snapshotId: null, baseline: undefined,
    divergence: null, divergenceStep: null,
    alerts: new Map(), alertsAvailable: true, focusAlert: null, focusT: null,
  };

  // ---------------------------------------------------------------- helpers
  const sensorInfo = (name) => state.device.sensors.find((s) => s.name === name);
  const gamma = () => state.device.engine_profile.gamma;
  const chartSensors = () => [state.sensor, ...state.overlay];
  let drawQueued = new Set();
  function redraw(...parts) {
    if (!drawQueued.size) requestAnimationFrame(() => { const parts = drawQueued; drawQueued = new Set(); parts.forEach((p) => DRAW[p]()); });
    parts.forEach((p) => drawQueued.add(p));
  }

  /** The newest device time known: the series' last reading, or the fleet's. */
  function newestT() {
    const s = state.series;
    const fromSeries = s.t.length ? s.t[s.t.length - 1] : null;
    const fromFleet = state.fleet?.last_reading?.t ?? null;
    if (fromSeries == null) return fromFleet;
    return fromFleet == null ? fromSeries : Math.max(fromSeries, fromFleet);
  }

  /** [start, end] of the shown range in device time (live: end is the newest reading). */
  function windowBounds() {
    if (!state.range.live) return [state.range.start, state.range.end];
    const end = newestT();
    return end == null ? [null, null] : [end - state.range.seconds, end];
  }

  /** Live mode: keep only the window (and at most MAX_POINTS). */
  function trimSeries() {
    const s = state.series;
    if (!state.range.live || !s.t.length) return;
    const from = s.t[s.t.length - 1] - state.range.seconds;
    let drop = 0;
    while (drop < s.t.length && s.t[drop] < from) drop += 1;
    drop = Math.max(drop, s.seq.length - MAX_POINTS);
    if (drop <= 0) return;
    s.seq.splice(0, drop); s.t.splice(0, drop);
    for (const key of Object.keys(s.reading)) { s.reading[key].splice(0, drop); s.prediction[key].splice(0, drop); }
  }

  /** Alerts drawn on the time charts: on the signal chart those implicating a charted sensor
   *  (or the whole device: no_data), shaded from start until resolved; on the divergence chart
   *  a line at each distinct start (many sensors often alert at once). */
  function chartAlerts(onlyCharted) {
    const [start, end] = windowBounds();
    const charted = new Set(chartSensors());
    return [...state.alerts.values()].filter((a) => inWindow(a, start, end) &&
      (!onlyCharted || !a.sensors.length || a.sensors.some((name) => charted.has(name))));
  }

  function alertColour(alert) { return alert.severity === "critical" ? COLOURS.threshold : "#d98200"; }

  function alertShapes(alerts, shaded) {
    const shapes = [];
    const now = newestT();
    const starts = new Map();
    for (const alert of alerts) {
      const colour = alertColour(alert);
      if (shaded) {
        const end = alert.resolved_t ?? now ?? alert.started_t;
        shapes.push({ type: "rect", xref: "x", yref: "paper", x0: alert.started_t, x1: Math.max(end, alert.started_t),
                      y0: 0, y1: 1, fillcolor: colour, opacity: 0.08, line: { width: 0 }, layer: "below" });
      }
      if (!starts.has(alert.started_t) || alert.severity === "critical") starts.set(alert.started_t, colour);
    }
    for (const [x, colour] of starts) {
      shapes.push({ type: "line", xref: "x", yref: "paper", x0: x, x1: x, y0: 0, y1: 1, line: { color: colour, width: 1.5, dash: "dot" } });
    }
    if (state.focusT != null) {
      shapes.push({ type: "line", xref: "x", yref: "paper", x0: state.focusT, x1: state.focusT, y0: 0, y1: 1,
                    line: { color: "#4a3a8c", width: 2 } });
    }
    return shapes;
  }

  function rangeKey() { return state.range.live ? `live${state.range.seconds}` : `${state.range.start}-${state.range.end}`; }

  const baseLayout = (extra) => ({
    margin: { l: 60, r: 16, t: 28, b: 44 }, hovermode: "x unified", uirevision: `${state.sensor}|${rangeKey()}`,
    legend: { orientation: "h", y: 1.12, x: 0 }, font: { size: 11 }, ...extra,
  });

  /** The x-axis of a time chart: the history range exactly; in live mode the data's extent. */
  function timeAxis() {
    const axis = { title: { text: "device time t (s)" } };
    if (!state.range.live) axis.range = [state.range.start, state.range.end];
    return axis;
  }

  // ---------------------------------------------------------------- drawing
  const DRAW = {
    signal() {
      const sensor = sensorInfo(state.sensor);
      const s = state.series;
      const unit = sensor.unit ? ` (${sensor.unit})` : "";
      document.getElementById("signal-title").textContent = state.overlay.length
        ? `${sensor.name} with ${state.overlay.join(", ")}` : `${sensor.name}: reading, prediction and realised return`;
      const realised = state.downsampled ? { values: [], lag: lagOf(gamma()) } : realisedReturn(s, sensor);
      const traces = [
        { name: `${sensor.name} reading`, x: s.t, y: s.reading[sensor.name] || [], mode: "lines", line: { color: COLOURS.reading, width: 1 } },
        { name: "prediction (1 − γ)·v in sensor units", x: s.t, y: s.prediction[sensor.name] || [], mode: "lines",
          line: { color: COLOURS.prediction, width: 1.5 } },
        { name: "realised return, same scale", x: s.t, y: realised.values, mode: "lines", connectgaps: false,
          line: { color: COLOURS.realised, width: 1.5, dash: "dash" } },
      ];
      // Overlaid sensors: their readings; on the left axis if in the same unit, else on a right one.
      const otherUnits = new Set();
      state.overlay.forEach((name, i) => {
        const info = sensorInfo(name);
        const sameAxis = info.unit === sensor.unit;
        if (!sameAxis) otherUnits.add(info.unit || "no unit");
        traces.push({ name: `${name}${info.unit ? " (" + info.unit + ")" : ""}`, x: s.t, y: s.reading[name] || [], mode: "lines",
                      yaxis: sameAxis ? "y" : "y2", line: { color: OVERLAY_COLOURS[i % OVERLAY_COLOURS.length], width: 1.2 },
                      meta: { overlay: name } });
      });
      const chart = document.getElementById("chart-signal");
      const range = state.range.live ? [s.t[0] ?? null, s.t[s.t.length - 1] ?? null] : [state.range.start, state.range.end];
      const layout = baseLayout({
        xaxis: timeAxis(),
        yaxis: { title: { text: `${sensor.name}${unit}` } },
        shapes: alertShapes(chartAlerts(true), true), annotations: alertAnnotations(chartAlerts(true), chart, range),
      });
      if (otherUnits.size) {
        layout.yaxis2 = { title: { text: [...otherUnits].join(", ") }, overlaying: "y", side: "right", showgrid: false };
        layout.margin = { ...layout.margin, r: 60 };
      }
      clearEmpty(chart);
      Plotly.react(chart, traces, layout, PLOT_CONFIG);
      watchZoom(chart);
      chart.dataset.points = String(s.t.length);
      chart.dataset.start = range[0] ?? "";
      chart.dataset.end = range[1] ?? "";
      chart.dataset.sensors = chartSensors().join(",");
      const period = samplePeriod();
      const lagSeconds = Number.isFinite(realised.lag) && period ? realised.lag * period : null;
      const count = `${s.t.length.toLocaleString()} readings` +
        (state.downsampled ? ` (1 in ${state.stride} of the range's, downsampled by the server)` : "") +
        (state.truncated ? " (the first ones of the range only: narrow it to see the rest)" : "") + ". ";
      document.getElementById("signal-note").textContent = s.t.length
        ? count + `The prediction is the GVF's discounted sum v of future normalised ` +
          `readings, times (1 − γ), mapped onto ${sensor.unit || "the sensor's"} range (γ = ${gamma()}). The realised ` +
          `return is computed in the browser from the readings with the same γ; it is known only ` +
          (Number.isFinite(realised.lag) ? `${realised.lag} readings later${lagSeconds ? ` (about ${duration(lagSeconds)} at this device's measured sample period of ${duration(period)})` : ""}, so it lags.`
                                         : "for γ < 1.") +
          (state.downsampled ? " It is not drawn on a downsampled series." : "")
        : state.range.live ? "No predictions yet: the device has not streamed, or its learner has not caught up."
                           : "No readings in this time range.";
    },

    histogram() {
      const chart = document.getElementById("chart-histogram");
      const note = document.getElementById("histogram-note");
      document.getElementById("histogram-title").textContent = state.range.live
        ? `Step sizes of ${state.sensor}'s GVF: now vs baseline`
        : `Step sizes of ${state.sensor}'s GVF at the range's end vs baseline`;
      const now = state.snapshot?.histograms.find((h) => h.sensor === state.sensor);
      if (!now) {
        Plotly.purge(chart); chart.replaceChildren(el("p", { class: "empty" }, state.range.live ? "No step-size snapshot yet." : "No step-size snapshot before this range's end."));
        note.textContent = ""; return;
      }
      const edges = state.snapshot.bin_edges_log10;
      const centres = edges.slice(0, -1).map((e, i) => (e + edges[i + 1]) / 2);
      const fractions = (h) => { const total = h.underflow + h.overflow + h.counts.reduce((a, b) => a + b, 0) || 1;
                                 return h.counts.map((c) => c / total); };
      const base = baselineFor(state.sensor);
      const range = binRange([now, base].filter(Boolean), edges);
      const traces = [{ name: `step ${state.snapshot.step.toLocaleString()} (t = ${HW.number(state.snapshot.t, 1)} s)`, type: "bar", x: centres, y: fractions(now),
                        marker: { color: directionColour(divergenceOf(state.sensor)) }, opacity: 0.75 }];
      if (base) traces.push({ name: `baseline v${state.baseline.version}`, x: centres, y: fractions(base), mode: "lines",
                              line: { color: COLOURS.baseline, width: 2, shape: "hvh" } });
      clearEmpty(chart);
      const alpha = state.device.engine_profile.alpha
        ?? 1 / Math.max(1, Math.round(state.device.engine_profile.prototypes * state.device.engine_profile.active_ratio));
      Plotly.react(chart, traces, baseLayout({
        hovermode: "closest", bargap: 0.05,
        xaxis: { title: { text: "log10 step size" }, range },
        yaxis: { title: { text: "fraction of updated features" }, rangemode: "tozero" },
        shapes: [{ type: "line", xref: "x", yref: "paper", x0: Math.log10(alpha), x1: Math.log10(alpha), y0: 0, y1: 1,
                   line: { color: "#667085", width: 1, dash: "dot" } }],
        annotations: [{ x: Math.log10(alpha), y: 0.5, xref: "x", yref: "paper", text: "initial α", showarrow: false,
                        textangle: -90, xanchor: "right", font: { size: 10, color: "#667085" } }],
      }), PLOT_CONFIG);
      const d = divergenceOf(state.sensor);
      note.textContent = (base ? "" : "No baseline yet: it is captured after the warm-up. ") +
        `Below 1e${edges[0]}: ${now.underflow}, at or above 1e${edges[edges.length - 1]}: ${now.overflow}; ` +
        `${state.snapshot.never_updated} of ${state.snapshot.n_features} features never updated (left out).` +
        (d != null ? ` Divergence of this GVF: ${HW.number(d)} (${d > 0 ? "rising" : d < 0 ? "falling" : "none"}).` : "");
    },

    multiples() {
      const box = document.getElementById("multiples");
      const note = document.getElementById("multiples-note");
      if (!state.snapshot) { box.replaceChildren(el("p", { class: "empty" }, "No step-size snapshot yet.")); return; }
      const edges = state.snapshot.bin_edges_log10;
      const byName = new Map(state.snapshot.histograms.map((h) => [h.sensor, h]));
      const all = [...byName.values()].concat(state.baseline ? state.baseline.histograms : []);
      const [lo, hi] = binRange(all, edges);
      const first = Math.max(0, Math.floor((lo - edges[0]) / (edges[1] - edges[0])));
      const last = Math.min(edges.length - 2, Math.ceil((hi - edges[0]) / (edges[1] - edges[0])));
      const threshold = latestThreshold();
      const groups = new Map();
      for (const sensor of state.device.sensors) {
        const now = byName.get(sensor.name);
        if (!now) continue;
        const d = divergenceOf(sensor.name);
        const direction = tileDirection(d, threshold);
        const canvas = el("canvas", { width: 160, height: 64 });
        // Inside its group's box a tile needs only the rest of the name (elbow_load -> load);
        // the label wraps at underscores rather than being cut, and the tooltip has it whole.
        const short = sensor.group && sensor.name.startsWith(sensor.group + "_") ? sensor.name.slice(sensor.group.length + 1) : sensor.name;
        const label = el("div", { class: "label" }, short.split("_").flatMap((part, i) => (i ? ["_", el("wbr"), part] : [part])));
        const tile = el("div", { class: "multiple" + (sensor.name === state.sensor ? " selected" : ""),
                                 title: `${sensor.name}${d != null ? ": divergence " + HW.number(d) : ""}`,
                                 dataset: { sensor: sensor.name, direction, beyond: threshold && d != null && Math.abs(d) >= threshold ? "yes" : "no" }, onclick: () => chooseSensor(sensor.name) },
                        canvas, label);
        drawTile(canvas, now, baselineFor(sensor.name), first, last, d, threshold);
        if (!groups.has(sensor.group)) groups.set(sensor.group, []);
        groups.get(sensor.group).push(tile);
      }
      const tiles = [...groups].map(([group, list]) => el("div", { class: "multiples-group" },
        el("div", { class: "caption" }, group || "sensors"), el("div", { class: "tiles" }, list)));
      box.replaceChildren(...tiles);
      note.textContent = `Snapshot at step ${state.snapshot.step.toLocaleString()} (t = ${HW.number(state.snapshot.t, 1)} s` +
        (state.range.live ? ")" : ", the last one in the range)") +
        (state.baseline ? `, baseline v${state.baseline.version}.` : "; no baseline yet.") +
        " Colour: the sign of each GVF's divergence statistic; its strength: how close it is to the threshold.";
    },

    divergence() {
      const chart = document.getElementById("chart-divergence");
      const note = document.getElementById("divergence-note");
      const d = state.divergence;
      const judged = d ? d.statistic.filter((x) => x !== null).length : 0;
      if (!judged) {
        Plotly.purge(chart);
        const baseline = state.fleet?.baseline;
        const wait = baseline?.state === "warming up" && baseline.capture_at_step != null
          ? ` (baseline in ${Math.max(0, baseline.capture_at_step - baseline.steps).toLocaleString()} steps)` : "";
        chart.replaceChildren(el("p", { class: "empty" }, d === null
          ? "The divergence statistic is not available on this server."
          : state.range.live ? `No divergence statistic yet: it starts once the baseline is captured${wait}.`
                             : "No divergence statistic in this time range (before the baseline, or no snapshots)."));
        chart.dataset.points = "0";
        note.textContent = "";
        return;
      }
      // From the first snapshot judged against a baseline (before it there is nothing to show).
      const from = d.statistic.findIndex((x) => x !== null);
      const range = state.range.live ? [d.t[from], d.t[d.t.length - 1]] : [state.range.start, state.range.end];
      const minus = d.threshold.map((x) => (x == null ? null : -x));
      const traces = [
        { name: "divergence statistic", x: d.t, y: d.statistic, mode: "lines", line: { color: COLOURS.prediction, width: 1.5 } },
        // A falling statistic goes negative: the threshold is ±threshold (one legend entry).
        { name: "threshold (±)", legendgroup: "threshold", x: d.t, y: d.threshold, mode: "lines",
          line: { color: COLOURS.threshold, width: 1.5, dash: "dash" }, meta: { threshold: "+" } },
        { name: "−threshold", legendgroup: "threshold", showlegend: false, x: d.t, y: minus, mode: "lines",
          line: { color: COLOURS.threshold, width: 1.5, dash: "dash" }, meta: { threshold: "-" } },
      ];
      const mine = (d.sensors || []).find((s) => s.name === state.sensor);
      clearEmpty(chart);
      if (mine) traces.push({ name: `${state.sensor} (signed: + rising, − falling)`, x: d.t, y: mine.statistic, mode: "lines",
                              line: { color: COLOURS.realised, width: 1 } });
      // The y-axis always covers both thresholds and every value drawn, with a margin.
      const values = [...d.statistic, ...d.threshold, ...minus, ...(mine ? mine.statistic : [])].filter((x) => x != null && Number.isFinite(x));
      const lo = Math.min(...values), hi = Math.max(...values);
      const pad = 0.08 * Math.max(1e-9, hi - lo);
      Plotly.react(chart, traces, baseLayout({
        xaxis: { ...timeAxis(), range: range[1] > range[0] ? range : undefined },
        yaxis: { title: { text: "statistic (baseline units)" }, range: [lo - pad, hi + pad], zeroline: true },
        shapes: alertShapes(chartAlerts(false), false), annotations: alertAnnotations(chartAlerts(false), chart, range),
      }), PLOT_CONFIG);
      watchZoom(chart);
      chart.dataset.points = String(d.step.length);
      chart.dataset.end = String(d.t[d.t.length - 1]);
      note.textContent = `${judged.toLocaleString()} snapshots judged against the baseline; an alert opens while the statistic is beyond ±threshold ` +
        "(above: rising step sizes, stuck-like; below: falling, broken or noisy). " +
        "Dotted lines: where alerts started (on the chart above: the charted sensors', shaded until they resolve).";
    },

    alerts() {
      const table = document.getElementById("device-alerts");
      const note = document.getElementById("alerts-note");
      if (!state.alertsAvailable) {
        table.tHead.replaceChildren(); table.tBodies[0].replaceChildren();
        note.textContent = "Alerts are not available on this server yet."; return;
      }
      const all = document.getElementById("alerts-all").checked;
      const [start, end] = windowBounds();
      table.tHead.replaceChildren(el("tr", {}, HW.alertHeaderCells(false).map((h) => el("th", {}, h))));
      const every = [...state.alerts.values()];
      const alerts = every.filter((a) => all || inWindow(a, start, end) || a.id === state.focusAlert).sort((a, b) => (b.id - a.id));
      table.tBodies[0].replaceChildren(...(alerts.length ? alerts.map((alert) => {
        const row = HW.alertRow(alert, {
          showDevice: false, onFollow: (a, sensor) => focusAlert(a, sensor),
          onAcknowledge: async (a, comment) => { mergeAlerts([await HW.acknowledge(a.id, comment)]); },
        });
        if (alert.id === state.focusAlert) row.classList.add("focused");
        return row;
      }) : [el("tr", {}, el("td", { colspan: 8, class: "empty" }, all ? "No alerts for this device." : "No alerts in this time range."))]));
      document.getElementById("alerts-title").textContent = all ? "Alerts of this device" : "Alerts of this device in the time range";
      note.textContent = (all ? `${every.length} alerts. ` : `${alerts.length} of the device's ${every.length} alerts overlap the time range. `) +
        (HW.canAct() ? "" : "Signed in read-only: acknowledging needs an operator or admin token.");
    },

    head() {
      const f = state.fleet;
      const d = state.device;
      document.getElementById("device-name").textContent = d.name;
      document.title = `${d.name} · hordewatch`;
      const badge = document.getElementById("device-state");
      const st = !feed.live && feed.state !== "connecting" ? "reconnecting" : f ? f.state : "–";
      badge.textContent = st; badge.className = `badge state-${st.replace(" ", "-")}`;
      const open = [...state.alerts.values()].filter((a) => a.state === "pending" || a.state === "firing");
      const period = samplePeriod();
      const facts = [
        ["steps learned", (f ? f.status.steps : d.status?.steps ?? 0).toLocaleString()],
        ["learner", f ? f.status.learner_state : d.status?.learner_state],
        ["last reading", f && f.last_reading ? `${HW.ago(f.last_reading.received_at)} (t = ${HW.number(f.last_reading.t, 1)} s)` : "never"],
        ["baseline", f?.baseline ? (f.baseline.state === "active" ? `active v${f.baseline.version}`
                                   : f.baseline.state === "warming up" && f.baseline.capture_at_step != null
                                     ? `warming up (${Math.max(0, f.baseline.capture_at_step - f.baseline.steps).toLocaleString()} steps to go)`
                                     : f.baseline.state) : "–"],
        ["detectors", detectorsText(f?.baseline?.detectors)],
        ["open alerts", state.alertsAvailable ? String(open.length) : "–"],
        ["sensors", String(d.sensors.length)], ["γ", String(gamma())], ["learner kind", d.engine_profile.learner],
        ["sample period", period ? `${duration(period)} (measured)` : "–"],
      ];
      document.getElementById("facts").replaceChildren(...facts.map(([k, v]) => el("span", {}, `${k}: `, el("b", {}, v ?? "–"))));
    },

    range() {
      const live = state.range.live;
      document.querySelectorAll("#range-presets button").forEach((b) => b.setAttribute("aria-pressed", String(live && Number(b.dataset.seconds) === state.range.seconds)));
      document.getElementById("range-live").setAttribute("aria-pressed", String(live));
      const [start, end] = windowBounds();
      const from = document.getElementById("range-from"), to = document.getElementById("range-to");
      if (document.activeElement !== from) from.value = start == null ? "" : String(Math.round(start * 1000) / 1000);
      if (document.activeElement !== to) to.value = live || end == null ? "" : String(Math.round(end * 1000) / 1000);
      const mode = document.getElementById("range-mode");
      mode.dataset.mode = live ? "live" : "history";
      mode.textContent = live ? `live · the last ${duration(state.range.seconds)} of device time`
        : `history · t = ${HW.number(start, 1)} s to ${HW.number(end, 1)} s (${duration(end - start)})`;
      const compare = document.getElementById("compare-link");
      compare.href = "/static/dashboard/compare.html" + HW.query({ sensor: state.sensor, devices: String(deviceId),
        ...(live ? { range: state.range.seconds } : { from: start, to: end }) });
      compare.textContent = `compare ${state.sensor} across devices`;
    },
  };

  /** Drop an empty-state message left in a chart's box before plotly draws into it. */
  function clearEmpty(chart) { chart.querySelectorAll(":scope > p.empty").forEach((p) => p.remove()); }

  // ---------------------------------------------------------------- histogram helpers
  function baselineFor(name) {
    return state.baseline ? state.baseline.histograms.find((h) => h.sensor === name) || null : null;
  }

  function divergenceOf(name) {
    const fromSnapshot = state.snapshot?.histograms.find((h) => h.sensor === name)?.divergence;
    if (fromSnapshot !== undefined && fromSnapshot !== null) return fromSnapshot;
    const fromSeries = state.divergence?.sensors?.find((s) => s.name === name);
    if (fromSeries && fromSeries.statistic.length) return fromSeries.statistic[fromSeries.statistic.length - 1];
    return null;
  }

  function latestThreshold() {
    if (state.snapshot?.threshold != null) return state.snapshot.threshold;
    const d = state.divergence;
    return d && d.threshold.length ? d.threshold[d.threshold.length - 1] : null;
  }

  // ---------------------------------------------------------------- loading
  const downsampling = { supported: null };  // null: not known yet; the server says in its page

  async function loadSeries() {
    const generation = ++state.generation;
    state.historyLoaded = false;
    const fresh = emptySeries();
    const [start, end] = windowBounds();
    let afterSeq = null, truncated = false;
    for (let page = 0; page < 20; page += 1) {
      const result = await HW.api(`/api/devices/${deviceId}/predictions` + HW.query({
        sensor: chartSensors(), start, end: state.range.live ? null : end, after_seq: afterSeq, limit: 10000,
        max_points: DRAW_POINTS }));
      if (generation !== state.generation) return false;  // a newer range or sensor is loading
      appendPage(fresh, result);
      if (result.next_after_seq == null) break;
      afterSeq = result.next_after_seq;
      if (page === 19) truncated = true;
    }
    state.series = fresh;
    // The server keeps every k-th row of a long range (?max_points=): the seq steps tell k.
    state.stride = DeviceCharts.stride(fresh);
    state.downsampled = state.stride > 1;
    state.truncated = truncated;
    if (state.range.live) trimSeries();
    state.historyLoaded = true;
    redraw("signal", "head", "range", "alerts");
    return true;
  }

  async function loadSnapshot(snapshotId) {
    let id = snapshotId;
    if (id == null) {
      const [, end] = windowBounds();
      const query = { newest_first: true, limit: 1, end: state.range.live ? null : end };
      id = (await HW.api(`/api/devices/${deviceId}/step-size-snapshots` + HW.query(query)))[0]?.id;
    }
    if (id == null) { state.snapshot = null; state.snapshotId = null; redraw("histogram", "multiples"); return; }
    const [snapshot, baseline] = await Promise.all([
      HW.apiOptional(`/api/devices/${deviceId}/step-size-snapshots/${id}`),
      state.baseline === undefined || !state.baseline || (state.fleet?.baseline?.version ?? null) !== (state.baseline?.version ?? null)
        ? HW.apiOptional(`/api/devices/${deviceId}/baseline`) : Promise.resolve(state.baseline),
    ]);
    if (snapshot) { state.snapshot = snapshot; if (state.range.live) state.snapshotId = snapshot.id; }
    state.baseline = baseline;
    redraw("histogram", "multiples", "head");
  }

  async function loadDivergence() {
    const [start, end] = windowBounds();
    const live = state.range.live;
    const result = await HW.apiOptional(`/api/devices/${deviceId}/divergence` + HW.query({
      sensor: state.sensor, limit: 5000, newest: live ? true : null, start, end: live ? null : end }));
    state.divergence = result;  // null: no detector / no baseline (404) -> empty state
    state.divergenceStep = result && result.step.length ? result.step[result.step.length - 1] : null;
    redraw("divergence", "multiples");
  }

  function appendDivergence(points) {
    if (!state.divergence) { state.divergence = { ...points, sensors: points.sensors || [] }; }
    else {
      const d = state.divergence;
      const last = d.step.length ? d.step[d.step.length - 1] : -Infinity;
      points.step.forEach((step, i) => {
        if (step <= last) return;
        d.step.push(step); d.t.push(points.t[i]); d.statistic.push(points.statistic[i]); d.threshold.push(points.threshold[i]);
        if (d.baseline_version && points.baseline_version) d.baseline_version.push(points.baseline_version[i]);
        for (const s of points.sensors || []) {
          let mine = d.sensors.find((x) => x.name === s.name);
          if (!mine) { mine = { name: s.name, statistic: new Array(d.step.length - 1).fill(null) }; d.sensors.push(mine); }
          mine.statistic.push(s.statistic[i]);
        }
      });
      // Live: keep the window (and at most MAX_POINTS).
      const from = d.t.length ? d.t[d.t.length - 1] - state.range.seconds : -Infinity;
      let extra = 0;
      while (extra < d.t.length - 1 && d.t[extra] < from) extra += 1;
      extra = Math.max(extra, d.step.length - MAX_POINTS);
      if (extra > 0) {
        for (const key of ["step", "t", "statistic", "threshold", "baseline_version"]) if (d[key]) d[key].splice(0, extra);
        for (const s of d.sensors) s.statistic.splice(0, extra);
      }
    }
    state.divergenceStep = state.divergence.step[state.divergence.step.length - 1];
    redraw("divergence", "multiples");
  }

  async function loadAlerts() {
    const result = await HW.apiOptional(`/api/alerts` + HW.query({ device_id: deviceId, sort: "started_at", order: "desc", limit: 1000 }));
    state.alertsAvailable = result !== null;
    state.alerts = new Map((result?.items || []).map((a) => [a.id, a]));
    redraw("alerts", "signal", "divergence", "head");
  }

  function mergeAlerts(items) {
    let changed = false;
    for (const alert of items) {
      if (alert.device_id !== deviceId) continue;
      state.alerts.set(alert.id, alert); changed = true;
    }
    if (changed) { state.alertsAvailable = true; redraw("alerts", "signal", "divergence", "head"); }
  }

  /** Everything that depends on the range or the charted sensors, loaded again. */
  async function reloadView() {
    writeUrl();
    redraw("range");
    await Promise.all([loadSeries(), loadDivergence(), loadSnapshot()]);
    redraw("alerts", "range");
    feed.resubscribe();
  }

  // ---------------------------------------------------------------- the URL
  function writeUrl() {
    const params = new URLSearchParams();
    params.set("sensor", state.sensor);
    if (state.overlay.length) params.set("overlay", state.overlay.join(","));
    if (state.range.live) { if (state.range.seconds !== DEFAULT_SECONDS) params.set("range", String(state.range.seconds)); }
    else { params.set("from", String(state.range.start)); params.set("to", String(state.range.end)); }
    if (state.focusAlert != null) params.set("alert", String(state.focusAlert));
    history.replaceState(null, "", `${location.pathname}?${params.toString()}`);
  }

  function readUrl() {
    const known = (name) => state.device.sensors.some((s) => s.name === name);
    // ?sensor= (and the older #sensor= links)
    const wanted = url.get("sensor") || new URLSearchParams(location.hash.slice(1)).get("sensor");
    state.sensor = known(wanted) ? wanted : state.device.sensors[0].name;
    state.overlay = (url.get("overlay") || "").split(",").filter((n) => known(n) && n !== state.sensor).slice(0, MAX_OVERLAY);
    const from = Number.parseFloat(url.get("from")), to = Number.parseFloat(url.get("to"));
    const t = Number.parseFloat(url.get("t"));
    const seconds = Number.parseFloat(url.get("range"));
    if (Number.isFinite(from) && Number.isFinite(to) && to > from) state.range = { live: false, start: from, end: to };
    else if (Number.isFinite(t)) state.range = { live: false, start: t - FOCUS_SECONDS / 2, end: t + FOCUS_SECONDS / 2 };
    else if (Number.isFinite(seconds) && seconds > 0) state.range = { live: true, seconds };
    if (Number.isFinite(t)) state.focusT = t;
    const alert = Number.parseInt(url.get("alert"), 10);
    state.focusAlert = Number.isFinite(alert) ? alert : null;
  }

  // ---------------------------------------------------------------- range picking and zoom
  async function setRange(range) {
    state.range = range;
    if (range.live) { state.focusT = null; state.focusAlert = null; }  // back to live: the followed alert is let go
    await reloadView();
  }

  function watchZoom(chart) {
    if (chart.dataset.zoomWatched) return;
    chart.dataset.zoomWatched = "yes";
    chart.on("plotly_relayout", (event) => {
      const start = event["xaxis.range[0]"] ?? event["xaxis.range"]?.[0];
      const end = event["xaxis.range[1]"] ?? event["xaxis.range"]?.[1];
      if (start === undefined || end === undefined) return;
      const [a, b] = [Number(start), Number(end)];
      if (!(Number.isFinite(a) && Number.isFinite(b) && b > a)) return;
      setRange({ live: false, start: a, end: b });
    });
  }

  document.querySelectorAll("#range-presets button").forEach((button) =>
    button.addEventListener("click", () => setRange({ live: true, seconds: Number(button.dataset.seconds) })));
  document.getElementById("range-live").addEventListener("click", () =>
    setRange({ live: true, seconds: state.range.live ? state.range.seconds : DEFAULT_SECONDS }));
  function applyCustom() {
    const from = Number.parseFloat(document.getElementById("range-from").value);
    const toText = document.getElementById("range-to").value.trim();
    const to = Number.parseFloat(toText);
    if (!Number.isFinite(from)) { HW.alertMessage("Give the range's start: a device time t in seconds."); return; }
    if (!toText) {  // to now: live, from this start
      const newest = newestT();
      if (newest == null || newest <= from) { HW.alertMessage("The start is after the newest reading."); return; }
      setRange({ live: true, seconds: newest - from });
      return;
    }
    if (!Number.isFinite(to) || to <= from) { HW.alertMessage("The range's end must be after its start."); return; }
    setRange({ live: false, start: from, end: to });
  }
  document.getElementById("range-apply").addEventListener("click", applyCustom);
  for (const id of ["range-from", "range-to"]) {
    document.getElementById(id).addEventListener("keydown", (event) => { if (event.key === "Enter") { event.preventDefault(); applyCustom(); } });
  }
  document.getElementById("alerts-all").addEventListener("change", () => redraw("alerts"));

  /** Follow an alert: select its sensor, zoom to its time, scroll the chart into view. */
  async function focusAlert(alert, sensor) {
    const name = sensor || HW.alertSensor(alert);
    state.focusAlert = alert.id;
    state.focusT = alert.started_t;
    if (name && name !== state.sensor) {
      state.sensor = name;
      state.overlay = state.overlay.filter((n) => n !== name);
      fillPicker();
    }
    state.range = { live: false, start: alert.started_t - FOCUS_SECONDS / 2, end: alert.started_t + FOCUS_SECONDS / 2 };
    document.getElementById("chart-signal").scrollIntoView({ block: "center" });
    await reloadView();
  }

  // ---------------------------------------------------------------- the sensor picker and the overlay
  const search = document.getElementById("sensor-search");
  const select = document.getElementById("sensor-select");
  const overlayAdd = document.getElementById("overlay-add");

  function sensorOptions(filter, selected) {
    const groups = new Map();
    for (const sensor of state.device.sensors) {
      if (!filter(sensor)) continue;
      if (!groups.has(sensor.group)) groups.set(sensor.group, []);
      groups.get(sensor.group).push(sensor);
    }
    return [[...groups].map(([group, sensors]) => el("optgroup", { label: group || "sensors" },
      sensors.map((s) => el("option", { value: s.name, selected: s.name === selected }, `${s.name}${s.unit ? " (" + s.unit + ")" : ""}`)))),
      [...groups.values()].reduce((n, list) => n + list.length, 0)];
  }

  function fillPicker() {
    const n = state.device.sensors.length;
    search.placeholder = `search ${n} sensor${n === 1 ? "" : "s"} or a group…`;
    const needle = search.value.trim().toLowerCase();
    const [options, shown] = sensorOptions((sensor) => {
      const text = `${sensor.name} ${sensor.group} ${sensor.unit}`.toLowerCase();
      return !needle || text.includes(needle) || sensor.name === state.sensor;
    }, state.sensor);
    select.replaceChildren(...options);
    document.getElementById("sensor-count").textContent = `${shown} of ${n} sensors`;
    const [addOptions] = sensorOptions((sensor) => sensor.name !== state.sensor && !state.overlay.includes(sensor.name), null);
    overlayAdd.replaceChildren(el("option", { value: "" }, state.overlay.length >= MAX_OVERLAY ? `at most ${MAX_OVERLAY}` : "add a sensor…"), ...addOptions);
    overlayAdd.disabled = state.overlay.length >= MAX_OVERLAY;
    document.getElementById("overlay-chips").replaceChildren(...state.overlay.map((name, i) =>
      el("span", { class: "chip", dataset: { sensor: name } },
         el("span", { class: "swatch", style: `background: ${OVERLAY_COLOURS[i % OVERLAY_COLOURS.length]}` }), name,
         el("button", { type: "button", "aria-label": `remove ${name} from the chart`, title: "remove from the chart",
                        onclick: () => { state.overlay = state.overlay.filter((n) => n !== name); fillPicker(); reloadView(); } }, "×"))));
  }

  async function chooseSensor(name) {
    if (name === state.sensor) return;
    state.sensor = name;
    state.overlay = state.overlay.filter((n) => n !== name);
    fillPicker();
    redraw("histogram", "multiples", "range");
    writeUrl();
    await Promise.all([loadSeries(), loadDivergence()]);
    feed.resubscribe();
  }

  search.addEventListener("input", () => fillPicker());
  // Enter in the search box picks the first match.
  search.addEventListener("keydown", (event) => {
    if (event.key === "Enter" && select.options.length) { event.preventDefault(); chooseSensor(select.options[0].value); }
  });
  select.addEventListener("change", () => chooseSensor(select.value));
  overlayAdd.addEventListener("change", () => {
    const name = overlayAdd.value;
    if (!name || state.overlay.includes(name) || state.overlay.length >= MAX_OVERLAY) return;
    state.overlay.push(name);
    fillPicker();
    reloadView();
  });

  // ---------------------------------------------------------------- the live feed
  // Live mode: the device, the charted sensors and the cursors; history mode: nothing of the
  // device's series (the range is fixed), only the fleet and alerts every page gets.
  const feed = new HW.LiveFeed({
    statusElement: status,
    onStatus: () => { if (state.device) redraw("head"); },
    view: () => (!state.historyLoaded ? null : !state.range.live ? { device_id: null }
      : { device_id: deviceId, sensor: state.sensor, sensors: state.overlay.length ? state.overlay : null,
          after_seq: state.series.seq.length ? state.series.seq[state.series.seq.length - 1] : null,
          after_snapshot_id: state.snapshotId, after_divergence_step: state.divergenceStep }),
    onMessage: (message) => {
      if (message.type === "fleet") {
        state.fleet = message.devices.find((d) => d.id === deviceId) || state.fleet;
        redraw("head");
      } else if (!state.range.live && ["predictions", "snapshots", "divergence"].includes(message.type)) {
        // a push for the live view that was on its way when the range changed
      } else if (message.type === "predictions" && message.device_id === deviceId && message.sensor === state.sensor) {
        appendPage(state.series, message.page); trimSeries(); redraw("signal", "range");
      } else if (message.type === "snapshots" && message.device_id === deviceId && message.items.length) {
        loadSnapshot(message.items[message.items.length - 1].id);
      } else if (message.type === "divergence" && message.device_id === deviceId && message.sensor === state.sensor) {
        appendDivergence(message.points);
      } else if (message.type === "alerts") {
        mergeAlerts(message.items);
      } else if (message.type === "error") {
        HW.alertMessage(message.detail);
      }
    },
  });

  async function start() {
    try {
      const [device, fleet] = await Promise.all([HW.api(`/api/devices/${deviceId}`), HW.api("/api/dashboard/fleet")]);
      state.device = device;
      state.fleet = fleet.find((d) => d.id === deviceId) || null;
    } catch (error) {
      if (error.status !== 401) HW.showError(document.querySelector("main"), error);
      return;
    }
    readUrl();
    fillPicker();
    writeUrl();
    redraw("head", "range");
    feed.connect();
    await Promise.all([loadSeries(), loadSnapshot(), loadDivergence(), loadAlerts()]);
    feed.resubscribe();
    if (state.focusT != null) document.getElementById("chart-signal").scrollIntoView({ block: "center" });
  }
  start().catch((error) => { if (error.status !== 401) HW.alertMessage(String(error.detail || error)); });
})();
