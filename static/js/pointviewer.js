// A 3D point-cloud viewer: orbit (drag), zoom (wheel or pinch), point size (buttons).
//
// three.js comes from the npm registry: scripts/setup copies its build into
// static/vendor/three/ (git-ignored), served by the app like any static file; no CDN.
// It is imported on first use, so the label page works (without 3D) where it is absent.
// Clouds are .npy files of float32 rows: LiDAR points (x y z [intensity], z up), or an
// RGB-D crop back-projected (x y z r g b; x right, y down, z ahead of the camera).

import { clear, el } from "./dom.js";

const THREE_URL = "/static/vendor/three/three.module.js";
let threeLoad = null;

function loadThree() {
  if (!threeLoad) {
    threeLoad = import(THREE_URL);
    threeLoad.catch(() => {
      threeLoad = null;
    });
  }
  return threeLoad;
}

/** The rows of a little-endian float32 .npy file: {rows, cols, data: Float32Array}. */
export function parseNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = String.fromCharCode(...bytes.subarray(1, 6));
  if (bytes[0] !== 0x93 || magic !== "NUMPY") throw new Error("not a .npy file");
  const view = new DataView(buffer);
  const major = bytes[6];
  const headerLen = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder("latin1").decode(bytes.subarray(start, start + headerLen));
  const descr = (header.match(/'descr':\s*'([^']+)'/) || [])[1];
  if (descr !== "<f4") throw new Error(`unsupported .npy dtype ${descr}`);
  if (/'fortran_order':\s*True/.test(header)) throw new Error("unsupported Fortran order");
  const shape = ((header.match(/'shape':\s*\(([^)]*)\)/) || [])[1] || "")
    .split(",")
    .map((x) => x.trim())
    .filter(Boolean)
    .map(Number);
  const rows = shape[0] || 0;
  const cols = shape.length > 1 ? shape[1] : 1;
  const offset = start + headerLen;
  const data =
    offset % 4 === 0
      ? new Float32Array(buffer, offset, rows * cols)
      : new Float32Array(buffer.slice(offset, offset + rows * cols * 4));
  return { rows, cols, data };
}

// viridis, 5 stops: far/low is dark violet, near/high yellow (as the server's pictures).
const RAMP = [
  [0.267, 0.005, 0.329],
  [0.231, 0.322, 0.545],
  [0.129, 0.569, 0.549],
  [0.365, 0.784, 0.388],
  [0.992, 0.906, 0.145],
];
function ramp(t) {
  const x = Math.min(1, Math.max(0, t)) * (RAMP.length - 1);
  const i = Math.min(RAMP.length - 2, Math.floor(x));
  const f = x - i;
  return RAMP[i].map((a, k) => a + (RAMP[i + 1][k] - a) * f);
}

/** Positions (z up, centred) and colours of a parsed cloud. */
function geometryOf(cloud, kind) {
  const { rows, cols, data } = cloud;
  const pos = new Float32Array(rows * 3);
  const col = new Float32Array(rows * 3);
  const rgb = kind === "rgbd" && cols >= 6;
  for (let i = 0; i < rows; i += 1) {
    const x = data[i * cols];
    const y = data[i * cols + 1];
    const z = data[i * cols + 2];
    // A camera's frame (y down, z ahead) turned z up: forward becomes y.
    if (rgb) pos.set([x, z, -y], i * 3);
    else pos.set([x, y, z], i * 3);
  }
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < rows * 3; i += 1) {
    lo[i % 3] = Math.min(lo[i % 3], pos[i]);
    hi[i % 3] = Math.max(hi[i % 3], pos[i]);
  }
  const mid = lo.map((l, k) => (rows ? (l + hi[k]) / 2 : 0));
  for (let i = 0; i < rows * 3; i += 1) pos[i] -= mid[i % 3];
  const span = rows ? Math.max(...hi.map((h, k) => h - lo[k]), 1e-3) : 1;
  const zspan = rows ? Math.max(hi[2] - lo[2], 1e-6) : 1;
  for (let i = 0; i < rows; i += 1) {
    const c = rgb
      ? [data[i * cols + 3], data[i * cols + 4], data[i * cols + 5]]
      : ramp(0.15 + (0.85 * (pos[i * 3 + 2] + zspan / 2)) / zspan);
    col.set(c, i * 3);
  }
  return { pos, col, span, rows };
}

/** Dots large enough that a handful of returns still read as a shape. */
export function defaultPointSize(n) {
  if (n < 30) return 9;
  if (n < 120) return 6;
  if (n < 600) return 4;
  if (n < 3000) return 3;
  return 2;
}

/**
 * A viewer in `root` (an element the caller places). show(url, kind, title) loads and
 * draws a cloud; the element gets data-state (loading, drawn, empty, error,
 * unavailable) and data-points.
 */
export function createViewer(root) {
  const canvasBox = el("div", { class: "viewer-canvas" });
  const status = el("p", { class: "viewer-status" }, "");
  const sizeOut = el("output", { class: "viewer-size", "aria-live": "polite" }, "");
  const smaller = el("button", { type: "button", class: "small", "aria-label": "Smaller points" }, "−");
  const larger = el("button", { type: "button", class: "small", "aria-label": "Larger points" }, "+");
  const reset = el("button", { type: "button", class: "small" }, "Reset view");
  const tools = el(
    "div",
    { class: "viewer-tools" },
    el("span", { class: "viewer-hint" }, "Drag to turn · wheel to zoom"),
    el("span", { class: "viewer-points" }, "Point size ", smaller, sizeOut, larger),
    reset,
  );
  clear(root);
  root.classList.add("viewer");
  root.append(canvasBox, status, tools);

  const st = { three: null, renderer: null, scene: null, camera: null, points: null, size: 3, span: 1 };
  const orbit = { theta: -Math.PI / 3, phi: 1.15, dist: 2.2 };
  let home = { ...orbit };
  let token = 0;

  function setState(state, text = "") {
    root.dataset.state = state;
    status.textContent = text;
    status.hidden = !text;
  }

  function render() {
    if (!st.renderer) return;
    const { camera } = st;
    const r = orbit.dist * st.span;
    camera.position.set(
      r * Math.sin(orbit.phi) * Math.cos(orbit.theta),
      r * Math.sin(orbit.phi) * Math.sin(orbit.theta),
      r * Math.cos(orbit.phi),
    );
    camera.up.set(0, 0, 1);
    camera.lookAt(0, 0, 0);
    camera.near = st.span / 100;
    camera.far = st.span * 100;
    camera.updateProjectionMatrix();
    st.renderer.render(st.scene, camera);
  }

  function resize() {
    if (!st.renderer) return;
    const w = Math.max(1, canvasBox.clientWidth);
    const h = Math.max(1, canvasBox.clientHeight);
    st.renderer.setSize(w, h, false);
    st.camera.aspect = w / h;
    render();
  }

  function setSize(px) {
    st.size = Math.min(16, Math.max(1, px));
    sizeOut.textContent = `${st.size} px`;
    if (st.points) st.points.material.size = st.size * (window.devicePixelRatio || 1);
    render();
  }

  async function ensureRenderer() {
    if (st.renderer) return true;
    let THREE;
    try {
      THREE = await loadThree();
    } catch {
      setState("unavailable", "The 3D viewer is not installed here (scripts/setup installs three.js).");
      return false;
    }
    const canvas = document.createElement("canvas");
    let renderer;
    try {
      renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
    } catch {
      setState("unavailable", "This browser has no WebGL: the 3D viewer cannot draw.");
      return false;
    }
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.setClearColor(0x0b0c0f, 1);
    st.three = THREE;
    st.renderer = renderer;
    st.scene = new THREE.Scene();
    st.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    canvasBox.append(canvas);
    root.dataset.renderer = "webgl";
    bindControls(canvas);
    new ResizeObserver(resize).observe(canvasBox);
    return true;
  }

  function bindControls(canvas) {
    const touches = new Map();
    let pinch = 0;
    canvas.addEventListener("pointerdown", (ev) => {
      canvas.setPointerCapture(ev.pointerId);
      touches.set(ev.pointerId, [ev.clientX, ev.clientY]);
    });
    canvas.addEventListener("pointermove", (ev) => {
      const last = touches.get(ev.pointerId);
      if (!last) return;
      if (touches.size === 2) {
        touches.set(ev.pointerId, [ev.clientX, ev.clientY]);
        const [a, b] = [...touches.values()];
        const d = Math.hypot(a[0] - b[0], a[1] - b[1]);
        if (pinch) zoom(pinch / d);
        pinch = d;
        return;
      }
      const dx = ev.clientX - last[0];
      const dy = ev.clientY - last[1];
      touches.set(ev.pointerId, [ev.clientX, ev.clientY]);
      orbit.theta -= dx * 0.01;
      orbit.phi = Math.min(Math.PI - 0.05, Math.max(0.05, orbit.phi - dy * 0.01));
      render();
    });
    const up = (ev) => {
      touches.delete(ev.pointerId);
      pinch = 0;
    };
    canvas.addEventListener("pointerup", up);
    canvas.addEventListener("pointercancel", up);
    canvas.addEventListener(
      "wheel",
      (ev) => {
        ev.preventDefault();
        zoom(Math.exp(ev.deltaY * 0.001));
      },
      { passive: false },
    );
  }

  function zoom(factor) {
    orbit.dist = Math.min(20, Math.max(0.3, orbit.dist * factor));
    render();
  }

  smaller.addEventListener("click", () => setSize(st.size - 1));
  larger.addEventListener("click", () => setSize(st.size + 1));
  reset.addEventListener("click", () => {
    Object.assign(orbit, home);
    render();
  });

  async function show(url, kind, title) {
    const mine = ++token;
    setState("loading", "Loading the point cloud…");
    root.setAttribute("aria-label", title || "Point cloud");
    if (!(await ensureRenderer()) || mine !== token) return;
    let cloud;
    try {
      const res = await fetch(url, { credentials: "same-origin" });
      if (!res.ok) throw new Error(`${res.status}`);
      cloud = parseNpy(await res.arrayBuffer());
    } catch (err) {
      if (mine === token) setState("error", `Could not load the point cloud (${err.message}).`);
      return;
    }
    if (mine !== token) return;
    const THREE = st.three;
    const g = geometryOf(cloud, kind);
    if (st.points) {
      st.scene.remove(st.points);
      st.points.geometry.dispose();
      st.points.material.dispose();
    }
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(g.pos, 3));
    geometry.setAttribute("color", new THREE.BufferAttribute(g.col, 3));
    const material = new THREE.PointsMaterial({ vertexColors: true, sizeAttenuation: false });
    st.points = new THREE.Points(geometry, material);
    st.scene.add(st.points);
    st.span = g.span;
    // LiDAR: from behind-left, a little above; RGB-D: from where the camera stood.
    home =
      kind === "rgbd"
        ? { theta: -Math.PI / 2, phi: Math.PI / 2 - 0.2, dist: 1.8 }
        : { theta: -Math.PI * 0.75, phi: 1.05, dist: 1.9 };
    Object.assign(orbit, home);
    root.dataset.points = String(g.rows);
    setSize(defaultPointSize(g.rows));
    resize();
    setState(g.rows ? "drawn" : "empty", g.rows ? "" : "This cloud has no points.");
  }

  return { show, root };
}
