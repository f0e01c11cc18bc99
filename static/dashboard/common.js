// hordewatch dashboard: what every page shares. Plain browser JavaScript, no build step.
//
// - The token (admin or viewer) is asked once on /dashboard/sign-in and kept in sessionStorage
//   for this tab's session; every API call sends it as `Authorization: Bearer`, like any client.
// - Any 401 (or a live-feed close with 4401) clears it and goes back to the sign-in page.
// - The live feed (/ws/dashboard) reconnects by itself with exponential backoff, and shows it.
"use strict";

const HW = (() => {
  const TOKEN_KEY = "hordewatch.token";
  const ROLE_KEY = "hordewatch.role";
  const NAME_KEY = "hordewatch.name";

  function token() { return sessionStorage.getItem(TOKEN_KEY); }
  function role() { return sessionStorage.getItem(ROLE_KEY); }
  function isAdmin() { return role() === "admin"; }

  function name() { return sessionStorage.getItem(NAME_KEY); }

  function signIn(newToken, newRole, newName) {
    sessionStorage.setItem(TOKEN_KEY, newToken);
    sessionStorage.setItem(ROLE_KEY, newRole);
    if (newName) sessionStorage.setItem(NAME_KEY, newName); else sessionStorage.removeItem(NAME_KEY);
  }

  function toSignIn(reason) {
    sessionStorage.removeItem(TOKEN_KEY);
    sessionStorage.removeItem(ROLE_KEY);
    sessionStorage.removeItem(NAME_KEY);
    const next = location.pathname + location.search + location.hash;
    const query = new URLSearchParams({ next });
    if (reason) query.set("reason", reason);
    location.replace("/dashboard/sign-in?" + query.toString());
  }

  /** False (and off to the sign-in page) without a token: the page script stops there. */
  function requireSignIn() {
    if (token()) return true;
    toSignIn();
    return false;
  }

  class ApiError extends Error {
    constructor(status, detail) { super(`${status}: ${detail}`); this.status = status; this.detail = detail; }
  }

  function detailText(body, fallback) {
    if (!body || body.detail === undefined) return fallback;
    if (typeof body.detail === "string") return body.detail;
    return JSON.stringify(body.detail);
  }

  /** Call the REST API with the session's token. Throws ApiError on a non-2xx answer;
   *  a 401 sends the user to sign-in. */
  async function api(path, { method = "GET", body, signal } = {}) {
    const headers = { Authorization: "Bearer " + token() };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const response = await fetch(path, { method, headers, signal,
                                         body: body === undefined ? undefined : JSON.stringify(body) });
    if (response.status === 401) {
      toSignIn("Your token was refused; sign in again.");
      throw new ApiError(401, "unauthorised");
    }
    let parsed = null;
    const text = await response.text();
    if (text) { try { parsed = JSON.parse(text); } catch (_) { parsed = null; } }
    if (!response.ok) throw new ApiError(response.status, detailText(parsed, response.statusText));
    return parsed;
  }

  /** The same, but a 404 gives null: for things that may not exist yet (no baseline, an API
   *  this server does not have). The page then shows an empty state, not an error. */
  async function apiOptional(path, options) {
    try { return await api(path, options); } catch (error) {
      if (error instanceof ApiError && (error.status === 404 || error.status === 405)) return null;
      throw error;
    }
  }

  function query(params) {
    const search = new URLSearchParams();
    for (const [key, value] of Object.entries(params)) {
      if (value === undefined || value === null || value === "") continue;
      if (Array.isArray(value)) value.forEach((v) => search.append(key, v)); else search.append(key, value);
    }
    const text = search.toString();
    return text ? "?" + text : "";
  }

  // ------------------------------------------------------------------ the live feed
  /** One WebSocket to /ws/dashboard that comes back after a server restart.
   *  `view()` gives the subscription (with the page's cursors) sent on every (re)connect. */
  class LiveFeed {
    constructor({ onMessage, view = () => null, statusElement, onStatus }) {
      this.onMessage = onMessage;
      this.onStatus = onStatus;
      this.state = "connecting";
      this.view = view;
      this.statusElement = statusElement;
      this.attempt = 0;
      this.socket = null;
      this.timer = null;
      this.closedByPage = false;
      window.addEventListener("beforeunload", () => { this.closedByPage = true; if (this.socket) this.socket.close(); });
    }

    connect() {
      clearTimeout(this.timer);
      const scheme = location.protocol === "https:" ? "wss:" : "ws:";
      const socket = new WebSocket(`${scheme}//${location.host}/ws/dashboard`);
      this.socket = socket;
      this.setStatus(this.attempt ? "reconnecting" : "connecting", this.attempt ? "reconnecting…" : "connecting…");
      socket.onopen = () => { socket.send(JSON.stringify({ token: token() })); };
      socket.onmessage = (event) => {
        const message = JSON.parse(event.data);
        if (message.type === "hello") {
          this.attempt = 0;
          this.setStatus("live", "live");
          this.resubscribe();
        }
        this.onMessage(message);
      };
      socket.onclose = (event) => {
        if (this.socket !== socket) return;
        if (event.code === 4401) { toSignIn(event.reason || "The live feed refused the token."); return; }
        if (this.closedByPage) return;
        this.scheduleReconnect();
      };
      socket.onerror = () => { /* onclose follows and reconnects */ };
    }

    scheduleReconnect() {
      // 0.5 s, 1 s, 2 s ... at most 15 s, with jitter so that many pages do not reconnect at once.
      const delay = Math.min(15000, 500 * 2 ** this.attempt) * (0.8 + 0.4 * Math.random());
      this.attempt += 1;
      const due = Date.now() + delay;
      const tick = () => {
        const left = Math.max(0, Math.ceil((due - Date.now()) / 1000));
        this.setStatus("reconnecting", `reconnecting in ${left} s (attempt ${this.attempt})`);
      };
      tick();
      clearInterval(this.countdown);
      this.countdown = setInterval(tick, 500);
      this.timer = setTimeout(() => { clearInterval(this.countdown); this.connect(); }, delay);
    }

    resubscribe() {
      const view = this.view();
      if (view && this.socket && this.socket.readyState === WebSocket.OPEN) {
        this.socket.send(JSON.stringify({ type: "subscribe", ...view }));
      }
    }

    /** True while the page has a working feed: what it shows is current. */
    get live() { return this.state === "live"; }

    setStatus(state, text) {
      const changed = state !== this.state;
      this.state = state;
      if (changed && this.onStatus) this.onStatus(state);
      if (!this.statusElement) return;
      this.statusElement.dataset.state = state;
      this.statusElement.textContent = text;
    }
  }

  // ------------------------------------------------------------------ page furniture
  function header(active) {
    const bar = document.createElement("header");
    bar.className = "topbar";
    bar.innerHTML = `
      <a class="brand" href="/dashboard/">hordewatch</a>
      <nav>
        <a href="/dashboard/" data-nav="fleet">Fleet</a>
        <a href="/dashboard/alerts" data-nav="alerts">Alerts</a>
        <a href="/static/dashboard/silences.html" data-nav="silences">Silences</a>
        <a href="/static/dashboard/compare.html" data-nav="compare">Compare</a>
      </nav>
      <span class="live-status" id="live-status" data-state="connecting" role="status" aria-live="polite">connecting…</span>
      <span class="role" id="role"></span>
      <button type="button" class="link-button" id="sign-out">Sign out</button>`;
    bar.querySelector(`[data-nav="${active}"]`)?.classList.add("active");
    bar.querySelector("#role").textContent = name() && name() !== role() ? `${name()} (${role()})` : (role() || "");
    bar.querySelector("#sign-out").addEventListener("click", () => toSignIn());
    document.body.prepend(bar);
    return bar.querySelector("#live-status");
  }

  function el(tag, attributes = {}, ...children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(attributes)) {
      if (value === undefined || value === null || value === false) continue;
      if (key === "class") node.className = value;
      else if (key === "text") node.textContent = value;
      else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
      else if (key === "dataset") Object.assign(node.dataset, value);
      else node.setAttribute(key, value === true ? "" : value);
    }
    for (const child of children.flat()) {
      if (child === null || child === undefined) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  function ago(iso) {
    if (!iso) return "never";
    const seconds = (Date.now() - Date.parse(iso)) / 1000;
    if (seconds < 2) return "just now";
    if (seconds < 90) return `${Math.round(seconds)} s ago`;
    if (seconds < 5400) return `${Math.round(seconds / 60)} min ago`;
    if (seconds < 129600) return `${Math.round(seconds / 3600)} h ago`;
    return `${Math.round(seconds / 86400)} d ago`;
  }

  function dateTime(iso) {
    if (!iso) return "";
    return new Date(iso).toLocaleString(undefined, { dateStyle: "short", timeStyle: "medium" });
  }

  function number(value, digits = 3) {
    if (value === null || value === undefined || Number.isNaN(value)) return "–";
    const magnitude = Math.abs(value);
    if (magnitude !== 0 && (magnitude < 1e-3 || magnitude >= 1e5)) return value.toExponential(2);
    return value.toLocaleString(undefined, { maximumFractionDigits: digits });
  }

  function showError(container, error) {
    const text = error instanceof ApiError ? error.detail : String(error);
    container.replaceChildren(el("p", { class: "error", role: "alert" }, text));
  }

  // ------------------------------------------------------------------ alerts (shared by two pages)
  const SEVERITY_ORDER = { critical: 2, warning: 1 };

  /** Who may acknowledge and silence: the admin and operator roles (viewer reads only). */
  function canAct() { return role() === "admin" || role() === "operator"; }

  /** The sensor an alert is about (the first implicated one; none for no_data). */
  function alertSensor(alert) { return (alert.sensors || [])[0] || null; }

  /** The device page focused on an alert: its sensor selected and its time in view. */
  function alertLink(alert, sensor) {
    const params = new URLSearchParams();
    const name = sensor === undefined ? alertSensor(alert) : sensor;
    if (name) params.set("sensor", name);
    if (alert.started_t != null) params.set("t", String(alert.started_t));
    params.set("alert", String(alert.id));
    return `/dashboard/devices/${alert.device_id}?${params.toString()}`;
  }

  /** Each kind in an operator's words (the kind cell's title; app/alerts/service.py's KIND_WORDS). */
  const KIND_WORDS = {
    rising: "step sizes rising (stuck-like)", falling: "step sizes falling (broken or noisy)",
    biased: "prediction error drifting or biased", noisy: "prediction error noisy (noisy or broken sensor)",
    flat: "prediction error flat (stuck)", stuck: "reading constant (stuck)", missing: "sensor not reporting",
    out_of_range: "reading outside its registered range", no_data: "no readings from the device",
  };

  /** "40 s", "3.2 min", "1.5 h". */
  function duration(seconds) {
    if (seconds === null || seconds === undefined || Number.isNaN(seconds)) return "–";
    if (seconds < 120) return `${number(seconds, 0)} s`;
    if (seconds < 7200) return `${number(seconds / 60, 1)} min`;
    return `${number(seconds / 3600, 1)} h`;
  }

  /** The statistic against its threshold in the kind's terms: "|z| 28.3 / 7.96" for the
   *  step-size and residual statistics (falling alerts have a negative statistic); how long a
   *  reading has been constant or missing against its limit; an out-of-range value and the
   *  bound it crossed; seconds of silence for no_data. */
  function strengthText(alert) {
    if (alert.kind === "no_data") return `${number(alert.statistic, 1)} s / ${number(alert.threshold, 1)} s`;
    if (alert.kind === "stuck" || alert.kind === "missing") return `${duration(alert.statistic)} / ${duration(alert.threshold)}`;
    if (alert.kind === "out_of_range") return `${number(alert.statistic)} (bound ${number(alert.threshold)})`;
    return `|z| ${number(Math.abs(alert.statistic), 1)} / ${number(alert.threshold, 2)}`;
  }

  function silencedBadge(alert) {
    if (!alert.silenced) return null;
    const ids = alert.silenced_by || [];
    return el("a", { class: "badge silenced", href: "/static/dashboard/silences.html" + (ids.length ? `#silence-${ids[0]}` : ""),
                     title: ids.length ? `silenced by silence ${ids.map((i) => "#" + i).join(", ")}` : "silenced",
                     dataset: { testid: "silenced" } }, "silenced");
  }

  function acknowledgedCell(alert) {
    const who = alert.acknowledged_by ? ` by ${alert.acknowledged_by}` : "";
    return el("span", { class: "acknowledged", title: dateTime(alert.acknowledged_at), dataset: { testid: "acknowledged" } },
              el("span", { class: "muted" }, `acknowledged${who}`),
              alert.acknowledge_comment ? el("span", { class: "comment" }, ` “${alert.acknowledge_comment}”`) : null);
  }

  /** Acknowledge with an optional comment: a small inline form in the row's last cell.
   *  The live feed re-renders alert rows as their statistics change; an open form (and what was
   *  typed in it) is kept by alert id across those re-renders, so it never vanishes mid-typing. */
  const openAckForms = new Map();  // alert id -> the comment typed so far
  function acknowledgeForm(alert, onAcknowledge) {
    const box = el("span", { class: "ack-box" });
    const start = el("button", { type: "button", class: "ack", dataset: { alertId: alert.id } }, "Acknowledge");
    const open = () => {
      const comment = el("input", { type: "text", class: "ack-comment", maxlength: 500, placeholder: "comment (optional)",
                                    "aria-label": "acknowledge comment" });
      comment.value = openAckForms.get(alert.id) || "";
      openAckForms.set(alert.id, comment.value);
      comment.addEventListener("input", () => openAckForms.set(alert.id, comment.value));
      const confirm = el("button", { type: "button", class: "ack ack-confirm" }, "Acknowledge");
      const cancel = el("button", { type: "button", class: "link-button muted" }, "cancel");
      const submit = async () => {
        confirm.disabled = true;
        try { await onAcknowledge(alert, comment.value.trim()); openAckForms.delete(alert.id); } catch (error) {
          confirm.disabled = false; alertMessage(String(error.detail || error));
        }
      };
      confirm.addEventListener("click", submit);
      comment.addEventListener("keydown", (event) => { if (event.key === "Enter") { event.preventDefault(); submit(); } });
      cancel.addEventListener("click", () => { openAckForms.delete(alert.id); box.replaceChildren(start); });
      box.replaceChildren(comment, confirm, cancel);
      return comment;
    };
    start.addEventListener("click", () => open().focus());
    box.append(start);
    if (openAckForms.has(alert.id)) open();  // re-rendered while its form was open
    return box;
  }

  function alertRow(alert, { onAcknowledge, showDevice = true, deviceNames = {}, onFollow } = {}) {
    const acknowledged = Boolean(alert.acknowledged_at);
    const open = alert.state === "pending" || alert.state === "firing";
    const follow = (event) => { if (onFollow) { event.preventDefault(); onFollow(alert, event.currentTarget.dataset.sensor || null); } };
    const sensorLinks = (alert.sensors || []).flatMap((name, i) => [i ? ", " : null,
      el("a", { href: alertLink(alert, name), class: "sensor-link", dataset: { sensor: name }, onclick: follow }, name)]);
    const cells = [
      el("td", {}, el("span", { class: `badge severity-${alert.severity}` }, alert.severity)),
      el("td", {}, el("span", { class: `badge state-${alert.state}` }, alert.state), " ", silencedBadge(alert)),
      el("td", { class: "kind", title: KIND_WORDS[alert.kind] || alert.kind, dataset: { testid: "kind" } },
         el("span", { class: `badge kind-${alert.kind}` }, alert.kind)),
      showDevice ? el("td", {}, el("a", { href: alertLink(alert), class: "device-link", onclick: follow },
                                   deviceNames[alert.device_id] || `device ${alert.device_id}`)) : null,
      el("td", { class: "sensors" }, sensorLinks.length ? sensorLinks : el("span", { class: "muted" }, "whole device")),
      el("td", { title: dateTime(alert.started_at) },
         el("a", { href: alertLink(alert), class: "time-link", onclick: follow }, ago(alert.started_at)),
         alert.started_t != null ? el("span", { class: "muted" }, ` · t = ${number(alert.started_t, 1)} s`) : null),
      el("td", { class: "num", title: `signed statistic ${number(alert.statistic)}`, dataset: { testid: "strength" } }, strengthText(alert)),
      el("td", { class: "summary" }, alert.summary || "",
         alert.evidence ? el("div", { class: "evidence", dataset: { testid: "evidence" } }, alert.evidence) : null),
    ];
    let action;
    if (acknowledged) action = acknowledgedCell(alert);
    else if (canAct() && onAcknowledge) action = acknowledgeForm(alert, onAcknowledge);
    else action = el("span", { class: "muted" }, open ? "not acknowledged" : "");
    const silence = canAct() && open && !alert.silenced
      ? el("a", { class: "silence-link", href: "/static/dashboard/silences.html" + query({ device_id: alert.device_id,
                  sensor: alertSensor(alert), kind: alert.kind, comment: `alert #${alert.id}` }) }, "silence…") : null;
    return el("tr", { dataset: { alertId: alert.id, state: alert.state, silenced: alert.silenced ? "yes" : "no" },
                      class: open ? "open" : "" }, cells, el("td", { class: "actions" }, action, silence ? " " : null, silence));
  }

  function alertHeaderCells(showDevice = true) {
    return ["severity", "state", "kind", showDevice ? "device" : null, "sensors", "started",
            "|statistic| / threshold", "summary · evidence", ""].filter((x) => x !== null);
  }

  async function acknowledge(alertId, comment) {
    return api(`/api/alerts/${alertId}/acknowledge`, { method: "POST", body: comment ? { comment } : undefined });
  }

  function alertMessage(text) {
    const box = document.getElementById("flash") || document.body.appendChild(el("div", { id: "flash", role: "alert" }));
    box.textContent = text;
    box.hidden = false;
    setTimeout(() => { box.hidden = true; }, 6000);
  }

  return { token, role, name, isAdmin, canAct, signIn, toSignIn, requireSignIn, api, apiOptional, ApiError, query,
           LiveFeed, header, el, ago, dateTime, number, showError, alertRow, alertHeaderCells, acknowledge,
           alertMessage, alertLink, alertSensor, strengthText, duration, KIND_WORDS, SEVERITY_ORDER };
})();
