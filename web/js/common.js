// Shared helpers of every page: the header, API calls, the live (SSE) connection and
// formatting. Plain ES modules, no build step.

const PAGES = [
  ['index.html', 'Fleet'],
  ['alerts.html', 'Alerts'],
  ['episodes.html', 'Episodes'],
  ['eval.html', 'Evaluation'],
];

/** Renders the top bar; `current` is the file name of the page. */
export function header(current) {
  const el = document.createElement('header');
  el.className = 'top';
  el.innerHTML = `<a class="brand" href="index.html">qualm<span>.</span></a><nav>${PAGES.map(
    ([href, label]) => `<a href="${href}" class="${href === current ? 'active' : ''}">${label}</a>`,
  ).join('')}</nav><div class="live"><span class="dot" id="live-dot"></span><span id="live-text"></span></div>`;
  document.body.prepend(el);
}

export class ApiError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

/** GET a JSON endpoint; throws ApiError with the server's message. */
export async function api(path, params = {}) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) if (v !== undefined && v !== null && v !== '') q.set(k, v);
  const url = '/api/' + path + (q.toString() ? '?' + q : '');
  const res = await fetch(url);
  let body = null;
  try { body = await res.json(); } catch { /* not JSON */ }
  if (!res.ok) throw new ApiError(res.status, (body && body.error) || res.statusText);
  return body;
}

/**
 * One EventSource for the page. `handlers` maps event types (episode, uncertainty,
 * alert) to callbacks. Shows the connection state in the header.
 */
export function live(handlers, topics = null) {
  const dot = document.getElementById('live-dot');
  const text = document.getElementById('live-text');
  const url = '/api/events' + (topics ? '?topics=' + topics.join(',') : '');
  const source = new EventSource(url);
  const set = (state, label) => {
    if (dot) dot.className = 'dot ' + state;
    if (text) text.textContent = label;
  };
  set('', 'connecting…');
  // The dashboard answers the stream even when it runs without DDS (--no-dds): then
  // nothing live will come, and the header says so instead of a green dot.
  let dds = true;
  source.addEventListener('hello', (e) => {
    try { dds = JSON.parse(e.data).live !== false; } catch { /* an older server */ }
    if (dds) set('on', 'live'); else set('nodds', 'no DDS: database only');
  });
  source.onerror = () => set('off', 'reconnecting…');
  for (const [type, fn] of Object.entries(handlers)) {
    source.addEventListener(type, (e) => {
      if (dds) set('on', 'live');
      try { fn(JSON.parse(e.data)); } catch (err) { console.error(err); }
    });
  }
  window.__qualmLive = source;
  return source;
}

/**
 * The four failure detectors, in the order the pages list them: the paper's two
 * (perturbation, sampling), the temporal consistency of consecutive chunks, and the
 * fused score (a Bonferroni -ln p of the others' running scores, on its own scale).
 * `cls` names the CSS colour variable (--pert, ...) and the badge class.
 */
export const METHODS = [
  { name: 'perturbation', short: 'pert.', cls: 'pert' },
  { name: 'sampling', short: 'samp.', cls: 'samp' },
  { name: 'consistency', short: 'cons.', cls: 'cons' },
  { name: 'fused', short: 'fused', cls: 'fused' },
];

/** A method's entry in METHODS; an unknown name keeps its name and a neutral colour. */
export function methodInfo(name) {
  return METHODS.find((m) => m.name === name) || { name: String(name ?? '?'), short: String(name ?? '?'), cls: 'other' };
}

export function esc(s) {
  return String(s ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
}

/** A score with 3 significant digits, always in decimal notation (0.00909, 0.0300). */
export function fmtScore(v, digits = 3) {
  if (v === null || v === undefined || !Number.isFinite(v)) return '—';
  if (v === 0) return '0';
  return Number(v).toPrecision(digits);
}

const nsToMs = (ns) => Number(BigInt(ns) / 1000000n);

/** ISO 8601 in UTC, to the second: 2026-12-14T10:15:30Z. */
export function isoTime(ns) {
  if (!ns) return '';
  return new Date(nsToMs(ns)).toISOString().replace(/\.\d{3}Z$/, 'Z');
}

export function fmtTime(ns) {
  if (!ns) return '—';
  const d = new Date(nsToMs(ns));
  return d.toLocaleString(undefined, { month: 'short', day: 'numeric', hour: '2-digit', minute: '2-digit', second: '2-digit' });
}

/** Relative time with two units, so that rows minutes apart read apart: "6 min 12 s ago". */
export function ago(ns) {
  if (!ns) return '—';
  const s = Math.max(0, Math.round((Date.now() - nsToMs(ns)) / 1000));
  const two = (a, ua, b, ub) => (b ? `${a} ${ua} ${b} ${ub} ago` : `${a} ${ua} ago`);
  if (s < 60) return `${s} s ago`;
  if (s < 3600) return two(Math.floor(s / 60), 'min', s % 60, 's');
  if (s < 86400) return two(Math.floor(s / 3600), 'h', Math.floor((s % 3600) / 60), 'min');
  return two(Math.floor(s / 86400), 'd', Math.floor((s % 86400) / 3600), 'h');
}

/** A relative time with the absolute UTC time on hover; kept current by the page. */
export function timeHtml(ns) {
  if (!ns) return '<span class="muted">—</span>';
  const iso = isoTime(ns);
  return `<time class="rel" datetime="${iso}" title="${iso}" data-ns="${esc(ns)}">${esc(ago(ns))}</time>`;
}

setInterval(() => {
  for (const t of document.querySelectorAll('time.rel[data-ns]')) t.textContent = ago(t.dataset.ns);
}, 5000);

/** Time-range presets: [label, seconds or null for all]. */
export const RANGES = [['1h', '1 h', 3600], ['24h', '24 h', 86400], ['7d', '7 d', 7 * 86400], ['all', 'all', null]];

/** `since` in ns for a preset key ('1h', ...), '' for all or an unknown key. */
export function sinceFor(key) {
  const r = RANGES.find((x) => x[0] === key);
  if (!r || r[2] === null) return '';
  return String(BigInt(Date.now() - r[2] * 1000) * 1000000n);
}

/** Renders preset buttons into `el`; `onPick(key)` on a click. Returns a setter for the active key. */
export function rangePresets(el, active, onPick) {
  el.innerHTML = RANGES.map(([k, label]) => `<button type="button" data-range="${k}">${label}</button>`).join('');
  const mark = (key) => { for (const b of el.querySelectorAll('button')) b.classList.toggle('active', b.dataset.range === key); };
  for (const b of el.querySelectorAll('button')) b.onclick = () => { mark(b.dataset.range); onPick(b.dataset.range); };
  mark(active);
  return mark;
}

export function outcomeBadge(outcome) {
  const o = outcome || 'running';
  return `<span class="badge ${esc(o)}">${esc(o)}</span>`;
}

export function suiteTags(suite, shift) {
  const base = (suite || '').split('-')[0] || '—';
  return `<span class="tag">${esc(base)}</span>${shift ? ` <span class="tag shift">${esc(shift)}</span>` : ''}`;
}

export function episodeLink(id, label = id) {
  return `<a class="mono" href="episode.html?id=${encodeURIComponent(id)}">${esc(label)}</a>`;
}

/** Theme colours from CSS variables, for canvases and charts. */
export function color(name) {
  return getComputedStyle(document.documentElement).getPropertyValue('--' + name).trim();
}

export function showError(el, err) {
  el.innerHTML = `<div class="empty error">${esc(err.message || err)}</div>`;
}
