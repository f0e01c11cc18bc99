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

  function token() { return sessionStorage.getItem(TOKEN_KEY); }
  function role() { return sessionStorage.getItem(ROLE_KEY); }
  function isAdmin() { return role() === "admin"; }

  function signIn(newToken, newRole) {
    sessionStorage.setItem(TOKEN_KEY, newToken);
    sessionStorage.setItem(ROLE_KEY, newRole);
  }

  function toSignIn(reason) {
    sessionStorage.removeItem(TOKEN_KEY);
    sessionStorage.removeItem(ROLE_KEY);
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
    constructor({ onMessage, view = () => null, statusElement }) {
      this.onMessage = onMessage;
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

    setStatus(state, text) {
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
      </nav>
      <span class="live-status" id="live-status" data-state="connecting" role="status" aria-live="polite">connecting…</span>
      <span class="role" id="role"></span>
      <button type="button" class="link-button" id="sign-out">Sign out</button>`;
    bar.querySelector(`[data-nav="${active}"]`)?.classList.add("active");
    bar.querySelector("#role").textContent = role() || "";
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

  function alertRow(alert, { onAcknowledge, showDevice = true, deviceNames = {} } = {}) {
    const acknowledged = Boolean(alert.acknowledged_at);
    const open = alert.state === "pending" || alert.state === "firing";
    const cells = [
      el("td", {}, el("span", { class: `badge severity-${alert.severity}` }, alert.severity)),
      el("td", {}, el("span", { class: `badge state-${alert.state}` }, alert.state)),
      el("td", {}, alert.kind),
      showDevice ? el("td", {}, el("a", { href: `/dashboard/devices/${alert.device_id}` },
                                   deviceNames[alert.device_id] || `device ${alert.device_id}`)) : null,
      el("td", { class: "sensors" }, (alert.sensors || []).join(", ")),
      el("td", { title: dateTime(alert.started_at) }, ago(alert.started_at)),
      el("td", { class: "num" }, `${number(alert.statistic)} / ${number(alert.threshold)}`),
      el("td", { class: "summary" }, alert.summary || ""),
    ];
    let action;
    if (acknowledged) action = el("span", { class: "muted", title: dateTime(alert.acknowledged_at) }, "acknowledged");
    else if (isAdmin() && onAcknowledge) {
      action = el("button", { type: "button", class: "ack", dataset: { alertId: alert.id },
                              onclick: async (event) => {
                                event.target.disabled = true;
                                try { await onAcknowledge(alert); } catch (error) {
                                  event.target.disabled = false; alertMessage(String(error.detail || error));
                                }
                              } }, "Acknowledge");
    } else action = el("span", { class: "muted" }, open ? "not acknowledged" : "");
    return el("tr", { dataset: { alertId: alert.id, state: alert.state }, class: open ? "open" : "" },
              cells, el("td", {}, action));
  }

  function alertHeaderCells(showDevice = true) {
    return ["severity", "state", "kind", showDevice ? "device" : null, "sensors", "started",
            "statistic / threshold", "summary", ""].filter((x) => x !== null);
  }

  async function acknowledge(alertId) {
    return api(`/api/alerts/${alertId}/acknowledge`, { method: "POST" });
  }

  function alertMessage(text) {
    const box = document.getElementById("flash") || document.body.appendChild(el("div", { id: "flash", role: "alert" }));
    box.textContent = text;
    box.hidden = false;
    setTimeout(() => { box.hidden = true; }, 6000);
  }

  return { token, role, isAdmin, signIn, toSignIn, requireSignIn, api, apiOptional, ApiError, query,
           LiveFeed, header, el, ago, dateTime, number, showError, alertRow, alertHeaderCells, acknowledge,
           alertMessage, SEVERITY_ORDER };
})();
