// The device page's pure helpers (no page state): series of prediction pages, the realised
// return, the device's measured sample period, alert labels laid out without overlap, the
// small multiples' tiles. Loaded before device.js, which holds the page's state.
"use strict";
const DeviceCharts = (() => {
  const RETURN_TOLERANCE = 1e-3; // realised return: truncate the discounted sum once gamma^k < this
  const COLOURS = { reading: "#1d2330", prediction: "#2557d6", realised: "#d98200", rising: "#d1495b",
                    falling: "#2e6fd8", neutral: "#9aa3b2", baseline: "#7d8595", threshold: "#c62828" };

  function emptySeries() { return { seq: [], t: [], reading: {}, prediction: {} }; }

  /** The device's sample period, measured: the median of device time per reading between
   *  successive rows (a downsampled series' rows are k readings apart: divided by k). */
  function samplePeriod(series) {
    const t = series.t, seq = series.seq;
    const steps = [];
    for (let i = Math.max(1, t.length - 400); i < t.length; i += 1) {
      const readings = seq[i] - seq[i - 1];
      if (readings > 0) steps.push((t[i] - t[i - 1]) / readings);
    }
    if (!steps.length) return null;
    steps.sort((a, b) => a - b);
    return steps[Math.floor(steps.length / 2)];
  }

  /** The stride of a downsampled series: the median seq step between rows (1: every reading). */
  function stride(series) {
    const seq = series.seq;
    if (seq.length < 3) return 1;
    const steps = [];
    for (let i = 1; i < seq.length; i += 1) steps.push(seq[i] - seq[i - 1]);
    steps.sort((a, b) => a - b);
    return steps[Math.floor(steps.length / 2)];
  }

  function duration(seconds) {
    if (seconds == null || !Number.isFinite(seconds)) return "–";
    if (seconds < 1) return `${HW.number(seconds, 3)} s`;
    if (seconds < 120) return `${HW.number(seconds, 1)} s`;
    if (seconds < 7200) return `${HW.number(seconds / 60, 1)} min`;
    return `${HW.number(seconds / 3600, 1)} h`;
  }

  /** The realised return in sensor units, computed here in the browser from the readings:
   *  G_t = sum_k gamma^k c_{t+k+1} with c the normalised reading (clipped into [0, 1) as the
   *  server's normaliser does), mapped back as low + (high - low)(1 - gamma) G_t, the scale of
   *  prediction_in_sensor_units. Known only once L readings have followed (gamma^L < 1e-3):
   *  the series lags the reading by L steps; its truncation error is below 0.1 % of the range.
   *  Needs consecutive readings: nothing is drawn across a gap (or a downsampled series). */
  function realisedReturn(series, sensor, g) {
    const n = series.seq.length;
    const out = new Array(n).fill(null);
    const readings = series.reading[sensor.name] || [];
    if (g >= 1 || n < 2) return { values: out, lag: g >= 1 ? Infinity : lagOf(g) };
    const lag = lagOf(g);
    const span = sensor.high - sensor.low;
    const top = 1 - 2 ** -53;
    let future = 0;   // G of the next reading
    let runEnd = n - 1;  // last index of the contiguous run (seq + 1 each) being summed
    for (let i = n - 1; i >= 0; i -= 1) {
      if (i === n - 1 || series.seq[i + 1] !== series.seq[i] + 1) { future = 0; runEnd = i; continue; }
      const c = Math.min(top, Math.max(0, (readings[i + 1] - sensor.low) / span));
      future = c + g * future;
      if (runEnd - i >= lag) out[i] = sensor.low + span * (1 - g) * future;
    }
    return { values: out, lag };
  }

  function lagOf(g) { return g <= 0 ? 1 : Math.max(1, Math.ceil(Math.log(RETURN_TOLERANCE) / Math.log(g))); }

  /** Add a PredictionsPage's rows (the REST shape, also what the feed pushes) to a series. */
  function appendPage(s, page) {
    const lastSeq = s.seq.length ? s.seq[s.seq.length - 1] : -Infinity;
    const bySensor = new Map(page.sensors.map((x) => [x.name, x]));
    for (const name of bySensor.keys()) { s.reading[name] ??= new Array(s.seq.length).fill(null); s.prediction[name] ??= new Array(s.seq.length).fill(null); }
    page.seq.forEach((seq, i) => {
      if (seq <= lastSeq) return;  // after a reconnect the feed may repeat what the page has
      s.seq.push(seq); s.t.push(page.t[i]);
      for (const name of Object.keys(s.reading)) {
        const x = bySensor.get(name);
        s.reading[name].push(x ? x.reading[i] : null);
        s.prediction[name].push(x ? x.prediction_in_sensor_units[i] : null);
      }
    });
  }

  /** Does an alert overlap [start, end] of device time (open alerts last until now)? */
  function inWindow(alert, start, end) {
    if (alert.started_t == null) return false;
    if (start == null) return true;
    return alert.started_t <= end && (alert.resolved_t ?? Infinity) >= start;
  }

  /** Labels of alert starts that never overlap: starts closer than a few pixels share one label
   *  ("3 alerts"); the others are laid out in up to four rows, each label in the first row where
   *  it clears the previous label's right end (estimated from its text at 10 px). */
  const LABEL_ROWS = 4, LABEL_ROW_PX = 15, CHAR_PX = 6.4, LABEL_PAD_PX = 10;
  function alertAnnotations(alerts, chart, range) {
    if (!alerts.length || range[0] == null) return [];
    const span = Math.max(1e-9, range[1] - range[0]);
    const plotPx = Math.max(120, (chart.clientWidth || 600) - 76);
    const perPx = span / plotPx;
    const starts = [...alerts].filter((a) => a.started_t >= range[0] - 1e-9 && a.started_t <= range[1] + 1e-9)
      .sort((a, b) => a.started_t - b.started_t || a.id - b.id);
    const clusters = [];
    for (const alert of starts) {
      const last = clusters[clusters.length - 1];
      if (last && (alert.started_t - last[0].started_t) / perPx < 4) last.push(alert); else clusters.push([alert]);
    }
    const text = (list) => (list.length === 1 ? `${list[0].kind} #${list[0].id}` : `${list.length} alerts`);
    const placed = [];   // { list, row }
    const rowEnds = [];  // per row: the data x where its last label ends
    for (const list of clusters) {
      const x = list[0].started_t;
      let row = rowEnds.findIndex((end) => end <= x);
      if (row === -1 && rowEnds.length < LABEL_ROWS) row = rowEnds.length;
      if (row === -1) {  // every row is taken here: fold it into the nearest label before it
        const previous = placed[placed.length - 1];
        previous.list.push(...list);
        rowEnds[previous.row] = Math.max(rowEnds[previous.row], previous.list[0].started_t + (text(previous.list).length * CHAR_PX + LABEL_PAD_PX) * perPx);
        continue;
      }
      rowEnds[row] = x + (text(list).length * CHAR_PX + LABEL_PAD_PX) * perPx;
      placed.push({ list, row });
    }
    return placed.map(({ list, row }) => ({
      // Inside the plot's top edge: above it is the legend.
      x: list[0].started_t, y: 1, xref: "x", yref: "paper", yanchor: "top", xanchor: "left", showarrow: false,
      yshift: -row * LABEL_ROW_PX, bgcolor: "rgba(255, 255, 255, 0.85)",
      text: text(list), hovertext: list.map((a) => `${a.kind} #${a.id} (${a.severity}) ${a.sensors.join(", ")}`).join("<br>"),
      font: { size: 10, color: list.some((a) => a.severity === "critical") ? COLOURS.threshold : "#a36200" },
    }));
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

  return { COLOURS, emptySeries, samplePeriod, stride, duration, realisedReturn, lagOf, appendPage, inWindow,
           alertAnnotations, tileDirection, directionColour, binRange, drawTile };
})();
