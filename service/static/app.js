// Regula console: plain JS, no build step, same-origin calls to /api/v1 with the operator's token.
"use strict";

const API = "/api/v1";
const KEY = "regula.token";
const REFRESH_MS = 5000;
const PANELS_MS = 60000; // the aggregates are heavier than the zone table: refreshed less often
const SOURCES = ["policy", "rbc", "override", "hold", "native", "relinquish", "explore"];
const state = { me: null, zones: [], selected: null, timer: null, panelsTimer: null, range: { since: null, until: null },
  timeline: [], timelineCursor: null };

const $ = (id) => document.getElementById(id);
const fmt = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k.startsWith("data-")) e.setAttribute(k, v);
    else if (k === "onclick") e.addEventListener("click", v);
    else e[k] = v;
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(c ?? ""));
  return e;
}

class ApiError extends Error {
  constructor(status, body) {
    const err = (body && body.error) || {};
    super(err.message || `HTTP ${status}`);
    this.status = status;
    this.code = err.code;
    this.details = err.details;
  }
}

async function api(path, opts = {}) {
  const token = sessionStorage.getItem(KEY);
  const headers = { Accept: "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  if (opts.body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch(API + path, {
    method: opts.method || "GET", headers, body: opts.body === undefined ? undefined : JSON.stringify(opts.body),
    cache: "no-store", credentials: "omit",
  });
  let body = null;
  try { body = await res.json(); } catch (_) { body = null; }
  if (!res.ok) {
    if (res.status === 401) logout("Your token is no longer accepted; sign in again.");
    throw new ApiError(res.status, body);
  }
  return body;
}

// ------------------------------------------------------------------------------ session
async function login(token) {
  sessionStorage.setItem(KEY, token);
  try {
    state.me = await api("/me");
  } catch (e) {
    sessionStorage.removeItem(KEY);
    $("login-error").textContent = e.status === 401 ? "That token is not valid." : `Sign-in failed: ${e.message}`;
    return;
  }
  $("login-error").textContent = "";
  $("token").value = "";
  $("who").textContent = `${state.me.name} (${state.me.role})`;
  $("logout").hidden = false;
  $("login-panel").hidden = true;
  $("main").hidden = false;
  $("override-panel").hidden = state.me.role === "viewer";
  await refresh();
  clearInterval(state.timer);
  state.timer = setInterval(refresh, REFRESH_MS);
  await refreshPanels();
  clearInterval(state.panelsTimer);
  state.panelsTimer = setInterval(refreshPanels, PANELS_MS);
}

function logout(message) {
  sessionStorage.removeItem(KEY);
  clearInterval(state.timer);
  clearInterval(state.panelsTimer);
  state.me = null;
  $("main").hidden = true;
  $("login-panel").hidden = false;
  $("logout").hidden = true;
  $("who").textContent = "";
  $("login-error").textContent = message || "";
}

// ------------------------------------------------------------------------------ refresh
async function refresh() {
  if (!state.me) return;
  try {
    const [sites, zones, models, ovs] = await Promise.all([
      api("/sites"), api("/zones"), api("/models"), api("/overrides?status=active&limit=200"),
    ]);
    renderSite(sites[0], models);
    state.zones = zones;
    renderZones(zones);
    renderOverrides(ovs.items);
    if (state.selected) await renderZone(state.selected);
    $("updated").textContent = new Date().toLocaleTimeString();
  } catch (e) {
    if (e.status !== 401) $("updated").textContent = `refresh failed: ${e.message}`;
  }
}

function renderSite(site, models) {
  $("site-name").textContent = site.name;
  $("site-clock").textContent = site.clock ? `${site.clock_kind} clock ${site.clock.replace("T", " ")}` : "";
  $("site-mode").textContent = site.control_mode;
  $("last-tick").textContent = site.last_tick ? `${site.last_tick.tick_time.replace("T", " ")} (${site.last_tick.outcome})` : "none yet";
  const byId = Object.fromEntries(models.items.map((m) => [m.id, m]));
  const promoted = Object.entries(models.promoted).map(([g, id]) => `${g}: ${byId[id] ? byId[id].version : id}`);
  $("site-models").textContent = promoted.length ? promoted.join(", ") : "none promoted (rules only)";
}

function renderZones(zones) {
  const tbody = $("zones").querySelector("tbody");
  const rows = zones.map((z) => {
    const o = z.observation || {};
    const d = z.decision;
    const dec = d ? `${d.source}${d.clamps.length ? " [" + d.clamps.join(", ") + "]" : ""}${d.fallback_reason ? " (" + d.fallback_reason + ")" : ""}` : "–";
    const ov = z.override;
    const tr = el("tr", { "data-zone": z.zone_id, onclick: () => selectZone(z.zone_id) },
      el("td", {}, z.zone_id), el("td", {}, z.control_mode), el("td", {}, fmt(o.zone_air_temp_c)),
      el("td", {}, `${fmt(o.heating_setpoint_c)} / ${fmt(o.cooling_setpoint_c)}`),
      el("td", {}, fmt(o.supply_airflow_cfm, 0)), el("td", {}, fmt(o.comfort_index, 2)),
      el("td", {}, fmt(o.power_estimate_w, 0)),
      el("td", { class: d ? `src-${d.source}` : "" }, dec),
      el("td", { class: "override-cell" }, ov ? `#${ov.id} until ${ov.expires_at.replace("T", " ")}` : ""));
    if (z.zone_id === state.selected) tr.classList.add("selected");
    return tr;
  });
  tbody.replaceChildren(...rows);
  const sel = $("ov-zone");
  if (sel.options.length !== zones.length) {
    const cur = sel.value;
    sel.replaceChildren(...zones.map((z) => el("option", { value: z.zone_id }, z.zone_id)));
    if (cur) sel.value = cur;
  }
}

function renderOverrides(items) {
  const tbody = $("overrides").querySelector("tbody");
  const canCancel = state.me && state.me.role !== "viewer";
  tbody.replaceChildren(...items.map((o) => el("tr", { "data-override": String(o.id), "data-zone": o.zone_id },
    el("td", {}, String(o.id)), el("td", {}, o.zone_id), el("td", {}, fmt(o.zone_temp_setpoint_c)),
    el("td", {}, fmt(o.deadband_c)), el("td", {}, fmt(o.supply_airflow_setpoint_cfm, 0)),
    el("td", {}, o.expires_at.replace("T", " ")), el("td", {}, o.created_by), el("td", {}, o.reason),
    el("td", {}, canCancel ? el("button", { type: "button", class: "cancel", onclick: (ev) => { ev.stopPropagation(); cancelOverride(o.id); } }, "Cancel") : ""))));
}

// ------------------------------------------------------------------------------ zone view
async function selectZone(id) {
  state.selected = id;
  $("ov-zone").value = id;
  for (const tr of $("zones").querySelectorAll("tbody tr")) tr.classList.toggle("selected", tr.dataset.zone === id);
  await renderZone(id);
}

async function renderZone(id) {
  const z = state.zones.find((x) => x.zone_id === id);
  if (!z) return;
  $("zone-view").hidden = false;
  $("zone-title").textContent = `${z.zone_id} (floor ${z.floor}, ${z.group})`;
  const b = z.bounds;
  $("zone-detail").textContent = `bounds ${b.setpoint_min_c}–${b.setpoint_max_c} °C, deadband ${b.min_deadband_c}–${b.max_deadband_c} °C, ` +
    `airflow ${fmt(b.safe_airflow_floor_cfm, 0)} (safe floor) – ${fmt(b.supply_airflow_max_cfm, 0)} cfm`;
  const h = await api(`/zones/${encodeURIComponent(id)}/history?limit=2000`);
  drawChart($("chart"), h.items);
}

const SVGNS = "http://www.w3.org/2000/svg";
function svg(tag, attrs) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  return e;
}

function drawChart(box, items) {
  const W = 900, H = 260, L = 44, R = 44, T = 10, B = 24;
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, role: "img" });
  const pts = items.filter((p) => p.zone_air_temp_c !== null || p.heating_setpoint_c !== null);
  if (pts.length < 2) {
    const t = svg("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "axis" });
    t.textContent = "not enough history yet";
    root.append(t);
    box.replaceChildren(root);
    return;
  }
  const ts = pts.map((p) => Date.parse(p.tick_time));
  const t0 = Math.min(...ts), t1 = Math.max(...ts);
  const temps = pts.flatMap((p) => [p.zone_air_temp_c, p.heating_setpoint_c, p.cooling_setpoint_c]).filter((v) => v !== null);
  let lo = Math.floor(Math.min(...temps)) - 1, hi = Math.ceil(Math.max(...temps)) + 1;
  const x = (t) => L + ((t - t0) / Math.max(1, t1 - t0)) * (W - L - R);
  const y = (v) => T + (1 - (v - lo) / (hi - lo)) * (H - T - B);
  const yc = (v) => T + (1 - (Math.max(-3, Math.min(3, v)) + 3) / 6) * (H - T - B);
  for (let v = lo; v <= hi; v += Math.max(1, Math.round((hi - lo) / 6))) {
    root.append(svg("line", { x1: L, x2: W - R, y1: y(v), y2: y(v), class: "grid" }));
    const t = svg("text", { x: L - 6, y: y(v) + 4, "text-anchor": "end", class: "axis" });
    t.textContent = String(v);
    root.append(t);
  }
  for (const v of [-3, 0, 3]) {
    const t = svg("text", { x: W - R + 6, y: yc(v) + 4, class: "axis" });
    t.textContent = String(v);
    root.append(t);
  }
  const tl = svg("text", { x: L, y: H - 6, class: "axis" });
  tl.textContent = new Date(t0).toISOString().slice(0, 16).replace("T", " ");
  const tr = svg("text", { x: W - R, y: H - 6, "text-anchor": "end", class: "axis" });
  tr.textContent = new Date(t1).toISOString().slice(0, 16).replace("T", " ");
  root.append(tl, tr);
  const line = (key, cls, yf) => {
    let d = "", pen = false;
    pts.forEach((p, i) => {
      const v = p[key];
      if (v === null || v === undefined) { pen = false; return; }
      d += `${pen ? "L" : "M"}${x(ts[i]).toFixed(1)},${yf(v).toFixed(1)}`;
      pen = true;
    });
    if (d) root.append(svg("path", { d, class: cls, "data-series": key }));
  };
  line("heating_setpoint_c", "sp", y);
  line("cooling_setpoint_c", "sp", y);
  line("zone_air_temp_c", "temp", y);
  line("comfort_index", "comfort", yc);
  box.replaceChildren(root);
}

// ------------------------------------------------------------------------------ is it paying?
async function refreshPanels() {
  if (!state.me) return;
  await Promise.all([loadDaily(), loadTimeline(), loadShadow()]);
}

async function loadDaily() {
  const q = new URLSearchParams();
  if (state.range.since) q.set("since", state.range.since);
  if (state.range.until) q.set("until", state.range.until);
  const msg = $("range-message");
  try {
    const d = await api(`/site/daily${q.toString() ? "?" + q : ""}`);
    msg.className = "";
    msg.textContent = `${d.since} to ${d.until}: ${d.days.length} day(s) with data` +
      (d.data_from ? ` (data from ${d.data_from.slice(0, 10)} to ${d.data_to.slice(0, 10)})` : " (no data yet)");
    $("range-max").textContent = String(d.max_range_days);
    if (!state.range.since) $("range-since").value = d.since;
    if (!state.range.until) $("range-until").value = d.until;
    renderDaily(d);
  } catch (e) {
    msg.className = "error";
    const det = Array.isArray(e.details) && e.details[0] ? ` (${e.details[0].field})` : "";
    msg.textContent = `Refused (${e.code || e.status}): ${e.message}${det}`;
  }
}

const pct = (v) => (v === null || v === undefined ? "–" : `${(100 * v).toFixed(1)} %`);

function renderDaily(d) {
  const t = d.total;
  const srcs = Object.entries(t.decisions_by_source);
  const n = srcs.reduce((a, [, v]) => a + v, 0);
  $("site-total").replaceChildren(
    el("span", { "data-total": "electricity" }, el("b", {}, fmt(t.electricity_kwh, 0)), " kWh electricity"),
    el("span", { "data-total": "gas" }, el("b", {}, fmt(t.gas_kwh, 0)), " kWh gas"),
    el("span", { "data-total": "violations" }, el("b", {}, pct(t.comfort_violation_share)), " comfort violations (occupied)"),
    el("span", { "data-total": "tdis" }, el("b", {}, fmt(t.tdis_kh, 1)), " K·h discomfort"),
    el("span", { "data-total": "sources" }, srcs.length ? srcs.map(([k, v]) => `${k} ${(100 * v / n).toFixed(1)} %`).join(", ") : "no decisions"));
  $("daily").querySelector("tbody").replaceChildren(...d.days.map((x) => el("tr", { "data-day": x.day },
    el("td", {}, x.day), el("td", {}, String(x.ticks)), el("td", {}, fmt(x.electricity_kwh, 1)),
    el("td", {}, fmt(x.gas_kwh, 1)), el("td", {}, pct(x.comfort_violation_share)), el("td", {}, fmt(x.tdis_kh, 2)),
    el("td", {}, Object.entries(x.decisions_by_source).map(([k, v]) => `${k} ${v}`).join(", ")))));
  const labels = d.days.map((x) => x.day.slice(5));
  barChart($("energy-chart"), labels, [
    { key: "electricity", cls: "s-elec", values: d.days.map((x) => x.electricity_kwh || 0) },
    { key: "gas", cls: "s-gas", values: d.days.map((x) => x.gas_kwh || 0) }], { stacked: true });
  barChart($("comfort-chart"), labels, [
    { key: "violations", cls: "s-viol", values: d.days.map((x) => (x.comfort_violation_share || 0) * 100) }],
    { line: { key: "tdis", cls: "tdis-line", values: d.days.map((x) => x.tdis_kh || 0) } });
  const seen = SOURCES.filter((k) => d.days.some((x) => x.decisions_by_source[k]));
  barChart($("sources-chart"), labels, seen.map((k) => ({ key: k, cls: `s-${k}`, values: d.days.map((x) => x.decisions_by_source[k] || 0) })),
    { stacked: true });
  $("sources-legend").replaceChildren(...seen.flatMap((k) => [el("span", { class: `sw s-${k}` }), k]));
}

// Bars per day (stacked series), an optional line on its own right-hand scale; SVG, no library.
function barChart(box, labels, series, opts = {}) {
  const W = 440, H = 180, L = 40, R = opts.line ? 40 : 8, T = 8, B = 22;
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, role: "img" });
  box.classList.add("bars");
  if (!labels.length) {
    const t = svg("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "none" });
    t.textContent = "no data in this range";
    root.append(t);
    box.replaceChildren(root);
    return;
  }
  const tot = labels.map((_, i) => (opts.stacked ? series.reduce((a, s) => a + s.values[i], 0) : Math.max(0, ...series.map((s) => s.values[i]))));
  const top = Math.max(1e-9, ...tot) * 1.1;
  const bw = (W - L - R) / labels.length;
  const y = (v) => T + (1 - v / top) * (H - T - B);
  for (const f of [0, 0.5, 1]) {
    root.append(svg("line", { x1: L, x2: W - R, y1: y(top * f / 1.1), y2: y(top * f / 1.1), class: "grid" }));
    const t = svg("text", { x: L - 4, y: y(top * f / 1.1) + 4, "text-anchor": "end", class: "axis" });
    t.textContent = (top * f / 1.1).toFixed(top > 20 ? 0 : 1);
    root.append(t);
  }
  labels.forEach((lab, i) => {
    let base = 0;
    series.forEach((s, k) => {
      const v = s.values[i];
      const w = opts.stacked ? bw * 0.7 : (bw * 0.7) / series.length;
      const x = L + i * bw + bw * 0.15 + (opts.stacked ? 0 : k * w);
      const y0 = opts.stacked ? base : 0;
      root.append(svg("rect", { x: x.toFixed(1), y: y(y0 + v).toFixed(1), width: Math.max(1, w).toFixed(1),
        height: Math.max(0, y(y0) - y(y0 + v)).toFixed(1), class: s.cls, "data-series": s.key, "data-day": lab }));
      if (opts.stacked) base += v;
    });
    if (labels.length <= 31 || i % Math.ceil(labels.length / 12) === 0) {
      const t = svg("text", { x: L + i * bw + bw / 2, y: H - 6, "text-anchor": "middle", class: "axis" });
      t.textContent = lab;
      root.append(t);
    }
  });
  if (opts.line) {
    const vals = opts.line.values, ltop = Math.max(1e-9, ...vals) * 1.1;
    const yl = (v) => T + (1 - v / ltop) * (H - T - B);
    const d = vals.map((v, i) => `${i ? "L" : "M"}${(L + i * bw + bw / 2).toFixed(1)},${yl(v).toFixed(1)}`).join("");
    root.append(svg("path", { d: vals.length === 1 ? d + `h1` : d, class: opts.line.cls, "data-series": opts.line.key }));
    const t = svg("text", { x: W - R + 4, y: yl(ltop / 1.1) + 4, class: "axis" });
    t.textContent = (ltop / 1.1).toFixed(1);
    root.append(t);
  }
  box.replaceChildren(root);
}

function applyRange(ev) {
  ev.preventDefault();
  state.range = { since: $("range-since").value || null, until: $("range-until").value || null };
  loadDaily();
}

const NUMBERS = { // the figures shown inline per gate check (all of them are in the tooltip)
  fqe: ["candidate.mean", "incumbent.mean", "margin"],
  safety: ["unsafe_share", "action_divergence", "max_action_divergence"],
  simulation: ["kpis.candidate.energy_kwh", "kpis.incumbent.energy_kwh", "kpis.candidate.tdis_kh_per_zone",
    "kpis.incumbent.tdis_kh_per_zone", "decision_share"],
};
const num = (v) => (Math.abs(v) >= 100 ? v.toFixed(0) : Math.abs(v) >= 1 ? v.toFixed(2) : v.toPrecision(3));

function gateCell(gate) {
  if (!gate) return el("td", { class: "gate muted" }, "not gated (registered by hand)");
  return el("td", { class: "gate" }, ...Object.entries(gate.checks).map(([name, c]) => {
    const keys = (NUMBERS[name] || Object.keys(c.numbers).slice(0, 3)).filter((k) => k in c.numbers);
    const all = Object.entries(c.numbers).map(([k, v]) => `${k} = ${v}`).join("\n");
    return el("span", { class: `check ${c.passed ? "pass" : "fail"}`, "data-check": name, title: all },
      name, " ", el("span", { class: "nums" }, keys.map((k) => `${k.replace("kpis.", "")} ${num(c.numbers[k])}`).join(", ")));
  }));
}

async function loadTimeline(more = false) {
  try {
    const q = more && state.timelineCursor ? `&cursor=${state.timelineCursor}` : "";
    const page = await api(`/learning/timeline?limit=20${q}`);
    state.timeline = more ? state.timeline.concat(page.items) : page.items;
    state.timelineCursor = page.next_cursor;
    renderTimeline();
  } catch (e) {
    $("learning-message").className = "error";
    $("learning-message").textContent = `Timeline unavailable: ${e.message}`;
  }
}

function renderTimeline() {
  const admin = state.me && state.me.role === "admin";
  const rows = state.timeline.map((m) => el("tr", { "data-model": String(m.id), "data-status": m.status },
    el("td", {}, m.created_at.slice(0, 19).replace("T", " ")), el("td", {}, m.kind), el("td", {}, m.zone_group),
    el("td", {}, `#${m.id} ${m.algorithm} ${m.version}`), gateCell(m.gate),
    el("td", { class: `status-${m.status}` }, m.status),
    el("td", { class: "history" }, m.events.map((e) => `${e.action} ${e.at.slice(0, 16).replace("T", " ")} by ${e.actor}`).join("; ")),
    el("td", {}, admin && m.status === "promoted"
      ? el("button", { type: "button", class: "rollback", onclick: (ev) => rollback(ev.currentTarget, m) }, "Roll back") : "")));
  $("timeline").querySelector("tbody").replaceChildren(...rows);
  if (!rows.length) {
    $("timeline").querySelector("tbody").append(el("tr", {}, el("td", { colSpan: 8, class: "muted" }, "no candidates yet")));
  }
  $("timeline-more").hidden = !state.timelineCursor;
}

async function rollback(button, m) {
  if (button.dataset.armed !== "1") { // a second click confirms: a rollback changes what controls the zones
    button.dataset.armed = "1";
    button.textContent = `Confirm: back to the previous policy of ${m.zone_group}`;
    return;
  }
  const msg = $("learning-message");
  try {
    const r = await api("/models/rollback", { method: "POST", body: { zone_group: m.zone_group } });
    msg.className = "ok";
    msg.textContent = `Rolled back #${r.rolled_back} (${r.zone_group}); now ` +
      (r.now_promoted ? `#${r.now_promoted.id} ${r.now_promoted.version}` : "the rules (RBC)") + ", from the next tick";
  } catch (e) {
    msg.className = "error";
    msg.textContent = `Rollback refused (${e.code || e.status}): ${e.message}`;
  }
  await Promise.all([loadTimeline(), refresh()]);
}

async function loadShadow() {
  let runs;
  try {
    runs = (await api("/shadow-runs?limit=10")).items;
  } catch (_) {
    return;
  }
  $("shadow-panel").hidden = runs.length === 0;
  const t = (v) => (v ? v.slice(0, 16).replace("T", " ") : "…");
  $("shadow").querySelector("tbody").replaceChildren(...runs.map((r) => el("tr", { "data-run": String(r.id) },
    el("td", {}, `#${r.id}`), el("td", {}, `#${r.model_id} ${r.algorithm} ${r.version}`), el("td", {}, r.zone_group || "all"),
    el("td", {}, `${t(r.started_at)} – ${t(r.stopped_at || r.ends_at)}`), el("td", {}, `${r.decisions} (${r.compared_with_live} compared)`),
    el("td", {}, fmt(r.mean_abs_difference.zone_temp_setpoint_c, 2)), el("td", {}, fmt(r.mean_abs_difference.deadband_c, 2)),
    el("td", {}, fmt(r.mean_abs_difference.supply_airflow_setpoint_cfm, 0)), el("td", {}, pct(r.would_fall_back_share)),
    el("td", {}, Object.entries(r.live_sources).map(([k, v]) => `${k} ${v}`).join(", ")))));
}

// ------------------------------------------------------------------------------ overrides
function numberOrNull(id) {
  const v = $(id).value.trim();
  return v === "" ? null : Number(v);
}

async function createOverride(ev) {
  ev.preventDefault();
  const msg = $("ov-message");
  const body = {
    zone_id: $("ov-zone").value, reason: $("ov-reason").value.trim(),
    duration_minutes: numberOrNull("ov-duration"), apply_now: $("ov-apply-now").checked,
  };
  for (const [k, id] of [["zone_temp_setpoint_c", "ov-temp"], ["deadband_c", "ov-deadband"], ["supply_airflow_setpoint_cfm", "ov-airflow"]]) {
    const v = numberOrNull(id);
    if (v !== null) body[k] = v;
  }
  try {
    const o = await api("/overrides", { method: "POST", body });
    msg.className = "ok";
    msg.textContent = `Override #${o.id} on ${o.zone_id} accepted until ${o.expires_at.replace("T", " ")}` +
      (o.superseded.length ? ` (supersedes #${o.superseded.join(", #")})` : "") +
      (o.applied ? (o.applied.written ? "; written now" : `; not written now: ${o.applied.error}`) : "; written at the next tick");
    await refresh();
  } catch (e) {
    msg.className = "error";
    const reasons = Array.isArray(e.details) ? e.details.map((d) => d.message || `${d.field}: ${d.message}`).filter(Boolean) : [];
    msg.textContent = `Refused (${e.code || e.status}): ${reasons.length ? reasons.join("; ") : e.message}`;
  }
}

async function cancelOverride(id) {
  const msg = $("ov-message");
  try {
    await api(`/overrides/${id}/cancel`, { method: "POST" });
    msg.className = "ok";
    msg.textContent = `Override #${id} cancelled`;
  } catch (e) {
    msg.className = "error";
    msg.textContent = `Cancel failed: ${e.message}`;
  }
  await refresh();
}

// ------------------------------------------------------------------------------ start
document.addEventListener("DOMContentLoaded", () => {
  $("login-form").addEventListener("submit", (ev) => { ev.preventDefault(); login($("token").value.trim()); });
  $("logout").addEventListener("click", () => logout());
  $("override-form").addEventListener("submit", createOverride);
  $("range-form").addEventListener("submit", applyRange);
  $("timeline-more").addEventListener("click", () => loadTimeline(true));
  const saved = sessionStorage.getItem(KEY);
  if (saved) login(saved);
});
