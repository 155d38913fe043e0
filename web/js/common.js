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
  source.addEventListener('hello', () => set('on', 'live'));
  source.onerror = () => set('off', 'reconnecting…');
  for (const [type, fn] of Object.entries(handlers)) {
    source.addEventListener(type, (e) => {
      set('on', 'live');
      try { fn(JSON.parse(e.data)); } catch (err) { console.error(err); }
    });
  }
  window.__qualmLive = source;
  return source;
}

export function esc(s) {
  return String(s ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
}

export function fmtScore(v, digits = 4) {
  if (v === null || v === undefined || !Number.isFinite(v)) return '—';
  if (Math.abs(v) > 0 && Math.abs(v) < 1e-3) return v.toExponential(2);
  return v.toFixed(digits);
}

export function fmtTime(ns) {
  if (!ns) return '—';
  const d = new Date(Number(BigInt(ns) / 1000000n));
  return d.toLocaleString(undefined, { month: 'short', day: 'numeric', hour: '2-digit', minute: '2-digit', second: '2-digit' });
}

export function ago(ns) {
  if (!ns) return '—';
  const s = (Date.now() - Number(BigInt(ns) / 1000000n)) / 1000;
  if (s < 60) return `${Math.max(0, Math.round(s))} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  if (s < 86400) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} d ago`;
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
