// The script of the `tlocr explore` page (page.html). Every text from the server (a model's name,
// an output's label, an optimisation's objectives) is set as textContent and every chart is built
// element by element: nothing the server sends is ever parsed as HTML.
"use strict";
const state = { space: null, predicted: null, solver: null, pareto: null, busy: false, again: false };
// The run's token, from the address tlocr explore printed: the API answers nothing without it.
const TOKEN = new URLSearchParams(location.search).get("token") || "";
const SVG = "http://www.w3.org/2000/svg";

async function api(path, body) {
  const headers = { "X-Tlocr-Token": TOKEN };
  const options = body === undefined ? { headers }
    : { method: "POST", headers: { ...headers, "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const response = await fetch(path, options);
  let payload;
  try {
    payload = await response.json();
  } catch (error) {
    throw new Error(`${response.status} ${response.statusText}`);
  }
  if (!response.ok) throw new Error(payload.error || response.statusText);
  return payload;
}

// An HTML element with its properties and text.
function element(tag, properties = {}, text = "") {
  const node = document.createElement(tag);
  Object.assign(node, properties);
  if (text) node.textContent = text;
  return node;
}

// An SVG element with its attributes and text.
function svgElement(tag, attributes = {}, text = "") {
  const node = document.createElementNS(SVG, tag);
  for (const [name, value] of Object.entries(attributes)) node.setAttribute(name, String(value));
  if (text) node.textContent = text;
  return node;
}

function currentDesign() {
  const design = {};
  for (const v of state.space.variables) design[v.path] = Number(document.getElementById("value-" + v.path).value);
  return design;
}
window.currentDesign = currentDesign;

function buildControls() {
  const box = document.getElementById("variables");
  for (const v of state.space.variables) {
    const row = element("div", { className: "variable" });
    const label = element("label");
    label.append(element("span", {}, v.path),
                 element("span", {}, `[${v.low.toPrecision(3)}, ${v.high.toPrecision(3)}] ${v.unit}`));
    const slider = element("input", { type: "range", id: "slider-" + v.path, min: v.low, max: v.high,
                                      step: (v.high - v.low) / 500, value: v.default });
    const field = element("input", { type: "number", id: "value-" + v.path, value: v.default, step: "any" });
    slider.addEventListener("input", () => { field.value = slider.value; changed(); });
    field.addEventListener("change", () => { slider.value = field.value; changed(); });
    row.append(label, slider, field);
    box.append(row);
  }
  const body = document.querySelector("#outputs tbody");
  for (const name of state.space.scalars) {
    const row = element("tr");
    row.append(element("td", { id: "label-" + name }, name), element("td", { id: "mean-" + name }, "-"),
               element("td", { id: "std-" + name }, "-"), element("td", { id: "solver-" + name }),
               element("td", { id: "unit-" + name }));
    body.append(row);
  }
  const charts = document.getElementById("charts");
  for (const name of [...state.space.curves, "pareto"]) {
    charts.append(svgElement("svg", { id: "chart-" + name, viewBox: "0 0 420 190" }));
  }
}

function changed() {
  state.solver = null;
  for (const name of state.space.scalars) document.getElementById("solver-" + name).textContent = "";
  document.getElementById("status").textContent = "";
  predict();
}

function showProblem(text) {
  const box = document.getElementById("coverage");
  box.className = "far";
  box.textContent = text;
}

async function predict() {
  if (state.busy) { state.again = true; return; }
  state.busy = true;
  try {
    do {
      state.again = false;
      const design = currentDesign();
      state.predicted = await api("/api/predict", { design });
      state.predicted.design = design;
    } while (state.again);
    showPrediction();
  } catch (error) {
    showProblem("Not answered: " + error.message);
  } finally {
    state.busy = false;
  }
}

function showPrediction() {
  const p = state.predicted;
  for (const [name, s] of Object.entries(p.scalars)) {
    document.getElementById("label-" + name).textContent = s.label;
    document.getElementById("mean-" + name).textContent = s.text;
    document.getElementById("std-" + name).textContent = s.std_text;
    document.getElementById("unit-" + name).textContent = s.unit;
  }
  document.getElementById("server-ms").textContent = p.server_ms.toFixed(1);
  const c = p.coverage, box = document.getElementById("coverage");
  if (c.outside.length || c.far) {
    const parts = [...c.outside];
    if (c.far) parts.push(`Far from the training data: distance ${c.distance.toPrecision(3)} to the nearest ` +
                          `training design (threshold ${c.threshold.toPrecision(3)}); the prediction extrapolates.`);
    box.className = "far";
    box.textContent = parts.join(" ");
  } else {
    box.className = "ok";
    box.textContent = `Within the training data (distance ${c.distance.toPrecision(3)}, threshold ` +
                      `${c.threshold.toPrecision(3)}).`;
  }
  for (const name of state.space.curves) drawCurve(name);
  drawPareto();
}

function scaler(values, low, high) {
  const finite = values.filter(Number.isFinite);
  let min = Math.min(...finite), max = Math.max(...finite);
  if (!(max > min)) { min = Number.isFinite(min) ? min - 1 : -1; max = Number.isFinite(max) ? max + 1 : 1; }
  const pad = 0.05 * (max - min);
  return { min: min - pad, max: max + pad, at: v => high - (v - (min - pad)) / (max - min + 2 * pad) * (high - low) };
}

function path(xs, ys, sx, sy) {
  let d = "", pen = "M";
  for (let k = 0; k < xs.length; k++) {
    if (ys[k] === null || !Number.isFinite(ys[k])) { pen = "M"; continue; }
    d += `${pen}${sx(xs[k]).toFixed(1)},${sy(ys[k]).toFixed(1)}`;
    pen = "L";
  }
  return d;
}

// Clear ``svg`` and draw its title and y-axis range.
function frame(svg, title, unit, sy, xLabel) {
  svg.replaceChildren(
    svgElement("text", { x: 40, y: 12 }, `${title} [${unit}]`),
    svgElement("text", { x: 4, y: sy.at(sy.max) + 10 }, sy.max.toPrecision(3)),
    svgElement("text", { x: 4, y: sy.at(sy.min) }, sy.min.toPrecision(3)),
    svgElement("text", { x: 360, y: 186 }, xLabel));
}

function drawCurve(name) {
  const p = state.predicted, curve = p.curves[name], angle = p.crank_angle_deg;
  const solver = state.solver && state.solver.curves[name];
  const bound = sign => curve.mean.map((m, k) => (m === null || curve.std[k] === null ? null : m + sign * 2 * curve.std[k]));
  const upper = bound(1), lower = bound(-1);
  const all = [...upper, ...lower, ...(solver || [])].filter(v => v !== null);
  const sx = a => 40 + (a / 720) * 370, sy = scaler(all, 20, 172);
  const svg = document.getElementById("chart-" + name);
  frame(svg, curve.label, curve.unit, sy, "crank angle [deg]");
  const band = path(angle, upper, sx, sy.at) + path([...angle].reverse(), [...lower].reverse(), sx, sy.at).replace(/^M/, "L");
  svg.append(svgElement("path", { d: band + "Z", fill: "#9cc3e6", opacity: 0.5 }),
             svgElement("path", { d: path(angle, curve.mean, sx, sy.at), fill: "none", stroke: "#1f5f99",
                                  "stroke-width": 1.5 }));
  if (solver) {
    svg.append(svgElement("path", { d: path(state.solver.crank_angle_deg, solver, sx, sy.at), fill: "none",
                                    stroke: "#c0392b", "stroke-width": 1.2, "stroke-dasharray": "4 2" }));
  }
}

function drawPareto() {
  const svg = document.getElementById("chart-pareto"), pareto = state.pareto;
  if (!pareto || !pareto.available) {
    svg.replaceChildren(svgElement("text", { x: 40, y: 90 }, "Pareto front: " + (pareto ? pareto.reason : "loading")));
    return;
  }
  const here = state.predicted.scalars;
  const xs = pareto.points.map(q => q.x), ys = pareto.points.map(q => q.y);
  if (here[pareto.x] && here[pareto.y]) { xs.push(here[pareto.x].mean); ys.push(here[pareto.y].mean); }
  const sxs = scaler(xs, 40, 410), sy = scaler(ys, 20, 172);
  const sx = v => 450 - sxs.at(v);  // scaler() runs high to low: turn it round for x
  frame(svg, `last optimisation: ${pareto.y} against ${pareto.x}`, "SI", sy, pareto.x);
  svg.append(svgElement("text", { x: 40, y: 186 }, sxs.min.toPrecision(3)),
             svgElement("text", { x: 300, y: 186 }, sxs.max.toPrecision(3)));
  for (const q of pareto.points) {
    svg.append(svgElement("circle", { cx: sx(q.x), cy: sy.at(q.y), r: q.front ? 4 : 2.5,
                                      fill: q.front ? "#1f5f99" : "#aaa" }));
  }
  if (here[pareto.x] && here[pareto.y]) {
    svg.append(svgElement("circle", { id: "pareto-here", cx: sx(here[pareto.x].mean), cy: sy.at(here[pareto.y].mean),
                                      r: 6, fill: "none", stroke: "#c0392b", "stroke-width": 2 }));
  }
}

async function verify() {
  const status = document.getElementById("status");
  const sensitivities = document.getElementById("with-sensitivities").checked;
  status.textContent = sensitivities ? "solving the engine cycle and its tangent..." : "solving the engine cycle...";
  try {
    const design = currentDesign();
    const result = await api("/api/verify", { design, sensitivities });
    if (JSON.stringify(design) !== JSON.stringify(currentDesign())) return;  // moved on meanwhile
    state.solver = result;
    for (const [name, s] of Object.entries(result.scalars)) document.getElementById("solver-" + name).textContent = s.text;
    status.textContent = (result.converged ? "solver: converged" : "solver: " + result.reason) +
                         ` in ${result.seconds.toFixed(1)} s`;
    for (const name of state.space.curves) drawCurve(name);
    drawSensitivities(result.sensitivities);
  } catch (error) {
    status.textContent = "verify failed: " + error.message;
  }
}

// The table of the verified run's sensitivities: a row per variable (per its display step), a
// column per output; hidden when the verify did not ask for them.
function drawSensitivities(found) {
  const box = document.getElementById("sensitivities");
  box.hidden = !found;
  if (!found) return;
  document.getElementById("sensitivity-method").textContent = found.method;
  const table = document.getElementById("sensitivity-table");
  const head = element("tr");
  head.append(element("th", {}, "variable (step)"), ...found.scalars.map(name => element("th", {}, name)));
  table.tHead.replaceChildren(head);
  const rows = found.rows.map(row => {
    const line = element("tr", { id: "sensitivity-" + row.path });
    line.append(element("td", {}, `${row.path} (${row.label})`));
    for (const name of found.scalars) {
      const change = row.changes[name];
      line.append(element("td", { className: change && change.value < 0 ? "down" : "up" },
                          change ? change.text : "failed"));
    }
    return line;
  });
  table.tBodies[0].replaceChildren(...rows);
}

async function start() {
  try {
    state.space = await api("/api/space");
  } catch (error) {
    showProblem("Not answered: " + error.message);
    return;
  }
  document.getElementById("model").textContent = state.space.model;
  buildControls();
  document.getElementById("verify").addEventListener("click", verify);
  try {
    state.pareto = await api("/api/pareto");
  } catch (error) {
    state.pareto = { available: false, reason: error.message };
  }
  await predict();
  document.body.dataset.ready = "yes";
}

start();
