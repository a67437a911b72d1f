// fleet-fdi dashboard: plain JavaScript, no build step. Reads the REST API and follows the
// fleet's server-sent events (GET /api/v1/fleets/{fleet}/events).
"use strict";

const API = "/api/v1";
const SVGNS = "http://www.w3.org/2000/svg";
const query = new URLSearchParams(location.search);
let token = query.get("token") || localStorage.getItem("fdi-token") || "";
const view = { fleet: null, info: null, filters: [], history: {}, source: null, geo: null };

async function api(path) {
  const headers = token ? { Authorization: `Bearer ${token}` } : {};
  let r = await fetch(API + path, { headers });
  if (r.status === 401) {
    token = window.prompt("This service needs its API token for reads:") || "";
    localStorage.setItem("fdi-token", token);
    r = await fetch(API + path, { headers: { Authorization: `Bearer ${token}` } });
  }
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return r.json();
}

function el(tag, attrs = {}, text = "") {
  const ns = ["svg", "rect", "text", "polyline", "polygon", "circle", "line", "g"].includes(tag);
  const e = ns ? document.createElementNS(SVGNS, tag) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

// ------------------------------------------------------------------ map
function geometry(info) {
  const g = info.grid;
  const w = g.cols * g.cell_size, h = g.rows * g.cell_size;
  const s = 100 / Math.max(w, h);
  return {
    g, s, w: w * s, h: h * s,
    X: (x) => (x - g.origin[0]) * s,
    Y: (y) => (g.origin[1] + h - y) * s,
  };
}

// a grid with a geodetic reference: the cells' corners and the tracks in latitude and
// longitude (from the API), drawn in an equirectangular frame at the area's mid-latitude
function chartGeometry(cells) {
  const pts = cells.flat();
  const lats = pts.map((p) => p[0]), lons = pts.map((p) => p[1]);
  const la0 = Math.min(...lats), la1 = Math.max(...lats);
  const lo0 = Math.min(...lons), lo1 = Math.max(...lons);
  const k = Math.cos(((la0 + la1) / 2) * Math.PI / 180);
  const w = (lo1 - lo0) * k, h = la1 - la0, s = 100 / Math.max(w, h);
  return {
    chart: true, cells, w: w * s, h: h * s, bounds: [la0, la1, lo0, lo1],
    P: (lat, lon) => [(lon - lo0) * k * s, (la1 - lat) * s],
  };
}

function deg(v, pos, neg) {
  return `${Math.abs(v).toFixed(3)}°${v >= 0 ? pos : neg}`;
}

function drawChart(svg, geo) {
  for (const f of view.filters) {
    const corners = geo.cells[f.filter_id];
    if (!corners) continue;
    const pts = corners.map(([la, lo]) => geo.P(la, lo).map((v) => v.toFixed(3)).join(","));
    svg.append(el("polygon", {
      class: `cell ${f.status}`, points: pts.join(" "),
      "data-filter": f.filter_id, "data-status": f.status,
    }));
    const [x, y] = geo.P(corners[3][0], corners[3][1]);
    svg.append(el("text", { x: x + 1.5, y: y + 4 }, `filter ${f.filter_id}`));
  }
  const [la0, la1, lo0, lo1] = geo.bounds;
  svg.append(el("text", { class: "axis", x: 0.5, y: geo.h - 0.8 }, `${deg(la0, "N", "S")} ${deg(lo0, "E", "W")}`));
  svg.append(el("text", { class: "axis", x: geo.w - 0.5, y: 3, "text-anchor": "end" }, `${deg(la1, "N", "S")} ${deg(lo1, "E", "W")}`));
  svg.append(el("g", { id: "tracks" }));
}

function drawMap() {
  const svg = document.getElementById("map");
  const geo = view.geo;
  svg.replaceChildren();
  svg.setAttribute("viewBox", `0 0 ${geo.w} ${geo.h}`);
  if (geo.chart) return drawChart(svg, geo);
  const cs = geo.g.cell_size * geo.s;
  for (const f of view.filters) {
    const r = Math.floor(f.filter_id / geo.g.cols), c = f.filter_id % geo.g.cols;
    const x = c * cs, y = geo.h - (r + 1) * cs;
    svg.append(el("rect", {
      class: `cell ${f.status}`, x, y, width: cs, height: cs,
      "data-filter": f.filter_id, "data-status": f.status,
    }));
    svg.append(el("text", { x: x + cs * 0.05, y: y + cs * 0.12 }, `filter ${f.filter_id}`));
  }
  svg.append(el("g", { id: "tracks" }));
}

async function drawTracks() {
  if (!view.fleet) return;
  const t = await api(`/fleets/${view.fleet}/tracks`);
  if (t.cells && !view.geo.chart) {  // first sight of a geodetic grid: redraw on the chart
    view.geo = chartGeometry(t.cells);
    drawMap();
  }
  const layer = document.getElementById("tracks");
  if (!layer) return;
  layer.replaceChildren();
  const geo = view.geo;
  for (const ship of t.ships) {
    if (!ship.points.length) continue;
    const xy = geo.chart
      ? ship.lat_lon.map(([la, lo]) => geo.P(la, lo))
      : ship.points.map((p) => [geo.X(p[1]), geo.Y(p[2])]);
    const pts = xy.map(([x, y]) => `${x.toFixed(2)},${y.toFixed(2)}`);
    layer.append(el("polyline", { points: pts.join(" "), "data-ship": ship.ship_id }));
    const [cx, cy] = xy[xy.length - 1];
    layer.append(el("circle", { cx, cy, r: 0.9 }));
  }
}

// ------------------------------------------------------------------ table, alarms
function drawFilters() {
  const body = document.querySelector("#filters tbody");
  body.replaceChildren();
  for (const f of view.filters) {
    const tr = el("tr", { "data-filter": f.filter_id, "data-status": f.status });
    tr.append(el("td", {}, String(f.filter_id)));
    tr.append(el("td", { class: `status ${f.status}` }, f.status));
    tr.append(el("td", {}, f.bank ? f.bank.statistic.toFixed(1) : "–"));
    tr.append(el("td", {}, f.bank ? f.bank.threshold.toFixed(1) : "–"));
    tr.append(el("td", {}, f.window_index === null ? "–" : String(f.window_index)));
    tr.append(el("td", { class: "note" }, f.note || ""));
    body.append(tr);
  }
}

// what makes the fleet's monitoring incomplete, from /fleets (the same lines as /health's
// problems): a failed calibration, unmonitored filters, held descriptors, a second source
function problemLines(info) {
  const out = [];
  if (info.calibration_error) {
    out.push(`calibration failed (${info.calibration_failures}×): ${info.calibration_error}`);
  }
  for (const [l, why] of Object.entries(info.unmonitored || {})) {
    if (!info.calibration_error) out.push(`filter ${l} unmonitored: ${why}`);
  }
  for (const [l, what] of Object.entries(info.pending_descriptors || {})) {
    out.push(`filter ${l}: a changed descriptor is held (${what})`);
  }
  for (const o of info.other_sources || []) {
    if (o.active) out.push(`a second source (${o.source}) publishes filters ${o.filters.join(", ")}: ${o.batches} batches dropped`);
  }
  return out;
}

function drawProblems() {
  const lines = problemLines(view.info);
  document.getElementById("attention").hidden = !lines.length;
  document.getElementById("problems").replaceChildren(...lines.map((t) => el("li", {}, t)));
}

function addAlarm(text, status, top = true) {
  const list = document.getElementById("alarms");
  const li = el("li", { class: status }, text);
  if (top) list.prepend(li); else list.append(li);
  while (list.children.length > 100) list.lastChild.remove();
}

function transitionText(t) {
  const w = t.window_index === null || t.window_index < 0 ? "" : ` (window ${t.window_index})`;
  const by = t.raised_by && t.raised_by.length ? ` by ${t.raised_by.join(", ")}` : "";
  return `filter ${t.filter_id}: ${t.previous} → ${t.status}${w}${by}`;
}

// ------------------------------------------------------------------ charts
function pushStats(windowIndex, bank) {
  for (const b of bank) {
    const h = (view.history[b.filter_id] = view.history[b.filter_id] || []);
    if (!h.length || h[h.length - 1].w < windowIndex) {
      h.push({ w: windowIndex, s: b.statistic, t: b.threshold });
      if (h.length > 60) h.shift();
    }
  }
}

function drawCharts() {
  const box = document.getElementById("charts");
  box.replaceChildren();
  for (const f of view.filters) {
    const h = view.history[f.filter_id] || [];
    const card = el("div", { class: "chart", "data-filter": f.filter_id });
    card.append(el("h3", {}, `filter ${f.filter_id} — ${f.status}`));
    const svg = el("svg", { viewBox: "0 0 200 100", preserveAspectRatio: "none" });
    if (h.length) {
      const ymax = Math.max(...h.map((p) => Math.max(p.s, p.t))) * 1.1 || 1;
      const x = (i) => (h.length === 1 ? 100 : (200 * i) / (h.length - 1));
      const y = (v) => 100 - (100 * Math.log1p(v)) / Math.log1p(ymax);
      svg.append(el("polyline", { class: "thr", points: h.map((p, i) => `${x(i)},${y(p.t)}`).join(" ") }));
      svg.append(el("polyline", { class: "stat", points: h.map((p, i) => `${x(i)},${y(p.s)}`).join(" ") }));
      h.forEach((p, i) => { if (p.s > p.t) svg.append(el("circle", { class: "over", cx: x(i), cy: y(p.s), r: 2.5 })); });
    }
    card.append(svg);
    box.append(card);
  }
}

// ------------------------------------------------------------------ state
async function refresh() {
  const [fleets, filters] = await Promise.all([api("/fleets"), api(`/fleets/${view.fleet}/filters`)]);
  view.info = fleets.find((f) => f.fleet === view.fleet) || view.info;
  view.filters = filters;
  document.getElementById("state").textContent = view.info.state;
  document.getElementById("windows").textContent = `${view.info.windows} windows`;
  drawMap();
  drawProblems();
  drawFilters();
  drawCharts();
  await drawTracks();
}

async function openFleet(fleet) {
  view.fleet = fleet;
  view.history = {};
  if (view.source) view.source.close();
  const fleets = await api("/fleets");
  view.info = fleets.find((f) => f.fleet === fleet);
  view.geo = view.geo && view.geo.chart && view.geo.fleet === fleet ? view.geo : geometry(view.info);
  view.geo.fleet = fleet;
  const reports = await api(`/fleets/${fleet}/reports?limit=60`);
  for (const r of reports.reverse()) pushStats(r.window_index, r.bank);
  if (reports.length) document.getElementById("summary").textContent = reports[reports.length - 1].summary;
  document.getElementById("alarms").replaceChildren();
  for (const t of await api(`/fleets/${fleet}/alarms?limit=50`)) addAlarm(transitionText(t), t.status, false);
  await refresh();
  const url = `${API}/fleets/${fleet}/events` + (token ? `?token=${encodeURIComponent(token)}` : "");
  const src = (view.source = new EventSource(url));
  const live = document.getElementById("live");
  src.onopen = () => live.classList.remove("off");
  src.onerror = () => live.classList.add("off");
  src.addEventListener("window", async (e) => {
    const d = JSON.parse(e.data);
    pushStats(d.window_index, d.bank);
    document.getElementById("summary").textContent = `window ${d.window_index}: ${d.summary}`;
    await refresh();
  });
  src.addEventListener("status", async (e) => {
    const t = JSON.parse(e.data);
    addAlarm(transitionText(t), t.status);
    await refresh();
  });
  src.addEventListener("alarm", (e) => {
    const a = JSON.parse(e.data);
    const who = a.filter_id < 0 ? "no filter isolated" : `filter ${a.filter_id} faulty`;
    addAlarm(`ALARM window ${a.window_index}: ${who} (${a.raised_by.join(", ")})`, "faulty");
  });
  src.addEventListener("notice", async (e) => {
    const n = JSON.parse(e.data);
    addAlarm(`notice: ${n.summary}`, "notice");
    await refresh();
  });
}

async function start() {
  let fleets = [];
  try { fleets = await api("/fleets"); } catch (err) { console.error(err); }
  if (!fleets.length) {
    document.getElementById("state").textContent = "waiting for a fleet…";
    setTimeout(start, 2000);
    return;
  }
  const select = document.getElementById("fleet");
  select.replaceChildren(...fleets.map((f) => el("option", { value: f.fleet }, f.fleet)));
  const wanted = query.get("fleet");
  select.value = fleets.some((f) => f.fleet === wanted) ? wanted : fleets[0].fleet;
  select.onchange = () => openFleet(select.value);
  await openFleet(select.value);
  setInterval(() => { drawTracks().catch(console.error); }, 5000);
}

start();
