// monopick dashboard: one EventSource of what changed, the DOM drawn from it. No framework.
"use strict";

const STAGES = ["view_move", "capture", "perception", "planning", "push", "pick",
                "changeover", "place", "gripper", "waiting"];
const STAGE_COLOUR = ["#5b8def", "#8e6be8", "#c05ad1", "#e05a8e", "#e0823d", "#f2c14e",
                      "#9ccc65", "#4caf78", "#26a69a", "#5b6672"];
const GLYPH = { RUNNING: "●", SUCCESS: "✔", FAILURE: "✕", INVALID: "–" };
const BAD_EVENTS = new Set(["error", "retry", "lost", "stuck"]);
const WARN_EVENTS = new Set(["estop", "resume", "nudge", "set_down"]);
const EVENTS_SHOWN = 200;
const CYCLES_SHOWN = 40;

const $ = (id) => document.getElementById(id);
let source = null;
let chosen = new URLSearchParams(location.search).get("cell");  // null: the server picks
function fresh(cell) {
  return { cell, alive: {}, goneAt: null, state: null, metrics: null, snapshot: null,
           cycles: [], images: {}, shownImage: null, loading: false, open: new Map(),
           treeSig: null };
}
let s = fresh(null);  // the state of the cell shown

function connect() {
  if (source) source.close();
  source = new EventSource("/api/stream" + (chosen ? "?cell=" + encodeURIComponent(chosen) : ""));
  source.onmessage = (e) => apply(JSON.parse(e.data));
  source.onerror = () => { $("offline").hidden = false; };
  source.onopen = () => { $("offline").hidden = true; };
}

function apply(msg) {
  if (msg.hello) {
    $("where").textContent = msg.hello.where;
    window.dashboardTls = msg.hello.tls;
    s = fresh(null);
    $("events").replaceChildren();
    return;
  }
  if (msg.reset || s.cell !== msg.cell) {
    s = fresh(msg.cell);
    $("events").replaceChildren();
    $("frame").removeAttribute("src");
    drawTree(); drawCycles();
  }
  if (msg.cells) drawCells(msg.cells);
  if (msg.alive) { s.alive = msg.alive; s.goneAt = msg.gone_at; drawPeers(); }
  if (msg.robot) { s.state = msg.robot; drawRobot(); }
  if (msg.metrics) { s.metrics = msg.metrics; drawCounts(); }
  if (msg["tree/snapshot"]) { s.snapshot = msg["tree/snapshot"]; drawTree(); drawRobot(); }
  if (msg.events) addEvents(msg.events);
  if (msg.cycles) { s.cycles.push(...msg.cycles); drawCycles(); }
  if (msg.images) { Object.assign(s.images, msg.images); drawFrame(); }
  $("cell-name").textContent = s.cell ? "cell " + s.cell : "";
  $("cell-name").hidden = !$("cell-pick").hidden;
  $("estop").disabled = !s.cell;
}

// -- header: cells, peers, robot, e-stop ----------------------------------------------------

function drawCells(cells) {
  const select = $("cell");
  $("nocell").hidden = cells.some((c) => c.live);
  $("cell-pick").hidden = cells.length < 2;
  select.replaceChildren(...cells.map((c) => {
    const o = document.createElement("option");
    o.value = c.id;
    o.textContent = c.id + (c.live ? "" : " (gone)");
    return o;
  }));
  if (s && s.cell) select.value = s.cell;
}

function drawPeers() {
  const names = Object.keys(s.alive);
  $("peers").replaceChildren(...names.map((name) => {
    const chip = document.createElement("span");
    chip.className = "chip peer " + (s.alive[name] ? "alive" : "dead");
    chip.dataset.peer = name;
    chip.textContent = name;
    chip.title = s.alive[name] ? "alive" : "gone";
    return chip;
  }));
  const anyAlive = names.some((n) => s.alive[n]);
  $("gone").hidden = anyAlive || !names.length;
  if (!anyAlive && names.length) {
    const at = s.goneAt ? new Date(s.goneAt * 1000).toLocaleTimeString() : "";
    $("gone").textContent = `Every peer of cell ${s.cell} is gone ${at ? "(since " + at + ")" : ""}; ` +
      "showing its last state.";
  }
}

function engaged() {
  return (s.state && s.state.mode === "estop") || (s.snapshot && s.snapshot.halted === true);
}

function drawRobot() {
  const st = s.state;
  const robot = $("robot");
  if (st) {
    const g = st.gripper || {};
    robot.className = "chip " + st.mode;
    robot.textContent = `robot ${st.mode} · gripper ${(1000 * (g.width || 0)).toFixed(0)} mm` +
      (g.holding ? " holding" : "");
  }
  const snap = s.snapshot;
  const status = $("status");
  status.className = "chip " + (snap ? snap.status : "");
  status.textContent = snap ? `tree ${snap.status}${snap.halted ? " (halted)" : ""}` : "—";
  const on = engaged();
  $("engaged").hidden = !on;
  $("estop").classList.toggle("engaged", !!on);
  $("release").disabled = !on || window.dashboardTls;
  $("release").title = window.dashboardTls
    ? "with TLS only the control role may release the e-stop" : "release the e-stop (asks first)";
}

async function post(path, body) {
  const r = await fetch(`/api/cell/${encodeURIComponent(s.cell)}/${path}`, {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  const reply = await r.json().catch(() => ({ ok: false, error: { message: r.statusText } }));
  toast(reply.ok ? (path === "estop" ? "e-stop engaged" : "e-stop released")
                 : "refused: " + reply.error.message, !reply.ok);
}

function toast(text, bad) {
  const t = $("toast");
  t.textContent = text;
  t.className = "banner" + (bad ? " bad" : "");
  t.hidden = false;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { t.hidden = true; }, 4000);
}

// -- counts, progress, cycles ---------------------------------------------------------------

function drawCounts() {
  const m = s.metrics;
  for (const k of ["placed", "present", "failed", "skipped", "pending"]) $(k).textContent = m[k] ?? 0;
  const of = Math.max(m.present || 0, 1);
  for (const k of ["placed", "failed", "skipped"]) {
    document.querySelector(`#progress .${k}`).style.width = `${100 * (m[k] || 0) / of}%`;
  }
  const parts = [];
  if (m.cycle_time_s != null) parts.push(`mean cycle ${m.cycle_time_s.toFixed(1)} s`);
  if (m.sim_time_s != null) parts.push(`sim ${m.sim_time_s.toFixed(0)} s`);
  if (m.wall_time_s != null) parts.push(`wall ${m.wall_time_s.toFixed(0)} s`);
  if (m.perception_ms != null) parts.push(`perception ${m.perception_ms.toFixed(0)} ms`);
  parts.push(`${m.retries || 0} retries`);
  $("timing").textContent = parts.join(" · ");
}

const SVG = "http://www.w3.org/2000/svg";
function svg(tag, attrs, text) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  if (text !== undefined) el.textContent = text;
  return el;
}

function drawCycles() {
  const box = $("cycles");
  const bars = s.cycles.slice(-CYCLES_SHOWN);
  const top = Math.max(1, ...bars.map((c) => c.total_s));
  const W = 400, H = 150, left = 26, bottom = 14, slot = (W - left) / Math.max(bars.length, 10);
  const y = (v) => (H - bottom) * (1 - v / top);
  const out = [svg("text", { x: 2, y: 9 }, top.toFixed(0) + " s"),
               svg("line", { x1: left, x2: W, y1: H - bottom, y2: H - bottom, stroke: "#2c353f" })];
  bars.forEach((c, i) => {
    let acc = 0;
    const x = left + i * slot + 1;
    STAGES.forEach((stage, j) => {
      const v = c.breakdown_s[stage] || 0;
      if (v <= 0) return;
      const rect = svg("rect", { x, width: Math.max(slot - 2, 1), y: y(acc + v),
                                 height: y(acc) - y(acc + v), fill: STAGE_COLOUR[j] });
      rect.append(svg("title", {}, `pellet ${c.n}: ${stage} ${v.toFixed(2)} s of ${c.total_s.toFixed(2)} s`));
      out.push(rect);
      acc += v;
    });
    out.push(svg("text", { x: x + slot / 2 - 3, y: H - 3 }, String(c.n)));
  });
  box.replaceChildren(...out);
  $("legend").replaceChildren(...STAGES.map((stage, j) => {
    const span = document.createElement("span");
    const i = document.createElement("i");
    i.style.background = STAGE_COLOUR[j];
    span.append(i, stage);
    return span;
  }));
}

// -- the tree -------------------------------------------------------------------------------

function drawTree() {
  const root = $("tree");
  if (!s.snapshot || !s.snapshot.tree) {
    root.replaceChildren(Object.assign(document.createElement("li"),
      { className: "muted", textContent: "no tree snapshot yet" }));
    s.treeSig = null;
    return;
  }
  // most snapshots change only what is folded away: redraw only when a shown row changes
  const sig = shown(s.snapshot.tree, "0");
  if (sig === s.treeSig) return;
  s.treeSig = sig;
  root.replaceChildren(node(s.snapshot.tree, "0"));
}

function shown(n, path) {
  const kids = n.children || [];
  let out = `${path}:${n.status}:${n.name}:${n.feedback || ""};`;
  if (kids.length && isOpen(n, path)) kids.forEach((k, i) => { out += shown(k, `${path}/${i}`); });
  return out;
}

function isOpen(n, path) {
  // folded to the running branch unless the user opened or closed it
  if (s.open.has(path)) return s.open.get(path);
  return (n.children || []).some((c) => c.status === "RUNNING");
}

function node(n, path) {
  const li = document.createElement("li");
  const kids = n.children || [];
  const open = kids.length > 0 && isOpen(n, path);
  const row = document.createElement("div");
  row.className = `node ${String(n.status).toLowerCase()}` + (kids.length ? " kids" : "");
  row.dataset.path = path;
  const fold = kids.length ? (open ? "▾" : "▸") : "";
  row.innerHTML = `<span class="fold">${fold}</span><span class="glyph"></span> <span class="name"></span>`;
  row.querySelector(".glyph").textContent = GLYPH[n.status] || "?";
  row.querySelector(".name").textContent = n.name;
  const extra = [];
  if (kids.length && !open) extra.push(Object.assign(document.createElement("span"),
    { className: "hidden", textContent: ` [+${kids.length}]` }));
  if (n.status === "RUNNING" && n.feedback) extra.push(Object.assign(document.createElement("span"),
    { className: "feedback", textContent: ` — ${n.feedback}` }));
  else if (n.status === "FAILURE" && n.feedback) extra.push(Object.assign(document.createElement("span"),
    { className: "feedback", textContent: ` — ${n.feedback}` }));
  row.append(...extra);
  if (kids.length) row.onclick = () => { s.open.set(path, !open); s.treeSig = null; drawTree(); };
  li.append(row);
  if (open) {
    const ul = document.createElement("ul");
    kids.forEach((k, i) => ul.append(node(k, `${path}/${i}`)));
    li.append(ul);
  }
  return li;
}

// -- events ---------------------------------------------------------------------------------

const short = (_k, v) => (typeof v === "number" && !Number.isInteger(v) ? +v.toFixed(3) : v);

function summary(e) {
  const skip = new Set(["stamp", "sim_time", "kind", "plan", "pellets", "tracks", "breakdown_s"]);
  if (e.kind === "error") return `${e.stage || ""}: ${e.code || ""} ${e.message || ""}`;
  if (e.kind === "retry") return `${e.attempt}/${e.of} after ${e.stage}: ${e.code} ${e.message || ""}`;
  if (e.kind === "perceived") return `${(e.pellets || []).length} pellets${e.kept ? " (kept look)" : ""}`;
  const rest = Object.entries(e).filter(([k]) => !skip.has(k))
    .map(([k, v]) => `${k}=${typeof v === "object" ? JSON.stringify(v, short) : short(k, v)}`)
    .join(" ");
  return rest.length > 160 ? rest.slice(0, 157) + "…" : rest;
}

function addEvents(events) {
  const list = $("events");
  for (const e of events) {
    const li = document.createElement("li");
    li.className = "ev kind-" + String(e.kind).replace(".", "-") +
      (BAD_EVENTS.has(e.kind) ? " bad" : WARN_EVENTS.has(e.kind) ? " warn" : "");
    const t = typeof e.sim_time === "number" ? e.sim_time.toFixed(1) + " s" : "";
    li.innerHTML = `<span class="t"></span><span class="k"></span><span class="d"></span>`;
    li.querySelector(".t").textContent = t;
    li.querySelector(".k").textContent = e.kind;
    li.querySelector(".d").textContent = summary(e);
    list.prepend(li);
  }
  while (list.children.length > EVENTS_SHOWN) list.lastChild.remove();
}

// -- the frame ------------------------------------------------------------------------------

function kind() {
  const want = document.querySelector("input[name=kind]:checked").value;
  return s.images[want] ? want : Object.keys(s.images)[0];
}

function drawFrame() {
  const k = kind();
  if (!k || s.loading) return;
  const info = s.images[k];
  const key = `${k}:${info.version}`;
  if (s.shownImage === key) return;
  s.loading = true;
  const cell = s.cell;
  const img = new Image();  // loaded aside, then swapped: no flicker, one request at a time
  img.onload = img.onerror = () => {
    if (s.cell !== cell) return;
    s.loading = false;
    if (img.naturalWidth) {
      $("frame").src = img.src;
      s.shownImage = key;
      $("frame").dataset.version = key;
      $("frame-none").hidden = true;
      $("frame-caption").textContent = `${k === "overlay" ? "perception overlay" : "camera"}` +
        (info.frame_id != null ? ` of frame ${info.frame_id}` : "");
    }
    drawFrame();  // a newer one may have come meanwhile
  };
  img.src = `/api/cell/${encodeURIComponent(cell)}/image/${k}?v=${info.version}`;
}

// -- wiring ---------------------------------------------------------------------------------

$("estop").onclick = () => post("estop", { engaged: true });  // at once, no question
$("release").onclick = () => { $("confirm-cell").textContent = s.cell; $("confirm").showModal(); };
$("confirm-cancel").onclick = () => $("confirm").close();
$("confirm-release").onclick = () => { $("confirm").close(); post("release", { confirm: true }); };
$("cell").onchange = (e) => { chosen = e.target.value; connect(); };
for (const r of document.querySelectorAll("input[name=kind]")) {
  r.onchange = () => { s.shownImage = null; drawFrame(); };
}
drawCycles();
connect();
