// The silences page: list (by state), create (matchers, start, end, comment) and expire, over
// /api/silences. ?device=&device_id=&sensor=&kind=&severity= prefill the new silence's matchers
// (an alert row's "silence…" link). Reading needs any token; creating and expiring an operator's.
"use strict";
(() => {
  if (!HW.requireSignIn()) return;
  const { el } = HW;
  const status = HW.header("silences");
  const form = document.getElementById("silence-form");
  const matchersBox = document.getElementById("matchers");
  const table = document.getElementById("silences");
  const NAMES = ["device", "device_id", "sensor", "kind", "severity"];
  let openAlerts = [];

  function localInput(date) {  // a Date as a datetime-local value in this browser's time zone
    const pad = (n) => String(n).padStart(2, "0");
    return `${date.getFullYear()}-${pad(date.getMonth() + 1)}-${pad(date.getDate())}T${pad(date.getHours())}:${pad(date.getMinutes())}:${pad(date.getSeconds())}`;
  }

  function matcherRow(name = "sensor", value = "", isRegex = false) {
    const row = el("div", { class: "matcher" },
      el("select", { name: "matcher-name", "aria-label": "label" }, NAMES.map((n) => el("option", { value: n, selected: n === name }, n))),
      el("span", {}, "="),
      el("input", { type: "text", name: "matcher-value", value, required: true, maxlength: 200, "aria-label": "value",
                    placeholder: "e.g. elbow_position or elbow_.*" }),
      el("label", {}, el("input", { type: "checkbox", name: "matcher-regex", checked: isRegex }), " regex"),
      el("button", { type: "button", class: "link-button muted", "aria-label": "remove matcher",
                     onclick: () => { row.remove(); if (!matchersBox.children.length) matchersBox.append(matcherRow()); } }, "remove"));
    return row;
  }

  function prefill() {
    const params = new URLSearchParams(location.search);
    const given = NAMES.filter((n) => params.get(n)).map((n) => matcherRow(n, params.get(n)));
    matchersBox.replaceChildren(...(given.length ? given : [matcherRow()]));
    const now = new Date();
    form.elements.starts_at.value = localInput(now);
    form.elements.ends_at.value = localInput(new Date(now.getTime() + 2 * 3600e3));
    if (params.get("comment")) form.elements.comment.value = params.get("comment");
  }

  function matchersText(matchers) {
    return matchers.map((m) => el("code", {}, `${m.name}${m.is_regex ? "=~" : "="}"${m.value}"`));
  }

  async function load() {
    const state = document.getElementById("state-filter").value;
    const [silences, alerts] = await Promise.all([
      HW.apiOptional("/api/silences" + HW.query({ state })),
      HW.apiOptional("/api/alerts" + HW.query({ state: ["pending", "firing"], limit: 1000 })),
    ]);
    openAlerts = alerts?.items || [];
    if (silences === null) {
      table.tBodies[0].replaceChildren(el("tr", {}, el("td", { colspan: 8, class: "empty" }, "Silences are not available on this server.")));
      return;
    }
    table.tBodies[0].replaceChildren(...(silences.length ? silences.map((silence) => {
      const silenced = openAlerts.filter((a) => (a.silenced_by || []).includes(silence.id));
      const expire = silence.state !== "expired" && HW.canAct()
        ? el("button", { type: "button", class: "expire", onclick: async (event) => {
            event.target.disabled = true;
            try { await HW.api(`/api/silences/${silence.id}`, { method: "DELETE" }); await load(); } catch (error) {
              event.target.disabled = false; HW.alertMessage(String(error.detail || error));
            }
          } }, "Expire") : null;
      return el("tr", { id: `silence-${silence.id}`, dataset: { silenceId: silence.id, state: silence.state } },
        el("td", {}, el("span", { class: `badge silence-${silence.state}` }, silence.state)),
        el("td", { class: "matchers-cell" }, matchersText(silence.matchers)),
        el("td", { title: silence.starts_at }, HW.dateTime(silence.starts_at)),
        el("td", { title: silence.ends_at }, HW.dateTime(silence.ends_at)),
        el("td", {}, silence.comment || ""),
        el("td", { dataset: { testid: "created-by" } }, silence.created_by),
        el("td", {}, silenced.length ? silenced.map((a, i) => [i ? ", " : null,
          el("a", { href: HW.alertLink(a) }, `${a.kind} #${a.id}`)]).flat() : el("span", { class: "muted" }, "no open alert")),
        el("td", {}, expire));
    }) : [el("tr", {}, el("td", { colspan: 8, class: "empty" }, "No silences" + (state ? ` ${state}` : "") + "."))]));
  }

  document.getElementById("add-matcher").addEventListener("click", () => matchersBox.append(matcherRow()));
  document.querySelectorAll("#duration-presets button").forEach((button) => button.addEventListener("click", () => {
    const starts = form.elements.starts_at.value ? new Date(form.elements.starts_at.value) : new Date();
    form.elements.ends_at.value = localInput(new Date(starts.getTime() + Number(button.dataset.hours) * 3600e3));
  }));
  document.getElementById("state-filter").addEventListener("change", load);
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const matchers = [...matchersBox.querySelectorAll(".matcher")].map((row) => ({
      name: row.querySelector("[name=matcher-name]").value, value: row.querySelector("[name=matcher-value]").value.trim(),
      is_regex: row.querySelector("[name=matcher-regex]").checked }));
    const body = { matchers, ends_at: new Date(form.elements.ends_at.value).toISOString(), comment: form.elements.comment.value.trim() };
    if (form.elements.starts_at.value) body.starts_at = new Date(form.elements.starts_at.value).toISOString();
    const button = document.getElementById("create-silence");
    button.disabled = true;
    try {
      const created = await HW.api("/api/silences", { method: "POST", body });
      document.getElementById("create-note").textContent = `Silence #${created.id} created (${created.state}).`;
      document.getElementById("state-filter").value = "";
      await load();
    } catch (error) {
      HW.alertMessage(String(error.detail || error));
    } finally { button.disabled = false; }
  });

  if (!HW.canAct()) { form.hidden = true; document.getElementById("create-denied").hidden = false; }
  prefill();
  load().catch((error) => { if (error.status !== 401) HW.alertMessage(String(error.detail || error)); });
  let reload = null;
  new HW.LiveFeed({
    statusElement: status, view: () => ({ device_id: null }),
    onMessage: (message) => { if (message.type === "alerts") { clearTimeout(reload); reload = setTimeout(load, 300); } },
  }).connect();
})();
