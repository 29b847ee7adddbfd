// Client-side point-cloud reading, for display only (the server parses the upload itself).
// The point order must match the server's (service/pipeline/parse.py): the correspondences the service returns
// are indices into the uploaded clouds. So PCD points with NaN/inf are dropped (the server does the same) and
// text files skip the same comment / header / point-count lines.
import { PLYLoader } from './vendor/three/PLYLoader.js';
import { PCDLoader } from './vendor/three/PCDLoader.js';

export const MAX_DISPLAY_POINTS = 200_000;

const TEXT_EXT = new Set(['xyz', 'txt', 'csv', 'pts']);
const NO_PREVIEW_EXT = new Set(['npz', 'las', 'laz']);

/** A File -> {positions: Float64Array (n*3) | null, count, format, note}. Throws Error with a readable message. */
export async function readCloud(file) {
  let buf = await file.arrayBuffer();
  let name = file.name.toLowerCase();
  if (isGzip(new Uint8Array(buf, 0, Math.min(2, buf.byteLength)))) {
    buf = await gunzip(buf);
    name = name.replace(/\.gz$/, '');
  }
  const bytes = new Uint8Array(buf);
  const format = sniff(bytes, name);
  let positions;
  if (format === 'ply') {
    positions = new PLYLoader().parse(buf).getAttribute('position')?.array;
    if (!positions) throw new Error('the PLY file has no vertex x/y/z');
  } else if (format === 'pcd') {
    positions = dropNonFinite(new PCDLoader().parse(buf).geometry.getAttribute('position').array);
  } else if (format === 'npy') {
    positions = parseNpy(buf);
    if (!positions) return { positions: null, count: 0, format, note: 'no preview for this NPY dtype' };
  } else if (format === 'text') {
    positions = parseText(new TextDecoder().decode(bytes));
  } else {
    return { positions: null, count: 0, format, note: `no 3D preview for .${format} (the service still reads it)` };
  }
  const out = Float64Array.from(positions);
  return { positions: out, count: out.length / 3, format, note: '' };
}

/** Every k-th point so that at most `max` remain: -> {positions: Float32Array, step}. Centred on `origin`. */
export function displayPoints(positions, origin, max = MAX_DISPLAY_POINTS) {
  const n = positions.length / 3;
  const step = Math.max(1, Math.ceil(n / max));
  const m = Math.ceil(n / step);
  const out = new Float32Array(m * 3);
  for (let i = 0, j = 0; i < n; i += step, j++) {
    out[3 * j] = positions[3 * i] - origin[0];
    out[3 * j + 1] = positions[3 * i + 1] - origin[1];
    out[3 * j + 2] = positions[3 * i + 2] - origin[2];
  }
  return { positions: out, step };
}

export function centroid(positions) {
  const n = positions.length / 3;
  const c = [0, 0, 0];
  for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) c[k] += positions[3 * i + k];
  return c.map((v) => v / Math.max(n, 1));
}

function isGzip(b) { return b.length >= 2 && b[0] === 0x1f && b[1] === 0x8b; }

async function gunzip(buf) {
  if (typeof DecompressionStream === 'undefined') throw new Error('this browser cannot read .gz files');
  const stream = new Blob([buf]).stream().pipeThrough(new DecompressionStream('gzip'));
  return await new Response(stream).arrayBuffer();
}

function ascii(bytes, n) {
  let s = '';
  for (let i = 0; i < Math.min(n, bytes.length); i++) s += String.fromCharCode(bytes[i]);
  return s;
}

function sniff(bytes, name) {
  const head = ascii(bytes, 4096);
  if (/^ply[\s]/.test(head)) return 'ply';
  if (bytes[0] === 0x93 && head.slice(1, 6) === 'NUMPY') return 'npy';
  if (head.startsWith('PK\x03\x04') || head.startsWith('PK\x05\x06')) return 'npz';
  if (head.startsWith('LASF')) return 'las';
  if (/^(?:\ufeff|\xef\xbb\xbf)?\s*(?:#[^\n]*\n\s*)*(?:VERSION|FIELDS)\b/.test(head)) return 'pcd';
  const m = /\.([a-z0-9]+)$/.exec(name);
  const ext = m ? m[1] : '';
  if (TEXT_EXT.has(ext)) return 'text';
  if (NO_PREVIEW_EXT.has(ext)) return ext;
  if (!head.includes('\0')) return 'text';
  return ext || 'unknown';
}

function dropNonFinite(a) {
  const n = a.length / 3;
  let bad = 0;
  for (let i = 0; i < a.length; i++) if (!Number.isFinite(a[i])) bad++;
  if (!bad) return a;
  const out = [];
  for (let i = 0; i < n; i++) {
    const x = a[3 * i], y = a[3 * i + 1], z = a[3 * i + 2];
    if (Number.isFinite(x) && Number.isFinite(y) && Number.isFinite(z)) out.push(x, y, z);
  }
  return out;
}

const isComment = (s) => s.startsWith('#') || s.startsWith('//');
const delimiterOf = (s) => (s.includes(',') ? ',' : s.includes(';') ? ';' : null);
const splitRow = (s, d) => (d ? s.split(d) : s.split(/\s+/));

// mirrors service/pipeline/parse.py::_parse_text: leading blank / comment / non-numeric header lines and one
// optional point-count line are skipped; after that every non-blank, non-comment line is a point
export function parseText(text) {
  const lines = text.replace(/^\ufeff/, '').split('\n');
  let first = -1, sawCount = false;
  for (let i = 0; i < lines.length; i++) {
    const s = lines[i].trim();
    if (!s || isComment(s)) continue;
    const toks = splitRow(s, delimiterOf(s));
    if (!Number.isFinite(Number(toks[0].trim())) || toks[0].trim() === '') continue;
    if (!sawCount && toks.length === 1 && /^[0-9]{1,18}$/.test(toks[0].trim())) { sawCount = true; continue; }
    first = i;
    break;
  }
  if (first < 0) throw new Error('no numeric rows (expected lines of x y z)');
  const delim = delimiterOf(lines[first].trim());
  const out = [];
  for (let i = first; i < lines.length; i++) {
    const s = lines[i].trim();
    if (!s || isComment(s)) continue;
    const t = splitRow(s, delim);
    out.push(Number(t[0]), Number(t[1]), Number(t[2]));
  }
  return out;
}

const NPY_TYPES = { f4: Float32Array, f8: Float64Array, i2: Int16Array, i4: Int32Array, u1: Uint8Array, u2: Uint16Array,
  u4: Uint32Array, i1: Int8Array };

// NPY v1-v3, little-endian numeric dtypes, shape (n, k >= 3) or (n*3,), C or Fortran order; null otherwise
export function parseNpy(buf) {
  const view = new DataView(buf);
  const major = view.getUint8(6);
  const hlen = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder('latin1').decode(new Uint8Array(buf, start, hlen));
  const descr = /'descr'\s*:\s*'([<>|=]?)([a-z]\d+)'/.exec(header);
  const fortran = /'fortran_order'\s*:\s*True/.test(header);
  const shapeM = /'shape'\s*:\s*\(([^)]*)\)/.exec(header);
  if (!descr || !shapeM || descr[1] === '>' || !NPY_TYPES[descr[2]]) return null;
  const shape = shapeM[1].split(',').map((s) => s.trim()).filter(Boolean).map(Number);
  const Typed = NPY_TYPES[descr[2]];
  const offset = start + hlen;
  const count = shape.reduce((a, b) => a * b, 1);
  const data = new Typed(buf.slice(offset, offset + count * Typed.BYTES_PER_ELEMENT));
  let n, k;
  if (shape.length === 2 && shape[1] >= 3) [n, k] = shape;
  else if (shape.length === 1 && shape[0] % 3 === 0) [n, k] = [shape[0] / 3, 3];
  else return null;
  const out = new Float64Array(n * 3);
  for (let i = 0; i < n; i++) {
    for (let c = 0; c < 3; c++) out[3 * i + c] = fortran && shape.length === 2 ? data[c * n + i] : data[i * k + c];
  }
  return out;
}
