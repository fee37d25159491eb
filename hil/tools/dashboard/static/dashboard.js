// The operator's page: Server-Sent Events from /events (a snapshot, then one frame per
// push period), commands as POST /api/cmd/<name>. Everything kept is bounded: ring
// buffers in the charts, the last MAX_EVENTS health events in the list.
"use strict";

const MAX_EVENTS = 100;
const STALE_S = 1.0;              // no state sample for this long: say so
const $ = id => document.getElementById(id);

const COLORS = ["#5cc8ff", "#ffb347", "#7ddc6f", "#ff6f91", "#c59bff", "#f4e06d", "#e8eef6"];

const dash = window.hilDash = {
  charts: {}, frames: 0, snapshots: 0, lastSeq: 0, limits: null,
  serverT: 0, localT: 0, state: null, drawsAtSecond: [], drawRate: 0,
};

function makeCharts(windowS, pushHz) {
  const cap = Math.ceil(windowS * pushHz * 2 * 1.5) + 16;
  const mk = (id, traces, unit, extra) =>
    new StripChart($(id), {windowS, traces, unit, capacity: cap, ...(extra || {})});
  dash.charts = {
    error: mk("c-error", [{key: "err_x_mm", label: "X", color: COLORS[0]},
                          {key: "err_y_mm", label: "Y", color: COLORS[1]}], "mm", {minSpan: 0.5}),
    base: mk("c-base", [{key: "heave_mm", label: "heave", color: COLORS[2]}], "mm", {minSpan: 1}),
    pitch: mk("c-pitch", [{key: "pitch_deg", label: "pitch", color: COLORS[4]}], "deg", {minSpan: 0.1}),
    spool: mk("c-spool", [1, 2, 3].flatMap(i => [
      {key: `u${i}`, label: `u${i}`, color: COLORS[i - 1]},
      {key: `s${i}`, label: `s${i}`, color: COLORS[i - 1], dash: [5, 3]}]), "stroke", {minSpan: 0.05}),
    pressure: mk("c-pressure", [1, 2, 3].flatMap(i => [
      {key: `pa${i}_bar`, label: `pA${i}`, color: COLORS[i - 1]},
      {key: `pb${i}_bar`, label: `pB${i}`, color: COLORS[i - 1], dash: [5, 3]}])
      .concat([{key: "ps_bar", label: "supply", color: COLORS[6]}]), "bar", {minSpan: 1}),
    health: mk("c-health", [{key: "mru_age_ms", label: "MRU age", color: COLORS[5]}], "ms", {minSpan: 1}),
  };
  dash.chartOf = {};
  for (const ch of Object.values(dash.charts)) for (const t of ch.traces) dash.chartOf[t.key] = ch;
}

function addPoints(points) {
  for (const [key, pts] of Object.entries(points || {})) {
    const ch = dash.chartOf[key];
    if (!ch) continue;
    for (const [t, v] of pts) ch.push(key, t, v);
  }
}

// ------------------------------------------------------------------ formatting
const num = (v, d = 3) => (typeof v === "number" && Number.isFinite(v)) ? v.toFixed(d) : "-";
const clock = t => {
  if (typeof t !== "number") return "-";
  const d = new Date(t * 1000);
  return d.toLocaleTimeString("en-GB", {hour12: false}) + "." + String(d.getMilliseconds()).padStart(3, "0");
};
function setBadge(el, text, cls, attr, value) {
  el.textContent = text;
  el.className = "badge " + cls;
  el.setAttribute(attr, String(value));
}
function setRO(id, v, d, k = 1) {
  const el = $(id);
  const x = (typeof v === "number" && Number.isFinite(v)) ? v * k : null;
  el.textContent = num(x, d);
  el.dataset.v = x === null ? "" : String(x);
}

// ------------------------------------------------------------------ status
function renderStatus(f) {
  const s = f.state || {};
  dash.state = s;
  const aliveEl = $("alive");
  const alive = f.alive === true ? "alive" : f.alive === false ? "gone" : "unknown";
  if (aliveEl.dataset.alive !== alive) aliveEl.dataset.changedAt = String(Date.now() / 1000);
  setBadge(aliveEl, alive === "alive" ? "gateway ALIVE" : alive === "gone" ? "gateway GONE" : "gateway ?",
           alive === "alive" ? "ok" : alive === "gone" ? "bad" : "unknown", "data-alive", alive);
  const stale = f.sample_age_s !== null && f.sample_age_s > STALE_S;
  setBadge($("mode"), "mode " + (s.mode || "?"), s.mode === "compensate" ? "ok" : s.mode ? "warn" : "unknown",
           "data-mode", s.mode || "");
  setBadge($("safe"), s.safe ? "SAFE STATE" : "not safe-stated", s.safe ? "bad" : "ok", "data-safe", !!s.safe);
  setBadge($("stopped"), s.stopped ? "STOP LATCHED" : "no stop", s.stopped ? "bad" : "ok", "data-stopped", !!s.stopped);
  $("conn").textContent = stale ? `no telemetry for ${num(f.sample_age_s, 1)} s` : `telemetry ${f.states} samples`;

  const ro = $("ro-t");
  ro.textContent = clock(s.t_s);
  ro.dataset.t = typeof s.t_s === "number" ? String(s.t_s) : "";
  const e = s.error_earth_m || [null, null], m = s.mru || {};
  setRO("ro-err-x", e[0], 3, 1e3);
  setRO("ro-err-y", e[1], 3, 1e3);
  setRO("ro-heave", m.heave_m, 1, 1e3);
  setRO("ro-pitch", m.pitch_rad, 2, 180 / Math.PI);

  // faults
  const ul = $("faults");
  const faults = s.faults || [];
  const fkey = JSON.stringify(faults);
  if (ul.dataset.key !== fkey) {
    ul.dataset.key = fkey;
    ul.replaceChildren(...(faults.length ? faults : ["none"]).map(x => {
      const li = document.createElement("li"); li.textContent = x; if (!faults.length) li.className = "dim"; return li;
    }));
  }
  // refusals: the page says why before the gateway does
  for (const [k, reason] of Object.entries(f.refusals || {})) {
    const b = $("b-" + k), h = $("h-" + k);
    if (!b) continue;
    b.classList.toggle("would-refuse", !!reason);
    b.title = reason ? "the gateway would refuse: " + reason : "";
    h.textContent = reason ? "would be refused: " + reason : "";
  }
  renderJoints(s, f.margins);
  renderHealth(s, f);
}

function renderJoints(s, margins) {
  const lim = dash.limits;
  if (!lim) return;
  const box = $("joints");
  if (!box.children.length) {
    for (let i = 0; i < 3; i++) {
      const d = document.createElement("div");
      d.className = "joint";
      d.innerHTML = `<div class="name"><span>q${i + 1} <b id="q${i}" data-v="">-</b> ${i < 2 ? "rad" : "m"}</span>` +
        `<span class="dim">[${lim.q_min[i]}, ${lim.q_max[i]}]</span>` +
        `<span>margin <b id="qm${i}" data-v="">-</b></span></div>` +
        `<div class="track"><div class="zone" id="zl${i}"></div><div class="zone" id="zr${i}"></div>` +
        `<div class="marker" id="qk${i}"></div></div>`;
      box.appendChild(d);
      const span = lim.q_max[i] - lim.q_min[i], z = 100 * lim.limit_margin[i] / span;
      $("zl" + i).style.cssText = `left:0;width:${z}%`;
      $("zr" + i).style.cssText = `right:0;width:${z}%`;
    }
  }
  const q = s.q || [];
  for (let i = 0; i < 3; i++) {
    setRO("q" + i, q[i], 4);
    setRO("qm" + i, margins ? margins[i] : null, 4);
    const span = lim.q_max[i] - lim.q_min[i];
    const k = $("qk" + i);
    if (typeof q[i] === "number") {
      k.style.left = `calc(${Math.min(100, Math.max(0, 100 * (q[i] - lim.q_min[i]) / span))}% - 1px)`;
      k.classList.toggle("near", !!margins && margins[i] < lim.limit_margin[i]);
    }
  }
}

function renderHealth(s, f) {
  const lp = s.loop || {}, bus = s.bus || {}, r = f.rates || {};
  const lat = f.lateness ? Object.entries(f.lateness).map(([k, v]) => `${k} ${num(v, 1)}`).join(", ")
                         : "not published by this gateway";
  const rows = [
    ["cycles", lp.cycles, r.cycles !== undefined && r.cycles !== null ? `${num(r.cycles, 0)} /s` : ""],
    ["lateness", lat, ""],
    ["overruns", lp.overruns, r.overruns ? `${num(r.overruns, 1)} /s` : ""],
    ["deadlines skipped", lp.skipped, ""],
    ["incomplete cycles (missing inputs)", lp.incomplete, r.incomplete ? `${num(r.incomplete, 1)} /s` : ""],
    ["non-finite inputs", lp.nonfinite, ""],
    ["MRU age", typeof s.mru_age_s === "number" ? `${num(1e3 * s.mru_age_s, 1)} ms` : "-", ""],
    ["missing TPDOs", bus.missing_tpdos, r.missing_tpdos ? `${num(r.missing_tpdos, 1)} /s` : ""],
    ["late TPDOs", bus.late_tpdos, r.late_tpdos ? `${num(r.late_tpdos, 1)} /s` : ""],
    ["bus frames received", bus.frames, r.bus_frames ? `${num(r.bus_frames, 0)} /s` : ""],
    ["bus load (estimate)", f.bus_load_est !== null && f.bus_load_est !== undefined ? `${num(100 * f.bus_load_est, 1)} %` : "-",
     "worst-case bits/cycle x cycle rate"],
    ["telemetry latency", typeof f.latency_s === "number" ? `${num(1e3 * f.latency_s, 1)} ms` : "-", "cycle to this page's server"],
  ];
  const t = $("health-table");
  if (t.rows.length !== rows.length) {
    t.replaceChildren(...rows.map(() => { const tr = document.createElement("tr"); tr.innerHTML = "<td></td><td></td><td class='dim'></td>"; return tr; }));
  }
  rows.forEach(([k, v, x], i) => {
    const c = t.rows[i].cells;
    c[0].textContent = k;
    c[1].textContent = (v === undefined || v === null) ? "-" : String(v);
    c[2].textContent = x;
  });
}

function addEvents(events) {
  const ol = $("events");
  for (const ev of events || []) {
    const li = document.createElement("li");
    const dev = Array.isArray(ev.devices) ? ev.devices.join(", ") : (ev.devices ? String(ev.devices) : "");
    const detail = String(ev.fault || ev.detail || dev || "");
    li.innerHTML = `<span class="dim"></span> <span class="ev"></span> <span></span>`;
    li.children[0].textContent = clock(ev.t_s);
    li.children[1].textContent = ev.event || "?";
    li.children[2].textContent = detail;
    li.dataset.event = ev.event || "";
    ol.prepend(li);
  }
  while (ol.children.length > MAX_EVENTS) ol.lastChild.remove();
  $("events-none").hidden = ol.children.length > 0;
}

function showReply(rec) {
  const el = $("reply");
  const r = rec.reply || {};
  const what = rec.command === "mode" ? (rec.args || {}).mode : rec.command;
  el.dataset.accepted = String(!!r.accepted);
  el.dataset.command = what || "";
  el.textContent = `${clock(rec.t_s)}  ${what}: ` + (r.accepted ? "accepted" : `refused: ${r.reason || "no reason given"}`);
}

// ------------------------------------------------------------------ drawing
let drawPending = false;
function scheduleDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => {
    drawPending = false;
    const tNow = dash.serverT + (performance.now() - dash.localT) / 1000;
    const a = performance.now();
    for (const ch of Object.values(dash.charts)) ch.draw(tNow);
    const now = performance.now();
    dash.drawMs = 0.9 * (dash.drawMs || 0) + 0.1 * (now - a);
    dash.drawsAtSecond.push(now);
    while (dash.drawsAtSecond.length && dash.drawsAtSecond[0] < now - 1000) dash.drawsAtSecond.shift();
    dash.drawRate = dash.drawsAtSecond.length;
    $("rate").textContent = `plots ${dash.drawRate} updates/s (${num(dash.drawMs, 1)} ms each)`;
  });
}

// ------------------------------------------------------------------ events
function onSnapshot(snap) {
  dash.snapshots++;
  dash.limits = snap.limits;
  if (!Object.keys(dash.charts).length) makeCharts(snap.window_s, snap.push_hz);
  for (const ch of Object.values(dash.charts)) ch.clear();
  for (const [key, pts] of Object.entries(snap.series || {})) addPoints({[key]: pts});
  $("events").replaceChildren();
  addEvents(snap.health);
  if (snap.commands && snap.commands.length) showReply(snap.commands[snap.commands.length - 1]);
  dash.serverT = snap.t_s; dash.localT = performance.now(); dash.lastSeq = snap.seq;
  renderStatus(snap);
  scheduleDraw();
}

function onFrame(f) {
  dash.frames++;
  dash.lastSeq = f.seq;
  dash.serverT = f.t_s; dash.localT = performance.now();
  addPoints(f.points);
  addEvents(f.health);
  for (const c of f.commands || []) showReply(c);
  renderStatus(f);
  scheduleDraw();
}

function connect() {
  const es = new EventSource("/events");
  es.addEventListener("snapshot", e => { $("conn").textContent = "connected"; onSnapshot(JSON.parse(e.data)); });
  es.addEventListener("frame", e => onFrame(JSON.parse(e.data)));
  es.onerror = () => { $("conn").textContent = "dashboard server unreachable: reconnecting..."; };
  dash.es = es;
}

async function send(cmd, args) {
  const el = $("reply");
  el.dataset.accepted = "";
  el.textContent = `sending ${cmd === "mode" ? args.mode : cmd}...`;
  try {
    const r = await fetch("/api/cmd/" + cmd, {method: "POST", headers: {"Content-Type": "application/json"},
                                              body: JSON.stringify(args)});
    const reply = await r.json();
    showReply({t_s: Date.now() / 1000, command: cmd, args, reply});
  } catch (err) {
    showReply({t_s: Date.now() / 1000, command: cmd, args, reply: {accepted: false, reason: "not sent: " + err}});
  }
}

for (const b of document.querySelectorAll("button[data-cmd]")) {
  b.addEventListener("click", () => send(b.dataset.cmd, b.dataset.cmd === "mode" ? {mode: b.dataset.mode} : {}));
}
connect();
