// Chart helpers over uPlot (npm, served from /node_modules) and a tiny canvas sparkline.
import uPlot from '/node_modules/uplot/dist/uPlot.esm.js';
import { color } from './common.js';

export { uPlot };

const AXIS = () => ({
  stroke: color('muted'),
  grid: { stroke: 'rgba(255,255,255,0.06)', width: 1 },
  ticks: { stroke: 'rgba(255,255,255,0.12)', width: 1 },
  font: '11px system-ui, sans-serif',
});

/** Common uPlot options on the dark theme. */
export function baseOptions(width, height, extra = {}) {
  return {
    width, height,
    cursor: { drag: { x: true, y: false } },
    axes: [AXIS(), AXIS()],
    legend: { live: true },
    ...extra,
  };
}

/** A vertical marker line (playhead, alert) drawn over a uPlot. */
export function markerPlugin(getMarkers) {
  return {
    hooks: {
      draw: (u) => {
        const ctx = u.ctx;
        for (const m of getMarkers()) {
          if (m.x === null || m.x === undefined) continue;
          const x = u.valToPos(m.x, 'x', true);
          if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
          ctx.save();
          ctx.strokeStyle = m.color;
          ctx.lineWidth = (m.width || 1.5) * devicePixelRatio;
          ctx.setLineDash(m.dash ? m.dash.map((d) => d * devicePixelRatio) : []);
          ctx.beginPath();
          ctx.moveTo(x, u.bbox.top);
          ctx.lineTo(x, u.bbox.top + u.bbox.height);
          ctx.stroke();
          if (m.label) {
            ctx.fillStyle = m.color;
            ctx.textBaseline = 'alphabetic';  // uPlot leaves the axes' alignment on the context
            ctx.font = `${11 * devicePixelRatio}px system-ui, sans-serif`;
            // Right of the line, or left of it where the label would leave the plot.
            const right = x + 4 * devicePixelRatio + ctx.measureText(m.label).width <= u.bbox.left + u.bbox.width;
            ctx.textAlign = right ? 'left' : 'right';
            ctx.fillText(m.label, x + (right ? 4 : -4) * devicePixelRatio, u.bbox.top + 12 * (1 + (m.row || 0)) * devicePixelRatio);
          }
          ctx.restore();
        }
      },
    },
  };
}

/**
 * Draws a sparkline of [[step, U_pert, U_samp, delta_pert, delta_samp, U_cons, U_fused,
 * delta_cons, delta_fused], ...] into `canvas` (points of five are from before the newer
 * methods). Perturbation, sampling and fused are drawn, each against its own threshold, as
 * U / delta, so one dashed line at 1 is every method's alert level (their scores differ in
 * scale: sampling's runs several times perturbation's, fused is a -ln p). A method
 * without a threshold is left out and named; when none has one, they are drawn as U on
 * one scale without a line. Consistency is left to the episode page (four lines do not
 * read in 70 pixels).
 */
export function sparkline(canvas, history, alertStep = null) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 300, h = canvas.clientHeight || 70;
  canvas.width = w * dpr; canvas.height = h * dpr;
  const ctx = canvas.getContext('2d');
  ctx.scale(dpr, dpr);
  ctx.clearRect(0, 0, w, h);
  ctx.font = '10.5px system-ui, sans-serif';
  if (!history || history.length === 0) {
    ctx.fillStyle = color('faint');
    ctx.font = '12px system-ui, sans-serif';
    ctx.fillText('no scores yet', 10, h / 2 + 4);
    return;
  }
  const finite = (v) => v !== null && v !== undefined && Number.isFinite(v);
  const lastDelta = (idx) => { for (let i = history.length - 1; i >= 0; i--) if (finite(history[i][idx]) && history[i][idx] > 0) return history[i][idx]; return null; };
  const methods = [
    { name: 'perturbation', u: 1, d: 3, stroke: color('pert'), width: 1.8, fill: 'rgba(255,159,67,0.12)' },
    { name: 'sampling', u: 2, d: 4, stroke: color('samp'), width: 1.4, fill: null },
    { name: 'fused', u: 6, d: 8, stroke: color('fused'), width: 1.4, fill: null },
  ];
  const ratio = methods.some((m) => lastDelta(m.d) !== null);
  // y of a point for a method: U / delta (its own, per point, else its last known), or U.
  const yOf = (m, p) => {
    if (!finite(p[m.u])) return null;
    if (!ratio) return p[m.u];
    const d = finite(p[m.d]) && p[m.d] > 0 ? p[m.d] : lastDelta(m.d);
    return d ? p[m.u] / d : null;
  };
  const drawn = methods.filter((m) => history.some((p) => yOf(m, p) !== null));
  const xs = history.map((p) => p[0]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs, x0 + 1);
  const vals = drawn.flatMap((m) => history.map((p) => yOf(m, p))).filter(finite);
  const ymax = Math.max(...vals, ratio ? 1 : 0, 1e-9) * 1.15;
  const px = (x) => 4 + ((x - x0) / (x1 - x0)) * (w - 8);
  const py = (y) => h - 4 - (y / ymax) * (h - 10);
  for (const m of drawn.slice().reverse()) {
    ctx.beginPath();
    let started = false, lastX = null;
    for (const p of history) {
      const y = yOf(m, p);
      if (y === null) continue;
      if (!started) { ctx.moveTo(px(p[0]), py(y)); started = true; } else ctx.lineTo(px(p[0]), py(y));
      lastX = p[0];
    }
    ctx.strokeStyle = m.stroke; ctx.lineWidth = m.width; ctx.stroke();
    if (m.fill && started) {
      ctx.lineTo(px(lastX), h - 4);
      ctx.lineTo(px(history[0][0]), h - 4);
      ctx.closePath(); ctx.fillStyle = m.fill; ctx.fill();
    }
  }
  if (ratio) {
    ctx.setLineDash([4, 3]);
    ctx.strokeStyle = color('thr'); ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(4, py(1)); ctx.lineTo(w - 4, py(1)); ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = color('thr');
    ctx.fillText('δ', w - 12, py(1) - 3);
  }
  const missing = methods.filter((m) => !drawn.includes(m) && history.some((p) => finite(p[m.u])));
  if (missing.length) {
    ctx.fillStyle = color('faint');
    ctx.fillText(missing.map((m) => `${m.name}: no δ`).join(' · '), 8, 12);
  }
  canvas.dataset.scale = ratio ? 'ratio' : 'raw';
  canvas.dataset.methods = drawn.map((m) => m.name).join(',');
  if (alertStep !== null && alertStep !== undefined) {
    ctx.strokeStyle = color('thr'); ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(px(alertStep), 2); ctx.lineTo(px(alertStep), h - 2); ctx.stroke();
  }
}
