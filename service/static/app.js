// hydra-db dashboard: plain JS + SVG, no dependencies. Polls the JSON API of the same origin.
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const STATUS_EVERY_MS = 3000;      // live counts
const NETWORK_EVERY_MS = 10000;    // network + disconnectivity graph, only when the counts changed

const ui = {
  runId: null, run: null, layout: null, network: null, positions: new Map(),
  selected: null, lastCounts: "", drawnCounts: "", writable: false, statusTimer: null, networkTimer: null, surface: null,
  committor: null, kineticsFor: null,  // committor: Map(minimum id -> q) of the last kinetics answer, or null
  data: {},            // the data behind each view, for its CSV download (see "downloads")
  saturationMode: "run",
};

// ---------------------------------------------------------------- helpers
function $(id) { return document.getElementById(id); }
function el(tag, attrs, parent) {
  const node = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}
function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
function fmt(x, digits) {
  if (x === null || x === undefined) return "–";
  if (typeof x !== "number") return String(x);
  if (x !== 0 && (Math.abs(x) < 1e-3 || Math.abs(x) >= 1e5)) return x.toExponential(digits === undefined ? 3 : digits);
  return x.toFixed(digits === undefined ? 4 : digits);
}
function esc(s) { return String(s).replace(/[&<>"']/g, c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c])); }
function ago(iso) {
  if (!iso) return "never";
  const s = (Date.now() - Date.parse(iso)) / 1000;
  if (!isFinite(s)) return iso;
  if (s < 90) return Math.max(0, Math.round(s)) + " s ago";
  if (s < 5400) return Math.round(s / 60) + " min ago";
  return Math.round(s / 3600) + " h ago";
}
async function post(path) {
  const token = $("token").value || sessionStorage.getItem("hydra-token") || "";
  const response = await fetch(path, {method: "POST", headers: {"Accept": "application/json", "Authorization": "Bearer " + token}});
  const body = await response.json().catch(() => ({}));
  if (!response.ok) throw new Error(path + ": " + response.status + " " + (typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)));
  if ($("token").value) sessionStorage.setItem("hydra-token", $("token").value);  // this tab only
  return body;
}

// The state-changing endpoints exist only when the service was started with a token.
async function setupActions() {
  const health = await api("health");
  if (!health.writable) return;
  $("actions").hidden = false;
  $("token").value = sessionStorage.getItem("hydra-token") || "";
  const act = what => async () => {
    try { await post("runs/" + ui.runId + "/" + what); showError(null); await refreshStatus(); } catch (err) { showError(err); }
  };
  $("pause-run").onclick = act("pause");
  $("resume-run").onclick = act("resume");
  ui.writable = true;
}

async function api(path) {
  const response = await fetch(path, {headers: {"Accept": "application/json"}});
  if (!response.ok) {
    let message = response.status + " " + response.statusText;
    try { const body = await response.json(); if (body && body.detail) message = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail); } catch (e) { /* not JSON */ }
    throw new Error(path + ": " + message);
  }
  return response.json();
}
function showError(err) {
  const box = $("error");
  if (!err) { box.hidden = true; return; }
  box.textContent = err.message || String(err);
  box.hidden = false;
}

// Viridis, 9 stops: the colour of a minimum is its energy between the lowest and highest drawn.
const VIRIDIS = ["#440154", "#472d7b", "#3b528b", "#2c728e", "#21918c", "#28ae80", "#5ec962", "#addc30", "#fde725"];
function colour(t) {
  if (!isFinite(t)) t = 0;
  t = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(t)), f = t - i;
  const a = parseInt(VIRIDIS[i].slice(1), 16), b = parseInt(VIRIDIS[i + 1].slice(1), 16);
  const mix = s => Math.round(((a >> s) & 255) * (1 - f) + ((b >> s) & 255) * f);
  return "rgb(" + mix(16) + "," + mix(8) + "," + mix(0) + ")";
}

// ---------------------------------------------------------------- axes for small charts
function linearScale(d0, d1, r0, r1) {
  const span = (d1 - d0) || 1;
  const f = v => r0 + (v - d0) / span * (r1 - r0);
  f.ticks = n => {
    const raw = (d1 - d0) / Math.max(1, n), mag = Math.pow(10, Math.floor(Math.log10(raw || 1)));
    const step = [1, 2, 5, 10].map(m => m * mag).find(s => s >= raw) || raw;
    const out = [];
    for (let v = Math.ceil(d0 / step) * step; v <= d1 + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    return out;
  };
  return f;
}
function drawAxes(svg, x, y, box, xlabel, ylabel) {
  const g = el("g", {class: "axis"}, svg);
  el("line", {x1: box.l, x2: box.r, y1: box.b, y2: box.b}, g);
  el("line", {x1: box.l, x2: box.l, y1: box.t, y2: box.b}, g);
  for (const v of x.ticks(5)) {
    el("line", {x1: x(v), x2: x(v), y1: box.b, y2: box.b + 3}, g);
    el("text", {x: x(v), y: box.b + 13, "text-anchor": "middle"}, g).textContent = +v.toPrecision(3);
  }
  for (const v of y.ticks(4)) {
    el("line", {x1: box.l - 3, x2: box.l, y1: y(v), y2: y(v)}, g);
    el("text", {x: box.l - 5, y: y(v) + 3, "text-anchor": "end"}, g).textContent = +v.toPrecision(4);
  }
  if (xlabel) el("text", {x: (box.l + box.r) / 2, y: box.b + 26, "text-anchor": "middle"}, g).textContent = xlabel;
  if (ylabel) el("text", {x: 10, y: (box.t + box.b) / 2, "text-anchor": "middle", transform: "rotate(-90 10 " + (box.t + box.b) / 2 + ")"}, g).textContent = ylabel;
}

// ---------------------------------------------------------------- runs and status
async function loadRuns() {
  const runs = await api("runs");
  const select = $("run-select");
  clear(select);
  for (const run of runs) {
    const option = document.createElement("option");
    option.value = run.id;
    option.textContent = "#" + run.id + " " + run.system;
    select.appendChild(option);
  }
  if (!runs.length) { $("run-info").textContent = "no runs in this database yet"; return runs; }
  const wanted = Number(new URLSearchParams(location.search).get("run"));
  const chosen = runs.find(r => r.id === wanted) || runs[runs.length - 1];
  select.value = chosen.id;
  selectRun(chosen);
  select.onchange = () => selectRun(runs.find(r => String(r.id) === select.value));
  return runs;
}

function is2d(run) { return run && run.ndof === 2; }
function isPacking(run) { return run && run.system_spec && run.system_spec.kind === "soft_disks" && [2, 3].includes((run.system_spec.box || []).length); }

// hex colour mixed with a dark slate by t in [0, 1] (depth shading of spheres)
function shade(hex, t) {
  const c = [1, 3, 5].map(k => parseInt(hex.slice(k, k + 2), 16)), dark = [43, 52, 64];
  return "rgb(" + c.map((v, k) => Math.round(v + t * (dark[k] - v))).join(", ") + ")";
}

function selectRun(run) {
  ui.committor = null; ui.kineticsFor = null; clear($("arrhenius")); $("kin-info").textContent = ""; $("kin-legend").textContent = "";
  ui.runId = run.id; ui.run = run; ui.data = {}; ui.network = null; ui.positions = new Map(); ui.selected = null; ui.lastCounts = ""; ui.drawnCounts = ""; ui.surface = null; ui.view = null;
  $("run-info").textContent = run.system + " · " + run.method + " · " + run.ndof + " DOF";
  const buttons = document.querySelectorAll("#layout-choice button");
  for (const b of buttons) {
    b.disabled = b.dataset.layout === "coords" && !is2d(run);
    b.onclick = () => { if (!b.disabled) { ui.layout = b.dataset.layout; drawNetwork(); } };
  }
  ui.layout = is2d(run) ? "coords" : "force";
  clear($("detail")); $("detail").innerHTML = '<p class="muted">Click a minimum (dot) or a saddle (link) in the network.</p>';
  $("detail-title").textContent = "details";
  clearInterval(ui.statusTimer); clearInterval(ui.networkTimer);
  refreshStatus().then(refreshNetwork);
  ui.statusTimer = setInterval(refreshStatus, STATUS_EVERY_MS);
  // redraw the network only when the counts moved since it was drawn, and at most every NETWORK_EVERY_MS
  ui.networkTimer = setInterval(() => { if (ui.lastCounts !== ui.drawnCounts) refreshNetwork(); }, NETWORK_EVERY_MS);
}

async function refreshStatus() {
  if (ui.runId === null) return;
  try {
    const s = await api("runs/" + ui.runId + "/status");
    renderStatus(s);
    $("live").textContent = "updated " + new Date().toLocaleTimeString() + " (counts " + s.age_s.toFixed(1) + " s old)";
    $("live").className = "live ok";
    showError(null);
  } catch (err) {
    $("live").textContent = "not updating";
    $("live").className = "live stale";
    showError(err);
  }
}

function renderStatus(s) {
  const m = s.minima;
  $("run-state").textContent = s.state;
  $("run-state").className = "badge " + s.state;
  $("c-minima").textContent = m.total;
  const pct = v => (m.total ? 100 * v / m.total : 0) + "%";
  $("c-minima-bar").querySelector(".b-explored").style.width = pct(m.explored);
  $("c-minima-bar").querySelector(".b-progress").style.width = pct(m.in_progress);
  $("c-minima-sub").textContent = m.explored + " explored · " + m.in_progress + " in progress · " + m.unexplored + " unexplored";
  $("c-saddles").textContent = s.saddles;
  $("c-edges").textContent = s.connections + " join two minima · " + s.edges + " edges";
  const tasks = s.tasks || {};
  const active = (tasks.todo || 0) + (tasks.running || 0);
  $("c-tasks").textContent = active;
  $("c-tasks-sub").textContent = Object.entries(tasks).map(([k, v]) => v + " " + k).join(" · ") || "no tasks";
  $("c-workers").textContent = s.workers_alive;
  const beats = s.workers.filter(w => w.alive).map(w => w.last_heartbeat).sort();
  $("c-workers-sub").textContent = beats.length ? "last heartbeat " + ago(beats[beats.length - 1]) : s.workers.length + " known, none alive";
  const st = s.strings;
  $("c-strings").textContent = st.total;
  $("c-strings-sub").textContent = st.total ? Math.round(100 * st.saddle_rate) + "% reached a saddle" : "none yet";
  renderThroughput(s.throughput);
  renderOutcomes(st);
  renderWorkers(s.workers);
  ui.lastCounts = [m.total, m.explored, s.saddles].join("/");
}

function renderThroughput(tp) {
  ui.data.throughput = tp;
  const svg = $("throughput"); clear(svg);
  const bins = tp.minutes;
  const peak = Math.max(1, ...bins.map(b => Math.max(b.minima, b.saddles)));
  const w = 300 / Math.max(1, bins.length);
  bins.forEach((b, i) => {
    const hm = 56 * b.minima / peak, hs = 56 * b.saddles / peak;
    el("rect", {x: i * w + 1, y: 58 - hs, width: w / 2 - 1, height: hs, fill: "#8893a0"}, svg);
    el("rect", {x: i * w + w / 2, y: 58 - hm, width: w / 2 - 1, height: hm, fill: "#21918c"}, svg)
      .appendChild(document.createElementNS(SVGNS, "title")).textContent = b.minute + ": " + b.minima + " minima, " + b.saddles + " saddles";
  });
  $("c-rate-sub").textContent = "last " + tp.window_min + " min: " + tp.minima_per_min.toFixed(2) + " minima/min, " + tp.saddles_per_min.toFixed(2) + " saddles/min";
}

function renderOutcomes(st) {
  ui.data.outcomes = st;
  const body = $("outcomes").querySelector("tbody"); clear(body);
  const rows = Object.entries(st.outcomes).sort((a, b) => b[1] - a[1]);
  for (const [name, n] of rows) {
    const tr = document.createElement("tr");
    tr.innerHTML = "<td>" + esc(name) + "</td><td>" + n + "</td><td>" + (st.total ? (100 * n / st.total).toFixed(1) : "0") + "%</td>";
    body.appendChild(tr);
  }
  if (!rows.length) body.innerHTML = '<tr><td colspan="3" class="muted">no strings yet</td></tr>';
}

function renderWorkers(workers) {
  const body = $("workers").querySelector("tbody"); clear(body);
  for (const w of workers.slice(0, 12)) {
    const tr = document.createElement("tr");
    tr.innerHTML = "<td>" + esc(w.name) + "</td><td>" + (w.alive ? "alive" : esc(w.state)) + "</td><td>" + ago(w.last_heartbeat) + "</td>";
    body.appendChild(tr);
  }
  if (!workers.length) body.innerHTML = '<tr><td colspan="3" class="muted">no workers registered</td></tr>';
}

// ---------------------------------------------------------------- network
async function refreshNetwork() {
  if (ui.runId === null) return;
  const runId = ui.runId;
  const counts = ui.lastCounts;
  try {
    const net = await api("runs/" + runId + "/network");
    ui.drawnCounts = counts;
    if (runId !== ui.runId) return;
    ui.network = net;
    if (is2d(ui.run)) {  // re-fetched with the network: the grid follows the region explored so far
      try { ui.surface = await api("runs/" + runId + "/surface"); } catch (e) { ui.surface = false; }
    }
    drawNetwork();
    if (ui.kineticsFor !== runId) { ui.kineticsFor = runId; kineticsDefaults(net); if ($("kin-from").value) runKinetics(); }
    const dg = await api("runs/" + runId + "/disconnectivity");
    if (runId === ui.runId) drawDisconnectivity(dg);
    await refreshLandscape(runId);
  } catch (err) { showError(err); }
}

// Force layout (Fruchterman-Reingold with a uniform grid for the repulsion). Nodes already placed keep
// their place, new minima start next to a placed neighbour, so the picture grows instead of jumping.
function forceLayout(nodes, links, positions) {
  const n = nodes.length, index = new Map(nodes.map((d, i) => [d.id, i]));
  const x = new Float64Array(n), y = new Float64Array(n), fresh = new Uint8Array(n);
  const adj = nodes.map(() => []);
  for (const [a, b] of links) { if (index.has(a) && index.has(b) && a !== b) { adj[index.get(a)].push(index.get(b)); adj[index.get(b)].push(index.get(a)); } }
  let nfresh = 0;
  nodes.forEach((d, i) => {
    const p = positions.get(d.id);
    if (p) { x[i] = p[0]; y[i] = p[1]; } else { fresh[i] = 1; nfresh++; }
  });
  const golden = Math.PI * (3 - Math.sqrt(5));
  nodes.forEach((d, i) => {
    if (!fresh[i]) return;
    const placed = adj[i].filter(j => !fresh[j]);
    if (placed.length) {
      const j = placed[0], angle = (d.id * golden) % (2 * Math.PI);
      x[i] = x[j] + 0.05 * Math.cos(angle); y[i] = y[j] + 0.05 * Math.sin(angle);
    } else {  // sunflower spiral: deterministic, no overlaps
      const r = 0.5 * Math.sqrt((i + 0.5) / n);
      x[i] = 0.5 + r * Math.cos(i * golden); y[i] = 0.5 + r * Math.sin(i * golden);
    }
  });
  const k = Math.sqrt(1 / Math.max(1, n)) * 0.9, iterations = nfresh === n ? 250 : Math.min(120, 30 + 3 * nfresh);
  let temp = nfresh === n ? 0.1 : 0.03;
  const dx = new Float64Array(n), dy = new Float64Array(n), cell = 2 * k;
  for (let it = 0; it < iterations; it++) {
    dx.fill(0); dy.fill(0);
    const grid = new Map();
    for (let i = 0; i < n; i++) {
      const key = Math.floor(x[i] / cell) + "," + Math.floor(y[i] / cell);
      let list = grid.get(key); if (!list) grid.set(key, list = []); list.push(i);
    }
    for (let i = 0; i < n; i++) {
      const cx = Math.floor(x[i] / cell), cy = Math.floor(y[i] / cell);
      for (let gx = cx - 1; gx <= cx + 1; gx++) for (let gy = cy - 1; gy <= cy + 1; gy++) {
        const list = grid.get(gx + "," + gy); if (!list) continue;
        for (const j of list) {
          if (j <= i) continue;
          let ex = x[i] - x[j], ey = y[i] - y[j], d2 = ex * ex + ey * ey;
          if (d2 < 1e-12) { ex = 1e-4 * ((i % 7) - 3); ey = 1e-4 * ((j % 5) - 2); d2 = ex * ex + ey * ey + 1e-12; }
          if (d2 > cell * cell) continue;
          const f = k * k / d2;
          dx[i] += ex * f; dy[i] += ey * f; dx[j] -= ex * f; dy[j] -= ey * f;
        }
      }
    }
    for (let i = 0; i < n; i++) for (const j of adj[i]) {
      if (j <= i) continue;
      const ex = x[i] - x[j], ey = y[i] - y[j], d = Math.sqrt(ex * ex + ey * ey) + 1e-12, f = d / k;
      dx[i] -= ex * f; dy[i] -= ey * f; dx[j] += ex * f; dy[j] += ey * f;
    }
    for (let i = 0; i < n; i++) {  // weak gravity keeps disconnected pieces on the canvas
      dx[i] += (0.5 - x[i]) * 0.02 * k * n; dy[i] += (0.5 - y[i]) * 0.02 * k * n;
      const d = Math.sqrt(dx[i] * dx[i] + dy[i] * dy[i]) + 1e-12, step = Math.min(d, temp);
      x[i] += dx[i] / d * step; y[i] += dy[i] / d * step;
    }
    temp *= 0.985;
  }
  nodes.forEach((d, i) => positions.set(d.id, [x[i], y[i]]));
}

function drawNetwork() {
  const net = ui.network, svg = $("network");
  clear(svg);
  if (!net) return;
  for (const b of document.querySelectorAll("#layout-choice button")) b.classList.toggle("on", b.dataset.layout === ui.layout);
  const W = svg.clientWidth || 800, H = svg.clientHeight || 520, pad = 24;
  const v = ui.view && ui.view.layout === ui.layout ? ui.view : (ui.view = {layout: ui.layout, x: 0, y: 0, w: W, h: H});
  svg.setAttribute("viewBox", [v.x, v.y, v.w, v.h].join(" "));
  const minima = net.minima, byId = new Map(minima.map(m => [m.id, m]));
  if (!minima.length) { $("network-info").textContent = "no minima yet"; return; }
  const energies = minima.map(m => m.energy);
  const emin = Math.min(...energies), emax = Math.max(...energies);
  const t = e => (emax > emin ? (e - emin) / (emax - emin) : 0.5);
  const links = net.saddles.filter(s => byId.has(s.minima[0]) && byId.has(s.minima[1]));

  let px, py, sx, sy;
  if (ui.layout === "coords" && is2d(ui.run)) {
    const pts = minima.map(m => m.xy).concat(net.saddles.map(s => s.xy)).filter(Boolean);
    let x0 = Math.min(...pts.map(p => p[0])), x1 = Math.max(...pts.map(p => p[0]));
    let y0 = Math.min(...pts.map(p => p[1])), y1 = Math.max(...pts.map(p => p[1]));
    if (ui.surface) { x0 = ui.surface.x[0]; x1 = ui.surface.x[ui.surface.x.length - 1]; y0 = ui.surface.y[0]; y1 = ui.surface.y[ui.surface.y.length - 1]; }
    const span = Math.max(x1 - x0, y1 - y0) || 1, scale = Math.min(W - 2 * pad, H - 2 * pad) / span;
    const ox = (W - (x1 - x0) * scale) / 2, oy = (H - (y1 - y0) * scale) / 2;
    sx = v => ox + (v - x0) * scale; sy = v => H - oy - (v - y0) * scale;
    if (ui.surface) drawSurface(svg, ui.surface, sx, sy);
    px = m => sx(m.xy[0]); py = m => sy(m.xy[1]);
  } else if (ui.layout === "energy") {
    const order = minima.slice().sort((a, b) => a.energy - b.energy || a.id - b.id);
    const rank = new Map(order.map((m, i) => [m.id, i]));
    const x = linearScale(0, Math.max(1, minima.length - 1), pad + 40, W - pad), y = linearScale(emin, emax, H - pad - 20, pad);
    drawAxes(svg, x, y, {l: pad + 40, r: W - pad, t: pad, b: H - pad - 20}, "rank by energy", "energy (ε)");
    px = m => x(rank.get(m.id)); py = m => y(m.energy);
  } else {
    forceLayout(minima, links.map(s => s.minima), ui.positions);
    const ps = minima.map(m => ui.positions.get(m.id));
    const x0 = Math.min(...ps.map(p => p[0])), x1 = Math.max(...ps.map(p => p[0]));
    const y0 = Math.min(...ps.map(p => p[1])), y1 = Math.max(...ps.map(p => p[1]));
    const scale = Math.min((W - 2 * pad) / ((x1 - x0) || 1), (H - 2 * pad) / ((y1 - y0) || 1));
    px = m => (W - (x1 - x0) * scale) / 2 + (ui.positions.get(m.id)[0] - x0) * scale;
    py = m => (H - (y1 - y0) * scale) / 2 + (ui.positions.get(m.id)[1] - y0) * scale;
  }

  const gEdges = el("g", {}, svg), gNodes = el("g", {}, svg);
  const radius = Math.max(2.5, Math.min(9, 160 / Math.sqrt(minima.length + 1)));
  for (const s of links) {
    const a = byId.get(s.minima[0]), b = byId.get(s.minima[1]);
    if (ui.layout === "coords" && s.xy) {  // through the saddle itself: the picture of the surface
      const path = el("path", {class: "edge", d: "M" + px(a) + "," + py(a) + "L" + sx(s.xy[0]) + "," + sy(s.xy[1]) + "L" + px(b) + "," + py(b), fill: "none", "stroke-width": 1.6, "data-saddle": s.id}, gEdges);
      path.onclick = () => selectSaddle(s.id);
      const dot = el("rect", {class: "saddle", x: sx(s.xy[0]) - 2.5, y: sy(s.xy[1]) - 2.5, width: 5, height: 5, transform: "rotate(45 " + sx(s.xy[0]) + " " + sy(s.xy[1]) + ")", "data-saddle": s.id}, gEdges);
      dot.onclick = () => selectSaddle(s.id);
      el("title", {}, dot).textContent = "saddle " + s.id + "  E = " + fmt(s.energy);
    } else {
      const line = el("line", {class: "edge", x1: px(a), y1: py(a), x2: px(b), y2: py(b), "stroke-width": 1.4, "data-saddle": s.id}, gEdges);
      line.onclick = () => selectSaddle(s.id);
      el("title", {}, line).textContent = "saddle " + s.id + "  E = " + fmt(s.energy);
    }
  }
  const q = m => (ui.committor && ui.committor.has(m.id) ? ui.committor.get(m.id) : null);
  for (const m of minima) {
    const attrs = {class: "node " + m.state + (ui.selected && ui.selected.kind === "minimum" && ui.selected.id === m.id ? " selected" : ""),
      cx: px(m), cy: py(m), r: radius, fill: ui.committor ? (q(m) === null ? "#c9ced6" : colour(q(m))) : colour(t(m.energy)), "data-minimum": m.id};
    if (q(m) !== null) attrs["data-committor"] = q(m);
    const c = el("circle", attrs, gNodes);
    c.onclick = () => selectMinimum(m.id);
    el("title", {}, c).textContent = "minimum " + m.id + "  E = " + fmt(m.energy) + "  (" + m.state + ")" + (q(m) === null ? "" : "  committor " + fmt(q(m), 3));
  }
  const shown = minima.length + " minima, " + links.length + " saddles drawn";
  $("network-info").textContent = net.truncated ? shown + " (of " + net.total_minima + ": the basin grown from the lowest minimum over the lowest saddles)" : shown;
  $("network-legend").innerHTML = (ui.committor ? 'committor (A 0 … 1 B; grey: outside their part) <span class="ramp" style="background:linear-gradient(90deg,' + VIRIDIS.join(",") + ')"></span> '
    : 'E (ε) <span class="ramp" style="background:linear-gradient(90deg,' + VIRIDIS.join(",") + ')"></span> ' + fmt(emin) + " … " + fmt(emax)) + ' <span class="spacer"></span> dashed ring: not explored yet · wheel: zoom · drag: pan · double-click: reset';
}

// Colours by rank (histogram equalisation): a surface whose corners climb steeply still shows its valleys.
function surfaceRanks(surface) {
  if (surface._rank) return surface._rank;
  const flat = [];
  surface.energy.forEach((row, j) => row.forEach((v, i) => flat.push([v === null ? Infinity : v, j, i])));
  flat.sort((a, b) => a[0] - b[0]);
  const rank = surface.energy.map(row => row.map(() => 1));
  flat.forEach((item, k) => { rank[item[1]][item[2]] = k / Math.max(1, flat.length - 1); });
  surface._rank = rank;
  return rank;
}

function drawSurface(svg, surface, sx, sy) {
  const nx = surface.x.length, ny = surface.y.length, rank = surfaceRanks(surface);
  const g = el("g", {opacity: 0.4}, svg);
  const dxh = (surface.x[1] - surface.x[0]) / 2, dyh = (surface.y[1] - surface.y[0]) / 2;
  for (let j = 0; j < ny; j++) for (let i = 0; i < nx; i++) {
    const x0 = sx(surface.x[i] - dxh), x1 = sx(surface.x[i] + dxh), y0 = sy(surface.y[j] + dyh), y1 = sy(surface.y[j] - dyh);
    el("rect", {x: x0, y: y0, width: x1 - x0 + 0.5, height: y1 - y0 + 0.5, fill: colour(rank[j][i])}, g);
  }
}

// Wheel zooms about the pointer, drag pans, double-click resets: all by moving the SVG viewBox.
function enableZoom(svg) {
  const point = ev => {
    const r = svg.getBoundingClientRect(), v = ui.view;
    return [v.x + (ev.clientX - r.left) / r.width * v.w, v.y + (ev.clientY - r.top) / r.height * v.h];
  };
  const apply = () => svg.setAttribute("viewBox", [ui.view.x, ui.view.y, ui.view.w, ui.view.h].join(" "));
  svg.addEventListener("wheel", ev => {
    if (!ui.view) return;
    ev.preventDefault();
    const [px, py] = point(ev), f = ev.deltaY > 0 ? 1.2 : 1 / 1.2, v = ui.view;
    v.x = px - (px - v.x) * f; v.y = py - (py - v.y) * f; v.w *= f; v.h *= f;
    apply();
  }, {passive: false});
  let drag = null;
  svg.addEventListener("mousedown", ev => { if (ui.view) drag = {x: ev.clientX, y: ev.clientY, vx: ui.view.x, vy: ui.view.y}; });
  window.addEventListener("mousemove", ev => {
    if (!drag) return;
    const r = svg.getBoundingClientRect();
    ui.view.x = drag.vx - (ev.clientX - drag.x) / r.width * ui.view.w;
    ui.view.y = drag.vy - (ev.clientY - drag.y) / r.height * ui.view.h;
    apply();
  });
  window.addEventListener("mouseup", () => { drag = null; });
  svg.addEventListener("dblclick", () => { ui.view = null; drawNetwork(); });
}

// ---------------------------------------------------------------- details
function markSelected() {
  for (const n of document.querySelectorAll("#network [data-minimum]")) n.classList.toggle("selected", ui.selected && ui.selected.kind === "minimum" && Number(n.dataset.minimum) === ui.selected.id);
  for (const n of document.querySelectorAll("#network [data-saddle]")) n.classList.toggle("selected", ui.selected && ui.selected.kind === "saddle" && Number(n.dataset.saddle) === ui.selected.id);
}

async function selectMinimum(id) {
  ui.selected = {kind: "minimum", id: id}; markSelected();
  try {
    const m = await api("runs/" + ui.runId + "/minima/" + id);
    $("detail-title").textContent = "minimum " + m.id;
    const box = $("detail"); clear(box);
    box.insertAdjacentHTML("beforeend", '<dl class="kv"><dt>energy (ε)</dt><dd>' + fmt(m.energy, 10) + "</dd><dt>state</dt><dd>" + esc(m.state) +
      "</dd><dt>lowest Hessian eigenvalues</dt><dd>" + (m.eigenvalues.length ? m.eigenvalues.slice(0, 4).map(v => fmt(v, 4)).join(", ") : "–") +
      "</dd><dt>contacts / rattlers</dt><dd>" + m.contacts.length + " / " + m.rattlers.length + "</dd></dl>");
    if (ui.writable && m.state === "new") {
      const b = document.createElement("button");
      b.type = "button"; b.id = "enqueue"; b.textContent = "explore this minimum next";
      b.onclick = async () => {
        try { await post("runs/" + ui.runId + "/minima/" + m.id + "/enqueue"); showError(null); selectMinimum(m.id); refreshStatus(); } catch (err) { showError(err); }
      };
      box.appendChild(b);
    }
    const svg = el("svg", {id: "config"}, box);
    drawConfiguration(svg, m.coords, m.contacts, m.rattlers);
    neighbourTable(box, m);
  } catch (err) { showError(err); }
}

function neighbourTable(box, m) {
  if (!m.neighbours.length) { box.insertAdjacentHTML("beforeend", '<p class="muted">no saddles found from or to this minimum yet</p>'); return; }
  const table = document.createElement("table"); table.className = "table";
  table.innerHTML = "<thead><tr><th>neighbour</th><th>saddle</th><th>barrier (ε)</th><th>back (ε)</th></tr></thead>";
  const body = document.createElement("tbody"); table.appendChild(body);
  for (const nb of m.neighbours) {
    const tr = document.createElement("tr"); tr.className = "link";
    tr.innerHTML = "<td>" + (nb.minimum_id === null ? "–" : "min " + nb.minimum_id) + "</td><td>" + nb.saddle_id + "</td><td>" + fmt(nb.barrier) + "</td><td>" + fmt(nb.barrier_back) + "</td>";
    tr.onclick = () => selectSaddle(nb.saddle_id);
    body.appendChild(tr);
  }
  box.appendChild(table);
}

// A configuration to scale: disks with their radii in their box, periodic images where a disk crosses an
// edge, contacts as lines; for a 2-D surface, the point on the surface. Spheres (3-D) are seen from +z, projected
// on the x-y plane: drawn far to near (low z first), the far ones darker.
function drawConfiguration(svg, coords, contacts, rattlers, trail) {
  clear(svg);
  const spec = ui.run.system_spec || {};
  if (isPacking(ui.run)) {
    const box = spec.box, dim = box.length, [Lx, Ly] = box, radii = spec.radii, n = radii.length, m = 0.03 * Math.max(Lx, Ly);
    svg.setAttribute("viewBox", (-m) + " " + (-m) + " " + (Lx + 2 * m) + " " + (Ly + 2 * m));
    svg.setAttribute("style", "aspect-ratio: " + (Lx + 2 * m) / (Ly + 2 * m));
    const clipId = "clip-" + Math.random().toString(36).slice(2);
    const clip = el("clipPath", {id: clipId}, el("defs", {}, svg));
    el("rect", {x: 0, y: 0, width: Lx, height: Ly}, clip);
    el("rect", {x: 0, y: 0, width: Lx, height: Ly, fill: "#fff", stroke: "#556", "stroke-width": 0.004}, svg);
    const g = el("g", {"clip-path": "url(#" + clipId + ")"}, svg);
    const periodic = spec.boundary === "periodic", rat = new Set(rattlers), pinned = new Set(spec.pinned || []);
    const rmax = Math.max(...radii), rmin = Math.min(...radii);
    const pos = i => {  // [x, y] or [x, y, z], wrapped into a periodic box
      const p = [];
      for (let k = 0; k < dim; k++) {
        const v = coords[dim * i + k];
        p.push(periodic ? v - Math.floor(v / box[k]) * box[k] : v);
      }
      return p;
    };
    const shifts = periodic ? [-1, 0, 1] : [0];
    const order = [...Array(n).keys()];
    if (dim === 3) order.sort((a, b) => pos(a)[2] - pos(b)[2]);
    for (const i of order) {
      const [x, y, z] = pos(i), r = radii[i];
      const base = radii[i] > (rmax + rmin) / 2 ? "#9cc3e6" : "#f2c48d";
      const fill = dim === 3 ? shade(base, 0.6 * (1 - Math.min(Math.max(z / box[2], 0), 1))) : base;
      for (const a of shifts) for (const b of shifts) {
        const cx = x + a * Lx, cy = y + b * Ly;
        if (cx + r < 0 || cx - r > Lx || cy + r < 0 || cy - r > Ly) continue;
        const attrs = {class: (dim === 3 ? "sphere" : "disk") + (rat.has(i) ? " rattler" : ""), cx: cx, cy: Ly - cy, r: r, fill: fill};
        if (dim === 3) attrs["data-depth"] = z;
        const c = el("circle", attrs, g);
        if (pinned.has(i)) c.setAttribute("stroke-width", 0.008);
        el("title", {}, c).textContent = "particle " + i + " r = " + r + (dim === 3 ? " z = " + fmt(z, 3) : "") +
          (rat.has(i) ? " (rattler)" : "") + (pinned.has(i) ? " (pinned)" : "");
      }
    }
    const width = (dim === 3 ? 0.025 : 0.05) * rmin;  // 3-D: thinner, the projected contacts cross every sphere
    for (const [i, j] of contacts) {
      const [xi, yi] = pos(i), [xj, yj] = pos(j);
      let dx = xj - xi, dy = yj - yi;
      if (periodic) { dx -= Math.round(dx / Lx) * Lx; dy -= Math.round(dy / Ly) * Ly; }
      // drawn from both ends so a contact across the edge shows on both sides of the box
      el("line", {class: "contact", x1: xi, y1: Ly - yi, x2: xi + dx, y2: Ly - (yi + dy), "stroke-width": width}, g);
      if (periodic) el("line", {class: "contact", x1: xj, y1: Ly - yj, x2: xj - dx, y2: Ly - (yj - dy), "stroke-width": width}, g);
    }
  } else if (coords.length === 2) {
    drawPointOnSurface(svg, coords, trail);
  } else {
    svg.setAttribute("viewBox", "0 0 300 40");
    el("text", {x: 6, y: 24, "font-size": 11, fill: "#6b7480"}, svg).textContent = coords.length + " coordinates (no picture for this system)";
  }
}

function drawPointOnSurface(svg, coords, trail) {
  const W = 300, H = 220;
  svg.setAttribute("viewBox", "0 0 " + W + " " + H);
  const s = ui.surface;
  const pts = (ui.network ? ui.network.minima.map(m => m.xy) : []).filter(Boolean).concat([coords]);
  let x0 = s ? s.x[0] : Math.min(...pts.map(p => p[0])), x1 = s ? s.x[s.x.length - 1] : Math.max(...pts.map(p => p[0]));
  let y0 = s ? s.y[0] : Math.min(...pts.map(p => p[1])), y1 = s ? s.y[s.y.length - 1] : Math.max(...pts.map(p => p[1]));
  const span = Math.max(x1 - x0, y1 - y0) || 1, scale = Math.min(W - 40, H - 30) / span;
  const sx = v => 30 + (v - x0) * scale, sy = v => H - 20 - (v - y0) * scale;
  if (s) drawSurface(svg, s, sx, sy);
  drawAxes(svg, linearScale(x0, x1, sx(x0), sx(x1)), linearScale(y0, y1, sy(y0), sy(y1)), {l: sx(x0), r: sx(x1), t: sy(y1), b: sy(y0)}, "", "");
  if (trail && trail.length > 1) {
    el("path", {d: trail.map((p, i) => (i ? "L" : "M") + sx(p[0]) + "," + sy(p[1])).join(""), fill: "none", stroke: "#2a6fdb", "stroke-width": 1.5}, svg);
  }
  el("circle", {cx: sx(coords[0]), cy: sy(coords[1]), r: 5, fill: "#c8453b", stroke: "#fff", "stroke-width": 1.5, class: "point"}, svg);
  el("text", {x: sx(coords[0]) + 8, y: sy(coords[1]) - 6, "font-size": 10}, svg).textContent = "(" + fmt(coords[0], 4) + ", " + fmt(coords[1], 4) + ")";
}

async function selectSaddle(id) {
  ui.selected = {kind: "saddle", id: id}; markSelected();
  try {
    const s = await api("runs/" + ui.runId + "/saddles/" + id);
    $("detail-title").textContent = "saddle " + s.id;
    const box = $("detail"); clear(box);
    box.insertAdjacentHTML("beforeend", '<dl class="kv"><dt>energy (ε)</dt><dd>' + fmt(s.energy, 10) + "</dd><dt>minima</dt><dd>" +
      s.minima.map(v => v === null ? "–" : v).join(" ⇄ ") + "</dd><dt>barriers (ε)</dt><dd>" + s.barriers.map(v => fmt(v)).join(" / ") +
      "</dd><dt>Hessian index</dt><dd>" + s.n_negative + " (λ = " + s.eigenvalues.slice(0, 3).map(v => fmt(v, 4)).join(", ") + ")</dd></dl>");
    if (s.path_id === null) { box.insertAdjacentHTML("beforeend", '<p class="muted">no stored path</p>'); return; }
    const p = await api("runs/" + ui.runId + "/paths/" + s.path_id);
    const chart = el("svg", {id: "profile"}, box);
    drawProfile(chart, p);
    const config = el("svg", {id: "path-config"}, box);
    const slider = document.createElement("input");
    slider.type = "range"; slider.min = 0; slider.max = p.images.length - 1; slider.value = p.saddle_index;
    slider.setAttribute("aria-label", "image along the path");
    const caption = document.createElement("div"); caption.className = "muted";
    const show = () => {
      const i = Number(slider.value);
      drawConfiguration(config, p.images[i], [], [], p.images);
      caption.textContent = "image " + i + " of " + (p.images.length - 1) + ": s = " + fmt(p.s[i], 3) + ", E = " + fmt(p.energies[i]);
      const marker = chart.querySelector(".cursor");
      if (marker) { marker.setAttribute("cx", chart._x(p.s[i])); marker.setAttribute("cy", chart._y(p.energies[i])); }
    };
    slider.oninput = show;
    box.appendChild(slider); box.appendChild(caption);
    show();
  } catch (err) { showError(err); }
}

// The MEP energy against the normalised arclength (the paper's Fig. 1c).
function drawProfile(svg, p) {
  ui.data.profile = p;
  const W = 320, H = 200, box = {l: 52, r: W - 10, t: 10, b: H - 32};
  svg.setAttribute("viewBox", "0 0 " + W + " " + H);
  const emin = Math.min(...p.energies), emax = Math.max(...p.energies), pad = 0.06 * ((emax - emin) || 1);
  const x = linearScale(0, 1, box.l, box.r), y = linearScale(emin - pad, emax + pad, box.b, box.t);
  drawAxes(svg, x, y, box, "reaction coordinate (normalised arclength)", "energy (ε)");
  el("path", {d: p.s.map((s, i) => (i ? "L" : "M") + x(s) + "," + y(p.energies[i])).join(""), fill: "none", stroke: "#2a6fdb", "stroke-width": 1.8}, svg);
  p.s.forEach((s, i) => el("circle", {cx: x(s), cy: y(p.energies[i]), r: 2, fill: i === p.saddle_index ? "#c8453b" : "#2a6fdb"}, svg));
  el("circle", {class: "cursor", cx: x(p.s[p.saddle_index]), cy: y(p.energies[p.saddle_index]), r: 5, fill: "none", stroke: "#c8453b", "stroke-width": 1.5}, svg);
  svg._x = x; svg._y = y;
}

// ---------------------------------------------------------------- disconnectivity graph
// Tree and layout come from the server (hydra_db.analysis.disconnectivity: superbasins level by level, x of a
// basin = mean x of its leaves); drawn as pele draws it, a line from each node up to its parent basin.
function drawDisconnectivity(dg) {
  ui.data.disconnectivity = dg;
  const svg = $("dgraph"); clear(svg);
  const W = svg.clientWidth || 800, H = svg.clientHeight || 360, box = {l: 60, r: W - 12, t: 12, b: H - 16};
  svg.setAttribute("viewBox", "0 0 " + W + " " + H);
  if (!dg.nodes.length) { $("dg-info").textContent = "no minima yet"; return; }
  $("dg-info").textContent = dg.n_minima + " minima, " + dg.levels.length + " levels" +
    (dg.truncated ? " · from the lowest " + (dg.n_minima + dg.left_out) + " of " + dg.total_minima : "") +
    (dg.left_out ? " · " + dg.left_out + " not joined to the lowest minimum left out" : "");
  const nodes = new Map(dg.nodes.map(n => [n.id, n]));
  const xs = dg.nodes.map(n => n.x), es = dg.nodes.map(n => n.energy);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), elo = Math.min(...es), ehi = Math.max(...es), pad = 0.03 * ((ehi - elo) || 1);
  const x = linearScale(x0 - 0.5, x1 + 0.5, box.l, box.r), y = linearScale(elo - pad, ehi + pad, box.b, box.t);
  drawAxes(svg, {ticks: () => []}, y, box, "", "energy (ε)");
  const g = el("g", {}, svg);
  const leaves = dg.n_minima, width = leaves > 300 ? 0.5 : 1, dot = Math.max(1, Math.min(3, 400 / leaves));
  for (const n of dg.nodes) {
    if (n.parent === null) {  // a root: its line runs up to the top of the graph
      el("line", {x1: x(n.x), y1: y(n.energy), x2: x(n.x), y2: box.t, stroke: "#1d2430", "stroke-width": width}, g);
      continue;
    }
    const p = nodes.get(n.parent), up = n.bend === null ? n.energy : n.bend;
    el("path", {d: "M" + x(n.x) + "," + y(n.energy) + "L" + x(n.x) + "," + y(up) + "L" + x(p.x) + "," + y(p.energy),
                fill: "none", stroke: "#1d2430", "stroke-width": width}, g);
  }
  for (const n of dg.nodes) {
    if (n.minimum_id === null) continue;
    const c = el("circle", {cx: x(n.x), cy: y(n.energy), r: dot, fill: "#21918c", "data-minimum": n.minimum_id, style: "cursor:pointer"}, g);
    c.onclick = () => selectMinimum(n.minimum_id);
    el("title", {}, c).textContent = "minimum " + n.minimum_id + "  E = " + fmt(n.energy);
  }
}

// ---------------------------------------------------------------- kinetics
// Defaults from the drawn network: A = the lowest minimum, B = the highest one joined to the rest by a saddle,
// temperatures from a tenth to a half of the median barrier of the drawn saddles.
const KIN_TEMPERATURES = 6;
function kineticsDefaults(net) {
  const byId = new Map(net.minima.map(m => [m.id, m]));
  const links = net.saddles.filter(s => byId.has(s.minima[0]) && byId.has(s.minima[1]) && s.minima[0] !== s.minima[1]);
  if (!links.length) return;
  const joined = [...new Set(links.flatMap(s => s.minima))].map(id => byId.get(id)).sort((a, b) => a.energy - b.energy || a.id - b.id);
  const barriers = links.map(s => s.energy - Math.min(byId.get(s.minima[0]).energy, byId.get(s.minima[1]).energy)).sort((a, b) => a - b);
  const median = barriers[Math.floor(barriers.length / 2)] || 1;
  $("kin-from").value = joined[0].id;
  $("kin-to").value = joined[joined.length - 1].id;
  $("kin-tmin").value = +(median / 10).toPrecision(3);
  $("kin-tmax").value = +(median / 2).toPrecision(3);
}

// One request per temperature (evenly spaced in 1/T): ln MFPT and ln rate against 1/T; the network is coloured
// by the committor at the highest temperature.
async function runKinetics() {
  const runId = ui.runId, info = $("kin-info");
  const tmin = parseFloat($("kin-tmin").value), tmax = parseFloat($("kin-tmax").value);
  if (!(tmin > 0 && tmax >= tmin)) { info.textContent = "temperatures: 0 < T_low <= T_high"; return; }
  const inv = Array.from({length: KIN_TEMPERATURES}, (_, k) => 1 / tmax + (1 / tmin - 1 / tmax) * k / (KIN_TEMPERATURES - 1));
  const query = T => "runs/" + runId + "/kinetics?temperature=" + T + "&from=" + encodeURIComponent($("kin-from").value) +
    "&to=" + encodeURIComponent($("kin-to").value) + "&model=" + $("kin-model").value;
  info.textContent = "computing…";
  try {
    const answers = [];
    for (const b of inv) answers.push(await api(query(1 / b)));
    if (runId !== ui.runId) return;
    drawArrhenius(inv, answers);
    ui.committor = new Map(Object.entries(answers[0].committor).map(([k, v]) => [Number(k), v]));
    const hot = answers[0];
    info.textContent = hot.model + " · " + hot.n_minima + " minima, " + hot.n_saddles + " saddles · dominant path at T = " +
      fmt(hot.temperature, 3) + ": " + hot.dominant_path.minima.join(" → ");
    drawNetwork();
  } catch (err) { info.textContent = err.message; }
}

function drawArrhenius(inv, answers) {
  const svg = $("arrhenius"); clear(svg);
  const W = svg.clientWidth || 600, H = svg.clientHeight || 260, box = {l: 56, r: W - 12, t: 12, b: H - 34};
  svg.setAttribute("viewBox", "0 0 " + W + " " + H);
  const lnMfpt = answers.map(a => a.ln_mfpt / Math.LN10), lnRate = lnMfpt.map(v => -v);
  const all = lnMfpt.concat(lnRate), lo = Math.min(...all), hi = Math.max(...all), pad = 0.05 * ((hi - lo) || 1);
  const x = linearScale(Math.min(...inv), Math.max(...inv), box.l, box.r), y = linearScale(lo - pad, hi + pad, box.b, box.t);
  drawAxes(svg, x, y, box, "1 / T", "log10");
  for (const [values, cls, label] of [[lnMfpt, "kin-mfpt", "MFPT"], [lnRate, "kin-rate", "rate"]]) {
    el("path", {d: values.map((v, i) => (i ? "L" : "M") + x(inv[i]) + "," + y(v)).join(""), fill: "none", stroke: cls === "kin-mfpt" ? "#2a6fdb" : "#c8453b", "stroke-width": 1.5}, svg);
    values.forEach((v, i) => {
      const c = el("circle", {class: cls, cx: x(inv[i]), cy: y(v), r: 3.5, "data-temperature": answers[i].temperature, "data-value": v}, svg);
      el("title", {}, c).textContent = label + " at T = " + fmt(answers[i].temperature, 4) + ": 10^" + fmt(v, 3);
    });
  }
  $("kin-legend").innerHTML = '<span style="color:#2a6fdb">● log10 MFPT A → B</span> <span style="color:#c8453b">● log10 rate_ab = 1/MFPT</span>';
}

$("kin-form").addEventListener("submit", ev => { ev.preventDefault(); runKinetics(); });
$("kin-clear").onclick = () => { ui.committor = null; drawNetwork(); };

// ---------------------------------------------------------------- the paper's questions: saturation, barriers
// Saturation (the paper's efficiency analysis, Sec. 4.3): distinct saddles against strings launched. Over the
// run, a curve that flattens means new strings mostly find saddles already known; per minimum, the first K
// strings of each minimum and their mean against the ideal "every string a new saddle" (the diagonal).
async function refreshLandscape(runId) {
  const [sat, barriers] = await Promise.all([api("runs/" + runId + "/saturation"), api("runs/" + runId + "/barriers")]);
  if (runId !== ui.runId) return;
  ui.data.saturation = sat; ui.data.barriers = barriers;
  drawSaturation(); drawBarriers();
}

function chartBox(svg, left) {
  const W = svg.clientWidth || 600, H = svg.clientHeight || 260;
  svg.setAttribute("viewBox", "0 0 " + W + " " + H);
  return {W: W, H: H, box: {l: left || 52, r: W - 12, t: 10, b: H - 34}};
}

function curvePath(xs, ys, x, y) { return xs.map((v, i) => (i ? "L" : "M") + x(v) + "," + y(ys[i])).join(""); }

function drawSaturation() {
  const sat = ui.data.saturation, svg = $("saturation"); clear(svg);
  for (const b of document.querySelectorAll("#sat-choice button")) b.classList.toggle("on", b.dataset.sat === ui.saturationMode);
  if (!sat) return;
  $("sat-info").textContent = sat.strings ? sat.strings + " strings → " + sat.distinct_saddles + " distinct saddles (" +
    Math.round(100 * sat.distinct_saddles / sat.strings) + "% new) from " + sat.total_minima + " minima" : "no strings yet";
  const {box} = chartBox(svg);
  if (ui.saturationMode === "run") {
    const xmax = Math.max(1, ...sat.run.strings), ymax = Math.max(1, ...sat.run.saddles);
    const x = linearScale(0, xmax, box.l, box.r), y = linearScale(0, ymax, box.b, box.t);
    drawAxes(svg, x, y, box, "strings launched (run)", "distinct saddles");
    if (sat.run.strings.length) el("path", {class: "run-curve", d: curvePath(sat.run.strings, sat.run.saddles, x, y)}, svg);
    return;
  }
  const kmax = Math.max(1, ...sat.mean.strings), ymax = Math.max(1, ...sat.minima.map(c => Math.max(0, ...c.saddles)));
  const x = linearScale(0, kmax, box.l, box.r), y = linearScale(0, Math.max(ymax, 1), box.b, box.t);
  drawAxes(svg, x, y, box, "strings launched from the minimum (K)", "distinct saddles");
  const top = Math.min(kmax, Math.max(ymax, 1));  // the diagonal up to the top of the chart
  el("line", {class: "ideal", x1: x(0), y1: y(0), x2: x(top), y2: y(top)}, svg)
    .appendChild(document.createElementNS(SVGNS, "title")).textContent = "every string a new saddle";
  for (const c of sat.minima) {
    el("path", {class: "minimum-curve", "data-minimum": c.minimum_id, d: curvePath(c.strings, c.saddles, x, y)}, svg)
      .appendChild(document.createElementNS(SVGNS, "title")).textContent = "minimum " + c.minimum_id + " (E = " + fmt(c.energy) + " ε)";
  }
  if (sat.mean.strings.length) el("path", {class: "mean-curve", d: curvePath(sat.mean.strings, sat.mean.saddles, x, y)}, svg);
}

function drawBarriers() {
  const h = ui.data.barriers, svg = $("barriers"); clear(svg);
  if (!h) return;
  $("barrier-info").textContent = h.n ? h.n + " minimum–saddle edges · median " + fmt(h.median) + " ε" : "no edges yet";
  if (!h.n) return;
  const {box} = chartBox(svg, 44);
  const lo = h.bin_edges[0], hi = h.bin_edges[h.bin_edges.length - 1];
  const x = linearScale(lo, hi > lo ? hi : lo + 1, box.l, box.r), y = linearScale(0, Math.max(...h.counts), box.b, box.t);
  drawAxes(svg, x, y, box, "barrier E_saddle − E_minimum (ε)", "edges");
  h.counts.forEach((n, i) => {
    const x0 = x(h.bin_edges[i]), x1 = hi > lo ? x(h.bin_edges[i + 1]) : box.r;
    el("rect", {class: "hist-bar", x: x0 + 0.5, y: y(n), width: Math.max(0.5, x1 - x0 - 1), height: box.b - y(n), "data-count": n}, svg)
      .appendChild(document.createElementNS(SVGNS, "title")).textContent = fmt(h.bin_edges[i]) + " – " + fmt(h.bin_edges[i + 1]) + " ε: " + n;
  });
}

function setupSaturationChoice() {
  for (const b of document.querySelectorAll("#sat-choice button")) b.onclick = () => { ui.saturationMode = b.dataset.sat; drawSaturation(); };
}

// ---------------------------------------------------------------- downloads (CSV and SVG of every view)
// Each view names its SVG element and how to turn the data behind it into rows; energies are in ε.
const VIEWS = {
  throughput: {svg: "throughput", header: ["minute", "minima", "saddles"],
               rows: d => d.minutes.map(b => [b.minute, b.minima, b.saddles])},
  network: {svg: "network", header: ["kind", "id", "energy_eps", "state", "minima", "x", "y"],
            rows: d => d.minima.map(m => ["minimum", m.id, m.energy, m.state, "", ...(m.xy || ["", ""])])
              .concat(d.saddles.map(s => ["saddle", s.id, s.energy, "", s.minima.join(" "), ...(s.xy || ["", ""])]))},
  profile: {svg: "profile", header: ["image", "s", "energy_eps"], rows: d => d.s.map((s, i) => [i, s, d.energies[i]])},
  disconnectivity: {svg: "dgraph", header: ["id", "parent", "level", "energy_eps", "x", "minimum_id", "size"],
                    rows: d => d.nodes.map(n => [n.id, n.parent, n.level, n.energy, n.x, n.minimum_id, n.size])},
  saturation: {svg: "saturation", header: ["curve", "minimum_id", "strings", "distinct_saddles"],
               rows: d => d.run.strings.map((k, i) => ["run", "", k, d.run.saddles[i]])
                 .concat(d.mean.strings.map((k, i) => ["mean", "", k, d.mean.saddles[i]]))
                 .concat(...d.minima.map(c => c.strings.map((k, i) => ["minimum", c.minimum_id, k, c.saddles[i]])))},
  barriers: {svg: "barriers", header: ["barrier_low_eps", "barrier_high_eps", "edges"],
             rows: d => d.counts.map((n, i) => [d.bin_edges[i], d.bin_edges[i + 1], n])},
  outcomes: {svg: null, header: ["outcome", "strings"], rows: d => Object.entries(d.outcomes)},
};
const DATA_OF = {network: () => ui.network};  // views whose data is kept elsewhere

function csvCell(v) {
  if (v === null || v === undefined) return "";
  const s = String(v);
  return /[",\n]/.test(s) ? '"' + s.replace(/"/g, '""') + '"' : s;
}
function viewCsv(name) {
  const view = VIEWS[name], data = DATA_OF[name] ? DATA_OF[name]() : ui.data[name];
  if (!data) throw new Error(name + ": nothing drawn yet" + (name === "profile" ? " (click a saddle)" : ""));
  return [view.header, ...view.rows(data)].map(r => r.map(csvCell).join(",")).join("\n") + "\n";
}
// A standalone SVG: the drawn element with the stylesheet's paint copied onto each node.
function viewSvg(name) {
  const source = VIEWS[name].svg && $(VIEWS[name].svg);
  if (!source || !source.firstChild) throw new Error(name + ": nothing drawn yet" + (name === "profile" ? " (click a saddle)" : ""));
  const copy = source.cloneNode(true), from = [source, ...source.querySelectorAll("*")], to = [copy, ...copy.querySelectorAll("*")];
  const props = ["fill", "stroke", "stroke-width", "stroke-opacity", "fill-opacity", "stroke-dasharray", "font-size", "font-family"];
  from.forEach((node, i) => {
    const style = getComputedStyle(node);
    to[i].setAttribute("style", props.map(p => p + ":" + style.getPropertyValue(p)).join(";"));
  });
  copy.setAttribute("xmlns", SVGNS);
  copy.setAttribute("width", source.clientWidth || 600);
  copy.setAttribute("height", source.clientHeight || 300);
  return new XMLSerializer().serializeToString(copy);
}
// The same picture as a PNG at twice the drawn size: the standalone SVG rendered onto a canvas.
function viewPng(name) {
  const svg = viewSvg(name), source = $(VIEWS[name].svg), scale = 2;
  const w = source.clientWidth || 600, h = source.clientHeight || 300;
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => {
      const canvas = document.createElement("canvas");
      canvas.width = w * scale; canvas.height = h * scale;
      const ctx = canvas.getContext("2d");
      ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, canvas.width, canvas.height);
      ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
      canvas.toBlob(blob => blob ? resolve(blob) : reject(new Error(name + ": PNG rendering failed")), "image/png");
    };
    img.onerror = () => reject(new Error(name + ": the SVG could not be rendered"));
    img.src = "data:image/svg+xml;charset=utf-8," + encodeURIComponent(svg);
  });
}
function saveFile(filename, text, type) {
  const url = URL.createObjectURL(text instanceof Blob ? text : new Blob([text], {type: type}));
  const a = document.createElement("a");
  a.href = url; a.download = filename;
  document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}
function setupDownloads() {
  for (const slot of document.querySelectorAll(".downloads[data-view]")) {
    const name = slot.dataset.view, stem = () => "hydra-run" + ui.runId + "-" + name;
    const button = (label, make) => {
      const b = document.createElement("button");
      b.type = "button"; b.textContent = label; b.dataset.download = label.toLowerCase(); b.title = "download this view as " + label;
      b.onclick = () => { try { make(); showError(null); } catch (err) { showError(err); } };
      slot.appendChild(b);
    };
    button("CSV", () => saveFile(stem() + ".csv", viewCsv(name), "text/csv"));
    if (VIEWS[name].svg) {
      button("SVG", () => saveFile(stem() + ".svg", viewSvg(name), "image/svg+xml"));
      button("PNG", () => viewPng(name).then(blob => saveFile(stem() + ".png", blob), showError));
    }
  }
}
window.hydraDownloads = {csv: viewCsv, svg: viewSvg, png: viewPng, views: Object.keys(VIEWS)};  // what the buttons save, for tests

// ---------------------------------------------------------------- start
window.addEventListener("resize", () => { ui.view = null; if (ui.network) drawNetwork(); drawSaturation(); drawBarriers(); });
enableZoom($("network"));
setupSaturationChoice();
setupDownloads();
loadRuns().catch(showError);
setupActions().catch(showError);
