import { header, api, live, esc, fmtScore, ago, timeHtml, suiteTags, episodeLink, showError, RANGES, sinceFor } from './common.js';
import { sparkline } from './charts.js';

header('index.html');
const robots = new Map();  // robot_id -> the /api/robots entry, updated live
const cardsEl = document.getElementById('cards');
const ONLINE_SECONDS = 15;
let database = { ok: true, error: null };  // /api/robots says whether the database opened
let liveEnabled = true;
const windowSel = document.getElementById('window');
const rankEl = document.getElementById('ranking');
let rankBy = 'failure_rate';

function view(r) {
  const l = r.live;
  const online = l && l.seconds_since_heard != null && l.seconds_since_heard < ONLINE_SECONDS;
  const dbCurrent = r.recent && r.recent[0] && r.recent[0].outcome === 'running' ? r.recent[0] : null;
  let episode = null, running = false, history = r.latest_history || [], alert = null, step = null;
  if (l && l.episode && l.episode.episode_id) {
    episode = l.episode; running = l.running; history = l.history.length ? l.history : history;
    alert = l.alert; step = l.step;
  } else if (r.recent && r.recent[0]) {
    episode = r.recent[0]; running = !!dbCurrent;
    if (r.recent[0].alerted) alert = { step: null };
  }
  let state = 'idle', label = 'idle';
  if (alert && running) { state = 'alert'; label = 'alert'; }
  else if (running) { state = 'running'; label = 'running'; }
  if (l && !running && l.outcome) { state = l.outcome; label = 'ended: ' + l.outcome; }
  if (!online && l && !running) { state = 'offline'; label = 'offline'; }
  if (!l && running) label = 'running (db)';
  return { online, episode, running, history, alert, step, state, label };
}

// The services' statuses that are not "ok" and concern this robot (ServiceStatus).
function problems(r) {
  return (r.live && r.live.problems) || [];
}

// U / δ of a history point for one method ("—" without a threshold), e.g. "0.62".
function ratio(point, u, d) {
  if (!point || !Number.isFinite(point[u])) return '—';
  if (!Number.isFinite(point[d]) || point[d] <= 0) return `U ${fmtScore(point[u])}, no δ`;
  return (point[u] / point[d]).toFixed(2);
}

// An episode's scores for a tooltip: " · score pert. 0.0387 · fused 3.52" (fused only where scored).
function scoresTitle(o) {
  let t = o.score_perturbation != null ? ` · score pert. ${fmtScore(o.score_perturbation)}` : '';
  if (o.score_fused != null) t += ` · fused ${fmtScore(o.score_fused)}`;
  return esc(t);
}

function card(r) {
  const v = view(r);
  const e = v.episode || {};
  const maxSteps = e.max_steps || 0;
  const step = v.step ?? (v.history.length ? v.history[v.history.length - 1][0] : 0);
  const pct = maxSteps ? Math.min(100, (100 * step) / maxSteps) : 0;
  const last = v.history.length ? v.history[v.history.length - 1] : null;
  // The fused score only where this episode has one (older databases and services have none).
  const fused = v.history.some((p) => Number.isFinite(p[6]));
  const recent = (r.recent || []).slice(0, 12).reverse();
  const counts = r.counts || {};
  return `
    <div class="head">
      <span class="name">${esc(r.robot_id)}</span>
      <span class="badge ${v.state === 'alert' ? 'alert' : v.state}" data-role="state">${esc(v.label)}</span>
      <span class="muted" style="margin-left:auto;font-size:12px">${v.online ? 'heard now' : r.last_seen_ns ? 'seen ' + timeHtml(r.last_seen_ns) : ''}</span>
    </div>
    ${problems(r).map((p) => `<div class="service-banner ${esc(p.state)}" data-role="service-state" title="${esc(p.service_id)}">
      <b>${esc(p.service_id)}: ${esc(p.state)}</b> ${esc(p.detail)}</div>`).join('')}
    <div class="episode">${e.episode_id ? episodeLink(e.episode_id) : '<span class="muted">no episode</span>'}
      ${e.suite !== undefined ? suiteTags(e.suite, e.shift) : ''}</div>
    <div class="instr" title="${esc(e.instruction || '')}">${esc(e.instruction || '')}</div>
    <canvas class="spark" data-robot="${esc(r.robot_id)}"></canvas>
    <div class="progress" title="step ${step} of ${maxSteps || '?'}"><div style="width:${pct}%"></div></div>
    <div class="foot">
      <span title="each method's last windowed score U over its threshold δ (1 = alert level): perturbation · sampling${fused ? ' · fused' : ''}">step ${step}${maxSteps ? ' / ' + maxSteps : ''} · U/δ
        <span style="color:var(--pert)" data-method="perturbation">${ratio(last, 1, 3)}</span> · <span style="color:var(--samp)" data-method="sampling">${ratio(last, 2, 4)}</span>${fused
          ? ` · <span style="color:var(--fused)" data-method="fused">${ratio(last, 6, 8)}</span>` : ''}</span>
      <span class="outcomes" title="last outcomes, oldest first">${recent.map((o) =>
        `<a class="o-${esc(o.outcome)}" href="episode.html?id=${encodeURIComponent(o.episode_id)}" title="${esc(o.episode_id)}: ${esc(o.outcome)}${scoresTitle(o)}"></a>`).join('')}</span>
    </div>
    <div class="foot"><span>${windowLabel()}: ${counts.episodes ?? 0} episodes · ${counts.success ?? 0} ok · ${counts.failure ?? 0} failed · ${counts.alerted ?? 0} alerted</span></div>`;
}

function render() {
  const banner = document.getElementById('db-banner');
  banner.hidden = database.ok;
  banner.textContent = database.ok ? '' : `The episode database cannot be read (${database.error}): only what DDS says is shown.`;
  if (robots.size === 0) {
    const db = database.ok ? 'nothing in the database' : 'no database';
    const dds = liveEnabled ? 'nothing heard on DDS' : 'DDS is off (--no-dds)';
    cardsEl.innerHTML = `<div class="empty">No robots yet: ${db}, ${dds}.</div>`;
    ranking();
    return;
  }
  const ids = [...robots.keys()].sort();
  for (const el of [...cardsEl.children]) if (!el.dataset.robot || !robots.has(el.dataset.robot)) el.remove();
  for (const id of ids) {
    let el = cardsEl.querySelector(`.card[data-robot="${CSS.escape(id)}"]`);
    if (!el) { el = document.createElement('div'); el.className = 'card'; el.dataset.robot = id; cardsEl.appendChild(el); }
    drawCard(el, robots.get(id));
  }
  ranking();
}

function windowLabel() {
  const r = RANGES.find((x) => x[0] === windowSel.value);
  return r && r[2] !== null ? 'last ' + r[1] : 'all time';
}

// Robots ranked by failure rate (failures over ended episodes) or alert rate (alerted
// over all episodes) in the chosen window.
function ranking() {
  const rate = (a, b) => (b ? a / b : null);
  const list = [...robots.values()].filter((r) => r.counts).map((r) => {
    const c = r.counts, ended = c.success + c.failure + c.aborted;
    return { id: r.robot_id, c, ended, failure_rate: rate(c.failure + c.aborted, ended), alert_rate: rate(c.alerted, c.episodes) };
  });
  list.sort((a, b) => (b[rankBy] ?? -1) - (a[rankBy] ?? -1) || a.id.localeCompare(b.id));
  const pct = (v) => (v === null ? '—' : (100 * v).toFixed(1) + ' %');
  for (const th of document.querySelectorAll('#ranking-table th[data-rank]')) th.classList.toggle('sorted', th.dataset.rank === rankBy);
  rankEl.innerHTML = list.length ? list.map((x, i) => `<tr data-robot="${esc(x.id)}"><td class="num">${i + 1}</td><td>${esc(x.id)}</td>
    <td class="num">${x.c.episodes}</td><td class="num">${x.ended}</td><td class="num">${x.c.failure + x.c.aborted}</td>
    <td class="num" data-role="failure-rate">${pct(x.failure_rate)}</td><td class="num">${x.c.alerted}</td><td class="num" data-role="alert-rate">${pct(x.alert_rate)}</td>
    <td><a href="episodes.html?robot=${encodeURIComponent(x.id)}&outcome=failure">failures</a> · <a href="alerts.html?range=${esc(windowSel.value)}">alerts</a></td></tr>`).join('')
    : `<tr><td colspan="9" class="empty">${database.ok ? 'No episodes in this window.' : 'No database.'}</td></tr>`;
}

function drawCard(el, r) {
  const v = view(r);
  el.innerHTML = card(r);
  el.classList.toggle('alerting', v.state === 'alert');
  sparkline(el.querySelector('canvas'), v.history, v.alert ? v.alert.step : null);
}

let pending = new Set();
function redraw(id) {
  if (pending.size === 0) requestAnimationFrame(() => {
    for (const rid of pending) {
      const el = cardsEl.querySelector(`.card[data-robot="${CSS.escape(rid)}"]`);
      if (el && robots.has(rid)) drawCard(el, robots.get(rid)); else render();
    }
    tiles();
    pending = new Set();
  });
  pending.add(id);
}

function ensure(id) {
  if (!robots.has(id)) robots.set(id, { robot_id: id, recent: [], counts: null, latest_history: null, live: null });
  const r = robots.get(id);
  if (!r.live) r.live = { episode: null, running: false, history: [], alert: null, step: 0, seconds_since_heard: 0 };
  r.live.seconds_since_heard = 0;
  return r;
}

async function refresh() {
  try {
    const data = await api('robots', { since: sinceFor(windowSel.value) });
    database = data.database || { ok: true };
    liveEnabled = data.live_enabled !== false;
    robots.clear();
    for (const r of data.robots) robots.set(r.robot_id, r);
    render();
    loaded = true;
    tiles();
  } catch (err) {
    if (robots.size === 0) showError(cardsEl, err);
  }
}

let loaded = false;
function tiles() {
  if (!loaded) return;
  const list = [...robots.values()];
  // Totals from the robots' counts (cheap), not /api/status (counts every step).
  const sum = (k) => list.reduce((a, r) => a + ((r.counts && r.counts[k]) || 0), 0);
  const s = { episodes: sum('episodes'), successes: sum('success'), failures: sum('failure'), alerts: sum('alerted') };
  const onlineCount = list.filter((r) => r.live && r.live.seconds_since_heard < ONLINE_SECONDS).length;
  const liveAlerts = list.filter((r) => r.live && r.live.alert && r.live.running).length;
  const done = (s.successes || 0) + (s.failures || 0);
  const items = [
    ['Robots', list.length], ['Live on DDS', onlineCount], ['Episodes', s.episodes ?? '—'],
    ['Running now', list.filter((r) => view(r).running).length], ['Success rate', done ? Math.round((100 * s.successes) / done) + ' %' : '—'],
    ['Alerting now', liveAlerts], ['Alerted episodes', s.alerts],
  ];
  document.getElementById('tiles').innerHTML = items.map(([k, v]) =>
    `<div class="tile"><div class="label">${k}</div><div class="value">${esc(v)}</div></div>`).join('');
}

live({
  uncertainty: (u) => {
    const r = ensure(u.robot_id);
    if (!r.live.episode || r.live.episode.episode_id !== u.episode_id) {
      r.live.episode = { episode_id: u.episode_id, robot_id: u.robot_id };
      r.live.history = []; r.live.alert = null;
    }
    r.live.running = true; r.live.step = u.step;
    const p = u.perturbation || {}, s = u.sampling || {}, c = u.consistency || {}, f = u.fused || {};
    // The points of /api/robots' latest_history (docs/api.md).
    r.live.history.push([u.step, p.U ?? null, s.U ?? null, p.threshold ?? null, s.threshold ?? null,
      c.U ?? null, f.U ?? null, c.threshold ?? null, f.threshold ?? null]);
    if (r.live.history.length > 240) r.live.history.shift();
    redraw(u.robot_id);
  },
  alert: (a) => {
    const r = ensure(a.robot_id);
    if (!r.live.alert) r.live.alert = a;
    redraw(a.robot_id);
  },
  status: (st) => {
    onServiceStatus(st);
    // A status replaces that service's earlier word on each robot it names.
    for (const r of robots.values()) {
      if (r.live && r.live.problems) r.live.problems = r.live.problems.filter((p) => p.service_id !== st.service_id);
    }
    if (st.state === 'ok') { for (const id of robots.keys()) redraw(id); return; }
    for (const id of st.robots || []) {
      const r = ensure(id);
      r.live.problems = (r.live.problems || []).concat([{ service_id: st.service_id, state: st.state, detail: st.detail }]);
      redraw(id);
    }
  },
  episode: (e) => {
    const r = ensure(e.robot_id);
    if (e.phase === 'start') { r.live.episode = e; r.live.running = true; r.live.history = []; r.live.alert = null; r.live.step = 0; }
    else { r.live.running = false; r.live.outcome = e.outcome; }
    redraw(e.robot_id);
  },
});

// service_id -> { status, heardAt }: the last ServiceStatus (GET /api/status, then live).
const services = new Map();
const servicesEl = document.getElementById('services');
const STALE_SECONDS = 30;  // the dashboard's own freshness bound (FleetState::kStatusFreshSeconds)

function heardSeconds(s) { return (Date.now() - s.heardAt) / 1000; }

function renderServices() {
  if (services.size === 0) {
    servicesEl.innerHTML = `<tr><td colspan="7" class="empty">${liveEnabled ? 'No ServiceStatus heard on DDS yet.' : 'DDS is off (--no-dds): no service statuses.'}</td></tr>`;
    return;
  }
  const ids = [...services.keys()].sort();
  servicesEl.innerHTML = ids.map((id) => {
    const s = services.get(id), st = s.status;
    const state = st.state || 'ok';
    const drops = Object.entries(st.dropped || {});
    const age = heardSeconds(s);
    return `<tr data-service="${esc(id)}" class="${age > STALE_SECONDS ? 'stale' : ''}">
      <td class="mono">${esc(id)}</td>
      <td><span class="badge ${esc(state)}" title="${esc(st.detail || '')}">${esc(state)}</span></td>
      <td class="num">${esc(st.received ?? 0)}</td>
      <td class="num">${esc(st.published ?? 0)}</td>
      <td><span class="drops">${drops.length ? drops.map(([reason, n]) => `<span class="tag nocase" data-reason="${esc(reason)}">${esc(reason)} ${esc(n)}</span>`).join('') : '<span class="muted">none</span>'}</span></td>
      <td class="num" title="seconds since its last status">${Math.round(age)} s ago</td>
      <td class="status-detail" data-role="detail">${st.detail ? esc(st.detail) : '<span class="muted">—</span>'}</td></tr>`;
  }).join('');
}

async function refreshServices() {
  try {
    const status = await api('status');
    const now = Date.now();
    for (const st of status.services || []) {
      services.set(st.service_id, { status: st, heardAt: now - 1000 * (st.seconds_since_heard || 0) });
    }
    renderServices();
  } catch (err) {
    if (services.size === 0) servicesEl.innerHTML = `<tr><td colspan="7" class="error">${esc(err.message)}</td></tr>`;
  }
}

function onServiceStatus(st) {
  services.set(st.service_id, { status: st, heardAt: Date.now() });
  renderServices();
}

windowSel.value = new URLSearchParams(location.search).get('window') || 'all';
windowSel.onchange = () => {
  history.replaceState(null, '', windowSel.value === 'all' ? 'index.html' : 'index.html?window=' + windowSel.value);
  refresh();
};
for (const th of document.querySelectorAll('#ranking-table th[data-rank]')) th.onclick = () => { rankBy = th.dataset.rank; ranking(); };
await refresh();
document.body.dataset.ready = '1';
setInterval(refresh, 10000);
refreshServices();
// Statuses arrive live; the poll only catches what came while the stream was down.
setInterval(refreshServices, 30000);
setInterval(renderServices, 1000);
