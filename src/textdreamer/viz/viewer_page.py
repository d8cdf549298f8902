"""The episode viewer's page (:mod:`textdreamer.viz.viewer`): HTML skeleton, style and script, all inline.

The script reads the episodes' JSON from ``<script id="data">`` and draws, for the decision chosen by
the step slider (or the arrow keys): the house map with the ground truth, the agent's path so far, the
agent (``#agent``, ``data-vp``: its viewpoint) and the scored actions; the instruction with the state
brain's current part marked; the action scores; the brains' texts beside their labels (``#details``);
the SGCA attention of one layer. ``#episode=K&step=T`` in the URL opens that decision. No external
resource is loaded.
"""

PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>__TITLE__</title>
<style>__STYLE__</style>
</head>
<body>
<header>
  <h1 id="title"></h1>
  <label>episode <select id="episode"></select></label>
  <span id="metrics"></span>
</header>
<p id="instruction"></p>
<div id="controls">
  <button id="prev" title="previous decision (left arrow)">&#9664;</button>
  <input type="range" id="step" min="0" max="0" value="0" aria-label="decision step">
  <button id="next" title="next decision (right arrow)">&#9654;</button>
  <span id="step-label"></span>
</div>
<main>
  <section id="map-box">
    <svg id="map" role="img" aria-label="house graph"></svg>
    <div id="legend"></div>
  </section>
  <section id="side">
    <h2 id="decision"></h2>
    <p>P(STOP) <span id="stop-prob"></span></p>
    <table id="actions"><thead><tr><th>action</th><th colspan="2">policy score (probability)</th></tr></thead>
      <tbody></tbody></table>
    <table id="details"><tbody></tbody></table>
    <h3 id="attention-title">SGCA attention</h3>
    <div id="layers"></div>
    <div id="attention-box"><svg id="attention" role="img" aria-label="SGCA attention"></svg></div>
  </section>
</main>
<script id="data" type="application/json">__DATA__</script>
<script>__SCRIPT__</script>
</body>
</html>
"""

STYLE = """
body { font: 13px/1.4 system-ui, sans-serif; margin: 12px 16px; color: #222; }
header { display: flex; gap: 16px; align-items: baseline; flex-wrap: wrap; }
h1 { font-size: 16px; margin: 0; } h2 { font-size: 14px; margin: 0 0 4px; } h3 { font-size: 13px; margin: 10px 0 4px; }
#metrics { color: #555; }
#instruction { max-width: 1100px; font-size: 14px; background: #f6f6f6; padding: 6px 8px; border-radius: 4px; }
mark.brain { background: #ffe680; } .label { text-decoration: underline 2px #2ca02c; }
#controls { display: flex; gap: 8px; align-items: center; margin: 6px 0; }
#step { width: 360px; }
main { display: flex; gap: 18px; align-items: flex-start; }
#map-box { overflow: auto; max-width: 58vw; }
#side { flex: 1; min-width: 360px; }
table { border-collapse: collapse; margin: 4px 0; width: 100%; }
td, th { padding: 2px 6px; text-align: left; vertical-align: top; border-bottom: 1px solid #eee; }
#details { table-layout: fixed; } #details td.what { white-space: nowrap; color: #555; width: 8.5em; }
#details td.text, #actions td { overflow-wrap: anywhere; }
tr.chosen td { font-weight: bold; }
.bar { height: 9px; background: #1f5fbf; display: inline-block; }
#legend span { margin-right: 12px; white-space: nowrap; }
#legend i { display: inline-block; width: 18px; height: 6px; margin-right: 4px; vertical-align: middle; }
#layers button { margin-right: 4px; } #layers button.on { font-weight: bold; }
#attention-box { overflow: auto; max-width: 40vw; }
svg text { font: 10px system-ui, sans-serif; }
"""

SCRIPT = r"""
"use strict";
const DATA = JSON.parse(document.getElementById("data").textContent);
const C = DATA.colours, NS = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);
let ep = null, cur = 0, layer = 0;

function svg(tag, attrs, parent, text) {
  const e = document.createElementNS(NS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}
function html(tag, parent, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (cls) e.className = cls;
  if (parent) parent.appendChild(e);
  return e;
}
function pathLines(parent, idx, attrs) {
  const nodes = ep.house.nodes;
  for (let k = 1; k < idx.length; k++) {
    const a = nodes[idx[k - 1]], b = nodes[idx[k]];
    if (a.floor === b.floor) svg("line", Object.assign({x1: a.x, y1: a.y, x2: b.x, y2: b.y}, attrs), parent);
  }
}

function drawHouse() {
  const map = $("map"), hs = ep.house, nodes = hs.nodes;
  map.innerHTML = "";
  const last = hs.panels[hs.panels.length - 1];
  map.setAttribute("width", last.x + last.w);
  map.setAttribute("height", hs.height + 18);
  const defs = svg("defs", {}, map);
  const m = svg("marker", {id: "arrow", viewBox: "0 0 10 10", refX: 9, refY: 5, markerWidth: 6, markerHeight: 6,
    orient: "auto-start-reverse"}, defs);
  svg("path", {d: "M0,0 L10,5 L0,10 z", fill: C.agent}, m);
  const g = svg("g", {transform: "translate(0,18)"}, map);
  for (const p of hs.panels) {
    svg("rect", {x: p.x, y: 0, width: p.w, height: p.h, fill: "#fafafa", stroke: "#ddd"}, g);
    svg("text", {x: p.x + 4, y: -5}, g, p.title);
  }
  for (const [i, j] of hs.edges) {
    svg("line", {x1: nodes[i].x, y1: nodes[i].y, x2: nodes[j].x, y2: nodes[j].y, stroke: "#bbb", "stroke-width": 1}, g);
  }
  if (ep.has_goal) {
    pathLines(g, ep.gt, {stroke: C.gt, "stroke-width": 7, "stroke-opacity": 0.45, "stroke-linecap": "round"});
  }
  for (const n of nodes) {
    const c = svg("circle", {cx: n.x, cy: n.y, r: 4.5, fill: n.colour, stroke: "#666", "stroke-width": 0.6}, g);
    svg("title", {}, c, n.name);
  }
  for (const r of hs.rooms) svg("text", {x: r.x, y: r.y, "text-anchor": "middle", fill: "#444"}, g, r.name);
  const start = nodes[ep.gt[0]];
  svg("circle", {cx: start.x, cy: start.y, r: 8, fill: "none", stroke: C.gt, "stroke-width": 2.5}, g);
  svg("line", {x1: start.x, y1: start.y, x2: start.x + 16 * Math.sin(ep.heading), y2: start.y - 16 * Math.cos(ep.heading),
    stroke: "#000", "stroke-width": 1.2}, g);
  if (ep.has_goal) {
    const goal = nodes[ep.gt[ep.gt.length - 1]];
    svg("circle", {cx: goal.x, cy: goal.y, r: 7, fill: C.goal, stroke: "#000"}, g);
    svg("circle", {cx: goal.x, cy: goal.y, r: 3 * hs.panels[goal.floor].scale, fill: "none", stroke: C.goal,
      "stroke-dasharray": "3 3"}, g);
  }
  svg("g", {id: "dynamic"}, g);
  const legend = $("legend");
  legend.innerHTML = "";
  const items = [[C.agent, "agent's path"], ["#f28e2b", "scored actions (ring: probability)"]];
  if (ep.has_goal) items.unshift([C.gt, "ground truth (green ring: start)"], [C.goal, "goal (dashed: 3 m)"]);
  for (const [col, what] of items) {
    const s = html("span", legend);
    html("i", s).style.background = col;
    s.appendChild(document.createTextNode(what));
  }
}

function drawStep() {
  const s = ep.steps[cur], nodes = ep.house.nodes, dyn = $("dynamic");
  dyn.innerHTML = "";
  const last = cur === ep.steps.length - 1;
  const upto = last ? ep.agent.length : s.path_index + 1;
  pathLines(dyn, ep.agent.slice(0, upto), {stroke: C.agent, "stroke-width": 2, "marker-end": "url(#arrow)"});
  for (const a of s.actions) {
    if (a.node === null) continue;
    const n = nodes[a.node];
    const c = svg("circle", {cx: n.x, cy: n.y, r: 6 + 14 * a.p, fill: "none", stroke: "#f28e2b",
      "stroke-width": a.chosen ? 3 : 1.5, class: "action"}, dyn);
    svg("title", {}, c, a.name + ": " + a.p.toFixed(3));
  }
  const at = nodes[s.node];
  const agent = svg("circle", {id: "agent", cx: at.x, cy: at.y, r: 6, fill: C.agent, stroke: "#000",
    "data-vp": at.id, "data-step": s.t}, dyn);
  svg("title", {}, agent, "agent at " + s.name);
  svg("text", {x: at.x + 9, y: at.y + 16, "font-weight": "bold", fill: C.agent}, dyn, s.name);
  if (last) {
    const e = nodes[ep.end];
    svg("text", {x: e.x, y: e.y + 4, "text-anchor": "middle", "font-size": 14, "font-weight": "bold"}, dyn, "\u2715");
  }
  $("step").value = cur;
  $("step-label").textContent = "decision " + cur + " of 0.." + (ep.steps.length - 1);
  const hops = s.hops > 1 ? " (" + s.hops + " hops)" : "";
  $("decision").textContent = "step " + s.t + ": at " + s.name + " \u2192 " + s.choice_name + hops;
  $("stop-prob").textContent = s.stop_prob.toFixed(3);
  drawInstruction(s);
  drawActions(s);
  drawDetails(s);
  drawAttention(s);
}

function drawInstruction(s) {
  const text = ep.instruction, box = $("instruction");
  box.innerHTML = "";
  const cuts = new Set([0, text.length]);
  for (const span of [s.now, s.now_label]) if (span) { cuts.add(span[0]); cuts.add(span[1]); }
  const at = [...cuts].sort((a, b) => a - b);
  const inside = (span, a) => span && span[0] <= a && a < span[1];
  for (let k = 1; k < at.length; k++) {
    const a = at[k - 1], piece = text.slice(a, at[k]);
    const e = html(inside(s.now, a) ? "mark" : "span", box, piece);
    if (inside(s.now, a)) { e.className = "brain"; e.title = "the state brain's current part"; }
    if (inside(s.now_label, a)) { e.classList.add("label"); e.title = (e.title ? e.title + "; " : "") + "the state label's"; }
  }
  const note = s.now ? "" : (ep.brains === "none" ? "" : "  (the state text names no part of the instruction)");
  if (note) html("span", box, note, "note");
}

function drawActions(s) {
  const body = $("actions").tBodies[0];
  body.innerHTML = "";
  for (const a of s.actions) {
    const tr = html("tr", body, undefined, a.chosen || (a.node === null && s.choice_name === "STOP") ? "chosen" : "");
    html("td", tr, a.name);
    html("td", tr, a.p.toFixed(3));
    const bar = html("span", html("td", tr), undefined, "bar");
    bar.style.width = Math.round(120 * a.p) + "px";
  }
}

function drawDetails(s) {
  const body = $("details").tBodies[0];
  body.innerHTML = "";
  for (const [what, text] of s.details) {
    const tr = html("tr", body, undefined, "detail");
    html("td", tr, what, "what");
    html("td", tr, text, "text");
  }
}

function viridis(v) {
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const x = Math.max(0, Math.min(1, v)) * (stops.length - 1), i = Math.min(stops.length - 2, Math.floor(x)), f = x - i;
  const c = stops[i].map((a, k) => Math.round(a + f * (stops[i + 1][k] - a)));
  return "rgb(" + c.join(",") + ")";
}

function drawAttention(s) {
  const box = $("attention"), layers = $("layers"), att = s.attention;
  box.innerHTML = "";
  layers.innerHTML = "";
  if (!att) {
    $("attention-title").textContent = "SGCA attention: none at this step (no SGCA in this policy)";
    box.setAttribute("width", 0); box.setAttribute("height", 0);
    return;
  }
  layer = Math.min(layer, att.layers.length - 1);
  att.layers.forEach((_, k) => {
    const b = html("button", layers, "layer " + (k + 1), k === layer ? "on" : "");
    b.addEventListener("click", () => { layer = k; drawAttention(s); });
  });
  $("attention-title").textContent = "SGCA attention, layer " + (layer + 1) + ": " + att.row_kind + " tokens (rows) over "
    + att.col_kind + " tokens (columns); max row difference " + att.row_difference[layer].toFixed(3);
  const a = att.layers[layer], cell = 9, top = 8;
  const left = 10 + 6 * Math.max(4, ...att.rows.map((r) => r.length));
  const longest = Math.max(10, ...att.cols.map((c) => c.length));
  const bottom = Math.min(200, 6 * longest);
  box.setAttribute("width", left + cell * att.cols.length + 10);
  box.setAttribute("height", top + cell * att.rows.length + bottom);
  const max = Math.max(1e-9, ...a.map((r) => Math.max(...r)));
  a.forEach((row, i) => {
    svg("text", {x: left - 4, y: top + cell * i + cell - 1, "text-anchor": "end"}, box, att.rows[i]);
    row.forEach((v, j) => {
      const r = svg("rect", {x: left + cell * j, y: top + cell * i, width: cell, height: cell, fill: viridis(v / max)}, box);
      svg("title", {}, r, att.rows[i] + " \u2192 " + att.cols[j] + ": " + v.toFixed(4));
    });
  });
  att.cols.forEach((c, j) => {
    const x = left + cell * j + cell - 2, y = top + cell * att.rows.length + 4;
    svg("text", {x: x, y: y, transform: "rotate(90 " + x + " " + y + ")"}, box, c.length > 32 ? c.slice(0, 31) + "\u2026" : c);
  });
}

function show(k) {
  ep = DATA.episodes[k];
  cur = 0;
  $("title").textContent = ep.instr_id + " (" + ep.scan + "), " + ep.title;
  const m = ep.metrics, keys = ["SR", "SPL", "NE", "TL", "nDTW"].filter((x) => x in m);
  $("metrics").textContent = keys.map((x) => x + " " + (x === "NE" || x === "TL" ? m[x].toFixed(2) : (100 * m[x]).toFixed(0))).join("  ");
  $("step").max = Math.max(0, ep.steps.length - 1);
  drawHouse();
  if (ep.steps.length) drawStep();
}

function go(k) {
  if (!ep || !ep.steps.length) return;
  cur = Math.max(0, Math.min(ep.steps.length - 1, k));
  drawStep();
}

DATA.episodes.forEach((e, k) => {
  const o = html("option", $("episode"), e.instr_id + ": " + e.instruction.slice(0, 60));
  o.value = k;
});
$("episode").addEventListener("change", (e) => show(+e.target.value));
$("step").addEventListener("input", (e) => go(+e.target.value));
$("prev").addEventListener("click", () => go(cur - 1));
$("next").addEventListener("click", () => go(cur + 1));
document.addEventListener("keydown", (e) => {
  if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;  // the slider moves itself
  if (e.key === "ArrowRight") { go(cur + 1); e.preventDefault(); }
  if (e.key === "ArrowLeft") { go(cur - 1); e.preventDefault(); }
  if (e.key === "Home") go(0);
  if (e.key === "End") go(ep.steps.length - 1);
});
if (DATA.episodes.length) {  // a link may name its place: viewer.html#episode=1&step=3
  const at = Object.fromEntries(location.hash.slice(1).split("&").map((kv) => kv.split("=")));
  const k = Math.max(0, Math.min(DATA.episodes.length - 1, +at.episode || 0));
  $("episode").value = k;
  show(k);
  go(+at.step || 0);
}
"""
