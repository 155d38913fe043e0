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
const domain = String(100 + (process.pid % 90));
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
const ORANGE = [255, 159, 67], BLUE = [79, 195, 247];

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
  await page.screenshot({ path: path.join(shots, 'alerts.png') });
  await page.close();
});

test('an episode page not yet in the database follows it live', async () => {
  await feed.catch(() => {});
  const page = await context.newPage();
  await page.goto(base + '/episode.html?id=robot-2-synthetic-1');
  await page.locator('body[data-ready="1"]').waitFor();
  await page.locator('#live-note').waitFor();
  await until('the live connection', () => page.locator('#live-text', { hasText: 'live' }).count());
  const before = await pixelsNear(page, '#chart-u canvas', ORANGE);
  feed = run(bin.qualm, ['feed', '--domain', domain, '--robots', '3', '--episodes', '1', '--queries', '40', '--rate', '50', '--seed', '12', '--quiet']);
  feed.catch(() => {});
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
  await page.screenshot({ path: path.join(shots, 'eval.png') });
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
  const scorer = start('qualm-uncertainty', bin.uncertainty, ['--domain', domain, '--threshold-perturbation', '0.002', '--threshold-sampling', '0.002']);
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
