import { header, api, esc, fmtScore, timeHtml, suiteTags, episodeLink, outcomeBadge, rangePresets, sinceFor, methodInfo } from './common.js';

header('episodes.html');
const form = document.getElementById('filters');
const body = document.querySelector('#episodes-table tbody');
const errorEl = document.getElementById('error');
const limitSel = document.getElementById('limit');
const FILTERS = ['robot', 'suite', 'shift', 'task', 'outcome', 'model', 'alerted', 'score_method', 'min_score', 'max_score'];
const state = { sort: 'started_ns', order: 'desc', offset: 0, limit: 50 };

const toNs = (local) => (local ? String(BigInt(new Date(local).getTime()) * 1000000n) : '');
const fromNs = (ns) => {
  if (!ns) return '';
  const d = new Date(Number(BigInt(ns) / 1000000n));
  return new Date(d.getTime() - d.getTimezoneOffset() * 60000).toISOString().slice(0, 16);
};

let taskNames = {};
const taskName = (e) => e.task_name || (taskNames[(e.suite || '').split('-')[0]] || [])[e.task] || '';

function params() {
  const p = { sort: state.sort, order: state.order, limit: state.limit, offset: state.offset };
  for (const name of FILTERS) p[name] = form.elements[name].value;
  if (p.score_method === 'perturbation') delete p.score_method;
  p.since = toNs(form.elements.since_local.value);
  p.until = toNs(form.elements.until_local.value);
  return p;
}

function fromUrl() {
  const q = new URLSearchParams(location.search);
  for (const name of FILTERS) if (q.has(name)) form.elements[name].value = q.get(name);
  if (q.has('since')) form.elements.since_local.value = fromNs(q.get('since'));
  if (q.has('until')) form.elements.until_local.value = fromNs(q.get('until'));
  state.sort = q.get('sort') || state.sort;
  state.order = q.get('order') || state.order;
  state.offset = Number(q.get('offset') || 0);
  state.limit = Number(q.get('limit') || 50);
  limitSel.value = String(state.limit);
}

function toUrl(p) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(p)) if (v !== '' && v !== undefined) q.set(k, v);
  for (const [k, d] of [['sort', 'started_ns'], ['order', 'desc'], ['offset', 0], ['limit', 50]]) if (String(q.get(k)) === String(d)) q.delete(k);
  history.replaceState(null, '', 'episodes.html' + (q.toString() ? '?' + q : ''));
}

let seq = 0;
async function load() {
  const p = params();
  toUrl(p);
  document.getElementById('csv').href = csvHref();
  const mine = ++seq;
  try {
    const data = await api('episodes', p);
    if (mine !== seq) return;  // a newer request is on its way
    errorEl.textContent = '';
    body.innerHTML = data.episodes.length ? data.episodes.map(rowHtml).join('') :
      '<tr><td colspan="12" class="empty">No episode matches these filters.</td></tr>';
    document.getElementById('count').textContent = `${data.total.toLocaleString()} matching`;
    const pages = Math.max(1, Math.ceil(data.total / data.limit));
    const page = Math.floor(data.offset / data.limit) + 1;
    document.getElementById('page').textContent = `page ${page} of ${pages}`;
    document.getElementById('prev').disabled = data.offset === 0;
    document.getElementById('next').disabled = data.offset + data.limit >= data.total;
    for (const th of document.querySelectorAll('th.sortable')) {
      th.classList.toggle('sorted', th.dataset.sort === state.sort);
      th.classList.toggle('asc', th.dataset.sort === state.sort && state.order === 'asc');
    }
  } catch (err) {
    if (mine === seq) errorEl.textContent = err.message;
  }
}

// The alert pill names each method that alerted and its step.
function alertPills(e) {
  if (!e.alerted) return '<span class="muted">—</span>';
  const list = e.alerts && e.alerts.length ? e.alerts : [{ method: 'perturbation', step: e.first_alert_step }];
  return `<div class="pills">${list.map((a) => { const m = methodInfo(a.method); return `<span class="badge alert ${m.cls}" data-method="${esc(a.method)}"
    title="${esc(a.method)} alerted at step ${a.step}">${esc(m.short)} @ ${a.step ?? '?'}</span>`; }).join(' ')}</div>`;
}

function rowHtml(e) {
  const name = taskName(e);
  return `<tr data-episode="${esc(e.episode_id)}">
    <td>${timeHtml(e.started_ns)}</td>
    <td>${episodeLink(e.episode_id)}</td>
    <td>${esc(e.robot_id)}</td>
    <td>${suiteTags(e.suite, e.shift)}</td>
    <td data-role="task" title="task ${e.task}${e.instruction ? ': ' + esc(e.instruction) : ''}">${name ? esc(name.replaceAll('_', ' ')) : ''} <span class="muted">#${e.task}</span></td>
    <td>${outcomeBadge(e.outcome)}</td>
    <td class="num">${e.length || '—'}<span class="muted"> / ${e.max_steps}</span></td>
    <td class="num">${fmtScore(e.score_perturbation)}</td>
    <td class="num" data-role="score-fused">${fmtScore(e.score_fused)}</td>
    <td class="num">${fmtScore(e.score_sampling)}</td>
    <td class="num">${fmtScore(e.early_perturbation)}</td>
    <td class="alerts">${alertPills(e)}</td></tr>`;
}

async function facets() {
  try {
    const f = await api('facets');
    const fill = (name, values, label = (v) => v) => {
      const sel = form.elements[name];
      for (const v of values) sel.add(new Option(label(v), v));
    };
    fill('robot', f.robots);
    fill('suite', f.suites.filter((s) => s !== ''));
    fill('shift', f.shifts, (s) => (s === '' ? '(nominal)' : s));
    taskNames = f.task_names || {};
    // A column is sortable where the API says so (the fused score, once storage sorts by it).
    for (const th of document.querySelectorAll('th[data-sort]')) th.classList.toggle('sortable', (f.sortable || []).includes(th.dataset.sort));
    // A task index means a different task in each suite: name them when one suite is chosen.
    fill('task', f.tasks);
    fill('model', f.models);
    // The nominal shift is the empty string, which the API reads as "any": not selectable.
    form.elements.shift.querySelector('option[value=""]:not(:first-child)')?.remove();
  } catch (err) {
    errorEl.textContent = err.message;
  }
}

function csvHref() {
  const p = params();
  for (const k of ['limit', 'offset']) delete p[k];
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(p)) if (v !== '' && v !== undefined) q.set(k, v);
  return '/api/episodes.csv' + (q.toString() ? '?' + q : '');
}

// Presets fill the Since field (and clear Until); editing them by hand clears the preset.
const markRange = rangePresets(document.getElementById('range'), '', (key) => {
  const since = sinceFor(key);
  form.elements.since_local.value = since ? fromNs(since) : '';
  form.elements.until_local.value = '';
  state.offset = 0;
  load();
});
for (const name of ['since_local', 'until_local']) form.elements[name].addEventListener('input', () => markRange(''));

let timer = null;
form.addEventListener('input', () => { clearTimeout(timer); state.offset = 0; timer = setTimeout(load, 200); });
form.addEventListener('submit', (e) => e.preventDefault());
document.getElementById('clear').onclick = () => { HTMLFormElement.prototype.reset.call(form); markRange(''); state.offset = 0; load(); };
document.getElementById('prev').onclick = () => { state.offset = Math.max(0, state.offset - state.limit); load(); };
document.getElementById('next').onclick = () => { state.offset += state.limit; load(); };
limitSel.onchange = () => { state.limit = Number(limitSel.value); state.offset = 0; load(); };
for (const th of document.querySelectorAll('th[data-sort]')) {
  th.onclick = () => {
    if (!th.classList.contains('sortable')) return;
    if (state.sort === th.dataset.sort) state.order = state.order === 'desc' ? 'asc' : 'desc';
    else { state.sort = th.dataset.sort; state.order = 'desc'; }
    state.offset = 0;
    load();
  };
}

await facets();
fromUrl();
await load();
document.body.dataset.ready = '1';
