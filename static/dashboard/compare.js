// The compare view: one sensor name, every device that has a sensor of that name to pick from,
// their readings (and predictions) on one chart over one range of device time: the last
// 10 min / 1 h / 6 h / 24 h up to the newest reading of the picked devices (refreshed every few
// seconds: live), or any from-to (and a drag across the chart zooms to it). The URL keeps the
// view: ?sensor=&devices=1,2&range= or &from=&to=.
"use strict";
(() => {
  if (!HW.requireSignIn()) return;
  const { el } = HW;
  HW.header("compare");
  const COLOURS = ["#1d2330", "#2557d6", "#d98200", "#1b8a4b", "#8e44ad", "#c0392b", "#16a085", "#7f8c8d"];
  const DRAW_POINTS = 2000, REFRESH_MS = 5000;
  const params = new URLSearchParams(location.search);
  const sensorInput = document.getElementById("compare-sensor");
  const box = document.getElementById("compare-devices");
  const chart = document.getElementById("chart-compare");
  let devices = [], fleet = [], picked = new Set((params.get("devices") || "").split(",").filter(Boolean).map(Number));
  let range = { live: true, seconds: Number(params.get("range")) || 600 };
  const from = Number.parseFloat(params.get("from")), to = Number.parseFloat(params.get("to"));
  if (Number.isFinite(from) && Number.isFinite(to) && to > from) range = { live: false, start: from, end: to };
  let generation = 0, zoomWatched = false;

  const withSensor = (name) => devices.filter((d) => d.sensors.some((s) => s.name === name));
  const newest = (id) => fleet.find((d) => d.id === id)?.last_reading?.t ?? null;

  function bounds(ids) {
    if (!range.live) return [range.start, range.end];
    const ends = ids.map(newest).filter((t) => t != null);
    if (!ends.length) return [null, null];
    const end = Math.max(...ends);
    return [end - range.seconds, end];
  }

  function writeUrl() {
    const query = { sensor: sensorInput.value.trim(), devices: [...picked].join(",") || null,
                    ...(range.live ? { range: range.seconds } : { from: range.start, to: range.end }) };
    history.replaceState(null, "", location.pathname + HW.query(query));
  }

  function fillDevices() {
    const name = sensorInput.value.trim();
    const having = withSensor(name);
    if (![...picked].some((id) => having.some((d) => d.id === id))) having.slice(0, 6).forEach((d) => picked.add(d.id));
    box.replaceChildren(...(having.length ? having.map((device) => el("label", { dataset: { deviceId: device.id } },
      el("input", { type: "checkbox", value: device.id, checked: picked.has(device.id),
                    onchange: (event) => { if (event.target.checked) picked.add(device.id); else picked.delete(device.id); draw(); } }),
      device.name)) : [el("span", { class: "muted" }, name ? `No device has a sensor named ${name}.` : "Pick a sensor name.")]));
  }

  async function draw() {
    const mine = ++generation;
    const name = sensorInput.value.trim();
    const ids = withSensor(name).map((d) => d.id).filter((id) => picked.has(id));
    writeUrl();
    const [start, end] = bounds(ids);
    document.querySelectorAll("#range-presets button").forEach((b) => b.setAttribute("aria-pressed", String(range.live && Number(b.dataset.seconds) === range.seconds)));
    const mode = document.getElementById("range-mode");
    mode.dataset.mode = range.live ? "live" : "history";
    mode.textContent = range.live ? `live · the last ${range.seconds / 60 >= 60 ? range.seconds / 3600 + " h" : range.seconds / 60 + " min"}`
                                  : `history · t = ${HW.number(start, 1)} s to ${HW.number(end, 1)} s`;
    if (document.activeElement !== document.getElementById("range-from")) document.getElementById("range-from").value = start ?? "";
    if (document.activeElement !== document.getElementById("range-to")) document.getElementById("range-to").value = range.live ? "" : end ?? "";
    const pages = await Promise.all(ids.map((id) => HW.apiOptional(`/api/devices/${id}/predictions` + HW.query({
      sensor: name, start, end: range.live ? null : end, limit: 10000, max_points: DRAW_POINTS }))));
    if (mine !== generation) return;
    const predictions = document.getElementById("show-predictions").checked;
    const traces = [];
    let unit = "";
    ids.forEach((id, i) => {
      const page = pages[i];
      const series = page?.sensors[0];
      const device = devices.find((d) => d.id === id);
      if (!series) return;
      unit = series.unit || unit;
      const colour = COLOURS[i % COLOURS.length];
      traces.push({ name: device.name, x: page.t, y: series.reading, mode: "lines", line: { color: colour, width: 1.2 }, meta: { device: id } });
      if (predictions) traces.push({ name: `${device.name} prediction`, x: page.t, y: series.prediction_in_sensor_units, mode: "lines",
                                     line: { color: colour, width: 1, dash: "dot" }, meta: { device: id, prediction: true } });
    });
    document.getElementById("compare-title").textContent = name ? `${name} on ${ids.length} device${ids.length === 1 ? "" : "s"}` : "Readings";
    Plotly.react(chart, traces, {
      margin: { l: 60, r: 16, t: 28, b: 44 }, hovermode: "x unified", uirevision: `${name}|${JSON.stringify(range)}`,
      legend: { orientation: "h", y: 1.12, x: 0 }, font: { size: 11 },
      xaxis: { title: { text: "device time t (s)" }, ...(range.live ? {} : { range: [start, end] }) },
      yaxis: { title: { text: `${name}${unit ? " (" + unit + ")" : ""}` } },
    }, { responsive: true, displaylogo: false });
    if (!zoomWatched) {
      zoomWatched = true;
      chart.on("plotly_relayout", (event) => {
        const a = Number(event["xaxis.range[0]"]), b = Number(event["xaxis.range[1]"]);
        if (Number.isFinite(a) && Number.isFinite(b) && b > a) { range = { live: false, start: a, end: b }; draw(); }
      });
    }
    chart.dataset.devices = ids.join(",");
    chart.dataset.points = String(traces.filter((t) => !t.meta.prediction).reduce((n, t) => n + t.x.length, 0));
    document.getElementById("compare-note").textContent = ids.length
      ? `${traces.filter((t) => !t.meta.prediction).map((t) => `${t.name}: ${t.x.length.toLocaleString()} readings`).join(" · ")}. ` +
        "Device time is each device's own clock: the devices line up only if their clocks do."
      : "Pick devices above.";
  }

  async function refreshFleet() { fleet = await HW.api("/api/dashboard/fleet"); }

  document.querySelectorAll("#range-presets button").forEach((button) => button.addEventListener("click", () => {
    range = { live: true, seconds: Number(button.dataset.seconds) }; draw();
  }));
  document.getElementById("range-apply").addEventListener("click", () => {
    const a = Number.parseFloat(document.getElementById("range-from").value), b = Number.parseFloat(document.getElementById("range-to").value);
    if (!(Number.isFinite(a) && Number.isFinite(b) && b > a)) { HW.alertMessage("Give a start and an end after it (device time t, s)."); return; }
    range = { live: false, start: a, end: b }; draw();
  });
  document.getElementById("show-predictions").addEventListener("change", draw);
  sensorInput.addEventListener("change", () => { fillDevices(); draw(); });

  (async () => {
    [devices] = await Promise.all([HW.api("/api/devices"), refreshFleet()]);
    const names = [...new Set(devices.flatMap((d) => d.sensors.map((s) => s.name)))].sort();
    document.getElementById("sensor-names").replaceChildren(...names.map((n) => el("option", { value: n })));
    sensorInput.value = params.get("sensor") || names[0] || "";
    fillDevices();
    await draw();
    setInterval(async () => { if (range.live && !document.hidden) { await refreshFleet(); draw(); } }, REFRESH_MS);
  })().catch((error) => { if (error.status !== 401) HW.alertMessage(String(error.detail || error)); });
})();
