// The InterDiff viewer: choose an object and a past, stream a forecast from this service's
// public HTTP API, and watch it in 3D as its windows arrive. Units: metres, z up, 30 fps.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const FPS = 30;
// The SMPL body joints' bones (joint index pairs) and the wrists, by name.
const BONES = [[0, 1], [0, 2], [0, 3], [1, 4], [2, 5], [3, 6], [4, 7], [5, 8], [6, 9], [7, 10],
  [8, 11], [9, 12], [9, 13], [9, 14], [12, 15], [13, 16], [14, 17], [16, 18], [17, 19],
  [18, 20], [19, 21]];
const WRIST = { l: 20, r: 21 };
const COLOURS = [0xe64d33, 0x3380e6, 0x33b34d, 0xcc801a, 0x994dcc, 0x1ab3b3];
const PAST_COLOUR = 0x8c8c8c;
const $ = (id) => document.getElementById(id);

const state = {
  past: null,        // {joints: H x 22 x 3, object_rotation: H x 4, object_translation: H x 3}
  samples: [],       // [sample] -> {joints: [], rot: [], trans: []} of the future frames
  windows: [],       // each window's diagnostics
  summary: null,
  frame: 0,
  playing: true,
  streaming: false,
  shape: null,       // the object's {kind, vertices, faces}
};

// ---- the service's API ---------------------------------------------------------------------

function headers(extra = {}) {
  const key = $("key").value.trim();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
}

class ServiceError extends Error {}

async function failure(r) {
  // The service's error body is {"error", "field", "code"}; shown as it is.
  const text = await r.text();
  return new ServiceError(`HTTP ${r.status}: ${text}`);
}

async function api(path, options = {}) {
  const r = await fetch(path, { ...options, headers: headers(options.headers) });
  if (!r.ok) throw await failure(r);
  return r.json();
}

function showError(e) {
  $("error").hidden = false;
  $("error").textContent = e instanceof ServiceError ? e.message : `${e.name}: ${e.message}`;
  setStatus("error");
}

function setStatus(text) { $("status").textContent = text; }

// ---- pasts: examples, .json and .npz files -------------------------------------------------

async function loadExamples() {
  const index = await (await fetch("examples/index.json")).json();
  for (const ex of index) {
    const o = document.createElement("option");
    o.value = ex.file;
    o.textContent = `${ex.name} (${ex.object})`;
    $("example").append(o);
  }
  const wanted = new URLSearchParams(location.search).get("example");
  if (wanted) $("example").value = wanted;
  await chooseExample();
}

async function chooseExample() {
  const ex = await (await fetch(`examples/${$("example").value}`)).json();
  setPast(ex.past, `${ex.name}: ${ex.source}; ${ex.licence}`);
}

function setPast(past, info) {
  for (const k of ["joints", "object_rotation", "object_translation"]) {
    if (!Array.isArray(past[k])) throw new Error(`the past has no ${k} array`);
  }
  state.past = past;
  state.samples = [];
  state.windows = [];
  $("past-info").textContent = `${past.joints.length} frames. ${info}`;
  renderWindows();
  // Look at the person's last observed pelvis, from the same side as before.
  const [x, y] = past.joints[past.joints.length - 1][0];
  const offset = camera.position.clone().sub(controls.target);
  controls.target.set(x, y, 0.8);
  camera.position.copy(controls.target).add(offset);
  setFrame(past.joints.length - 1);
}

async function readNpz(buffer) {
  // An .npz is a zip of .npy files (stored or deflated, zip64 extras as numpy writes them).
  const view = new DataView(buffer);
  let eocd = buffer.byteLength - 22;
  while (eocd >= 0 && view.getUint32(eocd, true) !== 0x06054b50) eocd--;
  if (eocd < 0) throw new Error("not a zip (.npz) file");
  const count = view.getUint16(eocd + 10, true);
  let p = view.getUint32(eocd + 16, true);
  const out = {};
  for (let i = 0; i < count; i++) {
    if (view.getUint32(p, true) !== 0x02014b50) throw new Error("broken zip directory");
    const method = view.getUint16(p + 10, true);
    let size = view.getUint32(p + 20, true);
    let offset = view.getUint32(p + 42, true);
    const nameLen = view.getUint16(p + 28, true), extraLen = view.getUint16(p + 30, true);
    const commentLen = view.getUint16(p + 32, true);
    const name = new TextDecoder().decode(new Uint8Array(buffer, p + 46, nameLen));
    let usize = view.getUint32(p + 24, true);
    for (let e = p + 46 + nameLen; e < p + 46 + nameLen + extraLen;) {
      const id = view.getUint16(e, true), len = view.getUint16(e + 2, true);
      if (id === 1) {  // zip64: the fields that are 0xffffffff above, in this order
        let q = e + 4;
        if (usize === 0xffffffff) { usize = Number(view.getBigUint64(q, true)); q += 8; }
        if (size === 0xffffffff) { size = Number(view.getBigUint64(q, true)); q += 8; }
        if (offset === 0xffffffff) { offset = Number(view.getBigUint64(q, true)); }
      }
      e += 4 + len;
    }
    const start = offset + 30 + view.getUint16(offset + 26, true) + view.getUint16(offset + 28, true);
    let bytes = new Uint8Array(buffer, start, size);
    if (method === 8) {
      const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate-raw"));
      bytes = new Uint8Array(await new Response(stream).arrayBuffer());
    } else if (method !== 0) {
      throw new Error(`${name}: unsupported zip compression ${method}`);
    }
    out[name.replace(/\.npy$/, "")] = readNpy(bytes, name);
    p += 46 + nameLen + extraLen + commentLen;
  }
  return out;
}

function readNpy(bytes, name) {
  const b = bytes.slice();  // aligned copy
  const view = new DataView(b.buffer);
  if (b[0] !== 0x93 || String.fromCharCode(...b.slice(1, 6)) !== "NUMPY") {
    throw new Error(`${name}: not an .npy array`);
  }
  const major = b[6];
  const hlen = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const hstart = major === 1 ? 10 : 12;
  const header = new TextDecoder().decode(b.slice(hstart, hstart + hlen));
  const descr = /'descr':\s*'([^']+)'/.exec(header)?.[1];
  const shape = (/'shape':\s*\(([^)]*)\)/.exec(header)?.[1] || "").split(",")
    .map((s) => s.trim()).filter(Boolean).map(Number);
  if (/'fortran_order':\s*True/.test(header)) throw new Error(`${name}: Fortran order`);
  const types = { "<f8": Float64Array, "<f4": Float32Array };
  if (!types[descr]) throw new Error(`${name}: dtype ${descr} (expected float32 or float64)`);
  const data = new types[descr](b.buffer, hstart + hlen);
  return nest(Array.from(data), shape);
}

function nest(flat, shape) {
  if (shape.length <= 1) return flat;
  const step = shape.slice(1).reduce((a, c) => a * c, 1);
  const out = [];
  for (let i = 0; i < shape[0]; i++) out.push(nest(flat.slice(i * step, (i + 1) * step), shape.slice(1)));
  return out;
}

async function uploadPast(file) {
  if (file.name.endsWith(".json")) {
    const j = JSON.parse(await file.text());
    setPast(j.past || j, `${file.name} (uploaded)`);
  } else {
    const a = await readNpz(await file.arrayBuffer());
    setPast({ joints: a.joints, object_rotation: a.object_rotation,
              object_translation: a.object_translation }, `${file.name} (uploaded)`);
  }
}

// ---- objects --------------------------------------------------------------------------------

function knownObjects() {
  return JSON.parse(localStorage.getItem("interdiff.objects") || "{}");
}

function remember(id, name) {
  const known = { ...knownObjects(), [id]: name };
  localStorage.setItem("interdiff.objects", JSON.stringify(known));
  listObjects();
}

function listObjects() {
  $("known-objects").replaceChildren(...Object.entries(knownObjects()).map(([id, name]) => {
    const o = document.createElement("option");
    o.value = id;
    o.textContent = name;
    return o;
  }));
}

async function uploadMesh(file) {
  setStatus(`registering ${file.name} ...`);
  const form = new FormData();
  form.append("file", file, file.name);
  const s = await api("../v1/objects", { method: "POST", body: form });
  remember(s.object_id, s.name);
  $("object").value = s.object_id;
  await chooseObject();
  setStatus(`registered ${s.name}: ${s.object_id}`);
}

async function chooseObject() {
  const id = $("object").value.trim();
  if (!id) return;
  const shape = await api(`../v1/objects/${encodeURIComponent(id)}/shape`);
  state.shape = shape;
  buildObjects();
  draw();
}

// ---- the scene ------------------------------------------------------------------------------

const canvas = $("view");
let renderer;
try {
  renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
} catch (e) {
  setStatus("this browser cannot draw WebGL");
  throw e;
}
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xf4f4f2);
const camera = new THREE.PerspectiveCamera(45, 1, 0.01, 100);
camera.up.set(0, 0, 1);  // the service's frames are z up
camera.position.set(2.4, -2.6, 1.7);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0, 0.8);
scene.add(new THREE.HemisphereLight(0xffffff, 0x888888, 2.5));
const grid = new THREE.GridHelper(10, 20, 0xaaaaaa, 0xdddddd);
grid.rotation.x = Math.PI / 2;  // onto the floor, z = 0
scene.add(grid);

// One figure per sample (and one for the past): bones, joints, the object.
const figures = [];
function figure(colour) {
  const positions = new Float32Array(BONES.length * 2 * 3);
  const bones = new THREE.LineSegments(new THREE.BufferGeometry(),
    new THREE.LineBasicMaterial({ color: colour }));
  bones.geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  const joints = new THREE.Points(new THREE.BufferGeometry(),
    new THREE.PointsMaterial({ color: colour, size: 0.04 }));
  joints.geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(66), 3));
  const contact = new THREE.Mesh(new THREE.SphereGeometry(0.05, 16, 12),
    new THREE.MeshBasicMaterial({ color: 0xffcc00 }));
  contact.visible = false;
  const f = { bones, joints, contact, object: null, colour };
  scene.add(bones, joints, contact);
  return f;
}

function buildObjects() {
  for (const f of figures) {
    if (f.object) scene.remove(f.object);
    f.object = null;
    if (!state.shape) continue;
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(
      new Float32Array(state.shape.vertices.flat()), 3));
    if (state.shape.faces) {
      g.setIndex(state.shape.faces.flat());
      g.computeVertexNormals();
      f.object = new THREE.Mesh(g, new THREE.MeshStandardMaterial({
        color: f.colour, transparent: true, opacity: 0.45, side: THREE.DoubleSide }));
    } else {
      f.object = new THREE.Points(g, new THREE.PointsMaterial({ color: f.colour, size: 0.02 }));
    }
    scene.add(f.object);
  }
}

function ensureFigures(n) {
  while (figures.length < n + 1) figures.push(figure(figures.length ? COLOURS[(figures.length - 1) % COLOURS.length] : PAST_COLOUR));
  buildObjects();
  $("legend").replaceChildren(...figures.slice(0, n + 1).map((f, i) => {
    const li = document.createElement("li");
    const sw = document.createElement("span");
    sw.style.background = `#${f.colour.toString(16).padStart(6, "0")}`;
    const consensus = state.summary && i - 1 === state.summary.consensus_sample && n > 1;
    li.append(sw, i === 0 ? "past" : `sample ${i - 1}${consensus ? " (consensus)" : ""}`);
    return li;
  }));
}

function pose(f, joints, rot, trans, visible) {
  for (const o of [f.bones, f.joints, f.object]) if (o) o.visible = visible;
  f.contact.visible = false;
  if (!visible) return;
  const bp = f.bones.geometry.attributes.position;
  BONES.forEach(([a, b], i) => {
    bp.setXYZ(2 * i, ...joints[a]);
    bp.setXYZ(2 * i + 1, ...joints[b]);
  });
  bp.needsUpdate = true;
  const jp = f.joints.geometry.attributes.position;
  joints.forEach((j, i) => jp.setXYZ(i, ...j));
  jp.needsUpdate = true;
  if (f.object) {
    f.object.quaternion.set(...rot);  // x y z w, as the service sends it
    f.object.quaternion.normalize();
    f.object.position.set(...trans);
  }
}

function framesAvailable() {
  const past = state.past ? state.past.joints.length : 0;
  return past + (state.samples[0]?.joints.length || 0);
}

function windowAt(futureFrame) {
  return state.windows.find((w) => futureFrame >= w.first_frame
    && futureFrame < w.first_frame + w.frames);
}

function draw() {
  if (!state.past) return;
  const h = state.past.joints.length;
  const i = Math.min(state.frame, framesAvailable() - 1);
  ensureFigures(state.samples.length);
  if (i < h) {
    pose(figures[0], state.past.joints[i], state.past.object_rotation[i],
      state.past.object_translation[i], true);
    figures.slice(1).forEach((f) => pose(f, null, null, null, false));
    $("frame-label").textContent = `past frame ${i - h + 1}`;
  } else {
    pose(figures[0], null, null, null, false);
    const k = i - h;
    const w = windowAt(k);
    state.samples.forEach((s, n) => {
      const f = figures[n + 1];
      pose(f, s.joints[k], s.rot[k], s.trans[k], true);
      const p = w?.plausibility?.[n];
      if (p?.hand_contact && p.contact_marker) {
        f.contact.position.set(...s.joints[k][WRIST[p.contact_marker[0]] ?? WRIST.r]);
        f.contact.visible = true;
      }
    });
    $("frame-label").textContent = `forecast +${k + 1}${w ? ` (window ${w.index})` : ""}`;
  }
  $("frame").max = String(Math.max(0, framesAvailable() - 1));
  $("frame").value = String(i);
}

function setFrame(i) {
  state.frame = i;
  draw();
}

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas;
  if (canvas.width !== w || canvas.height !== h) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
  }
}

let last = performance.now();
function loop(now) {
  resize();
  if (state.playing && state.past && now - last >= 1000 / FPS) {
    last = now;
    const n = framesAvailable();
    if (state.frame < n - 1) setFrame(state.frame + 1);
    else if (!state.streaming && n > state.past.joints.length) setFrame(0);
  }
  controls.update();
  renderer.render(scene, camera);
  requestAnimationFrame(loop);
}

// ---- the forecast stream --------------------------------------------------------------------

function renderWindows() {
  $("windows").tBodies[0].replaceChildren(...state.windows.map((w) => {
    const tr = document.createElement("tr");
    const p = w.plausibility?.[0];
    const plaus = p ? `body in object ${p.body_into_object_mm.toFixed(0)} mm, object in body `
      + `${p.object_into_body_mm.toFixed(0)} mm, ground ${p.ground_penetration_mm.toFixed(0)} mm`
      + `${p.hand_contact ? `, contact ${p.contact_marker}` : ""}` : "-";
    for (const text of [w.index, `${w.first_frame}-${w.first_frame + w.frames - 1}`,
      w.reference ?? "-", w.corrected_steps.length, w.compute_seconds.toFixed(2), plaus]) {
      const td = document.createElement("td");
      td.textContent = String(text);
      tr.append(td);
    }
    return tr;
  }));
}

function addWindow(msg) {
  msg.frames.forEach((frames, s) => {
    state.samples[s] ??= { joints: [], rot: [], trans: [] };
    for (const f of frames) {
      state.samples[s].joints.push(f.joints);
      state.samples[s].rot.push(f.object_rotation);
      state.samples[s].trans.push(f.object_translation);
    }
  });
  state.windows.push(msg.diagnostics);
  renderWindows();
}

async function forecast() {
  $("error").hidden = true;
  setStatus("starting ...");
  if (!state.past) throw new Error("choose a past first");
  const objectId = $("object").value.trim();
  if (!objectId) throw new Error("give a registered object id (or register a mesh)");
  if (!state.shape || state.shape.object_id !== objectId) await chooseObject();
  const body = { object_id: objectId, past: state.past };
  for (const k of ["horizon", "samples", "steps"]) {
    if ($(k).value) body[k] = Number($(k).value);
  }
  if ($("correction").value) body.correction = $("correction").value;
  state.samples = [];
  state.windows = [];
  state.summary = null;
  renderWindows();
  state.streaming = true;
  setFrame(state.past.joints.length - 1);
  setStatus("streaming ...");
  $("run").disabled = true;
  try {
    const r = await fetch("../v1/predict/stream", {
      method: "POST", headers: headers({ "Content-Type": "application/json" }),
      body: JSON.stringify(body) });
    if (!r.ok) throw await failure(r);
    const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffered = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffered += value;
      let nl;
      while ((nl = buffered.indexOf("\n")) >= 0) {
        const line = buffered.slice(0, nl).trim();
        buffered = buffered.slice(nl + 1);
        if (!line) continue;
        const msg = JSON.parse(line);
        // A seed is a 64-bit integer, beyond a JavaScript number's exact range: keep its text.
        if (msg.type === "summary") msg.seed = /"seed":(\d+)/.exec(line)?.[1] ?? msg.seed;
        if (msg.type === "window") {
          addWindow(msg);
          setStatus(`streaming ... ${state.samples[0].joints.length} frames`);
        } else if (msg.type === "summary") {
          state.summary = msg;
        } else if (msg.type === "error") {
          throw new ServiceError(`stream error: ${JSON.stringify(msg)}`);
        }
      }
    }
    if (!state.summary) throw new Error("the stream ended without its summary");
    const s = state.summary;
    setStatus(`done: ${s.samples} sample(s) x ${s.horizon} frames, ${s.correction_mode}, `
      + `seed ${s.seed}, ${s.compute_seconds.toFixed(1)} s`);
    ensureFigures(state.samples.length);
  } finally {
    state.streaming = false;
    $("run").disabled = false;
  }
}

// ---- wiring ---------------------------------------------------------------------------------

function guarded(fn) {
  return (...args) => fn(...args).catch(showError);
}

$("key").value = localStorage.getItem("interdiff.key") || "";
$("key").addEventListener("change", guarded(async () => {
  localStorage.setItem("interdiff.key", $("key").value);
  $("error").hidden = true;
  if ($("object").value) await chooseObject();
}));
$("example").addEventListener("change", guarded(chooseExample));
$("past-file").addEventListener("change", guarded(async (e) => uploadPast(e.target.files[0])));
$("mesh").addEventListener("change", guarded(async (e) => uploadMesh(e.target.files[0])));
$("object").addEventListener("change", guarded(chooseObject));
$("run").addEventListener("click", guarded(forecast));
$("frame").addEventListener("input", () => { state.playing = false; setFrame(Number($("frame").value)); });
$("play").addEventListener("click", () => { state.playing = !state.playing; });

const params = new URLSearchParams(location.search);
if (params.get("object")) $("object").value = params.get("object");
listObjects();
requestAnimationFrame(loop);
guarded(async () => {
  await loadExamples();
  if ($("object").value) await chooseObject();
})();
