import { header, api, live, esc, fmtScore, timeHtml, suiteTags, episodeLink, outcomeBadge, rangePresets, sinceFor, methodInfo } from './common.js';

header('alerts.html');
const body = document.querySelector('#alerts-table tbody');
const robotSel = document.getElementById('f-robot');
const methodSel = document.getElementById('f-method');
let offset = 0, total = 0;
const PAGE = 100;
const rows = new Map();  // episode_id -> { tr, alert }: one row per alerted episode
const q = new URLSearchParams(location.search);
let range = q.get('range') || 'all';

const methodClass = (m) => methodInfo(m).cls;

function methodsHtml(list) {
  return list.map((m) => `<span class="tag nocase" data-method="${esc(m.method)}" style="color:var(--${methodClass(m.method)})"
    title="U ${fmtScore(m.score)} > δ ${fmtScore(m.threshold)}, α ${m.alpha ?? '—'}">${esc(m.method)} @ ${m.step}</span>`).join(' ');
}

function fill(tr, a) {
  const list = a.methods && a.methods.length ? a.methods : [a];
  const first = list[0];
  tr.innerHTML = `<td>${timeHtml(first.stamp_ns)}</td>
    <td>${esc(a.robot_id)}</td>
    <td>${episodeLink(a.episode_id)}</td>
    <td class="num"><a href="episode.html?id=${encodeURIComponent(a.episode_id)}&step=${first.step}">${first.step}${a.max_steps ? ' <span class="muted">/ ' + a.max_steps + '</span>' : ''}</a></td>
    <td class="methods">${methodsHtml(list)}</td>
    <td class="num">${fmtScore(first.score)}</td><td class="num">${fmtScore(first.threshold)}</td><td class="num">${first.alpha ?? '—'}</td>
    <td>${a.suite !== undefined ? suiteTags(a.suite, a.shift) : '<span class="muted">live</span>'}</td>
    <td>${a.outcome !== undefined ? outcomeBadge(a.outcome) : outcomeBadge('running')}</td>`;
}

function add(a, fresh = false) {
  const known = rows.get(a.episode_id);
  if (known) {
    // Another method alerting in an episode already listed: one row, both methods.
    const list = known.alert.methods || [known.alert];
    if (!list.some((m) => m.method === a.method)) list.push({ method: a.method, step: a.step, score: a.score, threshold: a.threshold, alpha: a.alpha, stamp_ns: a.stamp_ns });
    known.alert.methods = list;
    fill(known.tr, known.alert);
    if (fresh) { known.tr.className = 'new'; body.prepend(known.tr); }
    return null;
  }
  const tr = document.createElement('tr');
  if (fresh) tr.className = 'new';
  tr.dataset.episode = a.episode_id;
  if (!a.methods) a.methods = [{ method: a.method, step: a.step, score: a.score, threshold: a.threshold, alpha: a.alpha, stamp_ns: a.stamp_ns }];
  rows.set(a.episode_id, { tr, alert: a });
  fill(tr, a);
  return tr;
}

async function load(reset = false) {
  if (reset) { offset = 0; body.innerHTML = ''; rows.clear(); }
  try {
    const data = await api('alerts', { limit: PAGE, offset, robot: robotSel.value, method: methodSel.value, since: sinceFor(range) });
    total = data.total;
    for (const a of data.alerts) { const tr = add(a); if (tr) body.appendChild(tr); }
    offset += data.alerts.length;
    if (!body.children.length) body.innerHTML = '<tr class="placeholder"><td colspan="10" class="empty">No alerts in this time range.</td></tr>';
  } catch (err) {
    body.innerHTML = `<tr><td colspan="10" class="empty error">${esc(err.message)}</td></tr>`;
  }
  document.getElementById('count').textContent = `${total} alerted episodes`;
  document.getElementById('more').disabled = offset >= total;
}

async function facets() {
  try {
    const f = await api('facets');
    for (const r of f.robots) robotSel.add(new Option(r, r));
  } catch { /* the table says why */ }
}

rangePresets(document.getElementById('range'), range, (key) => {
  range = key;
  const u = new URLSearchParams(location.search);
  if (key === 'all') u.delete('range'); else u.set('range', key);
  history.replaceState(null, '', 'alerts.html' + (u.toString() ? '?' + u : ''));
  load(true);
});
robotSel.onchange = methodSel.onchange = () => load(true);
document.getElementById('more').onclick = () => load();

live({
  alert: (a) => {
    if (robotSel.value && a.robot_id !== robotSel.value) return;
    if (methodSel.value && a.method !== methodSel.value) return;
    body.querySelector('tr.placeholder')?.remove();
    const tr = add(a, true);
    if (tr) body.prepend(tr);
  },
}, ['alert']);

await facets();
await load(true);
document.body.dataset.ready = '1';
