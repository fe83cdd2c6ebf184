// gidseg label: the page. Draws a scan (or a window of scans) with WebGL2, paints sparse labels with
// a brush or a lasso, and saves them to the server after every stroke. No libraries, no network
// beyond the server that served it.
'use strict';

const NONE = 65535;
const token = new URLSearchParams(location.search).get('token') || '';
const $ = (id) => document.getElementById(id);

// ---------- the server ----------
async function api(path, opts = {}) {
  const headers = Object.assign({ 'x-gidseg-token': token }, opts.headers || {});
  const r = await fetch('/api' + path, Object.assign({}, opts, { headers }));
  if (!r.ok) {
    let msg = r.status + ' ' + r.statusText;
    try { msg = (await r.json()).error || msg; } catch (_) { /* not JSON */ }
    throw new Error(msg);
  }
  return r;
}

// The binary points response (see crates/gidseg-label/src/points.rs): typed views, no copies.
function parsePoints(buf) {
  const magic = new TextDecoder().decode(new Uint8Array(buf, 0, 4));
  if (magic !== 'GSL1') throw new Error('not a points response');
  const hlen = new DataView(buf).getUint32(4, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, hlen)));
  const arrays = {};
  const kinds = { f32: Float32Array, u16: Uint16Array, u8: Uint8Array };
  for (const [name, a] of Object.entries(header.arrays)) arrays[name] = new kinds[a.type](buf, a.offset, a.length);
  return { header, arrays, n: header.points };
}

// ---------- small matrix helpers (column-major, as WebGL) ----------
function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
  return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
}
function lookAt(eye, target, up) {
  let zx = eye[0] - target[0], zy = eye[1] - target[1], zz = eye[2] - target[2];
  let l = Math.hypot(zx, zy, zz) || 1; zx /= l; zy /= l; zz /= l;
  let xx = up[1] * zz - up[2] * zy, xy = up[2] * zx - up[0] * zz, xz = up[0] * zy - up[1] * zx;
  l = Math.hypot(xx, xy, xz) || 1; xx /= l; xy /= l; xz /= l;
  const yx = zy * xz - zz * xy, yy = zz * xx - zx * xz, yz = zx * xy - zy * xx;
  return new Float32Array([
    xx, yx, zx, 0, xy, yy, zy, 0, xz, yz, zz, 0,
    -(xx * eye[0] + xy * eye[1] + xz * eye[2]), -(yx * eye[0] + yy * eye[1] + yz * eye[2]), -(zx * eye[0] + zy * eye[1] + zz * eye[2]), 1,
  ]);
}
function mul(a, b) {
  const o = new Float32Array(16);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
    let s = 0;
    for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
    o[c * 4 + r] = s;
  }
  return o;
}

// ---------- state ----------
const S = {
  info: null, scan: 0, window: 0, lastWindow: 2,
  data: null,              // { header, arrays, n }
  zrange: [0, 1], intensity: null, bounds: null,
  tool: 'brush', cls: 0, through: false, brush: 24, pointSize: 2.5, colour: 6,
  cam: { target: [0, 0, 0], dist: 50, yaw: -Math.PI / 2, pitch: 0.6, fov: Math.PI / 3 },
  undo: [], redo: [], dirty: new Set(), pending: 0, saveTimer: null,
  counts: [], focus: null, visited: [], unsureOrder: null,
  stroke: null, loadMs: 0, ready: false,
};

// ---------- WebGL ----------
const canvas = $('gl');
const gl = canvas.getContext('webgl2', { antialias: false, preserveDrawingBuffer: true });
if (!gl) { document.getElementById('status').textContent = 'this browser has no WebGL2'; throw new Error('no WebGL2'); }
const overlay = $('overlay');
const octx = overlay.getContext('2d');

const VS = `#version 300 es
in vec3 a_pos; in float a_int; in float a_gt; in float a_pred; in float a_paint; in float a_margin; in vec3 a_rgb;
uniform mat4 u_mvp; uniform float u_size; uniform int u_mode; uniform vec3 u_pal[64]; uniform vec2 u_z;
uniform vec4 u_focus; uniform float u_unsure;
out vec3 v_col;
vec3 ramp(float t) {
  t = clamp(t, 0.0, 1.0);
  return clamp(vec3(0.28 + t * (1.6 - 1.2 * t), 0.02 + 0.95 * t, 0.33 + 1.2 * t * (1.0 - t) - 0.1 * t), 0.0, 1.0);
}
vec3 cls(float c) { return c > 65000.0 ? vec3(0.32) : u_pal[int(c + 0.5) & 63]; }
void main() {
  gl_Position = u_mvp * vec4(a_pos, 1.0);
  float size = u_size;
  vec3 col;
  if (u_mode == 0) col = ramp(a_int);
  else if (u_mode == 1) col = ramp((a_pos.z - u_z.x) / max(u_z.y - u_z.x, 1e-3));
  else if (u_mode == 2) col = cls(a_gt);
  else if (u_mode == 3) col = cls(a_pred);
  else if (u_mode == 4) col = a_gt > 65000.0 || a_pred > 65000.0 ? vec3(0.3) : (abs(a_gt - a_pred) < 0.5 ? vec3(0.2, 0.75, 0.3) : vec3(0.95, 0.2, 0.15));
  else if (u_mode == 5) col = ramp(a_margin);
  else if (u_mode == 7) col = a_rgb;
  else col = a_paint > 65000.0 ? vec3(0.25 + 0.5 * a_int) : cls(a_paint);
  if (u_mode != 6 && a_paint < 65000.0) { col = mix(col, cls(a_paint), 0.7); }
  if (u_focus.w > 0.0 && distance(a_pos, u_focus.xyz) < u_focus.w && a_margin < u_unsure && a_paint > 65000.0) {
    col = vec3(1.0, 0.9, 0.1); size *= 1.8;
  }
  gl_PointSize = size;
  v_col = col;
}`;
const FS = `#version 300 es
precision mediump float;
in vec3 v_col; out vec4 o;
void main() {
  vec2 d = gl_PointCoord - 0.5;
  if (dot(d, d) > 0.25) discard;
  o = vec4(v_col, 1.0);
}`;

function compile(type, src) {
  const s = gl.createShader(type);
  gl.shaderSource(s, src); gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}
const prog = gl.createProgram();
gl.attachShader(prog, compile(gl.VERTEX_SHADER, VS));
gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FS));
gl.linkProgram(prog);
if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
const U = {};
for (const u of ['u_mvp', 'u_size', 'u_mode', 'u_pal', 'u_z', 'u_focus', 'u_unsure']) U[u] = gl.getUniformLocation(prog, u);
const A = {};
for (const a of ['a_pos', 'a_int', 'a_gt', 'a_pred', 'a_paint', 'a_margin', 'a_rgb']) A[a] = gl.getAttribLocation(prog, a);
const vao = gl.createVertexArray();
const buffers = {};

// Puts one attribute on the GPU, or a constant where the scan lacks it.
function attribute(name, data, size, type, normalized, constant) {
  const loc = A[name];
  if (loc < 0) return;
  gl.bindVertexArray(vao);
  if (!data) {
    gl.disableVertexAttribArray(loc);
    if (size === 1) gl.vertexAttrib1f(loc, constant); else gl.vertexAttrib3f(loc, constant, constant, constant);
    return;
  }
  if (!buffers[name]) buffers[name] = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, buffers[name]);
  gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
  gl.enableVertexAttribArray(loc);
  gl.vertexAttribPointer(loc, size, type, normalized, 0, 0);
}

function uploadPainted() {
  gl.bindBuffer(gl.ARRAY_BUFFER, buffers.a_paint);
  gl.bufferSubData(gl.ARRAY_BUFFER, 0, S.data.arrays.painted);
}

function cameraEye() {
  const c = S.cam, cp = Math.cos(c.pitch);
  return [c.target[0] - c.dist * cp * Math.cos(c.yaw), c.target[1] - c.dist * cp * Math.sin(c.yaw), c.target[2] + c.dist * Math.sin(c.pitch)];
}

// The camera's view-projection matrix for the canvas as laid out now.
function mvp() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  const eye = cameraEye();
  const b = S.bounds, ext = b ? Math.hypot(b.max[0] - b.min[0], b.max[1] - b.min[1], b.max[2] - b.min[2]) : 100;
  const near = Math.max(0.05, S.cam.dist * 0.002), far = S.cam.dist + ext * 2 + 10;
  const up = Math.abs(S.cam.pitch) > 1.55 ? [Math.cos(S.cam.yaw), Math.sin(S.cam.yaw), 0] : [0, 0, 1];
  return mul(perspective(S.cam.fov, w / Math.max(h, 1), near, far), lookAt(eye, S.cam.target, up));
}

let frameQueued = false;
function draw() {
  if (frameQueued) return;
  frameQueued = true;
  requestAnimationFrame(() => { frameQueued = false; render(); });
}

function render() {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.round(canvas.clientWidth * dpr), h = Math.round(canvas.clientHeight * dpr);
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  if (overlay.width !== w || overlay.height !== h) { overlay.width = w; overlay.height = h; drawOverlay(); }
  gl.viewport(0, 0, w, h);
  gl.clearColor(0.08, 0.09, 0.1, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  if (!S.data) return;
  gl.enable(gl.DEPTH_TEST);
  gl.useProgram(prog);
  gl.bindVertexArray(vao);
  gl.uniformMatrix4fv(U.u_mvp, false, mvp());
  gl.uniform1f(U.u_size, S.pointSize * dpr);
  gl.uniform1i(U.u_mode, S.colour);
  gl.uniform2f(U.u_z, S.zrange[0], S.zrange[1]);
  const f = S.focus;
  gl.uniform4f(U.u_focus, f ? f[0] : 0, f ? f[1] : 0, f ? f[2] : 0, f ? 3.0 : 0);
  gl.uniform1f(U.u_unsure, 0.35);
  gl.drawArrays(gl.POINTS, 0, S.data.n);
}

function palette() {
  const pal = new Float32Array(64 * 3);
  S.info.classes.forEach((c, i) => { if (i < 64) { pal[i * 3] = c.rgb[0] / 255; pal[i * 3 + 1] = c.rgb[1] / 255; pal[i * 3 + 2] = c.rgb[2] / 255; } });
  gl.useProgram(prog);
  gl.uniform3fv(U.u_pal, pal);
}

// ---------- loading a scan ----------
function percentile(sorted, q) { return sorted.length ? sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))] : 0; }

async function load(i, win) {
  await flush();
  const t0 = performance.now();
  status('loading ' + S.info.scans[i].id + '…');
  const r = await api('/scans/' + i + '/points?window=' + win);
  const d = parsePoints(await r.arrayBuffer());
  S.scan = i; S.window = win; S.data = d; S.undo = []; S.redo = []; S.focus = null; S.visited = []; S.unsureOrder = null;
  const a = d.arrays, n = d.n;
  // Bounds and robust ranges of height and intensity (2nd to 98th percentile).
  const min = [Infinity, Infinity, Infinity], max = [-Infinity, -Infinity, -Infinity];
  const step = Math.max(1, Math.floor(n / 200000));
  const xs = [], ys = [], zs = [], is = [];
  for (let p = 0; p < n; p++) {
    const x = a.xyz[3 * p], y = a.xyz[3 * p + 1], z = a.xyz[3 * p + 2];
    if (!(Number.isFinite(x) && Number.isFinite(y) && Number.isFinite(z))) continue;
    if (x < min[0]) min[0] = x; if (x > max[0]) max[0] = x;
    if (y < min[1]) min[1] = y; if (y > max[1]) max[1] = y;
    if (z < min[2]) min[2] = z; if (z > max[2]) max[2] = z;
    if (p % step === 0) { xs.push(x); ys.push(y); zs.push(z); is.push(a.intensity[p]); }
  }
  for (const v of [xs, ys, zs, is]) v.sort((x, y) => x - y);
  S.zrange = [percentile(zs, 0.02), percentile(zs, 0.98)];
  const [i0, i1] = [percentile(is, 0.02), percentile(is, 0.98)];
  // The views frame the middle 96 % of the points, so that a few far returns do not shrink the scene.
  const lo = [percentile(xs, 0.02), percentile(ys, 0.02), percentile(zs, 0.02)];
  const hi = [percentile(xs, 0.98), percentile(ys, 0.98), percentile(zs, 0.98)];
  S.bounds = xs.length ? { min, max, size: [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]], center: [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2] } : null;
  const inten = new Float32Array(n);
  const span = Math.max(i1 - i0, 1e-6);
  for (let p = 0; p < n; p++) inten[p] = (a.intensity[p] - i0) / span;
  attribute('a_pos', a.xyz, 3, gl.FLOAT, false);
  attribute('a_int', inten, 1, gl.FLOAT, false);
  attribute('a_gt', a.gt, 1, gl.UNSIGNED_SHORT, false, NONE);
  attribute('a_pred', a.pred, 1, gl.UNSIGNED_SHORT, false, NONE);
  attribute('a_paint', a.painted, 1, gl.UNSIGNED_SHORT, false, NONE);
  attribute('a_margin', a.margin, 1, gl.FLOAT, false, 1.0);
  attribute('a_rgb', a.rgb, 3, gl.UNSIGNED_BYTE, true, 0.5);
  if (!S.ready) fitView();
  recount();
  refreshPanel();
  render();
  S.loadMs = performance.now() - t0;
  status('loaded ' + describeScan() + ' in ' + Math.round(S.loadMs) + ' ms');
  S.ready = true;
}

function describeScan() {
  const segs = S.data.header.segments;
  return segs.length > 1 ? segs.length + ' scans around ' + S.info.scans[S.scan].id : S.info.scans[S.scan].id;
}

// ---------- views ----------
function fitView() {
  if (!S.bounds) return;
  const b = S.bounds;
  S.cam.target = b.center.slice();
  S.cam.dist = Math.max(5, 0.75 * Math.hypot(b.size[0], b.size[1]));
  S.cam.pitch = 0.7; S.cam.yaw = -Math.PI / 2; S.cam.fov = Math.PI / 3;
  draw();
}
function topView() {
  if (!S.bounds) return;
  const b = S.bounds;
  S.cam.target = b.center.slice();
  S.cam.pitch = Math.PI / 2 - 1e-4; S.cam.fov = Math.PI / 3;
  S.cam.dist = Math.max(5, 0.9 * Math.max(b.size[0], b.size[1]) / (2 * Math.tan(S.cam.fov / 2)));
  draw();
}
function sensorView() {
  // The scan frame's origin is the sensor: look along +x from it, wide, as a range image does.
  S.cam.yaw = 0; S.cam.pitch = 0.05; S.cam.dist = 8; S.cam.fov = Math.PI / 2;
  S.cam.target = [S.cam.dist * Math.cos(S.cam.pitch), 0, -S.cam.dist * Math.sin(S.cam.pitch)];
  draw();
}

// ---------- painting ----------
// Every point's screen position (CSS pixels) and depth under the current camera.
function project() {
  const n = S.data.n, xyz = S.data.arrays.xyz, m = mvp();
  const w = canvas.clientWidth, h = canvas.clientHeight;
  const sx = new Float32Array(n), sy = new Float32Array(n), depth = new Float32Array(n);
  for (let p = 0; p < n; p++) {
    const x = xyz[3 * p], y = xyz[3 * p + 1], z = xyz[3 * p + 2];
    const cw = m[3] * x + m[7] * y + m[11] * z + m[15];
    if (!(cw > 1e-6)) { depth[p] = NaN; sx[p] = NaN; sy[p] = NaN; continue; }
    const cx = (m[0] * x + m[4] * y + m[8] * z + m[12]) / cw;
    const cy = (m[1] * x + m[5] * y + m[9] * z + m[13]) / cw;
    sx[p] = (cx * 0.5 + 0.5) * w;
    sy[p] = (0.5 - cy * 0.5) * h;
    depth[p] = cw;
  }
  return { sx, sy, depth, w, h };
}

// Which points are the nearest of their pixel cell (the ones a person sees).
function visibility(pr) {
  const cell = Math.max(1, S.pointSize);
  const gw = Math.ceil(pr.w / cell) + 1, gh = Math.ceil(pr.h / cell) + 1;
  const zmin = new Float32Array(gw * gh).fill(Infinity);
  const n = pr.sx.length, at = new Int32Array(n).fill(-1);
  for (let p = 0; p < n; p++) {
    const x = pr.sx[p], y = pr.sy[p];
    if (!(x >= 0 && y >= 0 && x < pr.w && y < pr.h)) continue;
    const c = Math.floor(y / cell) * gw + Math.floor(x / cell);
    at[p] = c;
    if (pr.depth[p] < zmin[c]) zmin[c] = pr.depth[p];
  }
  const visible = new Uint8Array(n);
  for (let p = 0; p < n; p++) {
    const c = at[p];
    if (c >= 0 && pr.depth[p] <= zmin[c] * 1.01 + 0.05) visible[p] = 1;
  }
  return visible;
}

// Points bucketed by screen cell of the brush's size, for fast lookups along a stroke.
function buckets(pr, size) {
  const gw = Math.ceil(pr.w / size) + 1, gh = Math.ceil(pr.h / size) + 1, n = pr.sx.length;
  const start = new Int32Array(gw * gh + 1), cellOf = new Int32Array(n);
  for (let p = 0; p < n; p++) {
    const x = pr.sx[p], y = pr.sy[p];
    if (!(x >= 0 && y >= 0 && x < pr.w && y < pr.h)) { cellOf[p] = -1; continue; }
    const c = Math.floor(y / size) * gw + Math.floor(x / size);
    cellOf[p] = c; start[c + 1]++;
  }
  for (let c = 0; c < gw * gh; c++) start[c + 1] += start[c];
  const fill = start.slice(0, gw * gh), items = new Int32Array(start[gw * gh]);
  for (let p = 0; p < n; p++) if (cellOf[p] >= 0) items[fill[cellOf[p]]++] = p;
  return { gw, gh, size, start, items };
}

function editableMask() {
  const n = S.data.n, m = new Uint8Array(n);
  for (const s of S.data.header.segments) if (!s.locked) m.fill(1, s.start, s.start + s.count);
  return m;
}

function beginStroke(x, y, kind) {
  const pr = project();
  const value = S.tool === 'erase' ? NONE : S.cls;
  S.stroke = {
    kind, pr, value, visible: S.through ? null : visibility(pr), editable: editableMask(),
    grid: kind === 'brush' ? buckets(pr, Math.max(4, S.brush)) : null,
    changed: new Map(), last: [x, y], lasso: [[x, y]],
  };
  if (kind === 'brush') brushSegment(x, y, x, y);
}

function setPoint(p) {
  const st = S.stroke, painted = S.data.arrays.painted;
  if (!st.editable[p] || (st.visible && !st.visible[p]) || painted[p] === st.value) return;
  if (!st.changed.has(p)) st.changed.set(p, painted[p]);
  count(painted[p], -1); painted[p] = st.value; count(st.value, 1);
}

// Labels the points within the brush radius of the segment (x0, y0) - (x1, y1).
function brushSegment(x0, y0, x1, y1) {
  const st = S.stroke, g = st.grid, r = S.brush / 2, r2 = r * r, sx = st.pr.sx, sy = st.pr.sy;
  const dx = x1 - x0, dy = y1 - y0, l2 = dx * dx + dy * dy;
  const c0 = Math.max(0, Math.floor((Math.min(x0, x1) - r) / g.size)), c1 = Math.min(g.gw - 1, Math.floor((Math.max(x0, x1) + r) / g.size));
  const r0 = Math.max(0, Math.floor((Math.min(y0, y1) - r) / g.size)), r1 = Math.min(g.gh - 1, Math.floor((Math.max(y0, y1) + r) / g.size));
  for (let cy = r0; cy <= r1; cy++) for (let cx = c0; cx <= c1; cx++) {
    const c = cy * g.gw + cx;
    for (let k = g.start[c]; k < g.start[c + 1]; k++) {
      const p = g.items[k];
      let t = l2 > 0 ? ((sx[p] - x0) * dx + (sy[p] - y0) * dy) / l2 : 0;
      t = Math.max(0, Math.min(1, t));
      const ex = sx[p] - (x0 + t * dx), ey = sy[p] - (y0 + t * dy);
      if (ex * ex + ey * ey <= r2) setPoint(p);
    }
  }
}

function inPolygon(x, y, poly) {
  let inside = false;
  for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
    const [xi, yi] = poly[i], [xj, yj] = poly[j];
    if ((yi > y) !== (yj > y) && x < ((xj - xi) * (y - yi)) / (yj - yi) + xi) inside = !inside;
  }
  return inside;
}

function endStroke() {
  const st = S.stroke;
  if (!st) return;
  if (st.kind === 'lasso' && st.lasso.length > 2) {
    const poly = st.lasso;
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const [x, y] of poly) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
    for (let p = 0; p < S.data.n; p++) {
      const x = st.pr.sx[p], y = st.pr.sy[p];
      if (x >= x0 && x <= x1 && y >= y0 && y <= y1 && inPolygon(x, y, poly)) setPoint(p);
    }
  }
  S.stroke = null;
  drawOverlay();
  if (st.changed.size) {
    const idx = Int32Array.from(st.changed.keys()), old = Uint16Array.from(st.changed.values());
    S.undo.push({ idx, old, value: st.value });
    S.redo = [];
    touched(idx);
  }
  uploadPainted(); refreshCounts(); draw();
}

function applyEdit(e, forward) {
  const painted = S.data.arrays.painted;
  for (let k = 0; k < e.idx.length; k++) {
    const p = e.idx[k], v = forward ? e.value : e.old[k];
    count(painted[p], -1); painted[p] = v; count(v, 1);
  }
  touched(e.idx); uploadPainted(); refreshCounts(); draw();
}
function undo() { const e = S.undo.pop(); if (e) { applyEdit(e, false); S.redo.push(e); } }
function redo() { const e = S.redo.pop(); if (e) { applyEdit(e, true); S.undo.push(e); } }

// ---------- counts ----------
function count(v, d) { if (v !== NONE) S.counts[v] = (S.counts[v] || 0) + d; }
function recount() {
  S.counts = new Array(S.info.classes.length).fill(0);
  const painted = S.data.arrays.painted;
  for (let p = 0; p < S.data.n; p++) count(painted[p], 1);
}

// ---------- saving ----------
function touched(idx) {
  const segs = S.data.header.segments;
  for (const p of idx) {
    for (let s = 0; s < segs.length; s++) if (p >= segs[s].start && p < segs[s].start + segs[s].count) { S.dirty.add(s); break; }
  }
  clearTimeout(S.saveTimer);
  S.saveTimer = setTimeout(flush, 250);
  status('unsaved changes…');
}

async function flush() {
  clearTimeout(S.saveTimer);
  if (!S.data || !S.dirty.size) return;
  const segs = S.data.header.segments, painted = S.data.arrays.painted, classes = S.info.classes;
  const jobs = [];
  for (const s of S.dirty) {
    const seg = segs[s];
    const raw = new Uint32Array(seg.count);
    for (let k = 0; k < seg.count; k++) {
      const v = painted[seg.start + k];
      raw[k] = v === NONE ? 0 : classes[v].raw_id;
    }
    S.pending++;
    jobs.push(api('/scans/' + seg.scan + '/labels', { method: 'PUT', body: raw.buffer, keepalive: raw.byteLength < 60000 })
      .then((r) => r.json())
      .finally(() => { S.pending--; }));
  }
  S.dirty.clear();
  try {
    const done = await Promise.all(jobs);
    status('saved ' + done.map((d) => d.labelled + ' labels to ' + d.file).join('; '));
    hideMessage();
  } catch (e) {
    status('not saved');
    showMessage('Saving failed: ' + e.message);
  }
}

// ---------- what to label next ----------
function nextUnsure() {
  const a = S.data && S.data.arrays;
  if (!a || !a.margin) return;
  if (!S.unsureOrder) {
    const order = Array.from({ length: S.data.n }, (_, i) => i).filter((i) => Number.isFinite(a.xyz[3 * i]));
    order.sort((p, q) => a.margin[p] - a.margin[q]);
    S.unsureOrder = order;
  }
  if (S.focus) S.visited.push(S.focus);
  const far = (p) => S.visited.every((f) => Math.hypot(a.xyz[3 * p] - f[0], a.xyz[3 * p + 1] - f[1], a.xyz[3 * p + 2] - f[2]) > 6);
  const p = S.unsureOrder.find((q) => a.painted[q] === NONE && far(q));
  if (p === undefined) { $('unsure-facts').textContent = 'no unlabelled unsure point left'; return; }
  S.focus = [a.xyz[3 * p], a.xyz[3 * p + 1], a.xyz[3 * p + 2]];
  S.cam.target = S.focus.slice(); S.cam.dist = Math.min(S.cam.dist, 15);
  const pred = a.pred ? S.info.classes[a.pred[p]] : null;
  $('unsure-facts').textContent = 'margin ' + a.margin[p].toFixed(3) + (pred ? ', predicted ' + pred.name : '') + ' (highlighted in yellow)';
  draw();
}

// ---------- the panel ----------
function status(t) { $('status').textContent = t; }
function showMessage(t) { const m = $('message'); m.textContent = t; m.hidden = false; }
function hideMessage() { $('message').hidden = true; }

function buildPanel() {
  const sel = $('scan');
  S.info.scans.forEach((s, i) => { const o = document.createElement('option'); o.value = i; o.textContent = s.id; sel.appendChild(o); });
  const ul = $('legend');
  S.info.classes.forEach((c, i) => {
    const li = document.createElement('li');
    li.dataset.cls = i;
    const key = document.createElement('span'); key.className = 'key'; key.textContent = i < 9 ? String(i + 1) : '';
    const sw = document.createElement('span'); sw.className = 'swatch'; sw.style.background = 'rgb(' + c.rgb.join(',') + ')';
    const name = document.createElement('span'); name.className = 'name'; name.textContent = c.name;
    const cnt = document.createElement('span'); cnt.className = 'count'; cnt.textContent = '0';
    li.append(key, sw, name, cnt);
    li.addEventListener('click', () => selectClass(i));
    ul.appendChild(li);
  });
  $('window').max = String(S.info.max_window);
  $('unsure-section').hidden = !S.info.scorer;
}

function refreshPanel() {
  $('scan').value = String(S.scan);
  const segs = S.data.header.segments;
  const locked = segs.filter((s) => s.locked);
  $('scan-facts').textContent = S.data.n.toLocaleString() + ' points' + (segs.length > 1 ? ' in ' + segs.length + ' scans' : '') +
    (locked.length ? ' · read-only: ' + locked[0].locked : '');
  const a = S.data.arrays, opts = $('colour').options;
  const has = { 2: !!a.gt, 3: !!a.pred, 4: !!(a.gt && a.pred), 5: !!a.margin, 7: !!a.rgb };
  for (const o of opts) o.disabled = has[o.value] === false;
  if ($('colour').selectedOptions[0].disabled) { S.colour = 6; $('colour').value = '6'; }
  $('window').value = String(S.window);
  $('window').disabled = !S.info.scans[S.scan].sequence || S.info.max_window === 0;
  for (const b of document.querySelectorAll('#tools button')) b.classList.toggle('active', b.dataset.tool === S.tool);
  for (const li of document.querySelectorAll('#legend li')) li.classList.toggle('active', Number(li.dataset.cls) === S.cls);
  $('through').checked = S.through;
  $('brush-size-value').textContent = S.brush + ' px';
  refreshCounts();
}

function refreshCounts() {
  const lis = document.querySelectorAll('#legend li');
  let total = 0;
  lis.forEach((li, i) => { const c = S.counts[i] || 0; total += c; li.querySelector('.count').textContent = c.toLocaleString(); });
  const n = S.data ? S.data.n : 0;
  $('share').textContent = n ? '· ' + (100 * total / n).toFixed(2) + ' % labelled' : '';
}

function selectClass(i) { if (i < S.info.classes.length) { S.cls = i; if (S.tool === 'erase' || S.tool === 'view') S.tool = 'brush'; refreshPanel(); } }
function setTool(t) { S.tool = t; refreshPanel(); drawOverlay(); }

function drawOverlay() {
  const dpr = window.devicePixelRatio || 1;
  octx.setTransform(dpr, 0, 0, dpr, 0, 0);
  octx.clearRect(0, 0, overlay.width, overlay.height);
  const st = S.stroke;
  if (st && st.kind === 'lasso' && st.lasso.length > 1) {
    octx.strokeStyle = '#fff'; octx.lineWidth = 1.5; octx.setLineDash([5, 4]);
    octx.beginPath();
    st.lasso.forEach(([x, y], k) => (k ? octx.lineTo(x, y) : octx.moveTo(x, y)));
    octx.closePath(); octx.stroke();
  }
}

function moveBrushCursor(x, y) {
  const b = $('brush');
  const show = (S.tool === 'brush' || S.tool === 'erase') && x !== null;
  b.style.display = show ? 'block' : 'none';
  if (!show) return;
  b.style.width = b.style.height = S.brush + 'px';
  b.style.left = (x - S.brush / 2) + 'px'; b.style.top = (y - S.brush / 2) + 'px';
}

// ---------- input ----------
let drag = null;
canvas.addEventListener('contextmenu', (e) => e.preventDefault());
canvas.addEventListener('pointerdown', (e) => {
  if (!S.data) return;
  canvas.setPointerCapture(e.pointerId);
  const x = e.offsetX, y = e.offsetY;
  const paints = e.button === 0 && S.tool !== 'view';
  if (paints) {
    beginStroke(x, y, S.tool === 'lasso' ? 'lasso' : 'brush');
    drag = { mode: 'paint', x, y };
  } else {
    const pan = e.button === 1 || (e.button === 2 && e.shiftKey) || (e.button === 0 && e.shiftKey);
    drag = { mode: pan ? 'pan' : 'orbit', x, y };
  }
  e.preventDefault();
});
canvas.addEventListener('pointermove', (e) => {
  const x = e.offsetX, y = e.offsetY;
  moveBrushCursor(x, y);
  if (!drag) return;
  if (drag.mode === 'paint' && S.stroke) {
    if (S.stroke.kind === 'brush') {
      const [lx, ly] = S.stroke.last;
      brushSegment(lx, ly, x, y);
      S.stroke.last = [x, y];
      uploadPainted(); draw();
    } else {
      S.stroke.lasso.push([x, y]); drawOverlay();
    }
  } else if (drag.mode === 'orbit') {
    S.cam.yaw -= (x - drag.x) * 0.008;
    S.cam.pitch = Math.max(-1.55, Math.min(Math.PI / 2 - 1e-4, S.cam.pitch + (y - drag.y) * 0.008));
    draw();
  } else if (drag.mode === 'pan') {
    const k = S.cam.dist * 2 * Math.tan(S.cam.fov / 2) / Math.max(canvas.clientHeight, 1);
    const dx = -(x - drag.x) * k, dy = (y - drag.y) * k;
    const cy = Math.cos(S.cam.yaw), sy = Math.sin(S.cam.yaw), sp = Math.sin(S.cam.pitch), cp = Math.cos(S.cam.pitch);
    // Right = (sin yaw, -cos yaw, 0); up on screen = (-cos yaw sin pitch, -sin yaw sin pitch, cos pitch).
    S.cam.target[0] += dx * sy - dy * cy * sp;
    S.cam.target[1] += -dx * cy - dy * sy * sp;
    S.cam.target[2] += dy * cp;
    draw();
  }
  drag.x = x; drag.y = y;
});
function release() { if (drag && drag.mode === 'paint') endStroke(); drag = null; }
canvas.addEventListener('pointerup', release);
canvas.addEventListener('pointercancel', release);
canvas.addEventListener('pointerleave', () => moveBrushCursor(null, null));
canvas.addEventListener('wheel', (e) => {
  S.cam.dist = Math.max(0.5, S.cam.dist * Math.exp(e.deltaY * 0.0015));
  e.preventDefault(); draw();
}, { passive: false });

window.addEventListener('keydown', (e) => {
  if (e.target instanceof HTMLInputElement || e.target instanceof HTMLSelectElement) return;
  const k = e.key;
  if ((e.ctrlKey || e.metaKey) && (k === 'z' || k === 'Z')) { e.shiftKey ? redo() : undo(); e.preventDefault(); return; }
  if ((e.ctrlKey || e.metaKey) && (k === 'y' || k === 'Y')) { redo(); e.preventDefault(); return; }
  if (k >= '1' && k <= '9') selectClass(Number(k) - 1);
  else if (k === '0' || k === 'e' || k === 'E') setTool('erase');
  else if (k === 'b' || k === 'B') setTool('brush');
  else if (k === 'l' || k === 'L') setTool('lasso');
  else if (k === 'v' || k === 'V') setTool('view');
  else if (k === 'x' || k === 'X') { S.through = !S.through; refreshPanel(); }
  else if (k === '[') { S.brush = Math.max(4, S.brush - 4); $('brush-size').value = S.brush; refreshPanel(); }
  else if (k === ']') { S.brush = Math.min(120, S.brush + 4); $('brush-size').value = S.brush; refreshPanel(); }
  else if (k === '+' || k === '=') { S.pointSize = Math.min(12, S.pointSize + 0.5); $('point-size').value = S.pointSize; draw(); }
  else if (k === '-') { S.pointSize = Math.max(1, S.pointSize - 0.5); $('point-size').value = S.pointSize; draw(); }
  else if (k === 'ArrowRight' || k === 'PageDown') go(S.scan + 1);
  else if (k === 'ArrowLeft' || k === 'PageUp') go(S.scan - 1);
  else if (k === 'm' || k === 'M') toggleWindow();
  else if (k === 'f' || k === 'F') fitView();
  else if (k === 't' || k === 'T') topView();
  else if (k === 'r' || k === 'R') sensorView();
  else if (k === 'c' || k === 'C') cycleColour();
  else if (k === ' ') { nextUnsure(); e.preventDefault(); }
  else return;
});

function cycleColour() {
  const opts = Array.from($('colour').options).filter((o) => !o.disabled);
  const at = opts.findIndex((o) => Number(o.value) === S.colour);
  S.colour = Number(opts[(at + 1) % opts.length].value);
  $('colour').value = String(S.colour); draw();
}
function toggleWindow() {
  if ($('window').disabled) return;
  const w = S.window > 0 ? 0 : Math.min(S.lastWindow, S.info.max_window);
  if (S.window > 0) S.lastWindow = S.window;
  load(S.scan, w).catch((err) => showMessage(err.message));
}
function go(i) {
  if (i < 0 || i >= S.info.scans.length) return;
  const w = S.info.scans[i].sequence ? S.window : 0;
  load(i, w).catch((err) => showMessage(err.message));
}

$('prev').addEventListener('click', () => go(S.scan - 1));
$('next').addEventListener('click', () => go(S.scan + 1));
$('scan').addEventListener('change', (e) => go(Number(e.target.value)));
for (const b of document.querySelectorAll('#tools button')) b.addEventListener('click', () => setTool(b.dataset.tool));
$('brush-size').addEventListener('input', (e) => { S.brush = Number(e.target.value); refreshPanel(); });
$('point-size').addEventListener('input', (e) => { S.pointSize = Number(e.target.value); draw(); });
$('through').addEventListener('change', (e) => { S.through = e.target.checked; });
$('colour').addEventListener('change', (e) => { S.colour = Number(e.target.value); draw(); });
$('undo').addEventListener('click', undo);
$('redo').addEventListener('click', redo);
$('fit').addEventListener('click', fitView);
$('top').addEventListener('click', topView);
$('sensor').addEventListener('click', sensorView);
$('unsure').addEventListener('click', nextUnsure);
$('window').addEventListener('change', (e) => {
  const w = Math.max(0, Math.min(S.info.max_window, Number(e.target.value) || 0));
  if (w > 0) S.lastWindow = w;
  load(S.scan, w).catch((err) => showMessage(err.message));
});
window.addEventListener('resize', draw);
window.addEventListener('beforeunload', () => { flush(); });

// For scripts and tests: the state, the camera's matrix, and whether saves are in flight.
window.gidseg = {
  get ready() { return S.ready; },
  get pending() { return S.pending + S.dirty.size; },
  get loadMs() { return S.loadMs; },
  get state() { return { scan: S.scan, window: S.window, tool: S.tool, cls: S.cls, through: S.through, brush: S.brush, points: S.data ? S.data.n : 0, counts: S.counts.slice() }; },
  mvp: () => Array.from(mvp()),
  size: () => [canvas.clientWidth, canvas.clientHeight],
  canvasRect: () => { const r = canvas.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; },
  setTool, selectClass, topView, fitView, sensorView, flush, undo, redo, nextUnsure,
  setThrough: (v) => { S.through = !!v; refreshPanel(); },
  setBrush: (px) => { S.brush = px; refreshPanel(); },
  load: (i, w) => load(i, w),
};

(async () => {
  try {
    S.info = await (await api('/session')).json();
    buildPanel(); palette();
    S.window = 0;
    await load(S.info.start, 0);
  } catch (e) {
    status('failed');
    showMessage(e.message);
  }
})();
