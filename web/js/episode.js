import { header, api, live, esc, fmtScore, timeHtml, suiteTags, outcomeBadge, color, showError, ApiError, METHODS, methodInfo } from './common.js';
import { uPlot, baseOptions, markerPlugin } from './charts.js';

header('episodes.html');
const q = new URLSearchParams(location.search);
const id = q.get('id');
const content = document.getElementById('content');
const ACTION_NAMES = ['dx', 'dy', 'dz', 'rx', 'ry', 'rz', 'gripper'];
const ACTION_COLORS = ['#ff6b6b', '#51cf66', '#4dabf7', '#f783ac', '#94d82d', '#66d9e8', '#ffd43b'];

let detail = null, steps = [], playhead = null, charts = [], frameSteps = [], images = {};

function facts(d) {
  const e = d.episode, m = d.model || {};
  const rows = [
    ['Robot', esc(e.robot_id)], ['Suite', suiteTags(e.suite, e.shift) + ` <span class="muted">${esc(e.suite)}</span>`],
    ['Task', e.task_name ? `${esc(e.task_name.replaceAll('_', ' '))} <span class="muted">#${e.task}</span>` : esc(e.task)], ['Outcome', outcomeBadge(e.outcome) + (e.reason ? ` <span class="muted">${esc(e.reason)}</span>` : '')],
    ['Length', `${e.length || '—'} / ${e.max_steps} steps · ${e.queries} queries${e.missing_queries ? ` · <span class="error">${e.missing_queries} missing</span>` : ''}`],
    ['Model', `${esc(e.model_id)}${m.head ? ` <span class="muted">${esc(m.head)} head · K=${m.samples} · σ=${m.sigma}</span>` : ''}`],
    ['Scores', scoresTable(d)],
    ['Alerts', d.alerts.length ? d.alerts.map((a) => `<span class="m-${methodInfo(a.method).cls}">${esc(a.method)}</span> at step ${a.step} (U ${fmtScore(a.score)} &gt; δ ${fmtScore(a.threshold)})`).join('<br>') : '<span class="muted">none</span>'],
    ['Started', timeHtml(e.started_ns)], ['Ended', timeHtml(e.ended_ns)], ['Seed', e.seed ?? '—'],
  ];
  document.getElementById('facts').innerHTML = rows.map(([k, v]) => `<dt>${k}</dt><dd>${v}</dd>`).join('');
}

// Each method's episode score (Eq. 7: the max of U_t), its early score and the δ it
// was scored against; fused is a -ln p, on its own scale.
function scoresTable(d) {
  const e = d.episode;
  const rows = METHODS.map((m) => {
    const delta = lastDelta(m.name);
    return `<tr data-method="${m.name}"><td class="m-${m.cls}">${m.name}</td><td class="num">${fmtScore(e['score_' + m.name])}</td>
      <td class="num">${fmtScore(e['early_' + m.name])}</td><td class="num">${fmtScore(delta)}</td></tr>`;
  }).join('');
  return `<table class="mini" id="scores"><thead><tr><th></th><th class="num">score</th><th class="num">early</th><th class="num nocase">δ</th></tr></thead><tbody>${rows}</tbody></table>`;
}

// A method's threshold δ at the latest step that has one (null: uncalibrated or unscored).
function lastDelta(method) {
  for (let i = steps.length - 1; i >= 0; i--) {
    const m = steps[i][method];
    if (m && Number.isFinite(m.threshold) && m.threshold > 0) return m.threshold;
  }
  return null;
}

// One pill per method that alerted: "perturbation alert at step 172".
function alertPills(d) {
  const seen = new Set();
  return d.alerts.filter((a) => !seen.has(a.method) && seen.add(a.method)).map((a) =>
    `<span class="badge alert ${methodInfo(a.method).cls}" data-method="${esc(a.method)}">${esc(a.method)} alert at step ${a.step}</span>`).join(' ');
}

function title(d) {
  const e = d.episode;
  document.title = `${e.episode_id} · Qualm`;
  document.getElementById('title').innerHTML = `<h1><span class="mono" style="font-size:18px">${esc(e.episode_id)}</span>
    ${outcomeBadge(e.outcome)} ${alertPills(d)}</h1>
    <p class="muted" style="margin:-8px 0 16px">${e.instruction ? `“${esc(e.instruction)}”` : ''}</p>
    ${d.live_only ? '<p class="muted" id="live-note">Not in the database (yet): showing what DDS publishes about this episode.</p>' : ''}`;
}

function chartWidth(el) { return Math.max(320, el.clientWidth || el.parentElement.clientWidth - 32); }

function markers() {
  const out = [];
  // Each alert's label on its own line, so two alerts a few steps apart stay readable.
  // Each in its method's colour, named ("fused alert").
  detail.alerts.forEach((a, i) => out.push({ x: a.step, color: color(methodInfo(a.method).cls), width: 1.5, label: `${a.method} alert`, row: i }));
  if (playhead !== null) out.push({ x: playhead, color: 'rgba(255,255,255,0.85)', width: 1 });
  return out;
}

function clickToSeek(u) {
  u.over.addEventListener('click', () => {
    const idx = u.cursor.idx;
    if (idx === null || idx === undefined) return;
    seek(u.data[0][idx]);
  });
}

// The chart's scale: each method's U_t over its own threshold δ (per step, else its
// last known), so 1 is every method's alert level whatever its scale (fused is a -ln p);
// a method without any δ is left out and named. When no method has a δ, U itself.
function chartScale() {
  const scored = METHODS.filter((m) => steps.some((s) => s[m.name] && Number.isFinite(s[m.name].U)));
  const withDelta = scored.filter((m) => lastDelta(m.name) !== null);
  const ratio = withDelta.length > 0;
  return { ratio, drawn: ratio ? withDelta : scored, undrawn: ratio ? scored.filter((m) => !withDelta.includes(m)) : [] };
}

function uncertaintyData(scale = chartScale()) {
  const xs = steps.map((s) => s.step);
  const y = (m, key) => {
    const last = lastDelta(m.name);
    return steps.map((s) => {
      const v = s[m.name] ? s[m.name][key] : null;
      if (v === null || v === undefined || !Number.isFinite(v)) return null;
      if (!scale.ratio) return v;
      const d = Number.isFinite(s[m.name].threshold) && s[m.name].threshold > 0 ? s[m.name].threshold : last;
      return v / d;
    });
  };
  // U of each drawn method, then its u (hidden until switched on in the legend), then the alert line.
  return [xs, ...scale.drawn.map((m) => y(m, 'U')), ...scale.drawn.map((m) => y(m, 'u')), xs.map(() => (scale.ratio ? 1 : null))];
}

const rgba = (hex, a) => { const n = parseInt(hex.replace('#', ''), 16); return `rgba(${n >> 16},${(n >> 8) & 255},${n & 255},${a})`; };

function uncertaintyChart() {
  const el = document.getElementById('chart-u');
  const scale = chartScale();
  const data = uncertaintyData(scale);
  const over = scale.ratio ? ' / δ' : '';
  const fmt = (u, v) => (v === null || v === undefined ? '—' : scale.ratio ? v.toFixed(2) : fmtScore(v));
  const opts = baseOptions(chartWidth(el), 300, {
    cursor: { sync: { key: 'episode' }, drag: { x: true, y: false } },
    scales: { x: { time: false }, y: { range: (u, min, max) => [0, Math.max(scale.ratio ? 1.25 : 0, (max ?? 0) * 1.08, 1e-9)] } },
    series: [
      { label: 'step' },
      ...scale.drawn.map((m) => ({ label: `${m.name}`, stroke: color(m.cls), width: m.name === 'fused' ? 2.2 : 1.8,
        fill: m.name === 'perturbation' ? 'rgba(255,159,67,0.06)' : undefined, value: fmt })),
      ...scale.drawn.map((m) => ({ label: `u ${m.name}`, stroke: rgba(color(m.cls), 0.45), width: 1, show: false, value: fmt })),
      { label: scale.ratio ? 'δ (alert)' : 'no δ', stroke: color('thr'), dash: [6, 4], width: 1, points: { show: false }, show: scale.ratio, value: () => '1' },
    ],
    axes: [{ ...baseOptions(0, 0).axes[0], label: 'step' },
      { ...baseOptions(0, 0).axes[1], size: 50, label: scale.ratio ? 'U / δ' : 'U', labelSize: 18 }],
    hooks: { setCursor: [(u) => stepTable(u.cursor.idx ?? null)] },
    plugins: [markerPlugin(markers)],
  });
  const u = new uPlot(opts, data, el);
  el.dataset.scale = scale.ratio ? 'ratio' : 'raw';
  el.dataset.methods = scale.drawn.map((m) => m.name).join(',');
  const note = document.getElementById('chart-note');
  note.textContent = scale.undrawn.length ? scale.undrawn.map((m) => `${m.name}: no δ, not drawn (see the table)`).join(' · ') : '';
  clickToSeek(u);
  return u;
}

// The scores of every method at one step (the cursor's, else the playhead's): u, U, δ,
// U/δ and whether it has alerted.
function stepTable(idx) {
  const el = document.getElementById('step-table');
  if (!el) return;
  let s = idx !== null && idx !== undefined ? steps[idx] : null;
  if (!s && playhead !== null) s = steps.reduce((best, x) => (x.step <= playhead ? x : best), steps[0]);
  if (!s) s = steps[steps.length - 1];  // a live episode without a playhead: its latest step
  if (!s) { el.innerHTML = ''; return; }
  const first = (name) => (detail.alerts.find((a) => a.method === name) || {}).step;
  const rows = METHODS.map((m) => {
    const v = s[m.name];
    if (!v) return `<tr data-method="${m.name}"><td class="m-${m.cls}">${m.name}</td><td colspan="5" class="muted">not scored at this step</td></tr>`;
    const r = Number.isFinite(v.U) && Number.isFinite(v.threshold) && v.threshold > 0 ? v.U / v.threshold : null;
    const at = first(m.name);
    return `<tr data-method="${m.name}"><td class="m-${m.cls}">${m.name}</td><td class="num">${fmtScore(v.u)}</td><td class="num">${fmtScore(v.U)}</td>
      <td class="num">${fmtScore(v.threshold)}</td><td class="num${r !== null && r > 1 ? ' error' : ''}">${r === null ? '—' : r.toFixed(2)}</td>
      <td>${v.alert ? `<span class="badge alert ${m.cls}">alert${at !== undefined ? ' since ' + at : ''}</span>` : '<span class="muted">no</span>'}</td></tr>`;
  }).join('');
  el.innerHTML = `<caption>step ${s.step} <span class="muted">(query ${s.query ?? '—'})</span></caption>
    <thead><tr><th>Method</th><th class="num nocase">u<sub>t</sub></th><th class="num nocase">U<sub>t</sub></th><th class="num nocase">δ</th><th class="num nocase">U / δ</th><th>Alert</th></tr></thead><tbody>${rows}</tbody>`;
}

function actionsChart() {
  const el = document.getElementById('chart-a');
  const withChunk = steps.filter((s) => s.nominal && s.nominal.length >= s.action_dim && s.action_dim > 0);
  if (!withChunk.length) { el.innerHTML = '<div class="empty">No stored action chunks.</div>'; return null; }
  const d = withChunk[0].action_dim;
  const data = [withChunk.map((s) => s.step)];
  for (let i = 0; i < d; i++) data.push(withChunk.map((s) => s.nominal[i]));
  const opts = baseOptions(chartWidth(el), 220, {
    cursor: { sync: { key: 'episode' }, drag: { x: true, y: false } },
    scales: { x: { time: false }, y: { range: [-1.05, 1.05] } },
    series: [{ label: 'step' }, ...Array.from({ length: d }, (_, i) => ({
      label: ACTION_NAMES[i] || `a${i}`, stroke: ACTION_COLORS[i % ACTION_COLORS.length], width: 1.5,
      value: (u, v) => (v === null ? '—' : v.toFixed(3)),
    }))],
    plugins: [markerPlugin(() => (playhead === null ? [] : [{ x: playhead, color: 'rgba(255,255,255,0.85)', width: 1 }]))],
  });
  const u = new uPlot(opts, data, el);
  clickToSeek(u);
  return u;
}

function frameUrl(step, camera) {
  return detail.frames.url.replace('{step}', step).replace('{camera}', encodeURIComponent(camera));
}

function framesPanel() {
  const el = document.getElementById('frames');
  const cams = detail.frames.cameras;
  frameSteps = detail.frames.steps;
  if (!cams.length || !frameSteps.length) {
    el.innerHTML = '<div class="empty" style="grid-column: span 2">No stored frames for this episode.</div>';
  } else {
    el.innerHTML = cams.map((c) => `<figure><img data-camera="${esc(c)}" alt="${esc(c)} camera"><figcaption>${esc(c)}</figcaption></figure>`).join('');
    // Preload, so playing does not flicker.
    for (const c of cams) for (const s of frameSteps) { const img = new Image(); img.src = frameUrl(s, c); images[c + s] = img; }
  }
  const scrub = document.getElementById('scrub');
  const positions = frameSteps.length ? frameSteps : steps.map((s) => s.step);
  scrub.max = Math.max(0, positions.length - 1);
  scrub.oninput = () => seek(positions[Number(scrub.value)], false);
  let timer = null;
  const play = document.getElementById('play');
  const speed = document.getElementById('speed');
  // One stored frame every 250 ms at 1x; a new speed applies at once while playing.
  const period = () => 250 / Number(speed.value || 1);
  const toggle = () => {
    if (timer) { clearInterval(timer); timer = null; play.textContent = '▶'; return; }
    if (Number(scrub.value) >= positions.length - 1) scrub.value = 0;
    play.textContent = '❚❚';
    timer = setInterval(() => {
      const i = Number(scrub.value) + 1;
      if (i >= positions.length) { toggle(); return; }
      scrub.value = i;
      seek(positions[i], false);
    }, period());
  };
  play.onclick = toggle;
  speed.onchange = () => { if (timer) { toggle(); toggle(); } };
  document.addEventListener('keydown', (e) => { if (e.code === 'Space' && e.target === document.body) { e.preventDefault(); toggle(); } });
  return positions;
}

function seek(step, moveSlider = true) {
  const positions = frameSteps.length ? frameSteps : steps.map((s) => s.step);
  if (!positions.length) return;
  // The stored frame at or before `step` (frames are thinned).
  let i = 0;
  while (i + 1 < positions.length && positions[i + 1] <= step) i++;
  playhead = step;
  if (moveSlider) document.getElementById('scrub').value = i;
  const fs = frameSteps.length ? positions[i] : null;
  for (const img of document.querySelectorAll('#frames img')) img.src = frameUrl(fs, img.dataset.camera);
  document.getElementById('step-label').textContent = `step ${step}`;
  stepTable(null);
  for (const c of charts) if (c) c.redraw(false, false);
}

function liveOnly() {
  return {
    live_only: true,
    episode: { episode_id: id, robot_id: '', suite: '', shift: '', task: '—', outcome: 'running', instruction: '', max_steps: 0, queries: 0, length: 0 },
    steps: [], alerts: [], model: null, frames: { cameras: [], steps: [], url: '' },
  };
}

// Whether the dashboard's DDS side knows this episode (a robot's current or last one).
async function heardLive(episodeId) {
  try {
    const data = await api('robots');
    return data.robots.some((r) => r.live && r.live.episode && r.live.episode.episode_id === episodeId);
  } catch { return false; }
}

function notFound(message) {
  document.getElementById('title').innerHTML = `<h1><span class="mono" style="font-size:18px">${esc(id)}</span></h1>`;
  content.className = '';
  content.innerHTML = `<div class="panel empty error" id="not-found">${esc(message)}: not in the database, and no robot on DDS runs it.
    <div class="muted" style="margin-top:8px">Check the id, or find the episode on the <a href="episodes.html">Episodes</a> page.</div></div>`;
  document.body.dataset.ready = '1';
  // Should it start after all (an id copied before its episode began), reload to follow it.
  live({ uncertainty: (u) => { if (u.episode_id === id) location.reload(); },
    episode: (e) => { if (e.episode_id === id) location.reload(); } });
}

async function main() {
  if (!id) { showError(content, new Error('no episode id in the address (episode.html?id=...)')); return; }
  let stored = true;
  try {
    detail = await api('episodes/' + encodeURIComponent(id));
  } catch (err) {
    if (!(err instanceof ApiError && err.status === 404)) { showError(content, err); return; }
    // Not in the database: a running episode storage has not recorded yet, if DDS speaks
    // of it; otherwise (a mistyped or deleted id) say so, and still switch over should it
    // start.
    stored = false;
    if (!(await heardLive(id))) { notFound(err.message); return; }
    detail = liveOnly();
  }
  steps = detail.steps;
  title(detail);
  facts(detail);
  const positions = framesPanel();
  charts = [uncertaintyChart(), actionsChart()];
  const want = q.has('step') ? Number(q.get('step')) : (detail.alerts[0] ? detail.alerts[0].step : positions[0]);
  seek(want ?? 0);
  window.addEventListener('resize', () => {
    for (const [c, el] of [[charts[0], 'chart-u'], [charts[1], 'chart-a']]) if (c) c.setSize({ width: chartWidth(document.getElementById(el)), height: c.height });
  });
  if (detail.episode.outcome === 'running') follow(stored);
  document.body.dataset.ready = '1';
}

// Appends the live scores of a running episode to the chart (from /api/events).
function follow(stored) {
  let queued = false;
  const redraw = () => {
    if (queued) return;
    queued = true;
    requestAnimationFrame(() => {
      queued = false;
      // A method that gains its first score or δ changes the series: draw the chart anew.
      const scale = chartScale(), el = document.getElementById('chart-u');
      if (el.dataset.methods !== scale.drawn.map((m) => m.name).join(',') || el.dataset.scale !== (scale.ratio ? 'ratio' : 'raw')) {
        charts[0].destroy();
        charts[0] = uncertaintyChart();
      } else {
        charts[0].setData(uncertaintyData(scale));
      }
      facts(detail);
      stepTable(null);
      if (!frameSteps.length && steps.length) {
        const scrub = document.getElementById('scrub');
        scrub.max = steps.length - 1;
      }
    });
  };
  live({
    uncertainty: (u) => {
      if (u.episode_id !== id) return;
      if (steps.length && u.step <= steps[steps.length - 1].step) return;  // already stored
      steps.push({ step: u.step, query: u.query, perturbation: u.perturbation, sampling: u.sampling,
        consistency: u.consistency ?? null, fused: u.fused ?? null, nominal: [], action_dim: 0 });
      if (!stored && !detail.episode.robot_id) { detail.episode.robot_id = u.robot_id; facts(detail); }
      redraw();
    },
    alert: (a) => {
      if (a.episode_id !== id) return;
      detail.alerts.push(a);
      detail.episode.alerted = true;
      detail.episode.first_alert_step = detail.episode.first_alert_step ?? a.step;
      title(detail); facts(detail);
      redraw();
    },
    episode: (e) => {
      if (e.episode_id !== id) return;
      Object.assign(detail.episode, Object.fromEntries(Object.entries(e).filter(([k, v]) => v !== null && v !== '' && k !== 'phase' && k !== 'step')));
      if (e.phase === 'start') detail.episode.outcome = 'running';
      title(detail); facts(detail);
    },
  });
}

main();
