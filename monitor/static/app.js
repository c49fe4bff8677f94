// fleetwatch monitor page: REST for the initial state, one Server-Sent-Events stream for every update.
"use strict";

const ROBOT_COLOURS = ["#4cb3ff", "#3ecf8e", "#c792ea", "#ffcb6b", "#f78c6c", "#89ddff", "#ff9cac", "#c3e88d"];
const MAX_FEED = 300;

const state = {
  incidents: new Map(), // id -> incident
  robots: new Map(), // robot_id -> robot (with trajectory)
  status: null,
  selected: null, // incident id shown in the detail view
  highlighted: null,
  detailSighting: null,
};

const $ = (sel) => document.querySelector(sel);
const el = (tag, attrs = {}, ...children) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
};
const SVG = "http://www.w3.org/2000/svg";
const svg = (tag, attrs = {}) => {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== null && v !== undefined) e.setAttribute(k, v);
  return e;
};

// ------------------------------------------------------------------------------------------ formatting
function fmtTime(t) {
  if (t === null || t === undefined) return "–";
  if (t > 1e9) {
    const d = new Date(t * 1000);
    const today = new Date();
    const hms = d.toLocaleTimeString([], { hour12: false });
    return d.toDateString() === today.toDateString() ? hms : `${d.toLocaleDateString()} ${hms}`;
  }
  return `t=${t.toFixed(1)} s`;
}
function fmtAgo(t) {
  if (!t) return "";
  const s = Math.max(0, Date.now() / 1000 - t);
  if (s < 5) return "just now";
  if (s < 60) return `${Math.round(s)} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  if (s < 86400) return `${(s / 3600).toFixed(1)} h ago`;
  return `${Math.round(s / 86400)} d ago`;
}
const num = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));
function robotColour(id) {
  const ids = [...state.robots.keys()].sort();
  const i = ids.indexOf(id);
  return ROBOT_COLOURS[(i < 0 ? 0 : i) % ROBOT_COLOURS.length];
}

// ------------------------------------------------------------------------------------------ data
async function api(path, opts) {
  const r = await fetch(path, opts);
  const body = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(body.error || `${r.status} ${r.statusText}`);
  return body;
}

// incident events that arrive while a full reload is in flight are re-applied on top of it (the reload's
// snapshot may predate them)
let loading = 0;
const duringLoad = [];
async function loadAll() {
  loading++;
  try {
    const [inc, rob, st] = await Promise.all([api("/api/incidents?limit=500"), api("/api/robots"), api("/api/status")]);
    state.incidents = new Map(inc.incidents.map((i) => [i.id, i]));
    state.robots = new Map(rob.robots.map((r) => [r.robot_id, r]));
    setStatus(st);
  } finally {
    loading--;
  }
  if (!loading) for (const i of duringLoad.splice(0)) upsertIncident(i, false);
  renderAll();
}

function upsertIncident(inc, fresh) {
  if (loading) duringLoad.push(inc);
  const old = state.incidents.get(inc.id);
  if (old && old.updated_at > inc.updated_at) return; // an older event than what we show
  const { sighting, ...rest } = inc;
  state.incidents.set(inc.id, rest);
  if (fresh && !old) freshIds.add(inc.id); // flash new incidents only: a busy feed must not blink
  if (state.selected === inc.id) loadDetail(inc.id, false);
}
const freshIds = new Set();

function setStatus(st) {
  state.status = st;
  $("[data-testid=site-name]").textContent = st.site ? `site ${st.site}` : "";
  // the store's recorder alarm (e.g. a full disk): visible until the store reports it writes again
  const alarm = st.store && st.store.alarm;
  const box = $("#store-alarm");
  box.hidden = !alarm;
  box.textContent = alarm ? `store: ${alarm} — ${st.store.pending} reports waiting, ${st.store.dropped} dropped` : "";
  // "preparing" while `fleetwatch up` builds the clean run, reference features, calibration and workers
  const banner = $("[data-testid=preparing]");
  const f = st.fleet;
  banner.hidden = !(f && f.state === "preparing");
  if (!banner.hidden) {
    const pct = f.total > 0 ? ` ${f.done}/${f.total} (${Math.round((100 * f.done) / f.total)} %)` : "";
    banner.querySelector(".label").textContent = `preparing: ${f.step}${pct}`;
  }
}

// ------------------------------------------------------------------------------------------ live stream
let source = null;
function connect() {
  const conn = $("[data-testid=conn-status]");
  source = new EventSource("/api/events");
  source.addEventListener("hello", () => {
    conn.dataset.state = "open";
    conn.querySelector(".label").textContent = "live";
    loadAll().catch((e) => console.error(e)); // (re)connected: catch up on anything missed
  });
  source.addEventListener("error", () => {
    conn.dataset.state = "closed";
    conn.querySelector(".label").textContent = "reconnecting…";
  });
  source.addEventListener("incident", (ev) => {
    upsertIncident(JSON.parse(ev.data), true);
    schedule("feed");
    schedule("map");
    schedule("totals");
  });
  source.addEventListener("robot", (ev) => {
    const r = JSON.parse(ev.data);
    const old = state.robots.get(r.robot_id);
    r.trajectory = old ? old.trajectory : [];
    if (!old || old.cameras.join() !== r.cameras.join()) schedule("filters");
    state.robots.set(r.robot_id, r);
    schedule("robots");
    schedule("map");
  });
  source.addEventListener("poses", (ev) => {
    for (const [rid, pose] of Object.entries(JSON.parse(ev.data))) {
      let r = state.robots.get(rid);
      if (!r) {
        r = { robot_id: rid, status: "unknown", cameras: [], trajectory: [], counts: {}, stats: null };
        state.robots.set(rid, r);
        schedule("robots");
        schedule("filters");
      }
      const { trail, ...p } = pose;
      r.pose = p;
      for (const pt of trail || []) r.trajectory.push(pt); // the server's new trajectory points
      if (r.trajectory.length > 600) r.trajectory.splice(0, r.trajectory.length - 600);
    }
    schedule("map");
  });
  source.addEventListener("status", (ev) => {
    setStatus(JSON.parse(ev.data));
  });
}

const pending = new Set();
function schedule(what) {
  if (pending.size === 0) requestAnimationFrame(flush);
  pending.add(what);
}
function flush() {
  const p = new Set(pending);
  pending.clear();
  if (p.has("filters")) renderFilters();
  if (p.has("feed")) renderFeed();
  if (p.has("robots")) renderRobots();
  if (p.has("map")) renderMap();
  if (p.has("totals")) renderTotals();
}
function renderAll() {
  renderFilters();
  renderFeed();
  renderRobots();
  renderMap();
  renderTotals();
}

// ------------------------------------------------------------------------------------------ filters + feed
function filters() {
  return {
    robot: $("#f-robot").value, camera: $("#f-camera").value, kind: $("#f-kind").value,
    state: $("#f-state").value, since: Number($("#f-since").value || 0),
  };
}
function matches(inc, f) {
  if (f.robot && !inc.robots.includes(f.robot)) return false;
  if (f.camera && !inc.cameras.includes(f.camera)) return false;
  if (f.kind && inc.kind !== f.kind) return false;
  if (f.state === "active" && inc.state === "dismissed") return false;
  if (f.state && f.state !== "active" && inc.state !== f.state) return false;
  if (f.since && (inc.last_seen || 0) < Date.now() / 1000 - f.since) return false;
  return true;
}
function visibleIncidents() {
  const f = filters();
  return [...state.incidents.values()].filter((i) => matches(i, f))
    .sort((a, b) => (b.last_seen || 0) - (a.last_seen || 0) || b.id - a.id);
}

function renderFilters() {
  const fill = (sel, values) => {
    const cur = sel.value;
    const have = [...sel.options].map((o) => o.value).slice(1);
    if (have.join() === values.join()) return;
    while (sel.options.length > 1) sel.remove(1);
    for (const v of values) sel.add(new Option(v, v));
    sel.value = values.includes(cur) ? cur : "";
  };
  const robots = [...state.robots.keys()].sort();
  const cams = new Set();
  for (const r of state.robots.values()) for (const c of r.cameras || []) cams.add(`${r.robot_id}/${c}`);
  for (const i of state.incidents.values()) for (const c of i.cameras) cams.add(c);
  fill($("#f-robot"), robots);
  fill($("#f-camera"), [...cams].sort());
}

const cards = new Map(); // id -> {node, sig}
function cardSignature(i) {
  return [i.state, i.n_sightings, i.best && i.best.sighting_id, i.last_seen, i.method, Math.round(Date.now() / 10000)].join("|");
}
function renderFeed() {
  const feed = $("#feed");
  const list = visibleIncidents();
  const shown = list.slice(0, MAX_FEED);
  $("#feed-count").textContent = list.length ? `${list.length} shown of ${state.incidents.size}` : "";
  $("[data-testid=empty-feed]").hidden = shown.length > 0;
  const keep = new Set(shown.map((i) => i.id));
  for (const [id, c] of cards) if (!keep.has(id)) { c.node.remove(); cards.delete(id); }
  let prev = $("[data-testid=empty-feed]");
  for (const inc of shown) {
    let c = cards.get(inc.id);
    const sig = cardSignature(inc);
    if (!c || c.sig !== sig) {
      const node = incidentCard(inc);
      if (c) c.node.replaceWith(node);
      c = { node, sig };
      cards.set(inc.id, c);
    }
    if (freshIds.has(inc.id)) {
      c.node.classList.remove("fresh");
      void c.node.offsetWidth; // restart the animation
      c.node.classList.add("fresh");
    }
    if (prev.nextSibling !== c.node) prev.after(c.node);
    prev = c.node;
  }
  freshIds.clear();
}

function thumb(url, caption, alt) {
  return el("figure", {}, url ? el("img", { src: url, alt, loading: "lazy" }) : el("div", { class: "noimg", text: "no image" }),
    el("figcaption", { text: caption }));
}

function actionButtons(inc) {
  const mk = (action, label, cls, show) => el("button", {
    class: `btn ${cls}`, "data-testid": `btn-${action}`, hidden: !show, title: label,
    onclick: (e) => { e.stopPropagation(); act(inc.id, action); },
  }, label);
  return el("div", { class: "actions" },
    mk("ack", "Acknowledge", "ack", inc.state === "open"),
    mk("dismiss", "Dismiss (false alarm)", "dismiss", inc.state !== "dismissed"),
    mk("reopen", "Reopen", "reopen", inc.state !== "open"));
}

function incidentCard(inc) {
  const b = inc.best || {};
  const pos = inc.position ? `(${num(inc.position.x, 2)}, ${num(inc.position.y, 2)}) m` : "position unknown";
  const where = b.robot_id ? `${b.robot_id} / ${b.camera}` : "–";
  return el("article", {
    class: `card ${inc.state}`, "data-testid": "incident-card", "data-incident-id": inc.id, "data-state": inc.state,
    "data-kind": inc.kind,
    onclick: () => openDetail(inc.id),
    onmouseenter: () => { state.highlighted = inc.id; renderMap(); },
    onmouseleave: () => { state.highlighted = null; renderMap(); },
  },
  el("div", { class: "thumbs" }, thumb(b.reference_url, "before", "reference"), thumb(b.query_url, "after", "query")),
  el("div", { class: "meta" },
    el("div", { class: "title" }, `#${inc.id}`,
      el("span", { class: `tag ${inc.kind}`, "data-testid": "incident-kind", text: inc.kind }),
      inc.label ? el("span", { class: "tag", text: inc.label }) : null,
      el("span", { class: `state-badge ${inc.state}`, "data-testid": "incident-state", text: inc.state })),
    el("div", { class: "line" }, el("b", { text: where }), ` · ${fmtTime(b.stamp)} · seen ${fmtAgo(inc.last_seen)}`),
    el("div", { class: "line" }, el("b", { "data-testid": "incident-sightings", text: String(inc.n_sightings) }),
      ` sighting${inc.n_sightings === 1 ? "" : "s"} by ${inc.robots.join(", ") || "–"} · ${inc.cameras.length} camera${inc.cameras.length === 1 ? "" : "s"}`),
    el("div", { class: "line" }, `${pos} · `, el("b", { "data-testid": "incident-method", text: inc.method }),
      b.score !== undefined ? ` · score ${num(b.score, 2)}` : ""),
    actionButtons(inc)));
}

// ------------------------------------------------------------------------------------------ operator session
// State changes need a logged-in operator (a session cookie, HttpOnly) and the session's CSRF token in a
// header; the operator recorded is the session's. Without an accounts file the monitor prints a link with a
// one-time token (#token=…, never sent to the server in the URL): the page logs in with it by itself.
const auth = { mode: "", operator: null, csrf: null };
function renderAuth() {
  const inSession = Boolean(auth.operator);
  $("#login-form").hidden = inSession;
  $("#whoami-box").hidden = !inSession;
  $("#whoami").textContent = auth.operator || "";
  $("#secret").placeholder = auth.mode === "token" ? "token from the printed link" : "password";
}
async function refreshSession() {
  try { Object.assign(auth, await api("/api/session")); } catch (e) { console.error(e); }
  renderAuth();
}
async function login(operator, secret, quiet = false) {
  try {
    Object.assign(auth, await api("/api/login", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ operator, password: secret }),
    }));
    if (auth.mode === "token") sessionStorage.setItem("fleetwatch.token", secret);
  } catch (e) {
    if (!quiet) alert(`Could not log in: ${e.message}`);
  }
  renderAuth();
}
async function logout() {
  try {
    await api("/api/logout", { method: "POST", headers: { "Content-Type": "application/json", "X-CSRF-Token": auth.csrf || "" }, body: "{}" });
  } catch (e) { console.error(e); }
  auth.operator = null; auth.csrf = null; // token mode: the tab keeps the token, "log in" reuses it
  renderAuth();
}

async function act(id, action) {
  if (!auth.operator) {
    alert(`Log in as an operator to ${action} incidents.`);
    $("#operator").focus();
    return;
  }
  try {
    const inc = await api(`/api/incidents/${id}/${action}`, {
      method: "POST", headers: { "Content-Type": "application/json", "X-CSRF-Token": auth.csrf || "" }, body: "{}",
    });
    upsertIncident(inc, false);
    schedule("feed");
    schedule("map");
    schedule("totals");
  } catch (e) {
    alert(`Could not ${action} incident ${id}: ${e.message}`);
  }
}

function renderTotals() {
  const n = { open: 0, acknowledged: 0, dismissed: 0 };
  for (const i of state.incidents.values()) n[i.state] = (n[i.state] || 0) + 1;
  for (const k of Object.keys(n)) $(`[data-testid=count-${k}]`).textContent = n[k];
}

// ------------------------------------------------------------------------------------------ robots
function renderRobots() {
  const box = $("#robots");
  box.replaceChildren();
  let alive = 0;
  for (const id of [...state.robots.keys()].sort()) {
    const r = state.robots.get(id);
    if (r.status === "alive") alive++;
    const s = r.stats || {};
    const c = r.counts || {};
    const deltas = Object.entries(s.deltas || {});
    const stale = s.received_at && Date.now() / 1000 - s.received_at > 10;
    const card = el("div", { class: "robot-card", "data-testid": "robot-card", "data-robot-id": id, "data-status": r.status,
      style: `--rc:${robotColour(id)}` },
      el("div", { class: "row1" }, id,
        r.pose ? el("span", { class: "muted small", text: `(${num(r.pose.x, 1)}, ${num(r.pose.y, 1)})` }) : null,
        el("span", { class: "status", "data-testid": "robot-status", text: r.status === "unknown" ? "no token" : r.status,
          title: r.status === "lost" ? `lost ${fmtAgo(r.lost_at)}` : r.status === "alive" ? `alive since ${fmtTime(r.alive_since)}` : "no liveliness token seen" })),
      el("div", { class: "kv" },
        el("span", {}, "fps ", el("b", { "data-testid": "robot-fps", text: num(s.fps, 1) })),
        el("span", {}, "p50 ", el("b", { text: s.latency_ms_p50 === undefined ? "–" : `${num(s.latency_ms_p50, 0)} ms` })),
        el("span", {}, "p95 ", el("b", { text: s.latency_ms_p95 === undefined ? "–" : `${num(s.latency_ms_p95, 0)} ms` })),
        el("span", { class: s.drops ? "warn" : "" }, "drops ", el("b", { "data-testid": "robot-drops", text: s.drops ?? "–" })),
        el("span", { title: c.last_reason || "" }, "can't compare ", el("b", { "data-testid": "robot-cannot-compare", text: c.cannot_compare ?? 0 })),
        el("span", {}, "reports ", el("b", { text: c.reports ?? 0 }))),
      el("div", { class: "deltas", "data-testid": "robot-deltas" },
        deltas.length ? "Δ " : (stale ? "stats stale" : "Δ –"),
        ...deltas.map(([cam, d], k) => el("span", {}, k ? " · " : "", `${cam} `, el("b", { text: num(d, 3) })))));
    box.append(card);
  }
  $("#robots-summary").textContent = state.robots.size ? `${alive} of ${state.robots.size} alive` : "no robots yet";
}

// ------------------------------------------------------------------------------------------ map
function renderMap() {
  const root = $("#map");
  const w = root.clientWidth || 600;
  const h = root.clientHeight || 400;
  root.setAttribute("viewBox", `0 0 ${w} ${h}`);
  root.replaceChildren();
  const pts = [];
  for (const r of state.robots.values()) {
    for (const p of r.trajectory || []) pts.push(p);
    if (r.pose) pts.push([r.pose.x, r.pose.y]);
  }
  const incs = visibleIncidents().filter((i) => i.position);
  for (const i of incs) pts.push([i.position.x, i.position.y]);
  if (!pts.length) {
    root.append(Object.assign(svg("text", { x: w / 2, y: h / 2, "text-anchor": "middle", class: "empty-map" }),
      { textContent: "waiting for robot poses…" }));
    return;
  }
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const [x, y] of pts) { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  const pad = 1.5;
  x0 -= pad; y0 -= pad; x1 += pad; y1 += pad;
  const minSpan = 8;
  if (x1 - x0 < minSpan) { const c = (x0 + x1) / 2; x0 = c - minSpan / 2; x1 = c + minSpan / 2; }
  if (y1 - y0 < minSpan) { const c = (y0 + y1) / 2; y0 = c - minSpan / 2; y1 = c + minSpan / 2; }
  let s = Math.min(w / (x1 - x0), h / (y1 - y0));
  let vcx = (x0 + x1) / 2, vcy = (y0 + y1) / 2;
  if (mapView.manual) ({ s, cx: vcx, cy: vcy } = mapView.manual);
  mapView.current = { s, cx: vcx, cy: vcy, w, h };
  $("#map-fit").hidden = !mapView.manual;
  // the visible window, for the grid
  x0 = vcx - w / 2 / s; x1 = vcx + w / 2 / s; y0 = vcy - h / 2 / s; y1 = vcy + h / 2 / s;
  const X = (x) => w / 2 + (x - vcx) * s;
  const Y = (y) => h / 2 - (y - vcy) * s; // map y up, screen y down

  // grid: 1 m, or coarser when zoomed out
  const step = [1, 2, 5, 10, 20, 50].find((g) => g * s >= 28) || 100;
  const grid = svg("g", { class: "grid" });
  for (let gx = Math.ceil(x0 / step) * step; gx <= x1; gx += step)
    grid.append(svg("line", { x1: X(gx), x2: X(gx), y1: 0, y2: h, class: gx === 0 ? "axis" : null }));
  for (let gy = Math.ceil(y0 / step) * step; gy <= y1; gy += step)
    grid.append(svg("line", { y1: Y(gy), y2: Y(gy), x1: 0, x2: w, class: gy === 0 ? "axis" : null }));
  root.append(grid);
  const sc = svg("g", { class: "scale" });
  sc.append(svg("line", { x1: 14, x2: 14 + step * s, y1: h - 14, y2: h - 14, stroke: "#8a97a6", "stroke-width": 2 }));
  sc.append(Object.assign(svg("text", { x: 14, y: h - 20 }), { textContent: `${step} m` }));
  root.append(sc);

  for (const r of state.robots.values()) {
    const col = robotColour(r.robot_id);
    if ((r.trajectory || []).length > 1)
      root.append(svg("polyline", { class: "traj", stroke: col, "data-testid": "map-trajectory", "data-robot-id": r.robot_id, points: r.trajectory.map(([x, y]) => `${X(x).toFixed(1)},${Y(y).toFixed(1)}`).join(" ") }));
  }
  const sel = state.selected ?? state.highlighted;
  for (const i of incs.slice().reverse()) {
    const cx = X(i.position.x), cy = Y(i.position.y);
    const cls = `inc ${i.state} ${i.kind}${i.id === sel || i.id === state.highlighted ? " sel" : ""}`;
    const size = 7 + Math.min(5, Math.log2(i.n_sightings + 1));
    const m = i.kind === "missing"
      ? svg("rect", { x: cx - size, y: cy - size, width: 2 * size, height: 2 * size, rx: 2, class: cls })
      : svg("circle", { cx, cy, r: size, class: cls });
    m.setAttribute("data-testid", "map-incident");
    m.setAttribute("data-incident-id", i.id);
    m.setAttribute("data-state", i.state);
    const t = svg("title");
    t.textContent = `#${i.id} ${i.kind}${i.label ? ` (${i.label})` : ""} — ${i.state}, ${i.n_sightings} sightings`;
    m.append(t);
    m.addEventListener("click", () => { if (!mapView.dragged) openDetail(i.id); });
    root.append(m);
  }
  for (const r of state.robots.values()) {
    if (!r.pose) continue;
    const col = robotColour(r.robot_id);
    const g = svg("g", { class: `robot ${r.status}`, "data-testid": "map-robot", "data-robot-id": r.robot_id,
      transform: `translate(${X(r.pose.x).toFixed(1)},${Y(r.pose.y).toFixed(1)}) rotate(${(-r.pose.yaw * 180 / Math.PI).toFixed(1)})` });
    g.append(svg("path", { d: "M 12 0 L -8 -8 L -4 0 L -8 8 Z", fill: col, stroke: "#0b1015", "stroke-width": 1.5 }));
    root.append(g);
    const lbl = svg("text", { x: X(r.pose.x) + 12, y: Y(r.pose.y) - 10, class: "robot-lbl", fill: col });
    lbl.textContent = r.status === "lost" ? `${r.robot_id} (lost)` : r.robot_id;
    root.append(lbl);
  }
}

// zoom (wheel, about the cursor), pan (drag), back to fit-all (double-click or the "fit" button)
const mapView = { manual: null, current: null, drag: null, dragged: false };
function initMapControls() {
  const root = $("#map");
  root.addEventListener("wheel", (e) => {
    e.preventDefault();
    const c = mapView.current;
    if (!c) return;
    const r = root.getBoundingClientRect();
    const mx = c.cx + (e.clientX - r.left - c.w / 2) / c.s, my = c.cy - (e.clientY - r.top - c.h / 2) / c.s;
    const s = Math.min(400, Math.max(0.5, c.s * Math.exp(-e.deltaY * 0.0015)));
    mapView.manual = { s, cx: mx - (e.clientX - r.left - c.w / 2) / s, cy: my + (e.clientY - r.top - c.h / 2) / s };
    renderMap();
  }, { passive: false });
  root.addEventListener("mousedown", (e) => {
    if (!mapView.current) return;
    mapView.drag = { x: e.clientX, y: e.clientY, start: { ...mapView.current } };
    mapView.dragged = false;
  });
  window.addEventListener("mousemove", (e) => {
    const d = mapView.drag;
    if (!d) return;
    const dx = e.clientX - d.x, dy = e.clientY - d.y;
    if (Math.hypot(dx, dy) > 4) mapView.dragged = true;
    if (!mapView.dragged) return;
    mapView.manual = { s: d.start.s, cx: d.start.cx - dx / d.start.s, cy: d.start.cy + dy / d.start.s };
    schedule("map");
  });
  window.addEventListener("mouseup", () => { mapView.drag = null; setTimeout(() => { mapView.dragged = false; }, 0); });
  const fit = () => { mapView.manual = null; renderMap(); };
  root.addEventListener("dblclick", fit);
  $("#map-fit").addEventListener("click", fit);
}

// ------------------------------------------------------------------------------------------ detail view
function openDetail(id) {
  state.selected = id;
  state.detailSighting = null;
  $("#detail").hidden = false;
  loadDetail(id, true);
  renderMap();
}
function closeDetail() {
  state.selected = null;
  $("#detail").hidden = true;
  renderMap();
}
let detailSeq = 0;
async function loadDetail(id, first) {
  const seq = ++detailSeq;
  let d;
  try {
    d = await api(`/api/incidents/${id}`);
  } catch (e) {
    $("#d-title").textContent = `Incident ${id}: ${e.message}`;
    return;
  }
  if (seq !== detailSeq || state.selected !== id) return;
  state.incidents.set(id, Object.fromEntries(Object.entries(d).filter(([k]) => k !== "sightings" && k !== "actions")));
  renderDetail(d, first);
}

function renderDetail(d, first) {
  $("#detail").dataset.incidentId = d.id;
  $("#detail").dataset.state = d.state;
  $("#d-title").replaceChildren(`Incident #${d.id} `, el("span", { class: `tag ${d.kind}`, text: d.kind }), " ",
    d.label ? el("span", { class: "tag", text: d.label }) : "",
    " ", el("span", { class: `state-badge ${d.state}`, "data-testid": "detail-state", text: d.state }));
  $("#d-actions").replaceWith(Object.assign(actionButtons(d), { id: "d-actions" }));
  const pos = d.position ? `(${num(d.position.x, 2)}, ${num(d.position.y, 2)}, ${num(d.position.z, 2)}) m` : "unknown";
  const kv = (k, v) => el("div", {}, k, el("b", { text: v }));
  $("#d-summary").replaceChildren(
    kv("position (map)", pos), kv("estimated by", d.method), kv("sightings", String(d.n_sightings)),
    kv("first seen", `${fmtTime(d.first_stamp)}`), kv("last seen", `${fmtTime(d.last_stamp)} (${fmtAgo(d.last_seen)})`),
    kv("robots", d.robots.join(", ") || "–"), kv("cameras", d.cameras.join(", ") || "–"),
    kv("found by", d.sources.join(", ")));
  $("#d-count").textContent = d.n_sightings > d.sightings.length ? `(latest ${d.sightings.length} of ${d.n_sightings})` : `(${d.sightings.length})`;
  const box = $("#d-sightings");
  box.replaceChildren();
  const bestId = d.best && d.best.sighting_id;
  let chosen = d.sightings.find((s) => s.id === state.detailSighting && s.frame_url)
    || d.sightings.find((s) => s.id === bestId && s.frame_url) || d.sightings.find((s) => s.frame_url) || d.sightings[0];
  for (const s of d.sightings) {
    const row = el("div", { class: `srow${chosen && s.id === chosen.id ? " sel" : ""}`, "data-testid": "sighting-row", "data-sighting-id": s.id,
      onclick: () => { state.detailSighting = s.id; renderFrames(s); box.querySelectorAll(".srow").forEach((n) => n.classList.toggle("sel", n === row)); } },
    s.reference_url ? el("img", { src: s.reference_url, alt: "before", loading: "lazy" }) : el("div", { class: "noimg" }),
    s.query_url ? el("img", { src: s.query_url, alt: "after", loading: "lazy" }) : el("div", { class: "noimg" }),
    el("div", {}, el("b", { text: `${s.robot_id} / ${s.camera}` }), el("div", { class: "muted", text: fmtTime(s.stamp) })),
    el("div", {}, `${s.kind} (${s.source})${s.label ? ` · ${s.label}` : ""} · score ${num(s.score, 2)}`,
      el("div", { class: "muted", text: `box ${s.bbox.join(", ")}${s.id === bestId ? " · best view" : ""}` })),
    el("div", { class: "muted", text: s.ground ? `ground (${num(s.ground.x, 1)}, ${num(s.ground.y, 1)})${s.ground.clamped ? " clamped" : ""}` : "no pose" }),
    el("div", { class: "muted", text: s.frame_url ? "full frames ▸" : "frames pruned" }));
    box.append(row);
  }
  if (first || !state.detailSighting) renderFrames(chosen);
  const hist = $("#d-history");
  hist.replaceChildren(...(d.actions.length ? d.actions.map((a) => el("li", {},
    el("b", { text: a.action }), ` ${a.from_state} → ${a.to_state} · ${fmtTime(a.at)}${a.operator ? ` · ${a.operator}` : ""}${a.note ? ` — ${a.note}` : ""}`))
    : [el("li", { text: "none yet" })]));
}

function frameView(url, caption, s, colour, regions) {
  const box = el("div", { class: "frame" });
  if (!url) {
    box.append(el("div", { class: "noimg", text: `${caption}: frame not kept` }));
    return box;
  }
  const img = el("img", { src: url, alt: caption });
  box.append(img, el("span", { class: "cap", text: caption }));
  const [W, H] = s.image_size;
  if (W && H) {
    const o = svg("svg", { viewBox: `0 0 ${W} ${H}`, preserveAspectRatio: "none" });
    for (const r of regions) {
      const own = r.bbox.join() === s.bbox.join() && r.kind === s.kind;
      const [a, b, c, e] = r.bbox;
      o.append(svg("rect", { x: a, y: b, width: c - a, height: e - b, fill: "none", stroke: own ? colour : "#ffffff",
        "stroke-width": own ? 3 : 1.5, "stroke-dasharray": own ? null : "6 4", "vector-effect": "non-scaling-stroke" }));
      if (r.polygon && r.polygon.length > 2 && own)
        o.append(svg("polygon", { points: r.polygon.map((p) => p.join(",")).join(" "), fill: colour, "fill-opacity": 0.15,
          stroke: colour, "stroke-width": 1.5, "vector-effect": "non-scaling-stroke" }));
    }
    box.append(o);
  }
  return box;
}
function renderFrames(s) {
  const box = $("#d-frames");
  if (!s) { box.replaceChildren(el("div", { class: "muted", text: "no sightings" })); return; }
  box.dataset.sightingId = s.id;
  const regions = s.frame_regions && s.frame_regions.length ? s.frame_regions : [s];
  box.replaceChildren(
    frameView(s.reference_frame_url, `before · reference ${s.reference_id || ""}`, s, "#ffdc3c", [s]),
    frameView(s.frame_url, `after · ${s.robot_id}/${s.camera} · ${fmtTime(s.stamp)}`, s, "#ff3030", regions));
}

// ------------------------------------------------------------------------------------------ wiring
// a filter change also asks the server, so incidents older than the first 500 loaded show up too
async function fetchFiltered() {
  const f = filters();
  const q = new URLSearchParams({ limit: "500" });
  if (f.robot && f.camera) q.set("camera", f.camera);
  else if (f.robot) q.set("robot", f.robot);
  else if (f.camera) q.set("camera", f.camera);
  if (f.kind) q.set("kind", f.kind);
  if (f.state && f.state !== "active") q.set("state", f.state);
  if (f.since) q.set("since", String(Date.now() / 1000 - f.since));
  try {
    const d = await api(`/api/incidents?${q}`);
    for (const i of d.incidents) upsertIncident(i, false);
    schedule("feed");
    schedule("map");
    schedule("totals");
  } catch (e) {
    console.error(e);
  }
}
for (const id of ["#f-robot", "#f-camera", "#f-kind", "#f-state", "#f-since"])
  $(id).addEventListener("change", () => { renderFeed(); renderMap(); fetchFiltered(); });
const opInput = $("#operator");
opInput.value = localStorage.getItem("fleetwatch.operator") || "";
opInput.addEventListener("change", () => localStorage.setItem("fleetwatch.operator", opInput.value.trim()));
$("#login-form").addEventListener("submit", (e) => {
  e.preventDefault();
  const secret = $("#secret").value || (auth.mode === "token" ? sessionStorage.getItem("fleetwatch.token") || "" : "");
  localStorage.setItem("fleetwatch.operator", opInput.value.trim());
  $("#secret").value = "";
  login(opInput.value.trim(), secret);
});
$("#logout").addEventListener("click", logout);
(async () => {
  const m = /[#&]token=([^&]+)/.exec(location.hash);
  if (m) history.replaceState(null, "", location.pathname + location.search); // keep the token out of history
  await refreshSession();
  const token = m ? decodeURIComponent(m[1]) : sessionStorage.getItem("fleetwatch.token");
  if (!auth.operator && auth.mode === "token" && token) await login(opInput.value.trim() || "local", token, !m);
})();
$("[data-testid=detail-close]").addEventListener("click", closeDetail);
$("#detail").addEventListener("click", (e) => { if (e.target.id === "detail") closeDetail(); });
document.addEventListener("keydown", (e) => { if (e.key === "Escape" && state.selected !== null) closeDetail(); });
window.addEventListener("resize", () => schedule("map"));
setInterval(() => { schedule("feed"); schedule("robots"); }, 10000); // refresh "n s ago"
initMapControls();
connect();
