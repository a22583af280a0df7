// Drives the Sideview viewer in headless Chromium and takes screenshots; prints one JSON line:
// {shots: [{path, state, timedOut}], requests, console}.
//
//   node tests/browser/screenshot.mjs [--size 1000x700] [--timeout-ms 30000]
//        [--chromium /usr/bin/chromium] ACTION...
//
// The actions run in order on one page:
//   --goto URL    open URL
//   --file PATH   give PATH to the page's file input (#file)
//   --drop PATH   drop PATH on the page, as a drag from the file manager does
//   --busy N      answer the next N requests for a job's result (/jobs/{id}/result) with the 409
//                 problem the jobs API gives while the job runs (before --goto: from the start)
//   --shot PNG    wait until the viewer has drawn its model (window.__sideview.ready) or shows an
//                 error, then save a screenshot to PNG and record the page's state
// e.g. --goto http://127.0.0.1:8000/viewer --file a.glb --shot a.png --drop b.glb --shot b.png
//
// playwright-core (no browser download of its own) comes from viewer/node_modules
// (`npm ci --prefix viewer`); the browser is Debian's chromium (`apt-get install chromium`).
// Exits 0 when every action ran, whatever the page did: the caller judges the page.
import { mkdtempSync, readFileSync, rmSync } from 'node:fs';
import { createRequire } from 'node:module';
import { tmpdir } from 'node:os';
import { basename, join } from 'node:path';

const require = createRequire(new URL('../../viewer/package.json', import.meta.url));
const { chromium } = require('playwright-core');

const ACTIONS = ['busy', 'goto', 'file', 'drop', 'shot'];

function parse(argv) {
  const opts = { timeoutMs: 30000, size: '1000x700', chromium: '/usr/bin/chromium' };
  const actions = [];
  for (let i = 0; i < argv.length; i += 2) {
    const key = argv[i].replace(/^--/, '').replace(/-([a-z])/g, (_, c) => c.toUpperCase());
    if (argv[i + 1] === undefined) throw new Error(`${argv[i]} needs a value`);
    if (ACTIONS.includes(key)) actions.push([key, argv[i + 1]]);
    else if (key in opts) opts[key] = argv[i + 1];
    else throw new Error(`unknown option ${argv[i]}`);
  }
  if (!actions.some(([a]) => a === 'goto')) throw new Error('no --goto URL');
  return { opts, actions };
}

async function drop(page, path) {
  const dataTransfer = await page.evaluateHandle(({ name, b64 }) => {
    const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    const transfer = new DataTransfer();
    transfer.items.add(new File([bytes], name, { type: 'model/gltf-binary' }));
    return transfer;
  }, { name: basename(path), b64: readFileSync(path).toString('base64') });
  await page.dispatchEvent('body', 'dragover', { dataTransfer });
  await page.dispatchEvent('body', 'drop', { dataTransfer });
}

async function busy(page, n) {
  let left = n;
  await page.route('**/jobs/*/result', (route) => {
    if (left <= 0) return route.continue();
    left -= 1;
    return route.fulfill({
      status: 409,
      contentType: 'application/problem+json',
      body: JSON.stringify({ type: '/problems/conflict', title: 'Conflict', status: 409,
        detail: 'the job is running (test)' }),
    });
  });
}

async function shot(page, path, timeoutMs) {
  let timedOut = false;
  try {
    // A load resets ready and error at once, so this waits for the latest action's outcome.
    await page.waitForFunction(
      () => window.__sideview && (window.__sideview.ready || window.__sideview.error),
      null, { timeout: timeoutMs },
    );
  } catch {
    timedOut = true;
  }
  const state = await page.evaluate(() => (window.__sideview ? { ...window.__sideview } : null));
  await page.screenshot({ path });
  return { path, state, timedOut };
}

const { opts, actions } = parse(process.argv.slice(2));
const [width, height] = opts.size.split('x').map(Number);
// A new empty profile each run: nothing cached or remembered from an earlier run.
const profile = mkdtempSync(join(tmpdir(), 'sideview-chromium-'));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: opts.chromium,
  headless: true,
  viewport: { width, height },
  args: [
    '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync',
    // WebGL without a GPU: ANGLE on SwiftShader, Chromium's CPU rasteriser.
    '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
  ],
});
const result = { shots: [], requests: [], console: [] };
try {
  const page = context.pages()[0] ?? await context.newPage();
  page.on('request', (request) => result.requests.push(request.url().slice(0, 200)));
  page.on('console', (message) => result.console.push(`${message.type()}: ${message.text()}`));
  page.on('pageerror', (error) => result.console.push(`pageerror: ${error.message}`));
  for (const [action, value] of actions) {
    if (action === 'busy') await busy(page, Number(value));
    else if (action === 'goto') await page.goto(value, { waitUntil: 'load' });
    else if (action === 'file') await page.setInputFiles('#file', value);
    else if (action === 'drop') await drop(page, value);
    else result.shots.push(await shot(page, value, Number(opts.timeoutMs)));
  }
} finally {
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}
console.log(JSON.stringify(result));
