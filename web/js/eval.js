import { header, api, esc, fmtScore, fmtTime, timeHtml, episodeLink, outcomeBadge, color, showError, METHODS, methodInfo } from './common.js';
import { uPlot, baseOptions } from './charts.js';

header('eval.html');
const runSel = document.getElementById('run');
const runBody = document.getElementById('run-body');
const compareSel = document.getElementById('compare');
const reportSel = document.getElementById('report');
// `qualm eval` adds a row "pooled" (all suites' episodes together) to Table I; it is not
// a suite, so the mean over suites leaves it out.
const isSuite = (r) => r.suite !== 'pooled';
const runs = new Map();  // run_id -> the run as GET /api/eval-runs/{id} returned it
const reportBody = document.getElementById('report-body');
const f3 = (v) => (v === null || v === undefined ? '—' : Number(v).toFixed(3));
// The 95 % interval under its value (a second line keeps Table I within the page).
const ci = (c) => (Array.isArray(c) ? `<br><span class="muted ci">[${f3(c[0])}, ${f3(c[1])}]</span>` : '');
const signed = (v) => (v === null || v === undefined ? '—' : (v >= 0 ? '+' : '') + f3(v));
const pval = (p) => (p === null || p === undefined ? '—' : Number(p).toPrecision(2));
const mean = (xs) => { const v = xs.filter((x) => Number.isFinite(x)); return v.length ? v.reduce((a, b) => a + b, 0) / v.length : null; };

// A method's name in its colour, for headers and legends.
const mname = (m, label = m) => `<span class="m-${methodInfo(m).cls}">${esc(label)}</span>`;

// Table I: each method's AUC per suite, full and early, with its 95 % interval; the best
// of each row and cut in bold. Methods a run has no values for (runs before consistency
// and fused) show a dash.
function table1(rows) {
  if (!rows || !rows.length) return '<div class="empty">This run has no Table I.</div>';
  const suites = rows.filter(isSuite);
  const cuts = [['auc_full', 'ci_full'], ['auc_early', 'ci_early']];
  const cells = (r) => cuts.map(([k, c]) => {
    const vals = METHODS.map((m) => (r[m.name] || {})[k]).filter(Number.isFinite);
    const top = vals.length > 1 ? Math.max(...vals) : null;
    return METHODS.map((m) => {
      const x = r[m.name] || {};
      const bold = top !== null && x[k] === top ? ' style="color:var(--text);font-weight:600"' : '';
      return `<td class="num" data-method="${m.name}" data-cut="${k}"${bold}>${f3(x[k])} ${ci(x[c])}</td>`;
    }).join('');
  }).join('');
  const body = rows.map((r) => `<tr><td>${esc(r.suite)}</td><td class="num">${r.episodes ?? r.n ?? '—'}</td><td class="num">${f3(r.success_rate)}</td>${cells(r)}</tr>`).join('');
  const m = (k, j) => f3(mean(suites.map((r) => (r[k] || {})[j])));
  const meanCells = cuts.map(([k]) => METHODS.map((x) => `<td class="num" data-method="${x.name}" data-cut="${k}">${m(x.name, k)}</td>`).join('')).join('');
  const heads = cuts.map(() => METHODS.map((x) => `<th class="num">${mname(x.name, x.name[0].toUpperCase() + x.name.slice(1))}</th>`).join('')).join('');
  return `<div class="panel scroll-x" style="padding:0"><table class="grid" id="table1">
    <thead><tr><th rowspan="2">Suite</th><th class="num" rowspan="2">Episodes</th><th class="num" rowspan="2">Success</th>
      <th class="num group" colspan="${METHODS.length}">AUC, full episode</th><th class="num group" colspan="${METHODS.length}">AUC, early</th></tr>
      <tr>${heads}</tr></thead>
    <tbody>${body}<tr style="font-weight:600" data-role="mean"><td title="the mean of the suites' AUCs (those with a value); the pooled row is not a suite">mean over suites</td><td></td><td></td>${meanCells}</tr></tbody></table></div>
    <p class="legend-note">AUC of each method's episode score against failure, with its 95 % interval; the best of each row and cut in bold.
      “pooled” is every episode of the run together; the mean is over the suites only. A dash: the run has no such score (runs made before the consistency and fused detectors).</p>`;
}

// The paired differences on the same episodes: perturbation minus sampling (the paper's
// Δ), fused minus the better paper method of the row (`fused_versus`), consistency minus
// perturbation; each full and early with its interval and one-sided p.
function pairedTable(rows) {
  if (!rows || !rows.length) return '';
  const groups = [
    ['paired', 'Perturbation − sampling'],
    ['paired_fused', 'Fused − better paper method'],
    ['paired_consistency', 'Consistency − perturbation'],
  ];
  const cells = (r, key) => {
    const d = r[key] || {};
    const vs = key === 'paired_fused' ? `<td data-role="versus">${r.fused_versus ? mname(r.fused_versus) : '—'}</td>` : '';
    return `${vs}<td class="num" data-role="${key}">${signed(d.diff_full ?? d.diff)} ${ci(d.ci_full ?? d.ci)}</td><td class="num">${pval(d.p_full ?? d.p)}</td>
      <td class="num">${signed(d.diff_early)} ${ci(d.ci_early)}</td><td class="num">${pval(d.p_early)}</td>`;
  };
  const p = '<span class="nocase">p</span>';
  const ph = `<th class="num nocase" title="one-sided p-value: that the first method is not better">p</th>`;
  const sub = groups.map(([key]) => `${key === 'paired_fused' ? '<th>versus</th>' : ''}<th class="num">Δ full</th>${ph}<th class="num">Δ early</th>${ph}`).join('');
  return `<div class="panel scroll-x" style="padding:0"><table class="grid" id="table1-paired">
    <thead><tr><th rowspan="2">Suite</th>${groups.map(([key, label]) => `<th class="num group" colspan="${key === 'paired_fused' ? 5 : 4}">${esc(label)}</th>`).join('')}</tr>
      <tr>${sub}</tr></thead>
    <tbody>${rows.map((r) => `<tr><td>${esc(r.suite)}</td>${groups.map(([key]) => cells(r, key)).join('')}</tr>`).join('')}</tbody></table></div>
    <p class="legend-note" id="paired-note">Δ: the first method's AUC minus the second's on the same episodes, with its 95 % interval. ${p} is one-sided:
      the chance of a Δ this large if the first method were no better, so a negative Δ gives ${p} near 1.
      The fused detector is compared with the better of perturbation and sampling on each row (versus).</p>`;
}

// Table I of two runs: per shared suite and method, each AUC of this run, the other's,
// and the change. A method neither run scored on a suite is left out.
function compareTable(a, b, nameA, nameB) {
  const rowsA = (a.table1 || []), rowsB = new Map((b.table1 || []).map((r) => [r.suite, r]));
  const suites = rowsA.filter((r) => rowsB.has(r.suite));
  if (!suites.length) return `<div class="empty" id="compare-table">The two runs share no suite.</div>`;
  const has = (r, m) => Number.isFinite((r[m] || {}).auc_full) || Number.isFinite((r[m] || {}).auc_early);
  const cell = (x, y) => {
    const d = Number.isFinite(x) && Number.isFinite(y) ? x - y : null;
    const cls = d === null ? '' : d > 0 ? 'delta-up' : d < 0 ? 'delta-down' : '';
    return `<td class="num">${f3(x)}</td><td class="num muted">${f3(y)}</td><td class="num ${cls}" data-role="delta">${signed(d)}</td>`;
  };
  const body = suites.map((r) => {
    const o = rowsB.get(r.suite);
    const ms = METHODS.filter((m) => has(r, m.name) || has(o, m.name));
    return ms.map((m, i) => `<tr data-method="${m.name}">${i === 0 ? `<td rowspan="${ms.length}">${esc(r.suite)}</td>` : ''}<td>${mname(m.name)}</td>
      ${cell((r[m.name] || {}).auc_full, (o[m.name] || {}).auc_full)}${cell((r[m.name] || {}).auc_early, (o[m.name] || {}).auc_early)}</tr>`).join('');
  }).join('');
  const names = `<th class="num nocase">${esc(nameA)}</th><th class="num nocase">${esc(nameB)}</th><th class="num">Δ</th>`;
  return `<div class="panel scroll-x" style="padding:0"><table class="grid" id="compare-table"><thead>
    <tr><th rowspan="2">Suite</th><th rowspan="2">Method</th><th class="num group" colspan="3">AUC, full episode</th><th class="num group" colspan="3">AUC, early</th></tr>
    <tr>${names}${names}</tr></thead>
    <tbody>${body}</tbody></table></div>
    <p class="legend-note">Δ = ${esc(nameA)} minus ${esc(nameB)}, per suite both runs evaluated and method either scored (a dash where one run has no such score).</p>`;
}

// Table II: AUC against K, the mean over suites when rows are per suite. Fused where the
// run scored it at each K (runs before it have no fused_auc).
function table2(rows) {
  if (!rows || !rows.length) return '';
  const ks = [...new Set(rows.map((r) => r.K))].sort((a, b) => a - b);
  const keys = ['sampling_auc', 'perturbation_auc', 'fused_auc', 'sampling_auc_early', 'perturbation_auc_early', 'fused_auc_early'];
  const agg = ks.map((k) => {
    const mine = rows.filter((r) => r.K === k);
    const out = { K: k, suites: new Set(mine.map((r) => r.suite)).size };
    for (const key of keys) out[key] = mean(mine.map((r) => r[key]));
    return out;
  });
  const early = agg.some((r) => r.perturbation_auc_early !== null);
  const fused = agg.some((r) => r.fused_auc !== null);
  const cols = [['sampling_auc', 'Sampling AUC'], ['perturbation_auc', 'Perturbation AUC'], fused && ['fused_auc', 'Fused AUC'],
    early && ['sampling_auc_early', 'Sampling early'], early && ['perturbation_auc_early', 'Perturbation early'],
    early && fused && ['fused_auc_early', 'Fused early']].filter(Boolean);
  const perSuite = rows.some((r) => r.suite !== undefined);
  return `<div class="panel" style="padding:0"><table class="grid" id="table2"><thead><tr><th class="num">K</th>
    ${cols.map(([k, label]) => `<th class="num" data-key="${k}">${label}</th>`).join('')}</tr></thead>
    <tbody>${agg.map((r) => `<tr><td class="num">${r.K}</td>${cols.map(([k]) => `<td class="num" data-key="${k}">${f3(r[k])}</td>`).join('')}</tr>`).join('')}</tbody></table></div>
    ${perSuite ? '<p class="legend-note">Mean over the suites of the run.</p>' : ''}`;
}

function conformalTable(rows) {
  if (!rows || !rows.length) return '';
  const m = (r, k) => (r[k] !== undefined ? r[k] : (r.pooled || {})[k]);
  // The run's methods in the pages' order (any other name after them), then by α.
  const order = (x) => { const i = METHODS.findIndex((q) => q.name === x.method); return i < 0 ? METHODS.length : i; };
  rows = rows.slice().sort((x, y) => order(x) - order(y) || (x.alpha ?? 0) - (y.alpha ?? 0));
  return `<div class="panel" style="padding:0"><table class="grid" id="conformal"><thead><tr><th>Method</th><th class="num nocase">α</th><th class="num nocase">δ</th><th class="num">Calibration eps.</th>
    <th class="num">Held-out false alarms</th><th class="num">TPR</th><th class="num">TNR</th><th class="num">Balanced acc.</th><th class="num">Detection time</th></tr></thead>
    <tbody>${rows.map((r) => `<tr data-method="${esc(r.method)}"><td>${mname(r.method)}</td><td class="num">${r.alpha}</td><td class="num">${fmtScore(r.delta ?? r.threshold)}</td>
      <td class="num">${r.n_calibration ?? r.calibration_episodes ?? '—'}</td>
      <td class="num">${r.heldout_false_alarm !== undefined ? f3(r.heldout_false_alarm) + (r.heldout_n ? ` <span class="muted">of ${r.heldout_n}</span>` : '') : '—'}</td>
      <td class="num">${f3(m(r, 'tpr'))}</td><td class="num">${f3(m(r, 'tnr'))}</td><td class="num">${f3(m(r, 'balanced_accuracy'))}</td>
      <td class="num">${f3(m(r, 'median_detection_time') ?? m(r, 'detection_time'))}</td></tr>`).join('')}</tbody></table></div>
    <p class="legend-note">Detection time: the first alert's step over the episode length (median over detected failures).
      Fused δ is on its −ln <span class="nocase">p</span> scale (−ln α under Bonferroni fusion); the others are conformal quantiles of calibration successes. ${rows.some((r) => r.note) ? esc(rows.map((r) => r.note).filter(Boolean)[0]) : ''}</p>`;
}

// One suite's ROC curves: every method the run has a curve for (up to four).
function rocChart(el, name, curves) {
  const pts = (c) => (c || []).slice().sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  const present = METHODS.filter((m) => Array.isArray(curves[m.name]) && curves[m.name].length);
  const lines = present.map((m) => pts(curves[m.name]));
  // uPlot needs one x array: merge the curves' fpr values (mode 2 would too, but this is simpler).
  const xs = [...new Set(lines.flatMap((c) => c.map((q) => q[0])))].sort((a, b) => a - b);
  const at = (c) => xs.map((x) => { const m = c.filter((q) => q[0] === x); return m.length ? Math.max(...m.map((q) => q[1])) : null; });
  const opts = baseOptions(el.clientWidth || 260, 230, {
    title: name,
    scales: { x: { time: false, range: [0, 1] }, y: { range: [0, 1] } },
    legend: { show: false },
    series: [{ label: 'FPR' },
      ...present.map((m) => ({ label: m.name, stroke: color(m.cls), width: m.name === 'fused' ? 2 : 1.6, spanGaps: true })),
      { label: 'chance', stroke: 'rgba(255,255,255,0.2)', dash: [4, 4], width: 1 }],
    axes: [{ ...baseOptions(0, 0).axes[0], size: 30, label: 'false-positive rate', labelSize: 18 },
      { ...baseOptions(0, 0).axes[1], size: 36, label: 'true-positive rate', labelSize: 18 }],
  });
  el.dataset.methods = present.map((m) => m.name).join(',');
  return new uPlot(opts, [xs, ...lines.map(at), xs], el);
}

// σ sweep: AUC (full and early) against σ; one line per head if rows name one, else the
// mean over suites.
function sweepChart(el, rows) {
  const groups = [...new Set(rows.map((r) => r.head ?? 'perturbation'))];
  const sigmas = [...new Set(rows.map((r) => r.sigma))].sort((a, b) => a - b);
  const palette = [color('pert'), color('accent'), color('ok'), color('warn')];
  const series = [{ label: 'σ' }], data = [sigmas];
  groups.forEach((g, i) => {
    for (const [key, label, dash] of [['auc', 'full', null], ['auc_early', 'early', [5, 4]]]) {
      const ys = sigmas.map((s) => mean(rows.filter((r) => (r.head ?? 'perturbation') === g && r.sigma === s).map((r) => r[key])));
      if (ys.every((y) => y === null)) continue;
      data.push(ys);
      series.push({ label: `${g} ${label}`, stroke: palette[i % palette.length], width: 2, dash, points: { show: true, size: 6 }, value: (u, v) => f3(v) });
    }
  });
  // The fused detector at each σ, where the run scored it (fused_auc).
  const fusedYs = sigmas.map((s) => mean(rows.filter((r) => r.sigma === s).map((r) => r.fused_auc)));
  if (fusedYs.some((y) => y !== null)) {
    data.push(fusedYs);
    series.push({ label: 'fused full', stroke: color('fused'), width: 2, points: { show: true, size: 6 }, value: (u, v) => f3(v) });
  }
  // The axis spans the swept values (a factor 1.5 beyond each end), not uPlot's default
  // decades, so that two or three σ do not sit as dots on a 0.01..10 axis.
  const lo = sigmas[0] / 1.5, hi = sigmas[sigmas.length - 1] * 1.5;
  const opts = baseOptions(el.clientWidth || 400, 230, {
    scales: { x: { time: false, distr: 3, range: () => [lo, hi] }, y: { range: (u, mn, mx) => [Math.max(0, Math.min(mn, 0.5) - 0.05), Math.min(1, mx + 0.05)] } },
    series,
    axes: [{ ...baseOptions(0, 0).axes[0], label: 'σ (log scale)', splits: () => sigmas, filter: (u, splits) => splits, values: (u, v) => v.map((x) => (x == null ? '' : String(+x.toPrecision(2)))) },
      { ...baseOptions(0, 0).axes[1], label: 'AUC', size: 50 }],
  });
  return new uPlot(opts, data, el);
}

// The deployment's thresholds: those the uncertainty services scored the latest episodes
// with (GET /api/thresholds), and this run's split-conformal thresholds if it has any.
function deploymentHtml(th, r) {
  const recorded = ((th && th.recorded) || []).filter((x) => x.delta !== null);
  let out = '<h2>Deployment thresholds</h2>';
  if (recorded.length) {
    out += `<div class="panel" style="padding:0"><table class="grid" id="deployment"><thead><tr><th>Model</th><th>Method</th>
      <th class="num nocase">δ</th><th class="num nocase">α</th><th class="num">K</th><th class="num nocase">σ</th><th class="num">Episodes</th><th>Last used</th></tr></thead>
      <tbody>${recorded.map((x) => `<tr data-method="${esc(x.method)}"><td>${esc(x.model_id)}</td><td>${mname(x.method)}</td><td class="num">${fmtScore(x.delta)}</td>
        <td class="num">${x.alpha ?? '—'}</td><td class="num">${x.model.K ?? '—'}</td><td class="num">${x.model.sigma ?? '—'}</td>
        <td class="num">${x.episodes}</td><td>${timeHtml(x.last_started_ns)}</td></tr>`).join('')}</tbody></table></div>
      <p class="legend-note">As the uncertainty services recorded them with each step of the last ${th.recent_episodes} episodes in the database
        (their calibration file or --threshold flags); α from the alerts raised at that δ.</p>`;
  } else {
    out += '<div class="empty" id="deployment">No calibration recorded: the latest episodes were scored without an alert threshold.</div>';
  }
  if (r.conformal && r.conformal.length) out += `<h2>This run's conformal thresholds</h2>${conformalTable(r.conformal)}`;
  return out;
}

function runSummary(run) {
  const r = run.results || {}, c = run.config || {};
  const model = c.model ? String(c.model).split('/').pop() : r.model_id;
  const suites = Array.isArray(c.suites) ? c.suites.join(', ') : c.suites || (r.table1 || []).filter(isSuite).map((x) => x.suite).join(', ');
  return [model && `model ${model}`, (c.head || r.head) && `${c.head || r.head} head`, suites && `suites ${suites}`,
    c.episodes && `${c.episodes} episodes per suite`, (r.K ?? c.K) && `K = ${r.K ?? c.K}`, (r.sigma ?? c.sigma) && `σ = ${r.sigma ?? c.sigma}`,
    (r.window ?? c.window) && `T_w = ${r.window ?? c.window}`, r.fusion && `fusion ${r.fusion}`].filter(Boolean).join(' · ');
}

// The methods with a ROC curve in any suite of the run, in the pages' order.
function rocMethods(roc) {
  const curves = Object.values(roc || {});
  return METHODS.map((m) => m.name).filter((m) => curves.some((c) => Array.isArray(c[m]) && c[m].length));
}

async function getRun(id) {
  if (!runs.has(id)) runs.set(id, await api('eval-runs/' + encodeURIComponent(id)));
  return runs.get(id);
}

async function showRun(id) {
  try {
    const [run, th] = await Promise.all([getRun(id), api('thresholds').catch(() => null)]);
    document.getElementById('run-command').textContent = run.command ? '$ ' + run.command : '';
    const r = run.results || {};
    if (!run.results) { runBody.innerHTML = `<div class="empty error">${esc(run.results_error || 'this run has no results')}</div>`; return; }
    let compare = '';
    if (compareSel.value && compareSel.value !== id) {
      const other = await getRun(compareSel.value);
      compare = `<h2>Compared with ${esc(other.run_id)} <span class="muted" style="font-weight:400">(${esc(runSummary(other))})</span></h2>
        ${compareTable(r, other.results || {}, run.run_id, other.run_id)}`;
    }
    runBody.innerHTML = `<p style="margin:0" id="run-summary"><b>${esc(run.run_id)}</b> <span class="muted">${esc(runSummary(run))} · created ${timeHtml(run.created_ns)}</span></p>
      <h2>Table I — failure detection AUC per suite (full and early)</h2>${table1(r.table1)}
      <h2>Table I — paired differences</h2>${pairedTable(r.table1)}
      ${compare}
      <h2>ROC curves</h2><div class="small-multiples" id="rocs"></div>
      <p class="legend-note" id="roc-legend">${rocMethods(r.roc).map((m) => mname(m)).join(' · ')} · chance dashed</p>
      <h2>Table II — AUC against K</h2><div class="scroll-x">${table2(r.table2)}</div>
      <div class="panel"><h2>σ sweep <span class="muted" style="font-weight:400">(perturbation${(r.sigma_sweep || []).some((x) => Number.isFinite(x.fused_auc)) ? ' and fused' : ''} AUC, mean over suites)</span></h2><div id="sweep"></div></div>
      ${deploymentHtml(th, r)}`;
    const rocs = document.getElementById('rocs');
    // The charts, for the browser tests (uPlot draws axis labels on the canvas).
    const charts = window.__qualmCharts = { rocs: [], sweep: null };
    for (const [name, curves] of Object.entries(r.roc || {})) {
      const div = document.createElement('div');
      div.className = 'panel';
      rocs.appendChild(div);
      charts.rocs.push(rocChart(div, name, curves));
    }
    const sweep = document.getElementById('sweep');
    const sigmas = [...new Set((r.sigma_sweep || []).map((x) => x.sigma))];
    if (sigmas.length > 1) charts.sweep = sweepChart(sweep, r.sigma_sweep);
    else sweep.innerHTML = `<div class="empty">This run scored ${sigmas.length ? 'one σ (' + +Number(sigmas[0]).toPrecision(2) + ')' : 'no σ sweep'}: nothing to plot against σ (qualm eval run --sigmas adds scales).</div>`;
  } catch (err) {
    showError(runBody, err);
  }
}

async function showReport(id) {
  try {
    const rep = await api('replay-reports/' + encodeURIComponent(id));
    const r = rep.report || {};
    const s = r.summary || {}, b = r.baseline || {}, c = r.candidate || {};
    const eps = r.episodes || [];
    reportBody.innerHTML = `<div class="tiles">
        <div class="tile"><div class="label">Episodes</div><div class="value">${s.episodes ?? eps.length}</div></div>
        <div class="tile"><div class="label">AUC ${esc(b.label || 'baseline')}</div><div class="value">${f3(s.auc && s.auc.baseline)}</div></div>
        <div class="tile"><div class="label">AUC ${esc(c.label || 'candidate')}</div><div class="value">${f3(s.auc && s.auc.candidate)}</div></div>
        <div class="tile"><div class="label">Alert agreement</div><div class="value">${s.alert_agreement != null ? Math.round(100 * s.alert_agreement) + ' %' : '—'}</div></div></div>
      <p class="muted">${esc(b.label || 'baseline')}: ${esc(b.model_id || '')} K=${b.K ?? '?'} σ=${b.sigma ?? '?'} → ${esc(c.label || 'candidate')}: ${esc(c.model_id || '')} K=${c.K ?? '?'} σ=${c.sigma ?? '?'} · created ${timeHtml(rep.created_ns)}</p>
      <div class="panel" style="padding:0"><table class="grid"><thead><tr><th>Episode</th><th>Suite</th><th>Outcome</th><th class="num">Score ${esc(b.label || 'baseline')}</th><th class="num">Score ${esc(c.label || 'candidate')}</th><th class="num">Δ</th></tr></thead>
      <tbody>${eps.map((e) => { const x = (e.baseline || {}).score, y = (e.candidate || {}).score; return `<tr><td>${episodeLink(e.episode_id)}</td><td>${esc(e.suite)}</td><td>${outcomeBadge(e.outcome)}</td>
        <td class="num">${fmtScore(x)}</td><td class="num">${fmtScore(y)}</td><td class="num">${Number.isFinite(x) && Number.isFinite(y) ? fmtScore(y - x) : '—'}</td></tr>`; }).join('')}</tbody></table></div>`;
  } catch (err) {
    showError(reportBody, err);
  }
}

async function main() {
  try {
    const [runs, reports] = await Promise.all([api('eval-runs'), api('replay-reports')]);
    compareSel.add(new Option('— none —', ''));
    for (const r of runs.runs) {
      runSel.add(new Option(`${r.run_id} (${fmtTime(r.created_ns)})`, r.run_id));
      compareSel.add(new Option(r.run_id, r.run_id));
    }
    const q = new URLSearchParams(location.search);
    if (q.get('run') && runs.runs.some((r) => r.run_id === q.get('run'))) runSel.value = q.get('run');
    if (q.get('compare') && runs.runs.some((r) => r.run_id === q.get('compare'))) compareSel.value = q.get('compare');
    for (const r of reports.reports) reportSel.add(new Option(`${r.report_id} (${fmtTime(r.created_ns)})`, r.report_id));
    if (runs.runs.length) await showRun(runSel.value); else runBody.innerHTML = '<div class="empty">No eval runs yet (qualm eval writes them).</div>';
    if (reports.reports.length) await showReport(reports.reports[0].report_id);
    else { reportSel.closest('label').hidden = true; reportBody.innerHTML = '<div class="empty">No replay reports yet (qualm replay writes them).</div>'; }
  } catch (err) {
    showError(runBody, err);
  }
  const remember = () => {
    const u = new URLSearchParams();
    if (runSel.value) u.set('run', runSel.value);
    if (compareSel.value) u.set('compare', compareSel.value);
    history.replaceState(null, '', 'eval.html?' + u);
  };
  runSel.onchange = compareSel.onchange = () => { remember(); showRun(runSel.value); };
  reportSel.onchange = () => showReport(reportSel.value);
  document.body.dataset.ready = '1';
}

main();
