// The device page: one sensor's reading, prediction and realised return; its GVF's step sizes
// against the baseline; every GVF's step sizes as small multiples; the divergence statistic;
// the device's alerts. History comes over REST, then the live feed appends to it.
"use strict";
(() => {
  if (!HW.requireSignIn()) return;
  const { el } = HW;
  const status = HW.header("fleet");
  const deviceId = Number(location.pathname.split("/").filter(Boolean).pop());

  const HISTORY_SECONDS = 600;   // device time shown when the page opens
  const MAX_POINTS = 4000;       // kept per series; older points are dropped
  const RETURN_TOLERANCE = 1e-3; // realised return: truncate the discounted sum once gamma^k < this
  const PLOT_CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ["lasso2d", "select2d"] };
  const COLOURS = { reading: "#1d2330", prediction: "#2557d6", realised: "#d98200", rising: "#d1495b",
                    falling: "#2e6fd8", neutral: "#9aa3b2", baseline: "#7d8595", threshold: "#c62828" };

  const state = {
    device: null, fleet: null, sensor: null,
    series: { seq: [], t: [], reading: [], prediction: [] },
    historyLoaded: false,
    snapshot: null, snapshotId: null, baseline: undefined,
    divergence: null, divergenceStep: null,
    alerts: new Map(), alertsAvailable: true,
  };

  // ---------------------------------------------------------------- helpers
  const sensorInfo = (name) => state.device.sensors.find((s) => s.name === name);
  const gamma = () => state.device.engine_profile.gamma;
  let drawQueued = new Set();
  function redraw(...parts) {
    if (!drawQueued.size) requestAnimationFrame(() => { const parts = drawQueued; drawQueued = new Set(); parts.forEach((p) => DRAW[p]()); });
    parts.forEach((p) => drawQueued.add(p));
  }

  /** The realised return in sensor units, computed here in the browser from the readings:
   *  G_t = sum_k gamma^k c_{t+k+1} with c the normalised reading (clipped into [0, 1) as the
   *  server's normaliser does), mapped back as low + (high - low)(1 - gamma) G_t, the scale of
   *  prediction_in_sensor_units. Known only once L readings have followed (gamma^L < 1e-3):
   *  the series lags the reading by L steps; its truncation error is below 0.1 % of the range. */
  function realisedReturn(series, sensor) {
    const g = gamma();
    const n = series.seq.length;
    const out = new Array(n).fill(null);
    if (g >= 1 || n < 2) return { values: out, lag: Infinity };
    const lag = g <= 0 ? 1 : Math.max(1, Math.ceil(Math.log(RETURN_TOLERANCE) / Math.log(g)));
    const span = sensor.high - sensor.low;
    const top = 1 - 2 ** -53;
    let future = 0;   // G of the next reading
    let runEnd = n - 1;  // last index of the contiguous run (seq + 1 each) being summed
    for (let i = n - 1; i >= 0; i -= 1) {
      if (i === n - 1 || series.seq[i + 1] !== series.seq[i] + 1) { future = 0; runEnd = i; continue; }
      const c = Math.min(top, Math.max(0, (series.reading[i + 1] - sensor.low) / span));
      future = c + g * future;
      if (runEnd - i >= lag) out[i] = sensor.low + span * (1 - g) * future;
    }
    return { values: out, lag };
  }

  function append(page) {
    const s = state.series;
    const series = page.sensors[0];
    const lastSeq = s.seq.length ? s.seq[s.seq.length - 1] : -Infinity;
    page.seq.forEach((seq, i) => {
      if (seq <= lastSeq) return;  // after a reconnect the feed may repeat what the page has
      s.seq.push(seq); s.t.push(page.t[i]); s.reading.push(series.reading[i]);
      s.prediction.push(series.prediction_in_sensor_units[i]);
    });
    const extra = s.seq.length - MAX_POINTS;
    if (extra > 0) for (const key of Object.keys(s)) s[key].splice(0, extra);
  }

  /** Alerts drawn on the time charts: on the signal chart those implicating the chosen sensor
   *  (or the whole device: no_data), shaded from start until resolved; on the divergence chart
   *  a line at each distinct start (many sensors often alert at once). */
  function chartAlerts(onlyThisSensor) {
    return [...state.alerts.values()].filter((a) => a.started_t != null &&
      (!onlyThisSensor || !a.sensors.length || a.sensors.includes(state.sensor)));
  }

  function alertColour(alert) { return alert.severity === "critical" ? COLOURS.threshold : "#d98200"; }

  function alertShapes(alerts, shaded) {
    const shapes = [];
    const now = state.series.t.length ? state.series.t[state.series.t.length - 1] : null;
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
    return shapes;
  }

  /** One label per cluster of alert starts (starts closer than 3 % of the shown time range
   *  share a label): a fault often opens many alerts within seconds. */
  function alertAnnotations(alerts, times) {
    const starts = [...alerts].sort((a, b) => a.started_t - b.started_t);
    const span = times.length ? Math.max(1e-9, times[times.length - 1] - times[0]) : 1;
    const clusters = [];
    for (const alert of starts) {
      const last = clusters[clusters.length - 1];
      if (last && alert.started_t - last[0].started_t < 0.03 * span) last.push(alert); else clusters.push([alert]);
    }
    return clusters.map((list) => ({
      // Inside the plot's top edge: above it is the legend.
      x: list[0].started_t, y: 1, xref: "x", yref: "paper", yanchor: "top", xanchor: "left", showarrow: false,
      bgcolor: "rgba(255, 255, 255, 0.8)",
      text: list.length === 1 ? `${list[0].kind} #${list[0].id}` : `${list.length} alerts`,
      font: { size: 10, color: list.some((a) => a.severity === "critical") ? COLOURS.threshold : "#a36200" },
    }));
  }

  const baseLayout = (extra) => ({
    margin: { l: 60, r: 16, t: 28, b: 44 }, hovermode: "x unified", uirevision: state.sensor,
    legend: { orientation: "h", y: 1.12, x: 0 }, font: { size: 11 }, ...extra,
  });

  // ---------------------------------------------------------------- drawing
  const DRAW = {
    signal() {
      const sensor = sensorInfo(state.sensor);
      const s = state.series;
      const unit = sensor.unit ? ` (${sensor.unit})` : "";
      document.getElementById("signal-title").textContent = `${sensor.name}: reading, prediction and realised return`;
      const realised = realisedReturn(s, sensor);
      const traces = [
        { name: "reading", x: s.t, y: s.reading, mode: "lines", line: { color: COLOURS.reading, width: 1 } },
        { name: "prediction (1 − γ)·v in sensor units", x: s.t, y: s.prediction, mode: "lines",
          line: { color: COLOURS.prediction, width: 1.5 } },
        { name: "realised return, same scale", x: s.t, y: realised.values, mode: "lines", connectgaps: false,
          line: { color: COLOURS.realised, width: 1.5, dash: "dash" } },
      ];
      const layout = baseLayout({
        xaxis: { title: { text: "device time t (s)" } },
        yaxis: { title: { text: `${sensor.name}${unit}` } },
        shapes: alertShapes(chartAlerts(true), true), annotations: alertAnnotations(chartAlerts(true), s.t),
      });
      const chart = document.getElementById("chart-signal");
      clearEmpty(chart);
      Plotly.react(chart, traces, layout, PLOT_CONFIG);
      chart.dataset.points = String(s.t.length);
      const lagSeconds = Number.isFinite(realised.lag) ? realised.lag * 0.265 : null;
      document.getElementById("signal-note").textContent = s.t.length
        ? `${s.t.length.toLocaleString()} readings. The prediction is the GVF's discounted sum v of future normalised ` +
          `readings, times (1 − γ), mapped onto ${sensor.unit || "the sensor's"} range (γ = ${gamma()}). The realised ` +
          `return is computed in the browser from the readings with the same γ; it is known only ` +
          (Number.isFinite(realised.lag) ? `${realised.lag} readings later${lagSeconds ? ` (about ${lagSeconds.toFixed(0)} s at the MPL's rate)` : ""}, so it lags.`
                                         : "for γ < 1.")
        : "No predictions yet: the device has not streamed, or its learner has not caught up.";
    },

    histogram() {
      const chart = document.getElementById("chart-histogram");
      const note = document.getElementById("histogram-note");
      document.getElementById("histogram-title").textContent = `Step sizes of ${state.sensor}'s GVF: now vs baseline`;
      const now = state.snapshot?.histograms.find((h) => h.sensor === state.sensor);
      if (!now) {
        Plotly.purge(chart); chart.replaceChildren(el("p", { class: "empty" }, "No step-size snapshot yet."));
        note.textContent = ""; return;
      }
      const edges = state.snapshot.bin_edges_log10;
      const centres = edges.slice(0, -1).map((e, i) => (e + edges[i + 1]) / 2);
      const fractions = (h) => { const total = h.underflow + h.overflow + h.counts.reduce((a, b) => a + b, 0) || 1;
                                 return h.counts.map((c) => c / total); };
      const base = baselineFor(state.sensor);
      const range = binRange([now, base].filter(Boolean), edges);
      const traces = [{ name: `now (step ${state.snapshot.step.toLocaleString()})`, type: "bar", x: centres, y: fractions(now),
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
        const canvas = el("canvas", { width: 120, height: 60 });
        // Inside its group's box a tile needs only the rest of the name (elbow_load -> load).
        const short = sensor.group && sensor.name.startsWith(sensor.group + "_") ? sensor.name.slice(sensor.group.length + 1) : sensor.name;
        const tile = el("div", { class: "multiple" + (sensor.name === state.sensor ? " selected" : ""),
                                 title: `${sensor.name}${d != null ? ": divergence " + HW.number(d) : ""}`,
                                 dataset: { sensor: sensor.name, direction, beyond: threshold && d != null && Math.abs(d) >= threshold ? "yes" : "no" }, onclick: () => chooseSensor(sensor.name) },
                        canvas, el("div", { class: "label" }, short));
        drawTile(canvas, now, baselineFor(sensor.name), first, last, d, threshold);
        if (!groups.has(sensor.group)) groups.set(sensor.group, []);
        groups.get(sensor.group).push(tile);
      }
      const tiles = [...groups].map(([group, list]) => el("div", { class: "multiples-group" },
        el("div", { class: "caption" }, group || "sensors"), el("div", { class: "tiles" }, list)));
      box.replaceChildren(...tiles);
      note.textContent = `Snapshot at step ${state.snapshot.step.toLocaleString()} (t = ${HW.number(state.snapshot.t, 1)} s)` +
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
          : `No divergence statistic yet: it starts once the baseline is captured${wait}.`));
        chart.dataset.points = "0";
        note.textContent = "";
        return;
      }
      // From the first snapshot judged against a baseline (before it there is nothing to show).
      const from = d.statistic.findIndex((x) => x !== null);
      const range = [d.t[from], d.t[d.t.length - 1]];
      const traces = [
        { name: "divergence statistic", x: d.t, y: d.statistic, mode: "lines", line: { color: COLOURS.prediction, width: 1.5 } },
        { name: "threshold", x: d.t, y: d.threshold, mode: "lines", line: { color: COLOURS.threshold, width: 1.5, dash: "dash" } },
      ];
      const mine = (d.sensors || []).find((s) => s.name === state.sensor);
      clearEmpty(chart);
      if (mine) traces.push({ name: `${state.sensor} (signed: + rising, − falling)`, x: d.t, y: mine.statistic, mode: "lines",
                              line: { color: COLOURS.realised, width: 1 } });
      Plotly.react(chart, traces, baseLayout({
        xaxis: { title: { text: "device time t (s)" }, range: range[1] > range[0] ? range : undefined },
        yaxis: { title: { text: "statistic (baseline units)" } },
        shapes: alertShapes(chartAlerts(false), false), annotations: alertAnnotations(chartAlerts(false), d.t),
      }), PLOT_CONFIG);
      chart.dataset.points = String(d.step.length);
      note.textContent = `${judged.toLocaleString()} snapshots judged against the baseline; an alert opens while the statistic is above the threshold. ` +
        "Dotted lines: where alerts started (on the chart above: this sensor's, shaded until they resolve).";
    },

    alerts() {
      const table = document.getElementById("device-alerts");
      const note = document.getElementById("alerts-note");
      if (!state.alertsAvailable) {
        table.tHead.replaceChildren(); table.tBodies[0].replaceChildren();
        note.textContent = "Alerts are not available on this server yet."; return;
      }
      table.tHead.replaceChildren(el("tr", {}, HW.alertHeaderCells(false).map((h) => el("th", {}, h))));
      const alerts = [...state.alerts.values()].sort((a, b) => (b.id - a.id));
      table.tBodies[0].replaceChildren(...(alerts.length ? alerts.map((alert) => HW.alertRow(alert, {
        showDevice: false, onAcknowledge: async (a) => { mergeAlerts([await HW.acknowledge(a.id)]); },
      })) : [el("tr", {}, el("td", { colspan: 8, class: "empty" }, "No alerts for this device."))]));
      note.textContent = HW.isAdmin() ? "" : "Signed in with the viewer token: acknowledging needs the admin token.";
    },

    head() {
      const f = state.fleet;
      const d = state.device;
      document.getElementById("device-name").textContent = d.name;
      document.title = `${d.name} · hordewatch`;
      const badge = document.getElementById("device-state");
      const st = f ? f.state : "–";
      badge.textContent = st; badge.className = `badge state-${st.replace(" ", "-")}`;
      const open = [...state.alerts.values()].filter((a) => a.state === "pending" || a.state === "firing");
      const facts = [
        ["steps learned", (f ? f.status.steps : d.status?.steps ?? 0).toLocaleString()],
        ["learner", f ? f.status.learner_state : d.status?.learner_state],
        ["last reading", f && f.last_reading ? `${HW.ago(f.last_reading.received_at)} (t = ${HW.number(f.last_reading.t, 1)} s)` : "never"],
        ["baseline", f?.baseline ? (f.baseline.state === "active" ? `active v${f.baseline.version}`
                                   : f.baseline.state === "warming up" && f.baseline.capture_at_step != null
                                     ? `warming up (${Math.max(0, f.baseline.capture_at_step - f.baseline.steps).toLocaleString()} steps to go)`
                                     : f.baseline.state) : "–"],
        ["open alerts", state.alertsAvailable ? String(open.length) : "–"],
        ["sensors", String(d.sensors.length)], ["γ", String(gamma())], ["learner kind", d.engine_profile.learner],
      ];
      document.getElementById("facts").replaceChildren(...facts.map(([k, v]) => el("span", {}, `${k}: `, el("b", {}, v ?? "–"))));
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

  /** rising or falling once a GVF's statistic is beyond half the threshold; "beyond" past it. */
  function tileDirection(d, threshold) {
    if (d == null || d === 0) return "steady";
    if (threshold && Math.abs(d) < threshold / 2) return "steady";
    return d > 0 ? "rising" : "falling";
  }

  function directionColour(d) {
    if (d == null || d === 0) return COLOURS.neutral;
    return d > 0 ? COLOURS.rising : COLOURS.falling;
  }

  /** The log10 range covering every non-empty bin of these histograms, a bin either side. */
  function binRange(histograms, edges) {
    let first = Infinity, last = -Infinity;
    for (const h of histograms) h.counts.forEach((c, i) => { if (c > 0) { first = Math.min(first, i); last = Math.max(last, i); } });
    if (!Number.isFinite(first)) return [edges[0], edges[edges.length - 1]];
    return [edges[Math.max(0, first - 1)], edges[Math.min(edges.length - 1, last + 2)]];
  }

  function drawTile(canvas, now, base, first, last, d, threshold) {
    const ctx = canvas.getContext("2d");
    const w = canvas.width, h = canvas.height, bins = last - first + 1;
    const norm = (hist) => { const total = hist.underflow + hist.overflow + hist.counts.reduce((a, b) => a + b, 0) || 1;
                             return hist.counts.slice(first, last + 1).map((c) => c / total); };
    const a = norm(now), b = base ? norm(base) : null;
    const top = Math.max(...a, ...(b || [0]), 1e-9);
    const direction = tileDirection(d, threshold);
    const strength = direction === "steady" ? 0.6 : threshold ? Math.min(1, 0.4 + 0.6 * Math.abs(d) / threshold) : 0.8;
    ctx.clearRect(0, 0, w, h);
    ctx.globalAlpha = strength;
    ctx.fillStyle = direction === "steady" ? COLOURS.neutral : directionColour(d);
    a.forEach((v, i) => { const bh = (v / top) * (h - 2); ctx.fillRect((i * w) / bins, h - bh, w / bins - 0.5, bh); });
    ctx.globalAlpha = 1;
    if (b) {
      ctx.strokeStyle = "#4b5363"; ctx.lineWidth = 1.2; ctx.beginPath();
      b.forEach((v, i) => { const y = h - (v / top) * (h - 2); ctx.lineTo((i * w) / bins, y); ctx.lineTo(((i + 1) * w) / bins, y); });
      ctx.stroke();
    }
  }

  // ---------------------------------------------------------------- loading
  async function loadSeries() {
    state.historyLoaded = false;
    state.series = { seq: [], t: [], reading: [], prediction: [] };
    const lastT = state.fleet?.last_reading?.t;
    let afterSeq = null;
    for (let page = 0; page < 10; page += 1) {
      const result = await HW.api(`/api/devices/${deviceId}/predictions` + HW.query({
        sensor: state.sensor, start: lastT != null ? lastT - HISTORY_SECONDS : null, after_seq: afterSeq, limit: 10000 }));
      append(result);
      if (result.next_after_seq == null) break;
      afterSeq = result.next_after_seq;
    }
    state.historyLoaded = true;
    redraw("signal");
  }

  async function loadSnapshot(snapshotId) {
    const id = snapshotId ?? (await HW.api(`/api/devices/${deviceId}/step-size-snapshots?newest_first=true&limit=1`))[0]?.id;
    if (id == null) { state.snapshotId = null; redraw("histogram", "multiples"); return; }
    const [snapshot, baseline] = await Promise.all([
      HW.apiOptional(`/api/devices/${deviceId}/step-size-snapshots/${id}`),
      state.baseline === undefined || !state.baseline || (state.fleet?.baseline?.version ?? null) !== (state.baseline?.version ?? null)
        ? HW.apiOptional(`/api/devices/${deviceId}/baseline`) : Promise.resolve(state.baseline),
    ]);
    if (snapshot) { state.snapshot = snapshot; state.snapshotId = snapshot.id; }
    state.baseline = baseline;
    redraw("histogram", "multiples", "head");
  }

  async function loadDivergence() {
    const result = await HW.apiOptional(`/api/devices/${deviceId}/divergence` + HW.query({ sensor: state.sensor, limit: 5000, newest: true }));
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
      const extra = d.step.length - MAX_POINTS;
      if (extra > 0) {
        for (const key of ["step", "t", "statistic", "threshold", "baseline_version"]) if (d[key]) d[key].splice(0, extra);
        for (const s of d.sensors) s.statistic.splice(0, extra);
      }
    }
    state.divergenceStep = state.divergence.step[state.divergence.step.length - 1];
    redraw("divergence", "multiples");
  }

  async function loadAlerts() {
    const result = await HW.apiOptional(`/api/alerts` + HW.query({ device_id: deviceId, sort: "started_at", order: "desc", limit: 200 }));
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

  // ---------------------------------------------------------------- the sensor picker
  const search = document.getElementById("sensor-search");
  const select = document.getElementById("sensor-select");

  function fillPicker() {
    const needle = search.value.trim().toLowerCase();
    const groups = new Map();
    for (const sensor of state.device.sensors) {
      const text = `${sensor.name} ${sensor.group} ${sensor.unit}`.toLowerCase();
      if (needle && !text.includes(needle) && sensor.name !== state.sensor) continue;
      if (!groups.has(sensor.group)) groups.set(sensor.group, []);
      groups.get(sensor.group).push(sensor);
    }
    select.replaceChildren(...[...groups].map(([group, sensors]) => el("optgroup", { label: group || "sensors" },
      sensors.map((s) => el("option", { value: s.name, selected: s.name === state.sensor }, `${s.name}${s.unit ? " (" + s.unit + ")" : ""}`)))));
    const shown = [...groups.values()].reduce((n, list) => n + list.length, 0);
    document.getElementById("sensor-count").textContent = `${shown} of ${state.device.sensors.length} sensors`;
  }

  async function chooseSensor(name) {
    if (name === state.sensor) return;
    state.sensor = name;
    history.replaceState(null, "", `#sensor=${encodeURIComponent(name)}`);
    fillPicker();
    redraw("histogram", "multiples");
    await Promise.all([loadSeries(), loadDivergence()]);
    feed.resubscribe();
  }

  search.addEventListener("input", () => {
    fillPicker();
    // Enter in the search box picks the first match.
  });
  search.addEventListener("keydown", (event) => {
    if (event.key === "Enter" && select.options.length) { event.preventDefault(); chooseSensor(select.options[0].value); }
  });
  select.addEventListener("change", () => chooseSensor(select.value));

  // ---------------------------------------------------------------- the live feed
  const feed = new HW.LiveFeed({
    statusElement: status,
    view: () => (state.historyLoaded ? { device_id: deviceId, sensor: state.sensor,
      after_seq: state.series.seq.length ? state.series.seq[state.series.seq.length - 1] : null,
      after_snapshot_id: state.snapshotId, after_divergence_step: state.divergenceStep } : null),
    onMessage: (message) => {
      if (message.type === "fleet") {
        state.fleet = message.devices.find((d) => d.id === deviceId) || state.fleet;
        redraw("head");
      } else if (message.type === "predictions" && message.device_id === deviceId && message.sensor === state.sensor) {
        append(message.page); redraw("signal");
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
    const wanted = new URLSearchParams(location.hash.slice(1)).get("sensor");
    state.sensor = state.device.sensors.some((s) => s.name === wanted) ? wanted : state.device.sensors[0].name;
    fillPicker();
    redraw("head");
    feed.connect();
    await Promise.all([loadSeries(), loadSnapshot(), loadDivergence(), loadAlerts()]);
    feed.resubscribe();
  }
  start().catch((error) => { if (error.status !== 401) HW.alertMessage(String(error.detail || error)); });
})();
