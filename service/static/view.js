// The 3D view: target (blue) and source (orange) as point clouds, correspondences as line segments.
// Everything is drawn relative to the target's centroid (float32 on the GPU; georeferenced coordinates would
// lose precision otherwise). The source's pose is a 4x4 applied in double precision on the CPU side.
import * as THREE from 'three';
import { OrbitControls } from './vendor/three/OrbitControls.js';
import { displayPoints, centroid } from './clouds.js';

export const SOURCE_COLOR = 0xff7f0e;
export const TARGET_COLOR = 0x1f77b4;
const BACKGROUND = 0x0f1420;

// viridis, 5 stops
const RAMP = [[0x44, 0x01, 0x54], [0x3b, 0x52, 0x8b], [0x21, 0x91, 0x8c], [0x5e, 0xc9, 0x62], [0xfd, 0xe7, 0x25]];
export function ramp(t) {
  const x = Math.min(1, Math.max(0, t)) * (RAMP.length - 1);
  const i = Math.min(RAMP.length - 2, Math.floor(x));
  const f = x - i;
  return RAMP[i].map((a, k) => (a + (RAMP[i + 1][k] - a) * f) / 255);
}

export const IDENTITY = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]];

export class Viewer {
  constructor(canvas) {
    this.canvas = canvas;
    // preserveDrawingBuffer: "save PNG" (and tests) read the canvas back with toDataURL
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(BACKGROUND, 1);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1000);
    this.camera.position.set(0, 0, 5);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.enableDamping = true;
    this.controls.dampingFactor = 0.15;
    this.origin = [0, 0, 0];
    this.source = null;   // {full: Float64Array, c: [3], points: THREE.Points}
    this.target = null;
    this.corr = null;     // {lines: THREE.LineSegments, data: [[i, j, conf], ...]}
    this.pose = IDENTITY;
    this.pointScale = 1;
    this.minConfidence = 0;
    this.baseSize = 0.01;
    this.dirty = true;
    new ResizeObserver(() => this.resize()).observe(canvas.parentElement);
    this.resize();
    const loop = () => {
      requestAnimationFrame(loop);
      const moved = this.controls.update();
      if (moved || this.dirty) {
        this.renderer.render(this.scene, this.camera);
        this.dirty = false;
      }
    };
    loop();
  }

  resize() {
    const el = this.canvas.parentElement;
    const w = Math.max(1, el.clientWidth), h = Math.max(1, el.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.dirty = true;
  }

  /** Set one cloud ('source' | 'target') from full-resolution positions (Float64Array n*3), or clear it. */
  setCloud(role, full) {
    const old = this[role];
    if (old) { this.scene.remove(old.points); old.points.geometry.dispose(); old.points.material.dispose(); }
    this[role] = null;
    if (role === 'target' || (role === 'source' && !this.target)) this.clearCorrespondences();
    if (full && full.length) {
      const c = centroid(full);
      const { positions, step } = displayPoints(full, c);
      const geom = new THREE.BufferGeometry();
      geom.setAttribute('position', new THREE.BufferAttribute(positions, 3));
      const mat = new THREE.PointsMaterial({ color: role === 'source' ? SOURCE_COLOR : TARGET_COLOR,
        size: this.baseSize * this.pointScale, sizeAttenuation: true });
      const points = new THREE.Points(geom, mat);
      points.matrixAutoUpdate = false;
      this.scene.add(points);
      this[role] = { full, c, points, step, shown: positions.length / 3 };
    }
    if (role === 'target') {
      this.origin = this.target ? this.target.c : (this.source ? this.source.c : [0, 0, 0]);
      this.fit();
    } else if (!this.target) {
      this.origin = this.source ? this.source.c : [0, 0, 0];
      this.fit();
    }
    this.applyPose(this.pose);
    return this[role];
  }

  /** p_display = T p - origin, for the source; the target is drawn at q - origin. */
  applyPose(T) {
    this.pose = T;
    if (this.target) {
      const o = this.target.c.map((v, k) => v - this.origin[k]);
      this.target.points.matrix.makeTranslation(o[0], o[1], o[2]);
    }
    if (this.source) {
      // M = Translate(-origin) * T * Translate(c_source): the geometry holds p - c_source
      const c = this.source.c, o = this.origin;
      const m = new THREE.Matrix4();
      const e = [];
      for (let r = 0; r < 3; r++) {
        const t = T[r][0] * c[0] + T[r][1] * c[1] + T[r][2] * c[2] + T[r][3] - o[r];
        e.push(T[r][0], T[r][1], T[r][2], t);
      }
      m.set(...e, 0, 0, 0, 1);
      this.source.points.matrix.copy(m);
    }
    this.updateCorrespondenceLines();
    this.dirty = true;
  }

  clearCorrespondences() {
    if (this.corr) { this.scene.remove(this.corr.lines); this.corr.lines.geometry.dispose(); this.corr.lines.material.dispose(); }
    this.corr = null;
    this.dirty = true;
  }

  /** [[src_index, tgt_index, confidence], ...] -> line segments coloured by confidence (min..max mapped on the ramp). */
  setCorrespondences(data, visible = true) {
    this.clearCorrespondences();
    if (!this.source || !this.target || !data || !data.length) return null;
    const ns = this.source.full.length / 3, nt = this.target.full.length / 3;
    // most confident first, so that a confidence cut is a draw range
    const ok = data.filter(([i, j]) => i >= 0 && i < ns && j >= 0 && j < nt).sort((a, b) => b[2] - a[2]);
    let lo = Infinity, hi = -Infinity;
    for (const [, , w] of ok) { lo = Math.min(lo, w); hi = Math.max(hi, w); }
    const colors = new Float32Array(ok.length * 6);
    ok.forEach(([, , w], k) => {
      const rgb = ramp(hi > lo ? (w - lo) / (hi - lo) : 1);
      colors.set(rgb, 6 * k);
      colors.set(rgb, 6 * k + 3);
    });
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(new Float32Array(ok.length * 6), 3));
    geom.setAttribute('color', new THREE.BufferAttribute(colors, 3));
    const mat = new THREE.LineBasicMaterial({ vertexColors: true, transparent: true, opacity: 0.85 });
    const lines = new THREE.LineSegments(geom, mat);
    lines.frustumCulled = false;
    lines.visible = visible;
    this.scene.add(lines);
    this.corr = { lines, data: ok, lo, hi, dropped: data.length - ok.length };
    this.updateCorrespondenceLines();
    this.setMinConfidence(this.minConfidence);
    return this.corr;
  }

  /** Hide correspondences whose confidence is below lo + t * (hi - lo), t in [0, 1]. */
  setMinConfidence(t) {
    this.minConfidence = t;
    if (!this.corr) return;
    const { data, lo, hi } = this.corr;
    const cut = lo + t * (hi - lo);
    let n = 0;
    while (n < data.length && data[n][2] >= cut - 1e-12) n++;
    this.corr.lines.geometry.setDrawRange(0, 2 * n);
    this.corr.shown = n;
    this.dirty = true;
  }

  updateCorrespondenceLines() {
    if (!this.corr || !this.source || !this.target) return;
    const T = this.pose, s = this.source.full, t = this.target.full, o = this.origin;
    const pos = this.corr.lines.geometry.getAttribute('position');
    const a = pos.array;
    this.corr.data.forEach(([i, j], k) => {
      const x = s[3 * i], y = s[3 * i + 1], z = s[3 * i + 2];
      for (let r = 0; r < 3; r++) {
        a[6 * k + r] = T[r][0] * x + T[r][1] * y + T[r][2] * z + T[r][3] - o[r];
        a[6 * k + 3 + r] = t[3 * j + r] - o[r];
      }
    });
    pos.needsUpdate = true;
    this.corr.lines.geometry.computeBoundingSphere();
    this.dirty = true;
  }

  setVisible(what, on) {
    const obj = what === 'corr' ? this.corr?.lines : this[what]?.points;
    if (obj) obj.visible = on;
    this.dirty = true;
  }

  setPointScale(scale) {
    this.pointScale = scale;
    for (const role of ['source', 'target']) if (this[role]) this[role].points.material.size = this.baseSize * scale;
    this.dirty = true;
  }

  /** Look at the target (else the source) along its least-spread principal axis, slightly tilted. */
  fit() {
    const cloud = this.target || this.source;
    if (!cloud) return;
    const g = cloud.points.geometry;
    g.computeBoundingSphere();
    const r = Math.max(g.boundingSphere.radius, 1e-3);
    const centre = g.boundingSphere.center.clone();
    if (cloud === this.target) centre.add(new THREE.Vector3(...cloud.c.map((v, k) => v - this.origin[k])));
    const [a1, , a3] = principalAxes(g.getAttribute('position').array);
    const normal = new THREE.Vector3(...a3), up = new THREE.Vector3(...a1);
    const dist = r / Math.tan((this.camera.fov * Math.PI) / 360) * 1.2;
    this.camera.up.copy(normal);
    this.camera.position.copy(centre).addScaledVector(normal, dist * 0.85).addScaledVector(up, -dist * 0.5);
    this.camera.near = r / 500;
    this.camera.far = r * 50;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.update();
    this.baseSize = r / 300;
    this.setPointScale(this.pointScale);
  }

  toPNG() { this.renderer.render(this.scene, this.camera); return this.canvas.toDataURL('image/png'); }
}

/** Principal axes (unit vectors, most spread first) of a Float32Array of centred-ish points, by Jacobi. */
export function principalAxes(p) {
  const n = p.length / 3, step = Math.max(1, Math.floor(n / 20000));
  const m = [0, 0, 0];
  let cnt = 0;
  for (let i = 0; i < n; i += step, cnt++) for (let k = 0; k < 3; k++) m[k] += p[3 * i + k];
  for (let k = 0; k < 3; k++) m[k] /= Math.max(cnt, 1);
  const C = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let i = 0; i < n; i += step) {
    const d = [p[3 * i] - m[0], p[3 * i + 1] - m[1], p[3 * i + 2] - m[2]];
    for (let a = 0; a < 3; a++) for (let b = 0; b < 3; b++) C[a][b] += d[a] * d[b];
  }
  const V = [[1, 0, 0], [0, 1, 0], [0, 0, 1]];
  for (let sweep = 0; sweep < 30; sweep++) {
    let off = 0;
    for (let a = 0; a < 3; a++) for (let b = a + 1; b < 3; b++) off += C[a][b] ** 2;
    if (off < 1e-18) break;
    for (let a = 0; a < 3; a++) {
      for (let b = a + 1; b < 3; b++) {
        if (Math.abs(C[a][b]) < 1e-30) continue;
        const th = 0.5 * Math.atan2(2 * C[a][b], C[b][b] - C[a][a]);
        const c = Math.cos(th), s = Math.sin(th);
        for (let k = 0; k < 3; k++) {           // C = J^T C J
          const x = C[k][a], y = C[k][b];
          C[k][a] = c * x - s * y; C[k][b] = s * x + c * y;
        }
        for (let k = 0; k < 3; k++) {
          const x = C[a][k], y = C[b][k];
          C[a][k] = c * x - s * y; C[b][k] = s * x + c * y;
        }
        for (let k = 0; k < 3; k++) {
          const x = V[k][a], y = V[k][b];
          V[k][a] = c * x - s * y; V[k][b] = s * x + c * y;
        }
      }
    }
  }
  const order = [0, 1, 2].sort((i, j) => C[j][j] - C[i][i]);
  return order.map((j) => [V[0][j], V[1][j], V[2][j]]);
}
