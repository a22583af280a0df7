// The Sideview viewer: shows a textured .glb of POST /texture (or of a job's result) in 3D.
//
// Sources: ?src=URL (same origin, or a data: URL), a file dropped on the page, or the file input.
// Everything, three.js included, is bundled at build time (viewer/build.mjs): the page works offline.
//
// window.__sideview is the page's state for tests and scripts:
//   ready           true once a model is drawn (false again while another one loads)
//   meshes          three.js meshes drawn (one per glTF primitive)
//   buildings       glTF meshes (CONVENTIONS.md: one mesh per building)
//   faces           distinct model faces named by the primitives' extras.face_ids
//   triangles       triangles drawn
//   visibleFraction mean over faces of extras.visible_fraction (null when no primitive has one)
//   viewDirection   unit vector from the model's centre to the first camera position (glTF axes)
//   error           null, or the message shown to the user
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const BACKGROUND = 0x1e2228;
// /texture's textured faces are unlit (KHR_materials_unlit: the imagery carries the sun's shading
// already); the lights are for the rest (the neutral fill of unseen faces, other glbs): mostly
// ambient, with a sun that tells walls from roofs. Units are three.js's physical ones (pi = albedo).
const AMBIENT_INTENSITY = 0.7 * Math.PI;
const SUN_INTENSITY = 0.45 * Math.PI;
// The first view looks down at 35 deg from where the image saw the walls (see viewAzimuth); glTF is
// +Y up with model north at -Z (CONVENTIONS.md), so the fallback, south-east, is (+X, +Z).
const VIEW_ELEVATION = THREE.MathUtils.degToRad(35);
const FALLBACK_AZIMUTH = new THREE.Vector3(1, 0, 1).normalize();
// The textured surfaces' horizontal normals must agree this much (|sum| / sum of |n|) to set the view.
const MIN_FACING_AGREEMENT = 0.2;
const FIT_MARGIN = 1.1;        // the first view leaves 10 % of the field of view around the model
const JOB_POLL_MS = 2000;      // a job's result answers 409 while the job runs: ask again this often
const JOB_WAIT_MS = 30 * 60 * 1000;

const state = {
  ready: false, meshes: 0, buildings: 0, faces: 0, triangles: 0, visibleFraction: null,
  viewDirection: null, error: null,
};
window.__sideview = state;

const $ = (id) => document.getElementById(id);
const statusLine = $('status');

function setStatus(text, isError = false) {
  statusLine.textContent = text;
  statusLine.classList.toggle('error', isError);
}

function fail(message) {
  state.ready = false;
  state.error = message;
  setStatus(message, true);
  console.error('sideview viewer:', message);
}

// --- scene -------------------------------------------------------------------------------------

let renderer;
try {
  renderer = new THREE.WebGLRenderer({ canvas: $('scene'), antialias: true });
} catch (err) {
  fail(`WebGL is not available in this browser: ${err.message}`);
}
const scene = new THREE.Scene();
scene.background = new THREE.Color(BACKGROUND);
scene.add(new THREE.AmbientLight(0xffffff, AMBIENT_INTENSITY));
const sun = new THREE.DirectionalLight(0xffffff, SUN_INTENSITY);
scene.add(sun, sun.target);
const camera = new THREE.PerspectiveCamera(45, 1, 0.1, 1000);
const controls = renderer ? new OrbitControls(camera, renderer.domElement) : null;
let model = null;

// Render on demand (orbiting, resizing, loading), not in a loop: an idle page costs nothing.
function render() {
  if (renderer) renderer.render(scene, camera);
}
controls?.addEventListener('change', render);

function resize() {
  if (!renderer) return;
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setSize(window.innerWidth, window.innerHeight, false);
  camera.aspect = window.innerWidth / Math.max(1, window.innerHeight);
  camera.updateProjectionMatrix();
  render();
}
window.addEventListener('resize', resize);
resize();

const isTextured = (mesh) => [mesh.material].flat().some((m) => m.map);

/**
 * The horizontal direction the textured surfaces face, area-weighted: the image saw those (an
 * aerial tile sees the walls that face its nadir), the others carry only the neutral fill, so that
 * is where the first view should come from. Null when they do not agree on one (a closed textured
 * mesh, roofs only): then the fallback.
 */
function viewAzimuth(object) {
  const [a, b, c] = [new THREE.Vector3(), new THREE.Vector3(), new THREE.Vector3()];
  const sum = new THREE.Vector3();
  let total = 0;
  object.updateMatrixWorld(true);
  object.traverse((node) => {
    if (!node.isMesh || !isTextured(node)) return;
    const position = node.geometry.attributes.position;
    const index = node.geometry.index;
    const count = index ? index.count : position.count;
    const vertex = (i) => (index ? index.getX(i) : i);
    for (let i = 0; i + 2 < count; i += 3) {
      a.fromBufferAttribute(position, vertex(i)).applyMatrix4(node.matrixWorld);
      b.fromBufferAttribute(position, vertex(i + 1)).applyMatrix4(node.matrixWorld);
      c.fromBufferAttribute(position, vertex(i + 2)).applyMatrix4(node.matrixWorld);
      c.sub(a).cross(b.sub(a)).negate(); // (b - a) x (c - a): twice the area times the normal
      c.y = 0;
      sum.add(c);
      total += c.length();
    }
  });
  return total > 0 && sum.length() >= MIN_FACING_AGREEMENT * total ? sum.normalize() : null;
}

/**
 * Look at the model from ``viewAzimuth`` (35 deg up), from just far enough for all of it to be in
 * view, and orbit about its bounding box's centre. Returns the view direction.
 */
function frame(object) {
  const box = new THREE.Box3().setFromObject(object);
  const center = box.getCenter(new THREE.Vector3());
  const radius = Math.max(box.getBoundingSphere(new THREE.Sphere()).radius, 1e-3);
  const azimuth = viewAzimuth(object) ?? FALLBACK_AZIMUTH;
  const direction = azimuth.clone().multiplyScalar(Math.cos(VIEW_ELEVATION));
  direction.y = Math.sin(VIEW_ELEVATION);
  // A point at (x, y) across and z towards the camera is in view from distance d when
  // |x| <= (d - z) tan(hfov / 2) and |y| <= (d - z) tan(vfov / 2).
  const right = new THREE.Vector3().crossVectors(camera.up, direction).normalize();
  const up = new THREE.Vector3().crossVectors(direction, right);
  const tanV = Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2) / FIT_MARGIN;
  const tanH = tanV * camera.aspect;
  // Every vertex, not the box's corners: a city block's box is mostly air (one tower sets its top).
  let distance = 0;
  const p = new THREE.Vector3();
  object.traverse((node) => {
    if (!node.isMesh) return;
    const position = node.geometry.attributes.position;
    for (let i = 0; i < position.count; i += 1) {
      p.fromBufferAttribute(position, i).applyMatrix4(node.matrixWorld).sub(center);
      const z = p.dot(direction);
      distance = Math.max(distance, z + Math.abs(p.dot(right)) / tanH, z + Math.abs(p.dot(up)) / tanV);
    }
  });
  distance = Math.max(distance, 2 * radius * 1e-3);
  camera.position.copy(center).addScaledVector(direction, distance);
  controls.target.copy(center);
  controls.maxDistance = 20 * (distance + radius);
  camera.near = distance / 1000;
  camera.far = controls.maxDistance + 2 * radius; // nothing is cut off however far one zooms out
  camera.updateProjectionMatrix();
  controls.update();
  // The sun stands high in the south-west of the model, whatever its size.
  sun.position.copy(center).add(new THREE.Vector3(-0.5, 1.0, 0.6).multiplyScalar(radius));
  sun.target.position.copy(center);
  return direction;
}

function dispose(object) {
  object.traverse((node) => {
    if (!node.isMesh) return;
    node.geometry.dispose();
    for (const material of [node.material].flat()) {
      for (const value of Object.values(material)) if (value?.isTexture) value.dispose();
      material.dispose();
    }
  });
}

// --- model statistics --------------------------------------------------------------------------

/**
 * Buildings, faces and the mean visible fraction from the glTF JSON (three.js does not keep
 * primitive extras). visible_fraction may be one number per primitive or one per face_ids entry;
 * the mean is over faces, a primitive without face_ids counting as one face.
 */
function summarize(json) {
  const faceIds = new Set();
  let weighted = 0;
  let weight = 0;
  for (const mesh of json.meshes ?? []) {
    for (const primitive of mesh.primitives ?? []) {
      const extras = primitive.extras ?? {};
      const ids = Array.isArray(extras.face_ids) ? extras.face_ids : [];
      for (const id of ids) faceIds.add(id);
      const vf = extras.visible_fraction;
      if (Array.isArray(vf)) {
        for (const v of vf) if (Number.isFinite(v)) { weighted += v; weight += 1; }
      } else if (Number.isFinite(vf)) {
        const n = Math.max(1, ids.length);
        weighted += vf * n;
        weight += n;
      }
    }
  }
  return {
    buildings: (json.meshes ?? []).length,
    faces: faceIds.size,
    visibleFraction: weight > 0 ? weighted / weight : null,
    origin: json.scenes?.[json.scene ?? 0]?.extras?.origin ?? null,
  };
}

function showInfo(source, stats) {
  $('info-source').textContent = source;
  $('info-buildings').textContent = String(stats.buildings);
  $('info-faces').textContent = stats.faces ? String(stats.faces) : 'not given';
  $('info-triangles').textContent = String(stats.triangles);
  $('info-visible').textContent =
    stats.visibleFraction === null ? 'not given' : `${(100 * stats.visibleFraction).toFixed(1)} %`;
  $('info-origin').textContent = Array.isArray(stats.origin)
    ? stats.origin.map((v) => Number(v).toFixed(2)).join(', ') : 'not given';
  $('info').hidden = false;
}

// --- loading -----------------------------------------------------------------------------------

const loader = new GLTFLoader();
let generation = 0; // a newer load wins over one still waiting for its data

/** A .glb starts with the magic "glTF", a .gltf with a JSON object; say so plainly otherwise. */
function checkGltf(buffer) {
  const head = new TextDecoder().decode(new Uint8Array(buffer, 0, Math.min(64, buffer.byteLength)));
  if (!head.startsWith('glTF') && !head.trimStart().startsWith('{')) {
    throw new Error('this is not a glTF file (.glb)');
  }
}

async function show(buffer, source, basePath, token) {
  checkGltf(buffer);
  const gltf = await loader.parseAsync(buffer, basePath);
  if (token !== generation) return;
  let meshes = 0;
  let triangles = 0;
  gltf.scene.traverse((node) => {
    if (!node.isMesh) return;
    meshes += 1;
    const g = node.geometry;
    triangles += (g.index ? g.index.count : g.attributes.position.count) / 3;
  });
  if (meshes === 0) throw new Error('the glb holds no meshes');
  if (model) {
    scene.remove(model);
    dispose(model);
  }
  model = gltf.scene;
  scene.add(model);
  const direction = frame(model);
  const stats = { ...summarize(gltf.parser.json), triangles };
  Object.assign(state, {
    meshes, triangles, buildings: stats.buildings, faces: stats.faces,
    visibleFraction: stats.visibleFraction, viewDirection: direction.toArray(), error: null,
  });
  showInfo(source, stats);
  setStatus('Drag to orbit, right-drag to pan, scroll to zoom.');
  render();
  // Ready once the drawn frame has reached the screen, so a screenshot then shows the model.
  requestAnimationFrame(() => requestAnimationFrame(() => {
    if (token === generation) state.ready = true;
  }));
}

async function load(getBuffer, source, basePath = '') {
  const token = ++generation;
  Object.assign(state, { ready: false, error: null });
  setStatus(`Loading ${source} ...`);
  try {
    if (!renderer) throw new Error('WebGL is not available in this browser');
    const buffer = await getBuffer(token);
    if (token === generation) await show(buffer, source, basePath, token);
  } catch (err) {
    if (token === generation) fail(`${source}: ${err.message ?? err}`);
  }
}

/** The problem+json detail of an error response, or its status text. */
async function problemDetail(response) {
  try {
    const body = await response.json();
    return body.detail || body.title || response.statusText;
  } catch {
    return response.statusText;
  }
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

/** Fetch a glb; a 409 (the job is still running) is asked again until the job is done. */
async function fetchGlb(url, token) {
  const deadline = Date.now() + JOB_WAIT_MS;
  for (;;) {
    const response = await fetch(url, { headers: { Accept: 'model/gltf-binary' } });
    if (response.ok) return response.arrayBuffer();
    const detail = await problemDetail(response);
    if (response.status !== 409 || Date.now() > deadline || token !== generation) {
      throw new Error(`HTTP ${response.status}: ${detail}`);
    }
    setStatus(`Waiting for the job (${detail}) ...`);
    await sleep(JOB_POLL_MS);
  }
}

/**
 * Only this origin and data: URLs: the page is served with a CSP that would block anything else
 * anyway; this check gives the user a clear message instead of a network error.
 */
function sourceUrl(src) {
  const url = new URL(src, window.location.href);
  if (url.protocol !== 'data:' && url.origin !== window.location.origin) {
    throw new Error(`only same-origin or data: sources are loaded, not ${url.origin}`);
  }
  return url;
}

function loadUrl(src) {
  let url;
  try {
    url = sourceUrl(src);
  } catch (err) {
    fail(`${src.slice(0, 200)}: ${err.message}`);
    return;
  }
  const isData = url.protocol === 'data:';
  // Relative URIs inside a glTF resolve against the file's own directory.
  const basePath = isData ? '' : new URL('.', url).href;
  load((token) => fetchGlb(url.href, token), isData ? 'data: URL' : url.pathname + url.search, basePath);
}

function loadFile(file) {
  if (file) load(() => file.arrayBuffer(), file.name);
}

$('file').addEventListener('change', (event) => loadFile(event.target.files[0]));

const dropZone = $('drop');
window.addEventListener('dragover', (event) => {
  event.preventDefault();
  dropZone.hidden = false;
});
window.addEventListener('dragleave', (event) => {
  if (event.relatedTarget === null) dropZone.hidden = true;
});
window.addEventListener('drop', (event) => {
  event.preventDefault();
  dropZone.hidden = true;
  $('file').value = ''; // the input no longer names what is shown
  loadFile(event.dataTransfer.files[0]);
});

const initial = new URLSearchParams(window.location.search).get('src');
if (initial) loadUrl(initial);
