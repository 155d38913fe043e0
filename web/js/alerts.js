import { header, api, live, esc, fmtScore, fmtTime, ago, suiteTags, episodeLink, outcomeBadge } from './common.js';

header('alerts.html');
const body = document.querySelector('#alerts-table tbody');
const robotSel = document.getElementById('f-robot');
const methodSel = document.getElementById('f-method');
let offset = 0, total = 0;
const PAGE = 100;
const seen = new Set();

function row(a, fresh = false) {
  const key = a.episode_id + '|' + a.method;
  if (seen.has(key)) return null;
  seen.add(key);
  const tr = document.createElement('tr');
  if (fresh) tr.className = 'new';
  tr.dataset.episode = a.episode_id;
  tr.innerHTML = `<td title="${esc(fmtTime(a.stamp_ns))}">${esc(ago(a.stamp_ns))}</td>
    <td>${esc(a.robot_id)}</td>
    <td>${episodeLink(a.episode_id)}</td>
    <td class="num"><a href="episode.html?id=${encodeURIComponent(a.episode_id)}&step=${a.step}">${a.step}${a.max_steps ? ' <span class="muted">/ ' + a.max_steps + '</span>' : ''}</a></td>
    <td><span class="tag" style="color:var(--${a.method === 'sampling' ? 'samp' : 'pert'})">${esc(a.method)}</span></td>
    <td class="num">${fmtScore(a.score)}</td><td class="num">${fmtScore(a.threshold)}</td><td class="num">${a.alpha ?? '—'}</td>
    <td>${a.suite !== undefined ? suiteTags(a.suite, a.shift) : '<span class="muted">live</span>'}</td>
    <td>${a.outcome !== undefined ? outcomeBadge(a.outcome) : outcomeBadge('running')}</td>`;
  return tr;
}

async function load(reset = false) {
  if (reset) { offset = 0; body.innerHTML = ''; seen.clear(); }
  try {
    const data = await api('alerts', { limit: PAGE, offset, robot: robotSel.value, method: methodSel.value });
    total = data.total;
    for (const a of data.alerts) { const tr = row(a); if (tr) body.appendChild(tr); }
    offset += data.alerts.length;
    if (!body.children.length) body.innerHTML = '<tr class="placeholder"><td colspan="10" class="empty">No alerts.</td></tr>';
  } catch (err) {
    body.innerHTML = `<tr><td colspan="10" class="empty error">${esc(err.message)}</td></tr>`;
  }
  document.getElementById('count').textContent = `${total} stored`;
  document.getElementById('more').disabled = offset >= total;
}

async function facets() {
  try {
    const f = await api('facets');
    for (const r of f.robots) robotSel.add(new Option(r, r));
  } catch { /* the table says why */ }
}

robotSel.onchange = methodSel.onchange = () => load(true);
document.getElementById('more').onclick = () => load();

live({
  alert: (a) => {
    if (robotSel.value && a.robot_id !== robotSel.value) return;
    if (methodSel.value && a.method !== methodSel.value) return;
    body.querySelector('tr.placeholder')?.remove();
    const tr = row(a, true);
    if (tr) body.prepend(tr);
  },
}, ['alert']);

facets();
load(true);
