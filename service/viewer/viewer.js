// dsmloc viewer: a client of the public HTTP API only (what it shows is what any program gets).
// Drawn with the 2D canvas, no library: a few thousand points and some frusta need no WebGL, and the page
// then renders the same in every browser, headless ones without a GPU included.
"use strict";

const $ = (id) => document.getElementById(id);
const KEY = "dsmloc.key", INTRINSICS = "dsmloc.intrinsics";
const MAX_POINTS = 20000;

const state = {
  scene: null, map: null, photo: null, photoBitmap: null, result: null,
  estimate: null, trajectories: {},      // sequence id -> [camera centres]
  view: { yaw: 0.6, pitch: 0.5, zoom: 1, pan: [0, 0] },
  frame: null,                            // world -> "up-aligned" frame: {R, centre, radius}
};

// ------------------------------------------------------------------------------------------- API
function setStatus(text) { $("status").textContent = text || ""; }

async function api(path, options = {}) {
  const headers = new Headers(options.headers || {});
  const key = localStorage.getItem(KEY);
  if (key) headers.set("Authorization", `Bearer ${key}`);
  const r = await fetch(path, { ...options, headers });
  if (r.status === 401 || r.status === 403) {
    $("key-form").hidden = false;
    $("key").focus();
  }
  if (!r.ok) {
    let detail = r.statusText;
    try { const body = await r.json(); detail = body.detail ?? detail; if (body.field) detail = `${detail}`; } catch (e) { /* not JSON */ }
    throw new Error(`${r.status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`);
  }
  return r.json();
}

async function loadScenes() {
  try {
    const scenes = await api("/v1/scenes");
    const sel = $("scene");
    const keep = state.scene;
    sel.innerHTML = "";
    for (const s of scenes) {
      const o = document.createElement("option");
      o.value = s.id;
      o.textContent = `${s.name} (${s.frames} frames, ${s.keypoints} keypoints)${s.damaged ? " damaged" : ""}`;
      sel.appendChild(o);
    }
    $("key-form").hidden = true;
    if (!scenes.length) { setStatus("no scenes yet: register or import one"); return; }
    sel.value = scenes.some((s) => s.id === keep) ? keep : scenes[0].id;
    await selectScene(sel.value);
  } catch (e) { setStatus(e.message); }
}

async function selectScene(id) {
  state.scene = id;
  state.map = null; state.estimate = null;
  setStatus("loading map ...");
  try {
    state.map = await api(`/v1/scenes/${encodeURIComponent(id)}/map?max_points=${MAX_POINTS}`);
    state.frame = sceneFrame(state.map);
    document.body.dataset.map = "loaded";
    setStatus(`${state.map.frames} cameras, ${state.map.points.length} points`);
  } catch (e) { setStatus(e.message); }
  updateButton();
  drawMap();
}

// ---------------------------------------------------------------------------------- 3D geometry
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => { const n = Math.hypot(...a) || 1; return [a[0] / n, a[1] / n, a[2] / n]; };
const centreOf = (m) => [m[0][3], m[1][3], m[2][3]];
// camera-to-world 4x4 applied to a point in camera coordinates (OpenCV: x right, y down, z forward)
const toWorld = (m, p) => [0, 1, 2].map((i) => m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3]);

function sceneFrame(map) {
  // "up" = the mean of the cameras' -y axes (people hold cameras upright); centre and size from the points
  let up = [0, 0, 0];
  for (const c of map.cameras) { const m = c.camera_to_world; up = sub(up, [m[0][1], m[1][1], m[2][1]]); }
  up = map.cameras.length ? norm(up) : [0, -1, 0];
  const pts = map.points.length ? map.points : map.cameras.map((c) => centreOf(c.camera_to_world));
  const centre = [0, 1, 2].map((i) => pts.reduce((s, p) => s + p[i], 0) / Math.max(pts.length, 1));
  const dists = pts.map((p) => Math.hypot(...sub(p, centre))).sort((a, b) => a - b);
  const radius = dists[Math.floor(0.95 * (dists.length - 1))];   // a few stray points do not shrink the view
  const x = norm(cross(Math.abs(up[2]) < 0.9 ? [0, 0, 1] : [1, 0, 0], up));
  const y = cross(up, x);
  return { R: [x, y, up], centre, radius: radius || 1 };   // rows: world -> (x, y, up)
}

function projector(canvas) {
  const f = state.frame, v = state.view;
  const cy = Math.cos(v.yaw), sy = Math.sin(v.yaw), cp = Math.cos(v.pitch), sp = Math.sin(v.pitch);
  const dist = 1.7 * f.radius / v.zoom, focal = 0.9 * Math.min(canvas.width, canvas.height);
  return (p) => {
    const d = sub(p, f.centre);
    let x = dot(f.R[0], d), y = dot(f.R[1], d), z = dot(f.R[2], d);      // z = up
    [x, y] = [cy * x - sy * y, sy * x + cy * y];                          // turn about up
    const depth = dist - (cp * y + sp * z) ;                              // look along -y, tilted by pitch
    const h = -sp * y + cp * z;
    if (depth < 1e-3) return null;
    return [canvas.width / 2 + v.pan[0] + focal * x / depth, canvas.height / 2 + v.pan[1] - focal * h / depth, depth];
  };
}

function frustum(m, k, w, h, size) {
  const z = size, corners = [[0, 0], [w, 0], [w, h], [0, h]].map(([u, v]) =>
    toWorld(m, [(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z]));
  return { apex: centreOf(m), corners };
}

function drawFrustum(ctx, P, fr, colour, width) {
  const a = P(fr.apex), c = fr.corners.map(P);
  if (!a || c.some((x) => !x)) return;
  ctx.strokeStyle = colour; ctx.lineWidth = width;
  ctx.beginPath();
  for (const p of c) { ctx.moveTo(a[0], a[1]); ctx.lineTo(p[0], p[1]); }
  ctx.moveTo(c[3][0], c[3][1]);
  for (const p of c) ctx.lineTo(p[0], p[1]);
  ctx.stroke();
}

function drawMap() {
  const canvas = $("map"), ctx = canvas.getContext("2d");
  ctx.fillStyle = "#101418";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (!state.map) return;
  const P = projector(canvas), f = state.frame, map = state.map;
  // points, far to near, coloured by height
  const proj = [];
  for (const p of map.points) {
    const q = P(p);
    if (q) proj.push([q[0], q[1], q[2], dot(f.R[2], sub(p, f.centre)) / f.radius]);
  }
  proj.sort((a, b) => b[2] - a[2]);
  for (const [x, y, , h] of proj) {
    const t = Math.max(0, Math.min(1, 0.5 + h));
    ctx.fillStyle = `rgb(${Math.round(90 + 150 * t)},${Math.round(110 + 60 * t)},${Math.round(200 - 120 * t)})`;
    ctx.fillRect(x - 1, y - 1, 2, 2);
  }
  const size = 0.06 * f.radius;
  for (const c of map.cameras) drawFrustum(ctx, P, frustum(c.camera_to_world, c.intrinsics, map.width, map.height, size), "#4fc3f7", 1);
  const seq = $("sequence").value.trim();
  const traj = state.trajectories[`${state.scene}/${seq}`];
  if (seq && traj && traj.length > 1) {
    ctx.strokeStyle = "#ffd740"; ctx.lineWidth = 2; ctx.beginPath();
    traj.map(P).filter(Boolean).forEach((p, i) => (i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])));
    ctx.stroke();
  }
  if (state.estimate) drawFrustum(ctx, P, frustum(state.estimate.m, state.estimate.k, state.estimate.w, state.estimate.h, 2 * size), "#ff5252", 3);
  document.body.dataset.drawn = String(map.cameras.length + (state.estimate ? 1 : 0));
}

// ------------------------------------------------------------------------------------ map mouse
function bindMapControls() {
  const canvas = $("map");
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) { state.view.pan[0] += dx; state.view.pan[1] += dy; }
    else { state.view.yaw -= dx * 0.01; state.view.pitch = Math.max(-1.5, Math.min(1.5, state.view.pitch + dy * 0.01)); }
    drawMap();
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); state.view.zoom *= Math.exp(-e.deltaY * 0.001); drawMap(); }, { passive: false });
}

// ---------------------------------------------------------------------------------- the photo
function loadIntrinsics() {
  try {
    const k = JSON.parse(localStorage.getItem(INTRINSICS) || "null");
    if (k) for (const n of ["fx", "fy", "cx", "cy"]) $(n).value = k[n];
    if (k && k.distortion) $("distortion").value = k.distortion.join(",");
  } catch (e) { /* nothing remembered */ }
}

function readIntrinsics() {
  const k = {};
  for (const n of ["fx", "fy", "cx", "cy"]) {
    const v = parseFloat($(n).value);
    if (!Number.isFinite(v)) return null;
    k[n] = v;
  }
  const d = $("distortion").value.trim();
  if (d) k.distortion = d.split(",").map(Number);
  return k;
}

function updateButton() { $("localize").disabled = !(state.photo && state.scene && readIntrinsics()); }

async function setPhoto(file) {
  state.photo = file;
  state.photoBitmap = await createImageBitmap(file);
  state.result = null;
  $("result").hidden = true;
  drawPhoto();
  clearCanvas($("coords"));
  updateButton();
  if (!$("localize").disabled) await localize();
  else setStatus(readIntrinsics() ? "pick a scene" : "give the photo's intrinsics, then localize");
}

function clearCanvas(c) { c.getContext("2d").clearRect(0, 0, c.width, c.height); }

function drawPhoto() {
  const c = $("photo"), ctx = c.getContext("2d"), b = state.photoBitmap;
  if (!b) return;
  c.height = Math.round(c.width * b.height / b.width);
  ctx.drawImage(b, 0, 0, c.width, c.height);
  const m = state.result && state.result.matches;
  if (!m) return;
  const s = c.width / b.width;
  ctx.fillStyle = "#00e676";
  for (const [u, v] of m.query_px) ctx.fillRect((u + 0.5) * s - 1.5, (v + 0.5) * s - 1.5, 3, 3);
}

function halfToFloat(h) {
  const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 0x1f, f = h & 0x3ff;
  if (e === 0) return s * 2 ** -14 * (f / 1024);
  if (e === 31) return f ? NaN : s * Infinity;
  return s * 2 ** (e - 15) * (1 + f / 1024);
}

function decodeDense(b64) {
  const bin = atob(b64), n = bin.length / 2, out = new Float32Array(n);
  for (let i = 0; i < n; i++) out[i] = halfToFloat(bin.charCodeAt(2 * i) | (bin.charCodeAt(2 * i + 1) << 8));
  return out;
}

function drawCoords(dense) {
  const c = $("coords"), ctx = c.getContext("2d");
  const [rows, cols] = dense.shape, xyz = decodeDense(dense.coordinates);
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < rows * cols; i++) for (let j = 0; j < 3; j++) {
    const v = xyz[3 * i + j];
    if (Number.isFinite(v)) { lo[j] = Math.min(lo[j], v); hi[j] = Math.max(hi[j], v); }
  }
  const img = ctx.createImageData(cols, rows);
  for (let i = 0; i < rows * cols; i++) {
    const ok = [0, 1, 2].every((j) => Number.isFinite(xyz[3 * i + j]));
    for (let j = 0; j < 3; j++) img.data[4 * i + j] = ok ? Math.round(255 * (xyz[3 * i + j] - lo[j]) / ((hi[j] - lo[j]) || 1)) : 0;
    img.data[4 * i + 3] = 255;
  }
  const tmp = new OffscreenCanvas(cols, rows);
  tmp.getContext("2d").putImageData(img, 0, 0);
  c.height = Math.round(c.width * rows / cols);
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(tmp, 0, 0, c.width, c.height);
}

// ------------------------------------------------------------------------------------- localize
const fmt = (a, d) => a.map((v) => v.toFixed(d)).join(", ");

async function localize() {
  const k = readIntrinsics();
  if (!k || !state.photo || !state.scene) return;
  localStorage.setItem(INTRINSICS, JSON.stringify(k));
  const form = new FormData();
  form.append("image", state.photo, state.photo.name || "photo");
  form.append("intrinsics", JSON.stringify(k));
  form.append("method", $("method").value);
  form.append("return_coordinates", "true");
  form.append("return_matches", "true");
  const seq = $("sequence").value.trim();
  // no timestamp: photos dropped by hand come seconds apart, and a gap over DSMLOC_SEQUENCE_MAX_GAP_S
  // (2 s) would reset the sequence every time; without one only the idle limit (60 s) applies
  if (seq) form.append("sequence_id", seq);
  document.body.dataset.state = "localizing";
  setStatus("localizing ...");
  $("localize").disabled = true;
  try {
    const r = await api(`/v1/scenes/${encodeURIComponent(state.scene)}/localize`, { method: "POST", body: form });
    showResult(r, k, seq);
    setStatus("");
  } catch (e) {
    setStatus(e.message);
    $("verdict").textContent = e.message; $("verdict").className = "fail"; $("result").hidden = false;
    document.body.dataset.state = "error";
  } finally { updateButton(); }
}

function showResult(r, k, seq) {
  state.result = r;
  $("result").hidden = false;
  const v = $("verdict");
  if (r.localized) {
    const m = r.pose.camera_to_world;
    v.textContent = `localized (${r.method}${r.temporal ? ", " + r.temporal : ""})`; v.className = "ok";
    $("pose-translation").textContent = fmt(r.pose.translation, 4);
    $("pose-quaternion").textContent = fmt(r.pose.quaternion_wxyz, 5);
    $("camera-to-world").textContent = m.map((row) => row.map((x) => x.toFixed(6).padStart(10)).join(" ")).join("\n");
    const b = state.photoBitmap;
    state.estimate = { m, k, w: b.width, h: b.height };
    if (seq) (state.trajectories[`${state.scene}/${seq}`] ||= []).push(r.pose.translation);
  } else {
    v.textContent = `not localized: ${r.reason}`; v.className = "fail";
    for (const id of ["pose-translation", "pose-quaternion", "camera-to-world"]) $(id).textContent = "";
    state.estimate = null;
  }
  $("inliers").textContent = `${r.inliers} (${(100 * r.confidence).toFixed(1)} % of the cells used)`;
  const t = $("timings");
  t.innerHTML = "<tr><th colspan=2>timings (ms)</th></tr>";
  for (const [name, ms] of Object.entries(r.timings_ms)) {
    const row = t.insertRow(); row.insertCell().textContent = name; row.insertCell().textContent = ms.toFixed(1);
  }
  drawPhoto();
  if (r.coordinates) drawCoords(r.coordinates); else clearCanvas($("coords"));
  drawMap();
  document.body.dataset.state = r.localized ? "localized" : "not-localized";
}

// ---------------------------------------------------------------------------------------- wiring
function bind() {
  const drop = $("drop");
  for (const ev of ["dragenter", "dragover"]) drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault(); drop.classList.remove("over");
    const f = e.dataTransfer && e.dataTransfer.files[0];
    if (f) setPhoto(f);
  });
  $("file").addEventListener("change", (e) => { if (e.target.files[0]) setPhoto(e.target.files[0]); });
  $("localize").addEventListener("click", localize);
  $("scene").addEventListener("change", (e) => selectScene(e.target.value));
  $("reload").addEventListener("click", loadScenes);
  $("sequence").addEventListener("input", drawMap);
  for (const n of ["fx", "fy", "cx", "cy", "distortion"]) $(n).addEventListener("input", updateButton);
  $("key-form").addEventListener("submit", (e) => {
    e.preventDefault();
    localStorage.setItem(KEY, $("key").value.trim());
    loadScenes();
  });
  bindMapControls();
}

bind();
loadIntrinsics();
drawMap();
loadScenes();
