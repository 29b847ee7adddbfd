// diffreg viewer: pick two clouds, POST them to /register (multipart, return_steps=true), draw the answer.
import { readCloud, MAX_DISPLAY_POINTS } from './clouds.js';
import { Viewer, IDENTITY } from './view.js';

const $ = (sel) => document.querySelector(sel);
const state = {
  files: { source: null, target: null },
  clouds: { source: null, target: null },
  result: null,
  units: 'm',
  poseMode: 'before',
  step: 0,
  hypothesis: null,
  controller: null,
  playing: null,
};

let viewer = null;
try {
  viewer = new Viewer($('#view'));
} catch (e) {
  showViewError(`3D view unavailable (WebGL could not start: ${e.message}). The numbers below still work.`);
}

function showViewError(msg) { const el = $('#view-error'); el.textContent = msg; el.hidden = false; }
const fmt = (v, d = 4) => (typeof v === 'number' && Number.isFinite(v) ? v.toFixed(d) : String(v));
const plural = (n, w) => `${n.toLocaleString()} ${w}${n === 1 ? '' : 's'}`;
function ordinal(n) {
  const teen = n % 100 >= 11 && n % 100 <= 13;
  return `${n}${teen ? 'th' : ({ 1: 'st', 2: 'nd', 3: 'rd' }[n % 10] || 'th')}`;
}

// ---------------------------------------------------------------------------------------------- model info
// with DIFFREG_API_KEY set the service answers 401 until the key is given (sent as X-API-Key, kept in this tab)
const apiKey = () => $('#api-key').value.trim() || sessionStorage.getItem('diffreg-api-key') || '';
const authHeaders = () => (apiKey() ? { 'X-API-Key': apiKey() } : {});
$('#api-key').addEventListener('change', () => { sessionStorage.setItem('diffreg-api-key', $('#api-key').value.trim()); loadModel(); });

async function loadModel() {
  try {
    const r = await fetch('models', { headers: authHeaders() });
    if (r.status === 401) { $('#auth').hidden = false; throw new Error('an API key is needed'); }
    if (!r.ok) throw new Error((await r.json().catch(() => ({}))).detail || r.statusText);
    const m = (await r.json()).models[0];
    const steps = m.default_num_steps;
    $('#model').textContent = `model: ${m.model_name} ${m.version}` + (steps ? ` · ${steps} DDIM steps` : '');
    $('#model').dataset.ready = 'true';
  } catch (e) {
    $('#model').textContent = `model not ready: ${e.message}`;
  }
}
loadModel();

// ---------------------------------------------------------------------------------------------- inputs
async function setFile(role, file) {
  state.files[role] = file;
  state.clouds[role] = null;
  clearResult();
  const info = $(`#${role}-info`);
  if (!file) { info.textContent = 'pick or drop a file'; viewer?.setCloud(role, null); updateButtons(); return; }
  info.textContent = `${file.name} · ${(file.size / 1e6).toFixed(2)} MB · reading…`;
  updateButtons();
  const t0 = performance.now();
  try {
    const cloud = await readCloud(file);
    if (state.files[role] !== file) return;   // replaced meanwhile
    state.clouds[role] = cloud;
    const ms = Math.round(performance.now() - t0);
    if (cloud.positions) {
      const shown = viewer?.setCloud(role, cloud.positions);
      const thinned = shown && shown.step > 1 ? ` · showing ${plural(shown.shown, 'point')} (every ${ordinal(shown.step)}, > ${MAX_DISPLAY_POINTS.toLocaleString()})` : '';
      info.textContent = `${file.name} · ${plural(cloud.count, 'point')} · ${cloud.format.toUpperCase()} · read in ${ms} ms${thinned}`;
    } else {
      viewer?.setCloud(role, null);
      info.textContent = `${file.name} · ${cloud.note}`;
    }
  } catch (e) {
    if (state.files[role] !== file) return;
    viewer?.setCloud(role, null);
    info.textContent = `${file.name} · cannot preview: ${e.message} (the service may still read it)`;
  }
  updateButtons();
}

for (const role of ['source', 'target']) {
  const input = $(`#${role}-file`);
  input.addEventListener('change', () => setFile(role, input.files[0] || null));
  const zone = $(`#${role}-drop`);
  zone.addEventListener('dragover', (e) => { e.preventDefault(); zone.classList.add('over'); });
  zone.addEventListener('dragleave', () => zone.classList.remove('over'));
  zone.addEventListener('drop', (e) => {
    e.preventDefault(); e.stopPropagation();
    zone.classList.remove('over'); document.body.classList.remove('dragging');
    const f = e.dataTransfer.files[0];
    if (f) { assignInput(role, f); setFile(role, f); }
  });
}

function assignInput(role, file) {
  try { const dt = new DataTransfer(); dt.items.add(file); $(`#${role}-file`).files = dt.files; } catch { /* display only */ }
}

// two files dropped anywhere: source then target
document.addEventListener('dragover', (e) => { e.preventDefault(); document.body.classList.add('dragging'); });
document.addEventListener('dragleave', (e) => { if (!e.relatedTarget) document.body.classList.remove('dragging'); });
document.addEventListener('drop', (e) => {
  e.preventDefault();
  document.body.classList.remove('dragging');
  const files = [...e.dataTransfer.files];
  if (files.length >= 2) {
    assignInput('source', files[0]); assignInput('target', files[1]);
    setFile('source', files[0]); setFile('target', files[1]);
  } else if (files.length === 1) {
    const role = state.files.source ? 'target' : 'source';
    assignInput(role, files[0]); setFile(role, files[0]);
  }
});

function updateButtons() {
  const busy = !!state.controller;
  $('#register').disabled = busy || !state.files.source || !state.files.target;
  $('#cancel').hidden = !busy;
}

// ---------------------------------------------------------------------------------------------- register
$('#register').addEventListener('click', register);
$('#cancel').addEventListener('click', () => state.controller?.abort());

async function register() {
  const body = new FormData();
  body.append('source', state.files.source, state.files.source.name);
  body.append('target', state.files.target, state.files.target.name);
  body.append('return_steps', 'true');
  for (const [id, name] of [['#num-steps', 'num_steps'], ['#num-hypotheses', 'num_hypotheses'], ['#seed', 'seed']]) {
    const v = $(id).value.trim();
    if (v !== '') body.append(name, v);
  }
  body.append('refine', $('#refine').checked ? 'true' : 'false');
  if ($('#units').value !== 'm') body.append('units', $('#units').value);   // translations come back in them
  state.units = $('#units').value;
  clearResult();
  hideError();
  state.controller = new AbortController();
  updateButtons();
  const t0 = performance.now();
  const tick = setInterval(() => { $('#status').textContent = `registering… ${((performance.now() - t0) / 1000).toFixed(1)} s`; }, 100);
  $('#status').textContent = 'registering…';
  try {
    const r = await fetch('register', { method: 'POST', body, headers: authHeaders(), signal: state.controller.signal });
    const text = await r.text();
    let data;
    try { data = JSON.parse(text); } catch { data = null; }
    if (r.status === 401) $('#auth').hidden = false;
    if (!r.ok) {
      showError(data && data.title ? data : { title: `HTTP ${r.status}`, status: r.status, detail: text.slice(0, 500) });
      $('#status').textContent = '';
      return;
    }
    const ms = performance.now() - t0;
    $('#status').textContent = `done in ${(ms / 1000).toFixed(2)} s (round trip)`;
    showResult(data, ms);
  } catch (e) {
    $('#status').textContent = '';
    if (e.name === 'AbortError') showError({ title: 'Cancelled', detail: 'the request was cancelled; the server stops the work' });
    else showError({ title: 'Request failed', detail: e.message });
  } finally {
    clearInterval(tick);
    state.controller = null;
    updateButtons();
  }
}

function showError(p) {
  const el = $('#error');
  el.replaceChildren();
  const title = document.createElement('div');
  title.className = 'title';
  title.textContent = p.status ? `${p.title} (${p.status})` : p.title;
  const detail = document.createElement('div');
  detail.textContent = p.detail || '';
  el.append(title, detail);
  if (p.request_id) {
    const rid = document.createElement('div');
    rid.className = 'small';
    rid.textContent = `request id ${p.request_id}`;
    el.append(rid);
  }
  el.dataset.status = p.status ?? '';
  el.hidden = false;
}
function hideError() { $('#error').hidden = true; $('#error').replaceChildren(); }

// ---------------------------------------------------------------------------------------------- result
function clearResult() {
  stopPlay();
  state.result = null;
  state.hypothesis = null;
  $('#results').hidden = true;
  document.body.dataset.result = '';
  viewer?.clearCorrespondences();
  for (const id of ['#pose-step', '#pose-final', '#step-slider', '#play']) $(id).disabled = true;
  $('#step-label').textContent = 'no steps yet';
  $('#conf-min').textContent = $('#conf-max').textContent = '–';
  updateCorrCount();
  setPose('before');
}

function rotationAngleDeg(A, B) {   // angle of A^T B
  let tr = 0;
  for (let i = 0; i < 3; i++) for (let k = 0; k < 3; k++) tr += A[k][i] * B[k][i];
  return (Math.acos(Math.min(1, Math.max(-1, (tr - 1) / 2))) * 180) / Math.PI;
}
const translationDist = (A, B) => Math.hypot(A[0][3] - B[0][3], A[1][3] - B[1][3], A[2][3] - B[2][3]);

function showResult(r, roundTripMs) {
  state.result = r;
  $('#results').hidden = false;
  const trust = r.status != null;
  for (const el of document.querySelectorAll('.metrics .trust')) el.hidden = !trust;
  $('#reg-status').textContent = trust ? r.status : '';
  $('#reg-status').dataset.status = trust ? r.status : '';
  $('#confidence').textContent = r.confidence != null ? fmt(r.confidence, 3) : '';
  $('#overlap').textContent = r.estimated_overlap != null ? fmt(r.estimated_overlap, 3) : '–';
  const warn = $('#warnings');
  warn.replaceChildren(...(r.warnings || []).map((w) => Object.assign(document.createElement('li'), { textContent: w })));
  warn.hidden = !(r.warnings || []).length;
  $('#fitness').textContent = fmt(r.fitness);
  $('#inlier-rmse').textContent = `${fmt(r.inlier_rmse)} m`;   // the service reports it in metres
  $('#inlier-ratio').textContent = fmt(r.inlier_ratio);
  $('#num-corr').textContent = String(r.num_correspondences);
  $('#superpoints').textContent = `${r.num_superpoints.source} / ${r.num_superpoints.target}`;
  $('#ambiguity').textContent = fmt(r.ambiguity, 3);
  $('#ambiguity-bar').style.width = `${Math.round(r.ambiguity * 100)}%`;
  $('#ambiguity-bar').style.background = r.ambiguity < 0.1 ? '#16a34a' : r.ambiguity < 0.4 ? '#ca8a04' : '#dc2626';
  $('#ambiguity-note').textContent = r.hypotheses.length < 2
    ? 'one DDIM chain: no ambiguity estimate (raise hypotheses in Options)'
    : r.ambiguity < 0.1 ? `the ${r.hypotheses.length} DDIM chains agree`
      : `share of hypothesis score on poses that disagree with the answer (> 10° or > 0.2 m): check the table`;

  const table = $('#transformation');
  table.replaceChildren();
  for (const row of r.transformation) {
    const tr = table.insertRow();
    for (const v of row) tr.insertCell().textContent = fmt(v, 6);
  }
  table.dataset.matrix = JSON.stringify(r.transformation);
  const angle = rotationAngleDeg(IDENTITY, r.transformation);
  const u = state.units || 'm';
  $('#pose-summary').textContent = `rotation ${fmt(angle, 2)}° · translation ${fmt(translationDist(IDENTITY, r.transformation), 3)} ${u}`
    + ` · ${r.refined ? 'ICP-refined' : 'not refined'} · voxel ${r.voxel_size} m · ${r.num_steps} steps · seed ${r.seed}`;

  const tbody = $('#hypotheses tbody');
  tbody.replaceChildren();
  r.hypotheses.forEach((h, i) => {
    const tr = tbody.insertRow();
    tr.dataset.index = String(i);
    if (i === 0) tr.classList.add('best');
    const cells = [i + 1, h.chain, fmt(h.score), fmt(h.inlier_ratio, 3), h.num_inliers,
      `${fmt(rotationAngleDeg(r.transformation, h.transformation), 2)}°`, `${fmt(translationDist(r.transformation, h.transformation), 3)} ${u}`];
    for (const c of cells) tr.insertCell().textContent = String(c);
    tr.addEventListener('click', () => setPose('hypothesis', i));
  });

  const timings = $('#timings tbody');
  timings.replaceChildren();
  const total = r.timings_ms.total || Math.max(...Object.values(r.timings_ms));
  for (const [k, v] of Object.entries(r.timings_ms)) {
    const tr = timings.insertRow();
    tr.insertCell().textContent = k;
    tr.insertCell().textContent = fmt(v, 1);
    const bar = tr.insertCell();
    bar.className = 'bar-cell';
    if (k !== 'total') {
      const b = document.createElement('span');
      b.className = 'bar';
      b.style.width = `${Math.max(1, (100 * v) / total)}%`;
      bar.append(b);
    }
  }
  const rt = timings.insertRow();
  rt.insertCell().textContent = 'round trip';
  rt.insertCell().textContent = fmt(roundTripMs, 1);
  rt.insertCell();
  $('#request-id').textContent = `request id ${r.request_id} · model ${r.model.name} ${r.model.version}`;

  const corr = viewer?.setCorrespondences(r.correspondences, $('#show-corr').checked);
  if (corr) {
    $('#conf-min').textContent = fmt(corr.lo, 3);
    $('#conf-max').textContent = fmt(corr.hi, 3);
  }
  updateCorrCount();

  const steps = r.step_transformations || [];
  const slider = $('#step-slider');
  slider.max = String(Math.max(0, steps.length - 1));
  slider.value = slider.max;
  slider.disabled = steps.length === 0;
  $('#play').disabled = steps.length === 0;
  $('#pose-step').disabled = steps.length === 0;
  $('#pose-final').disabled = false;
  state.step = steps.length - 1;
  setPose('final');
  document.body.dataset.result = 'ready';
}

// ---------------------------------------------------------------------------------------------- pose
function setPose(mode, arg) {
  const r = state.result;
  if (!r && mode !== 'before') mode = 'before';
  state.poseMode = mode;
  let T = IDENTITY, label = 'before: the source as uploaded (identity)';
  const steps = r?.step_transformations || [];
  if (mode === 'step' && steps.length) {
    if (arg !== undefined) state.step = arg;
    T = steps[state.step];
    label = `DDIM step ${state.step + 1} / ${steps.length}: pose read off x_t (best chain, before RANSAC and ICP)`;
  } else if (mode === 'final') {
    T = r.transformation;
    label = `after: the answer${r.refined ? ' (best hypothesis, ICP-refined)' : ''}`;
  } else if (mode === 'hypothesis') {
    state.hypothesis = arg;
    const h = r.hypotheses[arg];
    T = h.transformation;
    label = `hypothesis ${arg + 1} (chain ${h.chain}, score ${fmt(h.score)}), before ICP`;
  }
  for (const el of document.querySelectorAll('#hypotheses tbody tr')) {
    el.classList.toggle('active', mode === 'hypothesis' && Number(el.dataset.index) === arg);
  }
  const radio = { before: '#pose-before', step: '#pose-step', final: '#pose-final' }[mode];
  for (const id of ['#pose-before', '#pose-step', '#pose-final']) $(id).checked = id === radio;
  if (steps.length) {
    $('#step-label').textContent = mode === 'step' ? `step ${state.step + 1} / ${steps.length}` : `${steps.length} steps`;
  }
  $('#pose-label').textContent = label;
  viewer?.applyPose(T);
}

for (const el of document.querySelectorAll('#pose-mode input')) {
  el.addEventListener('change', () => { stopPlay(); setPose(el.value); });
}
$('#step-slider').addEventListener('input', (e) => { stopPlay(); setPose('step', Number(e.target.value)); });

function stopPlay() {
  if (state.playing) { clearInterval(state.playing); state.playing = null; $('#play').textContent = '▶'; }
}
$('#play').addEventListener('click', () => {
  if (state.playing) { stopPlay(); return; }
  const steps = state.result?.step_transformations || [];
  if (!steps.length) return;
  let k = 0;
  $('#play').textContent = '❚❚';
  setPose('step', 0);
  $('#step-slider').value = '0';
  state.playing = setInterval(() => {
    k += 1;
    if (k >= steps.length) { stopPlay(); setPose('final'); return; }
    $('#step-slider').value = String(k);
    setPose('step', k);
  }, Math.max(60, Math.min(400, 4000 / steps.length)));
});

// ---------------------------------------------------------------------------------------------- view toggles
$('#show-source').addEventListener('change', (e) => viewer?.setVisible('source', e.target.checked));
$('#show-target').addEventListener('change', (e) => viewer?.setVisible('target', e.target.checked));
$('#show-corr').addEventListener('change', (e) => viewer?.setVisible('corr', e.target.checked));
function updateCorrCount() {
  const c = viewer?.corr;
  $('#corr-count').textContent = c ? `${c.shown} / ${c.data.length} lines` : '';
}
$('#min-confidence').addEventListener('input', (e) => { viewer?.setMinConfidence(Number(e.target.value)); updateCorrCount(); });
$('#point-size').addEventListener('input', (e) => viewer?.setPointScale(Number(e.target.value)));
$('#reset-view').addEventListener('click', () => viewer?.fit());
$('#save-view').addEventListener('click', () => {
  if (!viewer) return;
  const a = document.createElement('a');
  a.href = viewer.toPNG();
  a.download = 'diffreg-view.png';
  a.click();
});
$('#copy-transformation').addEventListener('click', async () => {
  if (!state.result) return;
  try { await navigator.clipboard.writeText(JSON.stringify(state.result.transformation)); $('#copy-transformation').textContent = 'copied'; }
  catch { $('#copy-transformation').textContent = 'copy failed'; }
  setTimeout(() => { $('#copy-transformation').textContent = 'copy'; }, 1500);
});

window.diffregViewer = { state, viewer };   // for debugging and the browser test
updateButtons();
