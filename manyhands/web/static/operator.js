// The operator page: the live scene (three.js, from the body poses the server sends each frame),
// the camera image with its landmarks, the session's state, and the buttons and keys that drive it.
import * as THREE from "three";
import { OrbitControls } from "/static/vendor/three/OrbitControls.js";

const $ = (id) => document.getElementById(id);
const KEYS = { s: "start", w: "save", d: "discard", r: "reset", c: "recalibrate" };
const stats = { states: 0, images: 0, geoms: 0, fps: 0, webgl: false, lastState: null, scenes: 0, renders: 0, paints: 0, paintFps: 0 };
window.operatorStats = stats; // read by the tests

// ------------------------------------------------------------------ the 3D scene
const holder = $("scene");
let renderer = null;
function softwareGL() {
  // With no GPU the browser renders WebGL on the CPU (SwiftShader): the CPU the pipeline needs too.
  const gl = document.createElement("canvas").getContext("webgl2");
  const info = gl && gl.getExtension("WEBGL_debug_renderer_info");
  return !gl || /swiftshader|llvmpipe|software/i.test(info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : "");
}
// Drawn on the CPU (no GPU: software WebGL and compositing), the page repaints at most PAINT_FPS_CPU
// times a second, the 3D view at half resolution with cheaper shading: the pipeline keeps the CPU it
// needs. Every state is still received and counted; only the newest is drawn.
const PAINT_FPS_CPU = 12;
let cheap = false;
try {
  cheap = softwareGL();
  renderer = new THREE.WebGLRenderer({ antialias: !cheap });
  renderer.setPixelRatio(cheap ? 0.5 : Math.min(window.devicePixelRatio, 2));
  stats.softwareGL = cheap;
  holder.prepend(renderer.domElement);
  stats.webgl = true;
} catch (err) {
  $("scenenote").textContent = "The 3D view needs WebGL, which this browser does not offer.";
}
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x16181c);
const camera = new THREE.PerspectiveCamera(45, 1, 0.01, 50);
camera.up.set(0, 0, 1); // MuJoCo is z-up
scene.add(new THREE.HemisphereLight(0xffffff, 0x303030, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.set(0.6, -0.8, 2.0);
scene.add(sun);
const controls = renderer ? new OrbitControls(camera, renderer.domElement) : null;
let bodies = [];
let needsRender = true;
if (controls) controls.addEventListener("change", () => { needsRender = true; });

function resize() {
  if (!renderer) return;
  const w = holder.clientWidth, h = holder.clientHeight;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
  needsRender = true;
}
window.addEventListener("resize", resize);

function geometry(g, meshes) {
  const s = g.size;
  const detail = cheap ? 2 : 1; // fewer triangles when the CPU draws them
  let geo;
  // three's capsules and cylinders run along y; MuJoCo's along z: turn them.
  const alongZ = (x) => x.rotateX(Math.PI / 2);
  switch (g.type) {
    case "plane": geo = new THREE.PlaneGeometry(2 * (s[0] || 2), 2 * (s[1] || 2)); break;
    case "sphere": geo = new THREE.SphereGeometry(s[0], 24 / detail, 16 / detail); break;
    case "ellipsoid": geo = new THREE.SphereGeometry(1, 24 / detail, 16 / detail).scale(s[0], s[1], s[2]); break;
    case "capsule": geo = alongZ(new THREE.CapsuleGeometry(s[0], 2 * s[1], 6 / detail, 16 / detail)); break;
    case "cylinder": geo = alongZ(new THREE.CylinderGeometry(s[0], s[0], 2 * s[1], 32 / detail)); break;
    case "box": geo = new THREE.BoxGeometry(2 * s[0], 2 * s[1], 2 * s[2]); break;
    case "mesh": {
      const m = meshes[String(g.mesh)];
      geo = new THREE.BufferGeometry();
      geo.setAttribute("position", new THREE.Float32BufferAttribute(m.vertices, 3));
      geo.setIndex(m.faces);
      geo.computeVertexNormals();
      break;
    }
    default: return null;
  }
  return geo;
}

let bones = [];
function buildScene(msg) {
  for (const b of bodies) scene.remove(b);
  bodies = [];
  for (let i = 0; i < msg.nbody; i++) {
    const group = new THREE.Group();
    scene.add(group);
    bodies.push(group);
  }
  for (const g of msg.geoms) {
    const geo = geometry(g, msg.meshes);
    if (!geo) continue;
    const [r, gr, b, a] = g.rgba;
    const look = {
      color: new THREE.Color(r, gr, b), transparent: a < 1, opacity: a,
      side: g.type === "plane" ? THREE.DoubleSide : THREE.FrontSide,
    };
    const material = cheap ? new THREE.MeshLambertMaterial(look)
      : new THREE.MeshStandardMaterial({ ...look, roughness: 0.65, metalness: 0.05 });
    const mesh = new THREE.Mesh(geo, material);
    mesh.position.set(...g.pos);
    mesh.quaternion.set(g.quat[1], g.quat[2], g.quat[3], g.quat[0]);
    bodies[g.body].add(mesh);
  }
  bones = msg.bones || [];
  stats.geoms = msg.geoms.length;
  stats.scenes += 1;
  const c = msg.camera;
  camera.position.set(...c.pos);
  camera.fov = c.fovy;
  if (controls) { controls.target.set(...c.target); controls.update(); } else camera.lookAt(...c.target);
  $("scenenote").textContent = "";
  resize();
}

function applyPoses(poses) {
  for (let i = 0; i < bodies.length && 7 * i + 6 < poses.length; i++) {
    const p = 7 * i;
    bodies[i].position.set(poses[p], poses[p + 1], poses[p + 2]);
    bodies[i].quaternion.set(poses[p + 4], poses[p + 5], poses[p + 6], poses[p + 3]);
  }
  needsRender = true;
}

let latest = null; // the newest state not drawn yet
let latestImage = null; // the newest camera JPEG not drawn yet, with its state
let lastPaint = -Infinity;
function animate(now) {
  if (!cheap || now - lastPaint >= 1000 / PAINT_FPS_CPU - 2) paint(now);
  requestAnimationFrame(animate);
}

function paint(now) {
  if (paintOnce()) { lastPaint = now; stats.paints += 1; }
}

function paintOnce() { // whether anything was drawn
  let drew = false;
  if (latest) {
    const st = latest;
    latest = null;
    applyPoses(st.poses);
    showState(st);
    showCamera(st.camera_connected, st.camera_fps);
    drew = true;
  }
  if (latestImage) {
    drawImage(latestImage.buffer, latestImage.state);
    latestImage = null;
    drew = true;
  }
  if (renderer && needsRender && bodies.length) {
    renderer.render(scene, camera);
    stats.renders += 1;
    needsRender = false;
    drew = true;
  }
  return drew;
}

// ------------------------------------------------------------------ the camera image
const cam = $("camera");
const cctx = cam.getContext("2d");
let pendingImageFor = null; // the state whose JPEG comes next

async function drawImage(buffer, state) {
  const bitmap = await createImageBitmap(new Blob([buffer], { type: "image/jpeg" }));
  stats.images += 1;
  if (cam.width !== bitmap.width || cam.height !== bitmap.height) { cam.width = bitmap.width; cam.height = bitmap.height; }
  cctx.drawImage(bitmap, 0, 0);
  bitmap.close();
  const marks = state.landmarks;
  if (!marks) return;
  cctx.lineWidth = 2;
  cctx.strokeStyle = "#f5f5f5";
  cctx.beginPath();
  bones.forEach((parent, child) => {
    if (parent < 0) return;
    cctx.moveTo(marks[parent][0], marks[parent][1]);
    cctx.lineTo(marks[child][0], marks[child][1]);
  });
  cctx.stroke();
  marks.forEach(([u, v], i) => {
    cctx.fillStyle = i % 4 === 0 ? "#e63c32" : "#3cc850";
    cctx.beginPath();
    cctx.arc(u, v, i % 4 === 0 ? 5 : 4, 0, 2 * Math.PI);
    cctx.fill();
  });
}

// ------------------------------------------------------------------ the state panel
// The panel writes only what changed: every write costs a relayout and a repaint.
const shown = new Map();
function changed(key, value) {
  if (shown.get(key) === value) return false;
  shown.set(key, value);
  return true;
}
function setText(id, text) { if (changed(id, text)) $(id).textContent = text; }
function setDisabled(id, disabled) { if (changed(`${id}.disabled`, disabled)) $(id).disabled = disabled; }
function bar(id, value) {
  const width = `${Math.round(100 * Math.min(Math.max(value, 0), 1))}%`;
  if (changed(id, width)) $(id).firstElementChild.style.width = width;
}

function showState(st) {
  const s = st.status;
  if (changed("mode", s.mode)) {
    const mode = $("mode");
    mode.textContent = s.mode.toUpperCase();
    mode.style.color = { recording: "var(--red)", ready: "var(--green)", saved: "var(--green)", calibrating: "var(--yellow)" }[s.mode] || "";
  }
  // A session started with the operator's calibration shows it as done.
  const calibration = st.calibrated && s.mode !== "calibrating" ? 1 : s.calibration_progress;
  bar("calbar", calibration);
  setText("cal", calibration.toFixed(2));
  bar("confbar", s.confidence);
  setText("conf", s.confidence.toFixed(2));
  bar("timebar", st.horizon_s ? s.elapsed / st.horizon_s : 0);
  setText("time", `${s.elapsed.toFixed(1)} s`);
  setText("stage", s.stage || "-");
  setText("demos", String(st.demos));
  setText("episodes", String(st.episodes_saved));
  const last = st.last_episode;
  setText("last", last ? `(last: ${last.success ? "success" : "no success"}, ${last.steps} steps${last.path ? "" : ", discarded"})` : "");
  const c = st.config;
  setText("task", `${s.task}  ${c.task === "relocate" ? c.object : ""}  (${c.hand} hand)`);
  let hint = "";
  if (!st.camera_connected) hint = s.mode === "recording"
    ? "Camera disconnected: the hand holds still and the episode is paused. Reconnect the camera to go on, or Save / Discard it."
    : "No camera: open the camera page on a phone or this computer.";
  else if (s.mode === "calibrating") hint = `Hold your hand flat and still, facing the camera. ${s.calibration_hint || ""}`;
  else if (s.mode === "recording" && !s.tracking) hint = "Hand lost: the robot holds still.";
  else if (s.mode === "ready" || s.mode === "saved") hint = "Press Start (s) to record an episode.";
  setText("hint", hint);
  // A stage that failed and was restarted stays on the page for a while (the server clears it).
  setText("alert", st.warning || "");
  const recording = s.mode === "recording";
  const idle = s.mode === "ready" || s.mode === "saved";
  setDisabled("start", !idle);
  for (const id of ["save", "discard", "reset"]) setDisabled(id, !recording);
  setDisabled("recalibrate", !idle);
  for (const id of ["seltask", "selhand", "apply"]) setDisabled(id, recording);
  setDisabled("selobject", recording || $("seltask").value !== "relocate");
}

function setPill(id, text, ok) {
  setText(id, text);
  const kind = "pill " + (ok ? "ok" : "bad");
  if (changed(`${id}.class`, kind)) $(id).className = kind;
}

function showCamera(connected, fps) { setPill("cam", connected ? `camera: ${fps.toFixed(0)} fps` : "camera: none", connected); }

// ------------------------------------------------------------------ the socket
let ws = null;
const stateTimes = [];
function send(obj) { if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj)); }

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${scheme}://${location.host}/ws/operator${location.search}`);
  ws.binaryType = "arraybuffer";
  let busy = false;
  ws.onopen = () => setPill("link", "connected", true);
  ws.onclose = () => {
    if (!busy) setPill("link", "disconnected", false);
    setTimeout(connect, busy ? 5000 : 1000);
  };
  ws.onmessage = (event) => {
    if (typeof event.data !== "string") {
      if (pendingImageFor) latestImage = { buffer: event.data, state: pendingImageFor };
      pendingImageFor = null;
      return;
    }
    const msg = JSON.parse(event.data);
    if (msg.type === "scene") buildScene(msg);
    else if (msg.type === "camera") showCamera(msg.connected, msg.fps);
    else if (msg.type === "state") {
      stats.states += 1;
      stats.lastState = msg;
      stateTimes.push(performance.now());
      latest = msg; // drawn at the next paint
      pendingImageFor = msg.has_image ? msg : null;
    } else if (msg.type === "busy") {
      busy = true; setPill("link", "busy", false); setText("hint", msg.message);
    } else if (msg.type === "warning") setText("alert", msg.message);
    else if (msg.type === "error") setText("alert", `The pipeline stopped: ${msg.message}`);
    else if (msg.type === "choices") addObjectChoices(msg.objects);
  };
}

function addObjectChoices(names) {
  // The page lists the task's own objects; those added from meshes come from the server.
  const select = $("selobject");
  const known = new Set([...select.options].map((o) => o.value));
  for (const name of Array.isArray(names) ? names : []) {
    if (typeof name !== "string" || known.has(name)) continue;
    const option = document.createElement("option");
    option.value = name;
    option.textContent = `${name} (added)`;
    select.appendChild(option);
    known.add(name);
  }
}

let paintsBefore = 0;
setInterval(() => {
  const now = performance.now();
  while (stateTimes.length && now - stateTimes[0] > 1000) stateTimes.shift();
  stats.fps = stateTimes.length;
  stats.paintFps = stats.paints - paintsBefore;
  paintsBefore = stats.paints;
  setText("rates", `view ${stats.fps} updates/s, ${stats.paintFps} drawn`);
  send({ type: "stats", fps: stats.fps, paint_fps: stats.paintFps });
}, 1000);

// ------------------------------------------------------------------ buttons and keys
document.querySelectorAll("button[data-command]").forEach((b) => {
  b.onclick = () => send({ type: "command", command: b.dataset.command });
});
document.addEventListener("keydown", (e) => {
  if (e.target instanceof HTMLSelectElement || e.ctrlKey || e.metaKey || e.altKey) return;
  const command = KEYS[e.key.toLowerCase()];
  if (command && !$(command).disabled) send({ type: "command", command });
});
$("seltask").onchange = () => setDisabled("selobject", $("seltask").value !== "relocate");
$("apply").onclick = () => send({
  type: "configure", task: $("seltask").value, hand: $("selhand").value,
  object: $("seltask").value === "relocate" ? $("selobject").value : null,
});

resize();
requestAnimationFrame(animate);
connect();
