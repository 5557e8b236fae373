// The planner's live 3D view: observed, predicted and goal clouds, the tool, the best candidate tool
// paths, cost and error over time, a drift indicator and a scrubber over the plans the planner keeps.
// Reads the planner's own API (relative URLs): /snapshot at the snapshot rate, /status, /plan/history
// and /plan (or /plan?iteration=I while scrubbing). three.js is served by the planner (vendor/three).
import * as THREE from "three";
import { OrbitControls } from "./vendor/three/OrbitControls.js";

const SNAPSHOT_MS = 100;   // the simulator's and perception's 10 Hz
const PLAN_MS = 500;
const POINT_SIZE = 0.006;  // metres
const MATERIAL_NAMES = { 0: "end effector", 1: "rigid", 2: "granular", 3: "rope", 4: "cloth" };
const MATERIAL_COLOURS = { 0: "#222222", 1: "#1f77b4", 2: "#d62728", 3: "#9467bd", 4: "#17becf" };
const OBJECT_COLOURS = ["#7f7f7f", "#1f77b4", "#9467bd", "#17becf", "#8c564b", "#e377c2", "#bcbd22", "#d62728"];  // by id
const PREDICTED = "#ff7f0e", GOAL = "#2ca02c", TOOL = "#111111", PLAN = "#d62728", CANDIDATE = "#555555";

// ---- numbers for people ------------------------------------------------------------------------
const fmt = v => v === null || v === undefined ? "-" :
  typeof v !== "number" ? String(v) : Number.isInteger(v) ? String(v) : v.toPrecision(4);
const cm = m => m === null || m === undefined ? "-" : (m * 100).toFixed(2) + " cm";
const secs = s => s === null || s === undefined ? "-" : s.toFixed(2) + " s";

// ---- the scene -----------------------------------------------------------------------------------
const box = document.getElementById("view3d");
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setSize(box.clientWidth, box.clientHeight);
box.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color("#fafafa");
const camera = new THREE.PerspectiveCamera(45, box.clientWidth / box.clientHeight, 0.005, 20);
camera.up.set(0, 0, 1);
camera.position.set(0.02, -0.30, 0.24);  // from the front, above: about 0.4 m from what it looks at
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0.45, 0, 0);
camera.position.add(controls.target);
controls.update();
const grid = new THREE.GridHelper(1.0, 20, "#bbbbbb", "#e2e2e2");
grid.rotation.x = Math.PI / 2;  // the table plane, z = 0
grid.position.set(0.45, 0, 0);
scene.add(grid, new THREE.AxesHelper(0.1));

function cloud(colour, size, opacity) {
  const material = new THREE.PointsMaterial({ size, sizeAttenuation: true, transparent: opacity < 1, opacity,
                                              vertexColors: colour === null });
  if (colour !== null) material.color = new THREE.Color(colour);
  const points = new THREE.Points(new THREE.BufferGeometry(), material);
  scene.add(points);
  return points;
}
const layers = {
  observed: cloud(null, POINT_SIZE, 1.0),
  predicted: cloud(PREDICTED, POINT_SIZE * 0.5, 1.0),  // smaller: the observed point shows around it
  goal: cloud(GOAL, POINT_SIZE * 0.8, 0.6),
  tool: cloud(TOOL, POINT_SIZE * 1.6, 1.0),
  candidates: new THREE.Group(),
};
scene.add(layers.candidates);

function setPoints(points, rows, colours) {
  const n = rows ? rows.length : 0;
  const pos = new Float32Array(n * 3);
  for (let i = 0; i < n; i++) pos.set(rows[i], 3 * i);
  const g = points.geometry;
  g.setAttribute("position", new THREE.BufferAttribute(pos, 3));
  if (colours) g.setAttribute("color", new THREE.BufferAttribute(colours, 3));
  g.computeBoundingSphere();
  return n;
}

function colourOf(ids, materials) {
  const byMaterial = document.querySelector("input[name=colour]:checked").value === "material";
  const out = new Float32Array(ids.length * 3), c = new THREE.Color();
  for (let i = 0; i < ids.length; i++) {
    c.set(byMaterial ? (MATERIAL_COLOURS[materials[i]] || "#000000") : OBJECT_COLOURS[ids[i] % OBJECT_COLOURS.length]);
    out.set([c.r, c.g, c.b], 3 * i);
  }
  return out;
}

function setPaths(plan) {
  const group = layers.candidates;
  for (const child of [...group.children]) { child.geometry.dispose(); child.material.dispose(); group.remove(child); }
  if (!plan) return 0;
  const lines = [];
  plan.candidates.forEach((cand, rank) => lines.push([cand.path, CANDIDATE, 0.75 - 0.5 * rank / plan.candidates.length]));
  lines.push([plan.plan_path, PLAN, 1.0]);
  for (const [perArm, colour, opacity] of lines) {
    for (const path of perArm) {
      const g = new THREE.BufferGeometry().setFromPoints(path.map(p => new THREE.Vector3(p[0], p[1], p[2])));
      group.add(new THREE.Line(g, new THREE.LineBasicMaterial({ color: colour, transparent: true, opacity })));
    }
  }
  return plan.candidates.length;
}

// ---- what is shown ---------------------------------------------------------------------------------
const view = { snapshots: 0, plans: 0, frames: 0, live: true, observed: 0, predicted: 0, goal: 0, tool: 0,
               candidates: 0, iteration: null, drift_flagged: false, webgl: !!renderer.getContext(), errors: 0 };
window.pfView = view;
let latestSnapshot = null, shownPlan = null, history = [], centred = false;

function centreOn(rows) {
  if (centred || !rows || !rows.length) return;
  const c = rows.reduce((a, p) => [a[0] + p[0], a[1] + p[1], a[2] + p[2]], [0, 0, 0]).map(v => v / rows.length);
  camera.position.sub(controls.target).add(new THREE.Vector3(...c));
  controls.target.set(...c);
  controls.update();
  centred = true;
}

function showObserved(rows, ids, materials, tool) {
  view.observed = setPoints(layers.observed, rows, colourOf(ids, materials));
  view.tool = setPoints(layers.tool, tool);
  centreOn(rows);
}

function showPlan(plan) {
  shownPlan = plan;
  view.predicted = setPoints(layers.predicted, plan ? plan.predicted : null);
  view.goal = setPoints(layers.goal, plan ? plan.goal : null);
  view.candidates = setPaths(plan);
  view.iteration = plan ? plan.iteration : null;
  view.drift_flagged = !!(plan && plan.drift_flagged);
  const d = document.getElementById("drift");
  if (!plan || plan.drift_m === null) {
    d.textContent = "drift: no prediction to check yet"; d.className = "";
  } else {
    d.textContent = `drift: the model's last one-step prediction was ${cm(plan.drift_m)} (Chamfer) from what was then ` +
                    `seen; nothing moves: ${cm(plan.still_m)}` + (plan.drift_flagged ? " - over the threshold" : "");
    d.className = plan.drift_flagged ? "flag" : "";
  }
  if (!view.live && plan) showObserved(plan.current, plan.object_id, plan.material, plan.tool);
  legend();
}

function legend() {
  const items = [];
  const snap = view.live ? latestSnapshot : null;
  const byMaterial = document.querySelector("input[name=colour]:checked").value === "material";
  if (byMaterial) {
    const codes = new Set(view.live && snap ? snap.material : shownPlan ? shownPlan.material : []);
    for (const code of codes) items.push([MATERIAL_COLOURS[code], MATERIAL_NAMES[code] || `material ${code}`]);
  } else if (snap && snap.objects.length) {
    for (const o of snap.objects) items.push([OBJECT_COLOURS[o.id % OBJECT_COLOURS.length], `${o.name} (id ${o.id})`]);
  } else if (shownPlan) {
    for (const id of new Set(shownPlan.object_id)) items.push([OBJECT_COLOURS[id % OBJECT_COLOURS.length], `object ${id}`]);
  }
  items.push([PREDICTED, "predicted (end of plan)"], [GOAL, "goal"], [TOOL, "tool"], [PLAN, "plan: tool path"],
             [CANDIDATE, "best candidates"]);
  document.getElementById("legend").innerHTML =
    items.map(([c, t]) => `<div><i style="background:${c}"></i>${t}</div>`).join("");
}

// ---- cost and error over time ------------------------------------------------------------------------
function timeline() {
  const c = document.getElementById("timeline"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  g.fillStyle = "#555"; g.font = "11px system-ui";
  if (history.length < 2) { g.fillText("waiting for plans", 8, 16); return; }
  const t0 = history[0].stamp, t1 = history[history.length - 1].stamp;
  const x = t => 36 + (c.width - 72) * (t - t0) / Math.max(t1 - t0, 1e-9);
  const series = [["cost", "#1f77b4", 1, 4], ["error_m", "#9467bd", 100, c.width - 34]];
  for (const [key, colour, scale, labelX] of series) {
    const ys = history.map(h => h[key]).filter(v => v !== null);
    if (!ys.length) continue;
    const top = Math.max(...ys) * scale || 1e-9;
    const y = v => c.height - 18 - (c.height - 30) * v * scale / top;
    g.strokeStyle = colour; g.beginPath();
    let started = false;
    for (const h of history) {
      if (h[key] === null) continue;
      started ? g.lineTo(x(h.stamp), y(h[key])) : g.moveTo(x(h.stamp), y(h[key]));
      started = true;
    }
    g.stroke(); g.fillStyle = colour; g.fillText(top.toPrecision(3), labelX, 12);
  }
  g.fillStyle = "#d62728";
  for (const h of history) if (h.drift_flagged) g.fillRect(x(h.stamp) - 1, c.height - 16, 2, 6);
  if (shownPlan) {
    g.strokeStyle = "#000"; g.beginPath(); g.moveTo(x(shownPlan.stamp), 4); g.lineTo(x(shownPlan.stamp), c.height - 18);
    g.stroke();
  }
  g.fillStyle = "#555"; g.fillText(`${(t1 - t0).toFixed(0)} s, ${history.length} plans`, c.width / 2 - 40, c.height - 2);
}

// ---- polling ---------------------------------------------------------------------------------------------
async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  return r.ok ? r.json() : null;
}

async function pollSnapshot() {
  if (!view.live) return;
  try {
    const snap = await getJSON("snapshot");
    if (snap && view.live) {
      latestSnapshot = snap;
      view.snapshots++;
      document.getElementById("seq").textContent = `${snap.seq} (${secs(snap.age_s)} old)`;
      showObserved(snap.points, snap.object_id, snap.material, snap.tool);
    }
  } catch (e) { view.errors++; }
}

async function pollPlans() {
  try {
    const st = await getJSON("status");
    if (st) {
      for (const [id, v] of [["state", st.state], ["reason", st.reason], ["cost", fmt(st.cost)],
                             ["best", fmt(st.best_cost)], ["error", cm(st.error_m)], ["iter", fmt(st.iteration)],
                             ["lat", secs(st.step_latency_s)], ["rate", st.control_rate_hz.toFixed(2) + " Hz"]])
        document.getElementById(id).textContent = v;
    }
    history = (await getJSON("plan/history")) || [];
    const scrub = document.getElementById("scrub");
    scrub.max = Math.max(history.length - 1, 0);
    if (view.live) {
      scrub.value = scrub.max;
      const newest = history.length ? history[history.length - 1].iteration : null;
      if (newest !== null && (!shownPlan || shownPlan.iteration !== newest)) {
        const plan = await getJSON("plan");
        if (plan) { view.plans++; showPlan(plan); }
      }
    }
    timeline();
  } catch (e) { view.errors++; }
}

async function scrubTo(index) {
  const entry = history[index];
  if (!entry) return;
  const plan = await getJSON(`plan?iteration=${entry.iteration}`);
  const info = document.getElementById("scrubinfo");
  if (!plan) { info.textContent = `plan ${entry.iteration} is no longer kept`; return; }
  view.plans++;
  showPlan(plan);
  const ago = (Date.now() / 1000 - plan.stamp).toFixed(0);
  info.textContent = `plan ${plan.iteration} of goal ${plan.goal_name}, ${ago} s ago, snapshot ${plan.snapshot_seq}`;
  timeline();
}

document.getElementById("scrub").addEventListener("input", e => {
  document.getElementById("live").checked = view.live = false;
  scrubTo(Number(e.target.value));
});
document.getElementById("live").addEventListener("change", e => {
  view.live = e.target.checked;
  document.getElementById("scrubinfo").textContent = view.live ? "live" : "paused: drag the slider";
  if (view.live) shownPlan = null;
});
for (const box of document.querySelectorAll("input[data-layer]"))
  box.addEventListener("change", e => { layers[e.target.dataset.layer].visible = e.target.checked; });
for (const radio of document.querySelectorAll("input[name=colour]"))
  radio.addEventListener("change", () => {
    const src = view.live && latestSnapshot ? latestSnapshot : shownPlan;
    if (src) showObserved(src.points || src.current, src.object_id, src.material, src.tool);
    legend();
  });
window.addEventListener("resize", () => {
  renderer.setSize(box.clientWidth, box.clientHeight);
  camera.aspect = box.clientWidth / box.clientHeight;
  camera.updateProjectionMatrix();
});

// ---- drawing: every animation frame; what it drew is readable by tests (#view-state, window.pfView) ----
const stateEl = document.getElementById("view-state");
function frame() {
  controls.update();
  renderer.render(scene, camera);
  view.frames++;
  view.rendered_points = renderer.info.render.points;
  view.draw_calls = renderer.info.render.calls;
  stateEl.textContent = JSON.stringify(view);
  requestAnimationFrame(frame);
}
// `/?iteration=I` opens paused on plan I (a link to a moment, while the planner still keeps it)
const asked = new URLSearchParams(window.location.search).get("iteration");
if (asked !== null) {
  document.getElementById("live").checked = view.live = false;
  getJSON("plan/history").then(h => {
    history = h || [];
    const index = history.findIndex(e => e.iteration === Number(asked));
    const scrub = document.getElementById("scrub");
    scrub.max = Math.max(history.length - 1, 0);
    if (index < 0) { document.getElementById("scrubinfo").textContent = `plan ${asked} is not kept`; return; }
    scrub.value = index;
    scrubTo(index);
  });
}
legend();
pollSnapshot(); pollPlans();
setInterval(pollSnapshot, SNAPSHOT_MS);
setInterval(pollPlans, PLAN_MS);
requestAnimationFrame(frame);
