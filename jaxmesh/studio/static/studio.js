// jaxmesh studio: the page. It sends requests over one websocket and draws what the server answers; the
// server runs every edit as JAX dynamics (see jaxmesh/studio/session.py). Plain JavaScript, no build step.
import { View, springsOfKind } from "./view.js";

const $ = (id) => document.getElementById(id);
const DEF_KIND = { S: 0, B: 1, TL: 2, TR: 3 };
const S = (window.studio = {
  ready: false, state: null, errors: [], frames: 0, lastFit: null, lastExport: null, exports: 0, progress: [],
  stats: { dragUpdates: 0, dragSeconds: 0, rate: 0, drags: [] },
});

// ---------------------------------------------------------------- websocket with one request per lane in flight
let ws, nextId = 1;
const lanes = {};   // lane -> {id, pending}
const byId = {};    // id -> lane
function connect() {
  ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
  ws.onclose = () => { status("disconnected from the studio server; restart 'jaxmesh studio' and reload"); S.ready = false; };
}
// Requests of one lane coalesce (only the latest pending one is sent); lane null: every request is sent.
function request(type, payload = {}, lane = null) {
  if (lane === null) lane = `once:${nextId}`;
  const l = (lanes[lane] = lanes[lane] || { id: null, pending: null });
  const msg = { type, ...payload };
  if (l.id !== null) { l.pending = msg; return; }
  send(lane, msg);
}
function send(lane, msg) {
  const id = nextId++;
  lanes[lane].id = id;
  byId[id] = lane;
  ws.send(JSON.stringify({ ...msg, id }));
}
function settled(re) {
  const lane = byId[re];
  if (lane === undefined) return;
  delete byId[re];
  const l = lanes[lane];
  l.id = null;
  if (l.pending) { const m = l.pending; l.pending = null; send(lane, m); }
  else if (lane.startsWith("once:")) delete lanes[lane];
}
const busy = (lane) => lanes[lane] && lanes[lane].id !== null;
S.idle = () => Object.values(lanes).every((l) => l.id === null && !l.pending);  // every request answered

// ---------------------------------------------------------------- messages
function onMessage(m) {
  if (m.type === "state") applyState(m);
  else if (m.type === "frame") applyFrame(m);
  else if (m.type === "progress") { S.progress.push(m.text); $("fit-progress").textContent = m.text; }
  else if (m.type === "region") view.setRegion(m.region);
  else if (m.type === "sliders") showSliderValues(m.key, m.values);
  else if (m.type === "confirm") confirmDialog(m);
  else if (m.type === "error") {
    if (m.request === "drag" || m.request === "drag_start") dragging = false;  // stop sending a failed drag
    showError(m.message);
  }
  if (m.re !== undefined && m.re !== null) settled(m.re);
}

let topoVersion = -1, opened = null;
function applyState(st) {
  const first = !S.state;
  S.state = st;
  const doc = st.doc;
  if (st.version !== topoVersion) {
    topoVersion = st.version;
    view.setDocument(doc, st.topology);
    opened = st.measures;
    view.setPositions(st.x);
    view.fitView();
    buildLegend(st.topology);
    buildModes(st);
    buildCohort(st);
    resetOperator(false);
  } else view.setPositions(st.x);
  $("doc-title").textContent = doc.title;
  $("doc-title").title = doc.image_path;
  $("doc-kind").textContent = doc.kind === "result" ? "correcting a result" : "new fit";
  $("export").textContent = doc.kind === "result" ? "Save correction" : "Export";
  $("dest").textContent = `${doc.suffix ? "corrections" : "export"} to ${doc.dest}${doc.suffix ? " (*" + doc.suffix + " files)" : ""}`;
  $("dest").title = doc.outputs.join(", ");
  showMeasures(st.measures, st.model);
  showMorphometry(st.morphometry);
  showHistory(st.history);
  showFeasibility(st.model);
  if (st.sliders) showSliderValues(st.sliders.key, st.sliders.values);
  else if (st.model && currentKey()) request("sliders", { key: currentKey() }, "sliders");
  if (st.region !== undefined) view.setRegion(st.region);
  if (st.history.group !== "op" && !busy("op")) resetOperator(true);
  const p = st.physics;
  $("physics").textContent = `jm.simulate (eq. 4) on the server: dt ${p.dt.toFixed(3)}, kv ${p.kv}, ` +
    `mouse k ${p.mouse_k}, ${p.steps_per_update} steps/update`;
  if (st.fit) { S.lastFit = st.fit; $("fit-progress").textContent = `fit: ${st.fit.method}, ${st.fit.seconds.toFixed(2)} s, ` +
    `${st.fit.stages.length} stages (${st.fit.stages.map((s) => s.stage).join(", ")})`; setFitting(false); }
  if (st.exported) { S.lastExport = st.exported; S.exports++; info(`wrote ${st.exported.files.length} files to ${st.exported.dest}`); }
  if (first) { status(`ready: ${doc.image_path}`); }
  S.ready = true;
}

function applyFrame(f) {
  S.frames++;
  view.setPositions(f.x);
  showMeasures(f.measures, S.state && S.state.model);
  if (f.phase === "drag") {
    const d = S.stats.drag;
    if (d) { d.updates++; d.last = performance.now(); }
    if (dragging) request("drag", { point: target }, "drag");  // the next update as soon as this one is in
  } else if (f.phase === "settle") status(`settling: largest speed ${f.speed.toFixed(3)} px/time`);
}

// ---------------------------------------------------------------- dragging (sec. 3.1)
let target = null, dragging = false;
const view = new View($("view"), {
  grab(node, point) {
    dragging = true; target = point;
    S.stats.drag = { node, updates: 0, t0: performance.now(), last: performance.now() };
    request("drag_start", { node, reach: +$("reach").value }, "drag");
    requestAnimationFrame(pump);
  },
  move(point) { target = point; },
  release() {
    dragging = false;
    const d = S.stats.drag;
    if (d && d.updates > 1) {
      const sec = (d.last - d.t0) / 1000;
      S.stats.dragUpdates += d.updates; S.stats.dragSeconds += sec;
      S.stats.rate = S.stats.dragUpdates / S.stats.dragSeconds;
      S.stats.drags.push({ updates: d.updates, seconds: sec, rate: d.updates / sec });
      $("rate").textContent = `drag: ${(d.updates / sec).toFixed(1)} updates/s`;
      $("rate").title = `${d.updates} mesh updates in ${sec.toFixed(2)} s`;
    }
    if (lanes.drag) lanes.drag.pending = null;
    const plastic = document.querySelector("input[name=release]:checked").value === "plastic";
    request("release", { plastic });
  },
});
$("reach").addEventListener("input", () => ($("reach-v").textContent = `${$("reach").value} px`));
$("reach-v").textContent = `${$("reach").value} px`;
function pump() {
  if (!dragging) return;
  if (!busy("drag")) request("drag", { point: target }, "drag");
  requestAnimationFrame(pump);
}

// ---------------------------------------------------------------- measures and the thickness profile
function fmt(v, unit) { return `${v.toFixed(unit === "px²" || unit === "mm²" ? 0 : 1)} ${unit}`; }
function delta(v, v0) {
  if (!v0) return "";
  const d = (100 * (v - v0)) / v0;
  return Math.abs(d) < 0.05 ? "" : `${d > 0 ? "+" : ""}${d.toFixed(1)}%`;
}
function showMorphometry(g) {
  const el = $("subdivisions");
  if (!g) { el.textContent = ""; return; }
  if (g.error) { el.textContent = `not measurable: ${g.error}`; return; }
  const w = g.subdivisions.witelson.map((v) => v.toFixed(0)).join(" / ");
  el.textContent = `Witelson W1-W5: ${w} mm²; length ${g.length_mm.toFixed(1)} mm, ` +
    `thickness ${g.thickness_min_mm.toFixed(1)}-${g.thickness_max_mm.toFixed(1)} mm`;
}
function showMeasures(m, model) {
  const mm = m.pixel_mm !== undefined;
  const rows = [["m-area", mm ? m.area_mm2 : m.area_px2, mm ? "mm²" : "px²", "area_px2"],
    ["m-length", mm ? m.medial_length_mm : m.medial_length_px, mm ? "mm" : "px", "medial_length_px"],
    ["m-thick", mm ? m.thickness_mean_mm : m.thickness_mean_px, mm ? "mm" : "px", "thickness_mean_px"]];
  for (const [id, v, unit, key] of rows) {
    $(id).textContent = fmt(v, unit);
    $(id + "-d").textContent = opened ? delta(m[key], opened[key]) : "";
  }
  $("measure-note").textContent = mm ? `${m.pixel_mm} mm/px; change since opened` : "pixels; change since opened";
  const t = m.thickness_px, band = model && model.band;
  let hi = Math.max(...t);
  if (band) hi = Math.max(hi, ...band.high);
  hi = hi * 1.1 || 1;
  const X = (i) => (360 * i) / Math.max(t.length - 1, 1), Y = (v) => 84 - (84 * v) / hi;
  const line = (vals) => vals.map((v, i) => `${i ? "L" : "M"}${X(i).toFixed(1)},${Y(v).toFixed(1)}`).join("");
  $("profile-line").setAttribute("d", line(t));
  if (band) {
    const up = band.high.map((v, i) => `${i ? "L" : "M"}${X(i).toFixed(1)},${Y(v).toFixed(1)}`).join("");
    const dn = band.low.map((v, i) => [i, v]).reverse().map(([i, v]) => `L${X(i).toFixed(1)},${Y(Math.max(v, 0)).toFixed(1)}`).join("");
    $("band").setAttribute("d", up + dn + "Z");
    $("band-mean").setAttribute("d", line(band.mean));
    $("profile-note").textContent = `thickness, 0-${hi.toFixed(0)} px; green: model ± 2 sd`;
  } else {
    $("band").setAttribute("d", ""); $("band-mean").setAttribute("d", "");
    $("profile-note").textContent = `thickness, 0-${hi.toFixed(0)} px`;
  }
}

function buildLegend(topo) {
  $("legend").replaceChildren(...Object.entries(topo.colors).map(([k, c]) => {
    const s = document.createElement("span");
    s.innerHTML = `<i style="background:${c}"></i>${topo.kind_names[k]}`;
    return s;
  }));
}

// ---------------------------------------------------------------- operators (sec. 3.2)
const opInputs = ["op-at", "op-radius", "op-amp", "op-angle", "op-factor"];
const opName = () => document.querySelector("input[name=op]:checked").value;
function opParams() {
  return { op: opName(), at: +$("op-at").value, radius: +$("op-radius").value,
    amplitude: 2 ** +$("op-amp").value, angle: +$("op-angle").value, factor: Math.exp(+$("op-factor").value) };
}
function showOpValues() {
  const p = opParams();
  $("op-at-v").textContent = `${(100 * p.at).toFixed(0)}% of axis`;
  $("op-radius-v").textContent = `${p.radius.toFixed(0)} px`;
  $("op-amp-v").textContent = `K = ${p.amplitude.toFixed(3)}`;
  $("op-angle-v").textContent = `${p.angle.toFixed(0)}° to axis`;
  $("op-factor-v").textContent = `× ${p.factor.toFixed(3)}`;
  const name = opName();
  document.querySelectorAll(".region-only").forEach((e) => (e.hidden = name === "scale"));
  document.querySelectorAll(".angle-only").forEach((e) => (e.hidden = !(name === "stretch" || name === "taper")));
  document.querySelectorAll(".scale-only").forEach((e) => (e.hidden = name !== "scale"));
  $("op-note").textContent = { bulge: "eq. 5, radial", stretch: "eq. 5, along the angle", local_scale: "eq. 6",
    bend: "eq. 7-8", taper: "eq. 9-10", scale: "sec. 3.3, r = S r" }[name];
}
function neutral(p) { return p.op === "scale" ? Math.abs(p.factor - 1) < 1e-9 : Math.abs(p.amplitude - 1) < 1e-9; }
function sendOperator() {
  showOpValues();
  const p = opParams();
  if (neutral(p) && !(S.state && S.state.history.group === "op")) {
    if (p.op === "scale") view.setRegion(null); else request("region", { params: p }, "region");
    return;
  }
  request("operator", { params: p }, "op");
}
function resetOperator(keepRegion) {
  $("op-amp").value = 0; $("op-factor").value = 0;
  showOpValues();
  if (!keepRegion) view.setRegion(null);
}
for (const id of opInputs) $(id).addEventListener("input", sendOperator);
document.querySelectorAll("input[name=op]").forEach((r) => r.addEventListener("change", () => {
  request("apply"); resetOperator(false); sendOperator();
}));
$("op-apply").addEventListener("click", applyOperator);
function applyOperator() { request("apply"); resetOperator(true); }

// ---------------------------------------------------------------- modes (sec. 3.4)
let catalogue = [];
function buildModes(st) {
  const on = !!st.model;
  $("modes-on").hidden = !on;
  $("modes-off").textContent = on ? "" : (st.model_error ? `shape model not usable here: ${st.model_error}` :
    "no shape model: start the studio with --model MODEL (from 'jaxmesh train') for the mode sliders");
  $("modes-off").classList.toggle("error", !!st.model_error);
  $("fit-model-wrap").hidden = !on;
  if (!on) return;
  catalogue = st.model.catalogue;
  $("mode-level").replaceChildren(...catalogue.map((l) => new Option(String(l.level), String(l.level))));
  fillRegions();
}
function fillRegions() {
  const level = catalogue.find((l) => String(l.level) === $("mode-level").value) || catalogue[0];
  $("mode-region").replaceChildren(...level.regions.map((r, i) => new Option(r.name, String(i))));
  buildSliders();
}
function currentRegion() {
  const level = catalogue.find((l) => String(l.level) === $("mode-level").value);
  return level && level.regions[+$("mode-region").value];
}
function currentKey() { const r = currentRegion(); return r ? r.key : null; }
function buildSliders() {
  const r = currentRegion();
  const box = $("mode-sliders");
  box.replaceChildren();
  if (!r) return;
  r.modes.forEach((m, j) => {
    const div = document.createElement("div");
    div.className = "slider";
    div.innerHTML = `<label for="mode-${j}" title="sd ${m.sigma.toExponential(2)}, explains ${(100 * m.explained).toFixed(0)}%">` +
      `mode ${j + 1}</label><input id="mode-${j}" data-mode="${j}" type="range" min="-3" max="3" step="0.05" value="0">` +
      `<output id="mode-${j}-v"></output>`;
    box.appendChild(div);
    div.querySelector("input").addEventListener("input", (e) => {
      const v = +e.target.value;
      $(`mode-${j}-v`).textContent = `${v >= 0 ? "+" : ""}${v.toFixed(2)} sd`;
      div.classList.remove("beyond");
      request("mode", { key: r.key, index: j, value: v }, `mode:${r.key}:${j}`);
    });
  });
  const kind = DEF_KIND[r.key[0]];
  const ofKind = springsOfKind(S.state.topology, kind);
  view.highlight(ofKind.slice(r.key[1], r.key[1] + r.key[2]));
  if (S.state) request("sliders", { key: r.key }, "sliders");
}
function showSliderValues(key, values) {
  if (!key || JSON.stringify(key) !== JSON.stringify(currentKey())) return;
  values.forEach((v, j) => {
    const input = $(`mode-${j}`);
    if (!input || busy(`mode:${key}:${j}`)) return;
    input.value = Math.max(-3, Math.min(3, v));
    const beyond = Math.abs(v) > 3.0001;
    input.parentElement.classList.toggle("beyond", beyond);
    $(`mode-${j}-v`).textContent = `${v >= 0 ? "+" : ""}${v.toFixed(2)} sd${beyond ? " (past 3)" : ""}`;
  });
}
function showFeasibility(model) {
  if (!model) return;
  const f = model.feasibility;
  const box = $("feasibility");
  box.classList.toggle("warn", f.warn);
  box.textContent = `Mahalanobis D = ${f.d.toFixed(2)} ${f.warn ? ">" : "≤"} ${f.bound.toFixed(2)} (3-sd bound, level 0, ` +
    `${f.k} modes): ${f.warn ? "past the bound" : "feasible"}`;
  $("feasibility-levels").textContent = f.levels.slice(1).map((l) =>
    `level ${l.level}: D ${l.d.toFixed(1)} / ${l.bound.toFixed(1)}${l.warn ? " (past)" : ""}`).join(" · ");
}
$("mode-level").addEventListener("change", fillRegions);
$("mode-region").addEventListener("change", buildSliders);

// ---------------------------------------------------------------- history, fit, export, cohort
function showHistory(h) {
  $("undo").disabled = h.index === 0;
  $("redo").disabled = h.index === h.length - 1;
  const ol = $("history");
  ol.replaceChildren(...h.edits.map((e, i) => {
    const li = document.createElement("li");
    li.textContent = e;
    li.className = i === h.index ? "current" : i > h.index ? "future" : "";
    return li;
  }));
  const cur = ol.children[h.index];
  if (cur) cur.scrollIntoView({ block: "nearest" });
}
function undo() { request("undo"); }
function redo() { request("redo"); }
function setFitting(on) { $("fit").disabled = on; }
function fit() {
  if ($("fit").disabled) return;
  setFitting(true);
  $("fit-progress").textContent = "fitting...";
  request("fit", { use_model: $("fit-model").checked });
}
function exportNow(overwrite = false) { request("export", { overwrite }); }
$("undo").addEventListener("click", undo);
$("redo").addEventListener("click", redo);
$("fit").addEventListener("click", fit);
$("export").addEventListener("click", () => exportNow(false));

let pendingConfirm = null;
function confirmDialog(m) {
  pendingConfirm = m;
  $("dialog-text").textContent = `${m.message}. Replace them with the current shape?`;
  $("dialog").hidden = false;
  $("dialog-ok").focus();
}
$("dialog-ok").addEventListener("click", () => { $("dialog").hidden = true; if (pendingConfirm) exportNow(true); pendingConfirm = null; });
$("dialog-cancel").addEventListener("click", () => { $("dialog").hidden = true; pendingConfirm = null; info("nothing was written"); });

function buildCohort(st) {
  const subs = st.cohort || [];
  $("cohort").hidden = !subs.length;
  if (!subs.length) return;
  $("subject-select").replaceChildren(...subs.map((s, i) => {
    const flags = s.flags.length ? ` ⚑${s.flags.length}` : "";
    const conf = s.confidence === null ? "" : ` ${s.confidence.toFixed(2)}`;
    const o = new Option(`${i + 1}. ${s.subject}${flags}${conf}${s.corrected ? " ✓" : ""}${s.openable ? "" : " (" + (s.error || s.status) + ")"}`, s.subject);
    o.disabled = !s.openable;
    return o;
  }));
  $("subject-select").value = st.doc.subject || "";
}
function openSubject(name) {
  if (!name || name === S.state.doc.subject) return;
  if (S.state.history.index > 0 && !window.confirm("This subject has edits that are not saved. Open another one?")) {
    $("subject-select").value = S.state.doc.subject; return;
  }
  status(`opening ${name}...`);
  request("open", { subject: name });
}
function stepSubject(d) {
  const subs = (S.state.cohort || []).filter((s) => s.openable);
  const i = subs.findIndex((s) => s.subject === S.state.doc.subject);
  const next = subs[i + d];
  if (next) openSubject(next.subject);
}
$("subject-select").addEventListener("change", (e) => openSubject(e.target.value));
$("prev-subject").addEventListener("click", () => stepSubject(-1));
$("next-subject").addEventListener("click", () => stepSubject(1));

// ---------------------------------------------------------------- messages to the user
function status(text) { $("status").textContent = text; }
function showError(text) {
  S.errors.push(text);
  setFitting(false);
  $("banner").classList.remove("info");
  $("banner-text").textContent = text;
  $("banner").hidden = false;
  status("error: " + text);
}
function info(text) {
  $("banner").classList.add("info");
  $("banner-text").textContent = text;
  $("banner").hidden = false;
  status(text);
}
$("banner-close").addEventListener("click", () => ($("banner").hidden = true));
window.studioOpen = (path) => request("open", { path });  // for scripts: open a file inside the roots

// ---------------------------------------------------------------- keyboard
const OPKEYS = { b: "bulge", s: "stretch", l: "local_scale", d: "bend", t: "taper", g: "scale" };
function chooseOp(name) {
  const r = document.querySelector(`input[name=op][value=${name}]`);
  if (!r.checked) { r.checked = true; r.dispatchEvent(new Event("change")); }
}
function nudge(d) {
  const id = opName() === "scale" ? "op-factor" : "op-amp";
  const e = $(id);
  e.value = +e.value + d * (+e.step * 5);
  e.dispatchEvent(new Event("input"));
}
document.addEventListener("keydown", (e) => {
  const tag = (e.target.tagName || "").toLowerCase();
  if (tag === "select" || (tag === "input" && e.target.type === "text")) return;
  const ctrl = e.ctrlKey || e.metaKey;
  const k = e.key;
  if (!$("help").hidden || !$("dialog").hidden) {
    if (k === "Escape") { $("help").hidden = true; $("dialog-cancel").click(); }
    return;
  }
  let done = true;
  if (ctrl && (k === "z" || k === "Z")) (e.shiftKey ? redo : undo)();
  else if (ctrl && k === "y") redo();
  else if (ctrl && k === "s") exportNow(false);
  else if (ctrl || e.altKey) done = false;
  else if (k === "u") undo();
  else if (k === "r") redo();
  else if (k === "f") fit();
  else if (k === "e") exportNow(false);
  else if (k === "a" || k === "Enter") applyOperator();
  else if (OPKEYS[k]) chooseOp(OPKEYS[k]);
  else if (k === "[") nudge(-1);
  else if (k === "]") nudge(1);
  else if (k === "n") stepSubject(1);
  else if (k === "p") stepSubject(-1);
  else if (k === "v") view.fitView();
  else if (k === "+" || k === "=") view.zoom(0.8);
  else if (k === "-") view.zoom(1.25);
  else if (k === "?" || k === "h") $("help").hidden = false;
  else if (k === "Escape") $("banner").hidden = true;
  else done = false;
  if (done) e.preventDefault();
});
$("help-button").addEventListener("click", () => ($("help").hidden = false));
$("help-close").addEventListener("click", () => ($("help").hidden = true));
$("view").addEventListener("contextmenu", (e) => e.preventDefault());

showOpValues();
connect();
