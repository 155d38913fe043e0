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
            ctx.font = `${11 * devicePixelRatio}px system-ui, sans-serif`;
            ctx.fillText(m.label, x + 4 * devicePixelRatio, u.bbox.top + 12 * devicePixelRatio);
          }
          ctx.restore();
        }
      },
    },
  };
}

/**
 * Draws a sparkline of [[step, U_pert, U_samp, threshold], ...] into `canvas`: the
 * perturbation curve, the sampling curve faint, the threshold dashed, alert dot.
 */
export function sparkline(canvas, history, alertStep = null) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 300, h = canvas.clientHeight || 70;
  canvas.width = w * dpr; canvas.height = h * dpr;
  const ctx = canvas.getContext('2d');
  ctx.scale(dpr, dpr);
  ctx.clearRect(0, 0, w, h);
  if (!history || history.length === 0) {
    ctx.fillStyle = color('faint');
    ctx.font = '12px system-ui, sans-serif';
    ctx.fillText('no scores yet', 10, h / 2 + 4);
    return;
  }
  const xs = history.map((p) => p[0]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs, x0 + 1);
  const thr = history.map((p) => p[3]).filter((v) => v !== null && Number.isFinite(v));
  const threshold = thr.length ? thr[thr.length - 1] : null;
  const vals = history.flatMap((p) => [p[1], p[2]]).filter((v) => v !== null && Number.isFinite(v));
  const ymax = Math.max(...vals, threshold ?? 0, 1e-9) * 1.15;
  const px = (x) => 4 + ((x - x0) / (x1 - x0)) * (w - 8);
  const py = (y) => h - 4 - (y / ymax) * (h - 10);
  const line = (idx, stroke, width, fill) => {
    ctx.beginPath();
    let started = false;
    for (const p of history) {
      if (p[idx] === null || !Number.isFinite(p[idx])) continue;
      if (!started) { ctx.moveTo(px(p[0]), py(p[idx])); started = true; } else ctx.lineTo(px(p[0]), py(p[idx]));
    }
    ctx.strokeStyle = stroke; ctx.lineWidth = width; ctx.stroke();
    if (fill && started) {
      ctx.lineTo(px(history[history.length - 1][0]), h - 4);
      ctx.lineTo(px(history[0][0]), h - 4);
      ctx.closePath(); ctx.fillStyle = fill; ctx.fill();
    }
  };
  line(2, 'rgba(79,195,247,0.55)', 1, null);
  line(1, color('pert'), 1.8, 'rgba(255,159,67,0.12)');
  if (threshold !== null) {
    ctx.setLineDash([4, 3]);
    ctx.strokeStyle = color('thr'); ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(4, py(threshold)); ctx.lineTo(w - 4, py(threshold)); ctx.stroke();
    ctx.setLineDash([]);
  }
  if (alertStep !== null && alertStep !== undefined) {
    ctx.strokeStyle = color('thr'); ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(px(alertStep), 2); ctx.lineTo(px(alertStep), h - 2); ctx.stroke();
  }
}
