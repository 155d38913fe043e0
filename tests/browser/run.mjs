// Browser tests of the dashboard: Playwright (playwright-core) driving Debian's chromium
// against a real qualm-dashboard over a generated database, with a small live demo on
// its own DDS domain (qualm-uncertainty + `qualm feed`'s synthetic robots).
//
//   node tests/browser/run.mjs            (scripts/test-browser sets it up)
// Env: QUALM_BUILD (default build), QUALM_SCREENSHOTS (default $QUALM_BUILD/screenshots).
import { launch } from './browser.mjs';
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const root = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '../..');
const build = path.resolve(root, process.env.QUALM_BUILD || 'build');
const shots = path.resolve(process.env.QUALM_SCREENSHOTS || path.join(build, 'screenshots'));
// Each binary from $QUALM_BUILD, else from the default build folder.
const binary = (rel) => [path.join(build, rel), path.join(root, 'build', rel)].find((f) => fs.existsSync(f)) || path.join(build, rel);
const bin = {
  dashboard: binary('services/dashboard/qualm-dashboard'),
  fixture: binary('services/dashboard/qualm-dashboard-fixture'),
  uncertainty: binary('services/uncertainty/qualm-uncertainty'),
  qualm: binary('tools/qualm'),
};
// The dashboard's browser tests own DDS domains 192-199.
const domain = String(192 + (process.pid % 8));
const tmp = fs.mkdtempSync(path.join(os.tmpdir(), 'qualm-browser-'));
const children = [];

function start(name, file, args, { quiet = true } = {}) {
  const child = spawn(file, args, { env: { ...process.env, QUALM_DOMAIN: domain }, stdio: ['ignore', 'pipe', 'pipe'] });
  let out = '';
  child.stdout.on('data', (d) => { out += d; if (!quiet) process.stdout.write(d); });
  child.stderr.on('data', (d) => { out += d; });
  child.output = () => out;
  child.name = name;
  children.push(child);
  return child;
}

function run(file, args) {
  return new Promise((resolve, reject) => {
    const child = start(path.basename(file), file, args);
    child.on('exit', (code) => (code === 0 ? resolve(child.output()) : reject(new Error(`${file} exited ${code}: ${child.output()}`))));
  });
}

async function until(what, fn, timeoutMs = 20000) {
  const end = Date.now() + timeoutMs;
  let last;
  while (Date.now() < end) {
    try { const v = await fn(); if (v) return v; } catch (e) { last = e; }
    await new Promise((r) => setTimeout(r, 100));
  }
  throw new Error(`timed out waiting for ${what}${last ? ': ' + last.message : ''}`);
}

function assert(cond, message) { if (!cond) throw new Error(message); }

// Counts canvas pixels near an RGB colour (curves are drawn in the theme's colours).
async function pixelsNear(page, selector, rgb, tol = 40) {
  return page.evaluate(([sel, [r, g, b], t]) => {
    let n = 0;
    for (const c of document.querySelectorAll(sel)) {
      const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      for (let i = 0; i < d.length; i += 4) {
        if (d[i + 3] > 200 && Math.abs(d[i] - r) < t && Math.abs(d[i + 1] - g) < t && Math.abs(d[i + 2] - b) < t) n++;
      }
    }
    return n;
  }, [selector, rgb, tol]);
}
const ORANGE = [255, 159, 67], BLUE = [79, 195, 247], LAVENDER = [177, 151, 252], YELLOW = [255, 212, 59];

const tests = [];
const test = (name, fn) => tests.push({ name, fn });
let base, context, feed;

test('fleet page shows the robots of a live demo', async () => {
  const page = await context.newPage();
  await page.goto(base + '/index.html');
  await until('the live connection', () => page.locator('#live-text', { hasText: 'live' }).count());
  feed = run(bin.qualm, ['feed', '--domain', domain, '--robots', '3', '--episodes', '2', '--queries', '40', '--rate', '50', '--quiet']);
  feed.catch(() => {});
  for (const robot of ['robot-1', 'robot-2', 'robot-3']) {
    await until(`${robot}'s live episode on its card`, async () =>
      (await page.locator(`.card[data-robot="${robot}"] .episode`).innerText()).includes('synthetic'));
  }
  await until('points on the sparklines', async () => (await pixelsNear(page, '.card canvas.spark', ORANGE)) > 50);
  await until('a live alert on a card', () => page.locator('.card.alerting').count(), 30000);
  // Both methods on each sparkline, each against its own threshold (U / δ).
  const spark = await page.locator('.card[data-robot="robot-1"] canvas.spark').evaluate((c) => ({ scale: c.dataset.scale, methods: c.dataset.methods }));
  assert(spark.scale === 'ratio' && spark.methods === 'perturbation,sampling', `the sparkline does not draw both methods against their δ: ${JSON.stringify(spark)}`);
  assert((await pixelsNear(page, '.card canvas.spark', BLUE)) > 20, 'no sampling curve on the sparklines');
  assert((await page.locator('#live-dot.on').count()) === 1, 'the live dot is not on with DDS');
  await page.screenshot({ path: path.join(shots, 'fleet.png') });
  context.fleetPage = page;
});

test('the alert list updates live when an alert is published', async () => {
  const page = await context.newPage();
  await page.goto(base + '/alerts.html');
  await until('the stored alerts', () => page.locator('#alerts-table tbody tr').count());
  const before = await page.locator('#alerts-table tbody tr').count();
  await until('the live connection', () => page.locator('#live-text', { hasText: 'live' }).count());
  await feed.catch(() => {});  // the first run's alerts came before this page opened
  feed = run(bin.qualm, ['feed', '--domain', domain, '--robots', '3', '--episodes', '2', '--queries', '40', '--rate', '50', '--seed', '11', '--quiet']);
  feed.catch(() => {});
  const row = page.locator('#alerts-table tbody tr.new', { hasText: 'synthetic' }).first();
  await row.waitFor({ timeout: 30000 });
  assert((await page.locator('#alerts-table tbody tr').count()) > before, 'no row was added');
  assert((await page.locator('#alerts-table tbody tr').first().innerText()).includes('synthetic'), 'the new alert is not on top');
  // The feed's episodes alert with both methods: still one row per episode.
  await feed.catch(() => {});
  const ids = await page.locator('#alerts-table tbody tr').evaluateAll((trs) => trs.map((t) => t.dataset.episode));
  assert(new Set(ids).size === ids.length, 'an episode has two rows: ' + ids.join(' '));
  await page.screenshot({ path: path.join(shots, 'alerts.png') });
  await page.close();
});

test('an episode page not yet in the database follows it live', async () => {
  await feed.catch(() => {});
  const page = await context.newPage();
  // robot-2's episode 1 ended long ago (it now runs its second): the page says it does
  // not know it, rather than show a running episode, and switches when it starts.
  await page.goto(base + '/episode.html?id=robot-2-synthetic-1');
  await page.locator('body[data-ready="1"]').waitFor();
  await page.locator('#not-found').waitFor();
  assert((await page.locator('.badge.running').count()) === 0, 'an unknown episode is shown as running');
  await until('the live connection', () => page.locator('#live-text', { hasText: 'live' }).count());
  feed = run(bin.qualm, ['feed', '--domain', domain, '--robots', '3', '--episodes', '1', '--queries', '40', '--rate', '50', '--seed', '12', '--quiet']);
  feed.catch(() => {});
  await page.locator('#live-note').waitFor({ timeout: 30000 });
  const before = 0;
  await until('the live curve', async () => (await pixelsNear(page, '#chart-u canvas', ORANGE)) > before + 200, 30000);
  await page.screenshot({ path: path.join(shots, 'episode-live.png') });
  await page.close();
});

test('filtering episodes works', async () => {
  const page = await context.newPage();
  await page.goto(base + '/episodes.html');
  await until('the table', () => page.locator('#episodes-table tbody tr[data-episode]').count());
  const total = await page.locator('#count').innerText();
  await page.selectOption('select[name=outcome]', 'failure');
  await until('only failures', async () => {
    const badges = await page.locator('#episodes-table tbody tr td:nth-child(6)').allInnerTexts();
    return badges.length > 0 && badges.every((b) => b.trim() === 'failure');
  });
  assert((await page.locator('#count').innerText()) !== total, 'the count did not change');
  await page.selectOption('select[name=robot]', 'robot-2');
  await until('only robot-2 failures', async () => {
    const robots = await page.locator('#episodes-table tbody tr td:nth-child(3)').allInnerTexts();
    return robots.length > 0 && robots.every((r) => r.trim() === 'robot-2');
  });
  assert(page.url().includes('outcome=failure') && page.url().includes('robot=robot-2'), 'filters are not in the address: ' + page.url());
  // Sorting by score: descending values.
  await page.click('th[data-sort=score_perturbation]');
  await until('sorted scores', async () => {
    const v = (await page.locator('#episodes-table tbody tr td:nth-child(8)').allInnerTexts()).map(Number);
    return v.length > 1 && v.every((x, i) => i === 0 || x <= v[i - 1]) && page.url().includes('sort=score_perturbation');
  });
  await page.click('#clear');
  await until('all episodes again', async () => (await page.locator('#count').innerText()) === total);
  // Time presets set the start of the range (in the address), "all" clears it.
  await page.click('#range button[data-range="1h"]');
  await until('a 1 h range in the address', () => page.url().includes('since='));
  await page.click('#range button[data-range="all"]');
  await until('no range in the address', () => !page.url().includes('since='));
  await page.screenshot({ path: path.join(shots, 'episodes.png') });
  await page.close();
});

test('an episode page draws both curves and shows frames', async () => {
  const res = await fetch(base + '/api/episodes?alerted=true&outcome=failure&limit=1');
  const id = (await res.json()).episodes[0].episode_id;
  const page = await context.newPage();
  await page.goto(base + '/episode.html?id=' + encodeURIComponent(id));
  await page.locator('body[data-ready="1"]').waitFor();
  assert((await pixelsNear(page, '#chart-u canvas', ORANGE)) > 200, 'no perturbation curve');
  assert((await pixelsNear(page, '#chart-u canvas', BLUE)) > 200, 'no sampling curve');
  assert((await pixelsNear(page, '#chart-a canvas', [255, 212, 59])) > 50, 'no action curves');
  await until('both frames loaded', () => page.evaluate(() => {
    const imgs = [...document.querySelectorAll('#frames img')];
    return imgs.length === 2 && imgs.every((i) => i.complete && i.naturalWidth > 0);
  }));
  const label = await page.locator('#step-label').innerText();
  const src = await page.locator('#frames img').first().getAttribute('src');
  await page.click('#play');
  await until('the playhead to move', async () => (await page.locator('#step-label').innerText()) !== label);
  await page.click('#play');
  assert((await page.locator('#frames img').first().getAttribute('src')) !== src, 'the frame did not change');
  await page.locator('#scrub').fill('3');
  await page.screenshot({ path: path.join(shots, 'episode.png') });
  await page.close();
});

test('the evaluation page shows Table I, ROC curves and the replay report', async () => {
  const page = await context.newPage();
  await page.goto(base + '/eval.html');
  await page.locator('body[data-ready="1"]').waitFor();
  assert((await page.locator('#table1 tbody tr').count()) > 4, 'no Table I rows');
  assert((await page.locator('#rocs canvas').count()) > 4, 'no ROC charts');
  assert((await pixelsNear(page, '#rocs canvas', ORANGE)) > 200, 'ROC curves are blank');
  assert((await page.locator('#report-body tbody tr').count()) > 3, 'no replay rows');
  // The mean is over the suites, not the pooled row.
  const mean = await page.evaluate(() => {
    const rows = [...document.querySelectorAll('#table1 tbody tr')];
    const cell = (r) => r.querySelector('td[data-method="perturbation"][data-cut="auc_full"]');
    const suites = rows.filter((r) => !r.dataset.role && r.cells[0].textContent !== 'pooled');
    const v = suites.map((r) => parseFloat(cell(r).textContent));
    const shown = parseFloat(cell(rows.find((r) => r.dataset.role === 'mean')).textContent);
    return { shown, computed: v.reduce((a, b) => a + b, 0) / v.length, pooled: rows.some((r) => r.cells[0].textContent === 'pooled') };
  });
  assert(mean.pooled && Math.abs(mean.shown - mean.computed) < 0.0015, `the mean row is not the mean of the suites: ${JSON.stringify(mean)}`);
  assert((await page.locator('#table1-paired thead').innerText()).includes('PERTURBATION − SAMPLING'), 'no paired differences of the paper\'s methods');
  assert((await page.locator('#paired-note').innerText()).includes('one-sided'), 'p is not said to be one-sided');
  const summary = await page.locator('#run-summary').innerText();
  assert(summary.includes('model qualm-vla-s.qwts') && summary.includes('suites'), 'the run header names no model or suites: ' + summary);
  // Table II's last column is visible, not under the σ panel.
  const hidden = await page.evaluate(() => {
    const th = [...document.querySelectorAll('#table2 th')].pop().getBoundingClientRect();
    const sweep = document.getElementById('sweep').closest('.panel').getBoundingClientRect();
    return th.right > window.innerWidth || (th.bottom > sweep.top && th.top < sweep.bottom && th.right > sweep.left && th.left < sweep.right);
  });
  assert(!hidden, "Table II's last column is hidden");
  // The σ axis spans the swept values (not decades around them); the ROC axes are labelled.
  const axes = await page.evaluate(() => {
    const c = window.__qualmCharts;
    return { roc: [c.rocs[0].axes[0].label, c.rocs[0].axes[1].label], x: [c.sweep.scales.x.min, c.sweep.scales.x.max], sigmas: c.sweep.data[0] };
  });
  const [smin, smax] = [Math.min(...axes.sigmas), Math.max(...axes.sigmas)];
  assert(axes.x[0] >= smin / 2 && axes.x[1] <= smax * 2, `the σ axis spans ${axes.x} for σ in ${axes.sigmas}`);
  assert(axes.roc[0] === 'false-positive rate' && axes.roc[1] === 'true-positive rate', 'ROC axes have no labels: ' + axes.roc);
  const deployment = await page.locator('#deployment').innerText();
  assert(deployment.includes('perturbation') && deployment.includes('0.0120'), 'the deployment thresholds are not shown: ' + deployment);
  // Two runs side by side.
  await page.selectOption('#compare', 'fixture-eval-0');
  await page.locator('#compare-table').waitFor();
  assert((await page.locator('#compare-table td[data-role="delta"]').count()) > 4, 'no Table I deltas between the runs');
  assert(page.url().includes('compare=fixture-eval-0'), 'the comparison is not in the address');
  await page.screenshot({ path: path.join(shots, 'eval.png'), fullPage: true });
  await page.close();
});
test('an episode page draws the four methods against their own δ, with a legend, alert markers and a step table', async () => {
  const res = await fetch(base + '/api/episodes?alerted=true&outcome=failure&limit=50');
  // A failure where every method alerted, so each has its marker.
  const list = (await res.json()).episodes;
  const e = list.find((x) => new Set(x.alerts.map((a) => a.method)).size === 4) || list[0];
  const page = await context.newPage();
  await page.goto(base + '/episode.html?id=' + encodeURIComponent(e.episode_id));
  await page.locator('body[data-ready="1"]').waitFor();
  const chart = await page.locator('#chart-u').evaluate((el) => ({ scale: el.dataset.scale, methods: el.dataset.methods }));
  assert(chart.scale === 'ratio' && chart.methods === 'perturbation,sampling,consistency,fused',
    `the chart does not draw four methods over their δ: ${JSON.stringify(chart)}`);
  for (const [name, rgb] of [['perturbation', ORANGE], ['sampling', BLUE], ['consistency', LAVENDER], ['fused', YELLOW]]) {
    assert((await pixelsNear(page, '#chart-u canvas', rgb, 30)) > 150, `no ${name} curve on the chart`);
  }
  const legend = await page.locator('#chart-u .u-legend').innerText();
  for (const m of ['perturbation', 'sampling', 'consistency', 'fused', 'δ (alert)']) assert(legend.includes(m), `the legend does not name ${m}: ${legend}`);
  const pills = await page.locator('#title .badge.alert[data-method]').evaluateAll((b) => b.map((x) => x.dataset.method));
  assert(pills.includes('fused') && pills.includes('consistency'), 'the title names no fused or consistency alert: ' + pills);
  // The step table: u, U, δ, U/δ and alert per method; a fused alert at its step.
  const fusedAlert = e.alerts.find((a) => a.method === 'fused');
  await page.goto(base + '/episode.html?id=' + encodeURIComponent(e.episode_id) + '&step=' + fusedAlert.step);
  await page.locator('body[data-ready="1"]').waitFor();
  const rows = await page.locator('#step-table tbody tr').evaluateAll((trs) => trs.map((t) => [t.dataset.method, ...[...t.cells].map((c) => c.textContent.trim())]));
  assert(rows.length === 4 && rows.map((r) => r[0]).join(',') === 'perturbation,sampling,consistency,fused', 'the step table does not list four methods: ' + JSON.stringify(rows));
  const f = rows[3];
  assert(Math.abs(parseFloat(f[4]) - 2.3) < 0.01 && parseFloat(f[5]) > 1 && f[6].includes('alert'), 'the fused row at its alert: ' + f);
  assert((await page.locator('#step-table caption').innerText()).startsWith(`step ${fusedAlert.step}`), 'the step table is not at the playhead');
  // Hovering the chart moves the table to the cursor's step.
  const box = await page.locator('#chart-u .u-over').boundingBox();
  await page.mouse.move(box.x + 5, box.y + box.height / 2);
  await until('the table at the cursor', async () => (await page.locator('#step-table caption').innerText()).startsWith('step 0'));
  const first = await page.locator('#step-table tbody tr[data-method="consistency"]').innerText();
  assert(first.includes('not scored'), 'consistency at step 0 (no previous chunk) is not said to be unscored: ' + first);
  await page.close();
});

test('the evaluation page shows the consistency and fused columns, their ROC curves, and older runs with dashes', async () => {
  const page = await context.newPage();
  await page.goto(base + '/eval.html?run=fixture-eval-1');
  await page.locator('body[data-ready="1"]').waitFor();
  const head = await page.locator('#table1 thead').innerText();
  assert(head.includes('CONSISTENCY') && head.includes('FUSED'), 'Table I has no consistency or fused column: ' + head);
  const fused = await page.locator('#table1 tbody tr:not([data-role]) td[data-method="fused"][data-cut="auc_full"]').allInnerTexts();
  assert(fused.length > 4 && fused.every((v) => /^0\.\d{3}\s*\[/.test(v.trim())), 'fused AUCs without intervals: ' + fused.slice(0, 3));
  assert((await page.locator('#table1 tbody td[data-method="consistency"][data-cut="auc_early"]').first().innerText()).match(/^0\.\d{3}/), 'no consistency early AUC');
  const versus = await page.locator('#table1-paired td[data-role="versus"]').allInnerTexts();
  assert(versus.length > 4 && versus.every((v) => v === 'perturbation' || v === 'sampling'), 'the fused difference names no method it is against: ' + versus.slice(0, 3));
  assert(/[+-]0\.\d{3}/.test(await page.locator('#table1-paired td[data-role="paired_fused"]').first().innerText()), 'no fused paired difference');
  const rocs = await page.locator('#rocs .panel').evaluateAll((ps) => ps.map((p) => p.dataset.methods));
  assert(rocs.length > 4 && rocs.every((m) => m === 'perturbation,sampling,consistency,fused'), 'ROC charts without four curves: ' + rocs[0]);
  assert((await pixelsNear(page, '#rocs canvas', YELLOW, 30)) > 200, 'no fused ROC curve drawn');
  assert((await page.locator('#roc-legend').innerText()).includes('fused'), 'the ROC legend does not name fused');
  const conformal = await page.locator('#conformal tbody tr').evaluateAll((trs) => [...new Set(trs.map((t) => t.dataset.method))]);
  assert(conformal.join(',') === 'perturbation,sampling,consistency,fused', 'the conformal table lists ' + conformal);
  const deployment = await page.locator('#deployment tbody tr').evaluateAll((trs) => trs.map((t) => t.dataset.method));
  assert(deployment.includes('fused') && deployment.includes('consistency'), 'deployment thresholds without the newer methods: ' + deployment);
  assert((await page.locator('#run-summary').innerText()).includes('fusion bonferroni'), 'the run header does not say how it fuses');
  // Table II and the σ sweep with the fused detector at each K and σ.
  const t2 = await page.locator('#table2 td[data-key="fused_auc"]').allInnerTexts();
  assert(t2.length === 4 && t2.every((v) => /^0\.\d{3}$/.test(v)), 'Table II has no fused column: ' + t2);
  const sweepSeries = await page.evaluate(() => window.__qualmCharts.sweep.series.map((x) => x.label));
  assert(sweepSeries.includes('fused full'), 'the σ sweep has no fused line: ' + sweepSeries);
  // Compared with a run from before the newer detectors: their rows, with dashes for it.
  await page.selectOption('#compare', 'fixture-eval-0');
  await page.locator('#compare-table').waitFor();
  const cmp = await page.locator('#compare-table tbody tr[data-method="fused"]').first().evaluate((t) => [...t.querySelectorAll('td.num')].map((c) => c.textContent.trim()));
  assert(/^0\.\d{3}$/.test(cmp[0]) && cmp[1] === '—' && cmp[2] === '—', 'the fused comparison with an older run: ' + cmp);
  await page.screenshot({ path: path.join(shots, 'eval-compare.png'), fullPage: true });
  // The older run alone still renders, with dashes where it has no such scores.
  await page.goto(base + '/eval.html?run=fixture-eval-0');
  await page.locator('body[data-ready="1"]').waitFor();
  const old = await page.locator('#table1 tbody td[data-method="fused"]').allInnerTexts();
  assert(old.length > 4 && old.every((v) => v.trim() === '—'), 'an older run shows fused values: ' + old.slice(0, 3));
  assert((await page.locator('#table1 tbody td[data-method="perturbation"]').first().innerText()).match(/^0\.\d{3}/), 'an older run lost its perturbation AUC');
  const oldRocs = await page.locator('#rocs .panel').evaluateAll((ps) => ps.map((p) => p.dataset.methods));
  assert(oldRocs.every((m) => m === 'perturbation,sampling'), 'an older run\'s ROC curves: ' + oldRocs[0]);
  assert((await page.locator('#table2 [data-key^="fused"]').count()) === 0, 'an older run\'s Table II has a fused column');
  await page.close();
});

test('episode rows: relative times with UTC on hover, task names, which method alerted, one score format', async () => {
  const page = await context.newPage();
  await page.goto(base + '/episodes.html?alerted=true');
  await page.locator('body[data-ready="1"]').waitFor();
  const t = page.locator('#episodes-table tbody tr time').first();
  assert(/ago$/.test(await t.innerText()), 'Started is not a relative time: ' + await t.innerText());
  assert(/^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ$/.test(await t.getAttribute('title')), 'no UTC time on hover: ' + await t.getAttribute('title'));
  const task = await page.locator('#episodes-table tbody tr td[data-role="task"]').first().innerText();
  assert(/[a-z]{3,}.*#\d/.test(task), 'the task is not named: ' + task);
  const pills = await page.locator('#episodes-table tbody .badge.alert[data-method]').allInnerTexts();
  assert(pills.length > 0 && pills.every((p) => /^(pert\.|samp\.|cons\.|fused) @ \d+$/.test(p.trim())), 'alert pills do not name the method: ' + pills.slice(0, 3));
  // The fixture's episodes alert with all four methods: each is named.
  for (const short of ['pert.', 'samp.', 'cons.', 'fused']) assert(pills.some((p) => p.startsWith(short + ' @')), `no ${short} alert pill: ${pills.slice(0, 8)}`);
  const heads = await page.locator('#episodes-table thead th').allInnerTexts();
  assert(heads[7] === 'SCORE PERT.' && heads[8] === 'SCORE FUSED', 'the fused score is not beside perturbation\'s: ' + heads.join(' | '));
  const fused = await page.locator('#episodes-table tbody td[data-role="score-fused"]').allInnerTexts();
  assert(fused.some((v) => parseFloat(v) > 2.3), 'no fused episode score above its threshold: ' + fused.slice(0, 5));
  // Sortable by the fused score.
  await page.click('th[data-sort=score_fused]');
  await until('sorted by the fused score', async () => {
    const v = (await page.locator('#episodes-table tbody td[data-role="score-fused"]').allInnerTexts()).map(Number);
    return page.url().includes('sort=score_fused') && v.length > 1 && v.every((x, i) => i === 0 || x <= v[i - 1]);
  });
  const scores = (await page.locator('#episodes-table tbody tr td:nth-child(8)').allInnerTexts()).concat(
    await page.locator('#episodes-table tbody tr td:nth-child(9)').allInnerTexts(),
    await page.locator('#episodes-table tbody tr td:nth-child(10)').allInnerTexts());
  assert(scores.every((v) => /^(0|0\.\d+|\d+\.\d+|—)$/.test(v.trim())), 'mixed score formats: ' + scores.filter((v) => /e/.test(v)).slice(0, 3));
  await page.close();
});

test('the filtered episodes export as CSV, quoted as RFC 4180 says', async () => {
  const page = await context.newPage();
  await page.goto(base + '/episodes.html?outcome=failure&robot=robot-1');
  await page.locator('body[data-ready="1"]').waitFor();
  const href = await page.locator('#csv').getAttribute('href');
  assert(href.includes('outcome=failure') && href.includes('robot=robot-1'), 'the export does not carry the filters: ' + href);
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('#csv')]);
  const csv = fs.readFileSync(await download.path(), 'utf8');
  const lines = csv.split('\r\n').filter(Boolean);
  const total = Number((await page.locator('#count').innerText()).replace(/\D/g, ''));
  assert(lines[0].startsWith('episode_id,robot_id,started_utc'), 'no header line: ' + lines[0]);
  assert(lines.length === total + 1, `${lines.length - 1} rows for ${total} matching episodes`);
  assert(lines.slice(1).every((l) => l.startsWith('robot-1-') && l.includes(',failure,')), 'rows outside the filters');
  await page.close();
});

test('the alert list filters by time range and shows times with UTC on hover', async () => {
  const page = await context.newPage();
  await page.goto(base + '/alerts.html');
  await page.locator('body[data-ready="1"]').waitFor();
  const all = await page.locator('#alerts-table tbody tr[data-episode]').count();
  const times = await page.locator('#alerts-table tbody tr time').evaluateAll((ts) => ts.map((t) => [t.textContent, t.title]));
  assert(times.every(([, title]) => /Z$/.test(title)), 'an alert time has no UTC title');
  assert(new Set(times.map(([text]) => text)).size > 1, 'every alert reads the same time: ' + times[0][0]);
  const methods = await page.locator('#alerts-table tbody tr').first().locator('[data-method]').count();
  assert(methods >= 1, 'no method on the row');
  await page.click('#range button[data-range="1h"]');
  await until('the 1 h range in the address', () => page.url().includes('range=1h'));
  await until('the 1 h range applied', async () => (await page.locator('#count').innerText()).includes('alerted episodes'));
  // The fixture's alerts are all within the last hour; the feed's are seconds old.
  assert((await page.locator('#alerts-table tbody tr[data-episode]').count()) <= all, 'more rows in 1 h than in all');
  const res = await fetch(base + '/api/alerts?since=5&until=1');
  assert(res.status === 400 && (await res.json()).error.includes('after'), 'a reversed range is not refused');
  await page.close();
});

test('Greek letters in headers keep their case', async () => {
  const page = await context.newPage();
  await page.goto(base + '/alerts.html');
  await page.locator('body[data-ready="1"]').waitFor();
  const heads = await page.locator('#alerts-table th .nocase, #alerts-table th.nocase').allInnerTexts();
  assert(heads.includes('α') && heads.includes('δ'), 'Greek headers are upper-cased: ' + heads.join(' '));
  await page.close();
});

test('the fleet ranks robots by failure and alert rate over a window', async () => {
  const page = await context.newPage();
  await page.goto(base + '/index.html');
  await page.locator('body[data-ready="1"]').waitFor();
  await until('ranked robots', () => page.locator('#ranking tr[data-robot]').count());
  const rates = async (role) => (await page.locator(`#ranking td[data-role="${role}"]`).allInnerTexts()).map((v) => parseFloat(v));
  const desc = (v) => v.every((x, i) => i === 0 || x <= v[i - 1]);
  assert(desc(await rates('failure-rate')), 'not ranked by failure rate: ' + await rates('failure-rate'));
  await page.click('#ranking-table th[data-rank="alert_rate"]');
  assert(desc(await rates('alert-rate')), 'not ranked by alert rate: ' + await rates('alert-rate'));
  await page.selectOption('#window', '1h');
  await until('the window in the address', () => page.url().includes('window=1h'));
  await until('cards counting the last hour', async () => (await page.locator('.card .foot').allInnerTexts()).some((t) => t.includes('last 1 h')));
  await page.close();
});

test('the header says when the dashboard has no DDS, and the fleet when it has no database', async () => {
  const dash = start('qualm-dashboard (no DDS, no database)', bin.dashboard, ['--db', path.join(tmp, 'missing.db'), '--port', '0', '--no-dds']);
  const port = await until('the second dashboard', () => (dash.output().match(/http:\/\/127\.0\.0\.1:(\d+)\//) || [])[1], 15000);
  const page = await context.newPage();
  await page.goto(`http://127.0.0.1:${port}/index.html`);
  await page.locator('body[data-ready="1"]').waitFor();
  await until('the no-DDS state', () => page.locator('#live-dot.nodds').count());
  assert((await page.locator('#live-dot.on').count()) === 0, 'the live dot is green without DDS');
  assert((await page.locator('#live-text').innerText()).includes('no DDS'), 'the header does not say there is no DDS');
  const banner = page.locator('#db-banner');
  assert(await banner.isVisible() && (await banner.innerText()).includes('cannot be read'), 'no banner for the missing database');
  const empty = await page.locator('#cards').innerText();
  assert(empty.includes('no database') && !empty.includes('nothing in the database'), 'a missing database reads as empty: ' + empty);
  await page.screenshot({ path: path.join(shots, 'fleet-no-database.png') });
  dash.kill('SIGINT');
  await page.close();
});

test('the episode player has a speed control', async () => {
  const res = await fetch(base + '/api/episodes?outcome=failure&limit=1');
  const id = (await res.json()).episodes[0].episode_id;
  const page = await context.newPage();
  await page.goto(base + '/episode.html?id=' + encodeURIComponent(id));
  await page.locator('body[data-ready="1"]').waitFor();
  const advanced = async (speed) => {
    await page.selectOption('#speed', speed);
    await page.locator('#scrub').fill('0');
    await page.click('#play');
    await page.waitForTimeout(1000);
    await page.click('#play');
    return Number(await page.locator('#scrub').inputValue());
  };
  const slow = await advanced('1'), fast = await advanced('4');
  assert(fast >= 2 * slow && slow >= 2, `4x advanced ${fast} frames in 1 s, 1x ${slow}`);
  const started = await page.locator('#facts time').first().getAttribute('title');
  assert(/Z$/.test(started || ''), 'the episode facts have no UTC time');
  await page.close();
});

// Runs last: its second uncertainty service scores robot-2 beside the first one.
test('a robot whose uncertainty service cannot alert shows the service\'s error on its card', async () => {
  await feed.catch(() => {});
  // Calibrated for flow-kp3 only, while the synthetic robots claim model "synthetic".
  const strict = start('qualm-uncertainty (flow-kp3 calibration)', bin.uncertainty, ['--domain', domain,
    '--calibration', path.join(root, 'models/flow-kp3.calibration.json'), '--robots', 'robot-2',
    '--service-id', 'uncertainty/robot-2', '--status-period', '1']);
  await until('the calibrated qualm-uncertainty to serve', () => strict.output().includes('serving'), 15000);
  const page = await context.newPage();
  await page.goto(base + '/index.html');
  await until('the live connection', () => page.locator('#live-text', { hasText: 'live' }).count());
  feed = run(bin.qualm, ['feed', '--domain', domain, '--robots', '2', '--episodes', '1', '--queries', '60', '--rate', '25', '--seed', '13', '--quiet']);
  feed.catch(() => {});
  const banner = page.locator('.card[data-robot="robot-2"] [data-role="service-state"]');
  await banner.first().waitFor({ timeout: 30000 });
  const text = await banner.first().innerText();
  assert(text.includes('uncertainty/robot-2') && text.includes('error') && text.includes('model=synthetic'),
    `the banner does not name the service, its state and the uncovered model: ${text}`);
  assert((await page.locator('.card[data-robot="robot-1"] [data-role="service-state"]').count()) === 0,
    'robot-1, which that service does not serve, has a banner');
  const row = page.locator('#services tr[data-service="uncertainty/robot-2"]');
  await row.waitFor({ timeout: 15000 });
  const cells = await row.innerText();
  assert(cells.includes('error') && /\d+ s/.test(cells),
    `the Services table's row does not show the service's state and when it was heard: ${cells}`);
  await page.locator('.card[data-robot="robot-2"]').screenshot({ path: path.join(shots, 'fleet-service-error.png') });
  strict.kill('SIGINT');
  await page.close();
});

async function main() {
  for (const [k, f] of Object.entries(bin)) if (!fs.existsSync(f)) throw new Error(`${k}: ${f} is not built`);
  fs.mkdirSync(shots, { recursive: true });
  const db = path.join(tmp, 'episodes.db');
  await run(bin.fixture, [db, '--robots', '3', '--episodes', '36', '--seed', '3']);
  const dash = start('qualm-dashboard', bin.dashboard, ['--db', db, '--port', '0', '--domain', domain]);
  const port = await until('the dashboard to listen', () => (dash.output().match(/http:\/\/127\.0\.0\.1:(\d+)\//) || [])[1], 15000);
  base = `http://127.0.0.1:${port}`;
  // Hand thresholds and no calibration file: it alerts on the two methods it has a δ for
  // (the default, fused, would fall back to perturbation with a degraded status on every card).
  const scorer = start('qualm-uncertainty', bin.uncertainty, ['--domain', domain, '--threshold-perturbation', '0.002', '--threshold-sampling', '0.002',
    '--alert-method', 'perturbation,sampling']);
  await until('qualm-uncertainty to serve', () => scorer.output().includes('serving'), 15000);
  const browser = await launch();
  context = browser.context;
  let failed = 0;
  console.log(`1..${tests.length}`);
  for (const [i, t] of tests.entries()) {
    const t0 = Date.now();
    try {
      await t.fn();
      console.log(`ok ${i + 1} - ${t.name} (${((Date.now() - t0) / 1000).toFixed(1)} s)`);
    } catch (e) {
      failed++;
      console.log(`not ok ${i + 1} - ${t.name}\n  ${String(e.message).split('\n').join('\n  ')}`);
    }
  }
  await browser.close();
  console.log(`# ${tests.length - failed} passed, ${failed} failed; screenshots in ${shots}`);
  return failed;
}

let code = 1;
try {
  code = (await main()) ? 1 : 0;
} catch (e) {
  console.error('browser tests: ' + e.message);
  for (const c of children) if (c.exitCode !== null && c.exitCode !== 0) console.error(`--- ${c.name}:\n${c.output().slice(-2000)}`);
} finally {
  for (const c of children) if (c.exitCode === null) c.kill('SIGINT');
  await new Promise((r) => setTimeout(r, 300));
  for (const c of children) if (c.exitCode === null) c.kill('SIGKILL');
  fs.rmSync(tmp, { recursive: true, force: true });
}
process.exit(code);
