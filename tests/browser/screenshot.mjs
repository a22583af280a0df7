// Opens a page in headless Chromium, optionally gives a file to its file input (--file) or drops
// one on the page (--drop), waits until the Sideview viewer has drawn its model
// (window.__sideview.ready) or reported an error, saves a screenshot and prints one JSON line:
// {state, requests, console, timedOut}.
//
//   node tests/browser/screenshot.mjs --url URL --out shot.png [--file model.glb | --drop model.glb]
//        [--timeout-ms 30000] [--size 1000x700] [--chromium /usr/bin/chromium]
//
// playwright-core (no browser download of its own) comes from viewer/node_modules
// (`npm ci --prefix viewer`); the browser is Debian's chromium (`apt-get install chromium`).
// Exits 0 whenever a screenshot was taken, whatever the page did: the caller judges the page.
import { mkdtempSync, readFileSync, rmSync } from 'node:fs';
import { createRequire } from 'node:module';
import { tmpdir } from 'node:os';
import { basename, join } from 'node:path';

const require = createRequire(new URL('../../viewer/package.json', import.meta.url));
const { chromium } = require('playwright-core');

function options(argv) {
  const opts = { timeoutMs: 30000, size: '1000x700', chromium: '/usr/bin/chromium' };
  for (let i = 0; i < argv.length; i += 2) {
    const key = argv[i].replace(/^--/, '').replace(/-([a-z])/g, (_, c) => c.toUpperCase());
    if (!(key in opts) && !['url', 'out', 'file', 'drop'].includes(key)) {
      throw new Error(`unknown option ${argv[i]}`);
    }
    opts[key] = argv[i + 1];
  }
  if (!opts.url || !opts.out) throw new Error('--url and --out are required');
  return opts;
}

const opts = options(process.argv.slice(2));
const [width, height] = opts.size.split('x').map(Number);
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
const result = { state: null, requests: [], console: [], timedOut: false };
try {
  const page = context.pages()[0] ?? await context.newPage();
  page.on('request', (request) => result.requests.push(request.url().slice(0, 200)));
  page.on('console', (message) => result.console.push(`${message.type()}: ${message.text()}`));
  page.on('pageerror', (error) => result.console.push(`pageerror: ${error.message}`));
  await page.goto(opts.url, { waitUntil: 'load' });
  if (opts.file) await page.setInputFiles('#file', opts.file);
  if (opts.drop) {
    // What a drag from the file manager delivers: a drop event whose DataTransfer holds the file.
    const dataTransfer = await page.evaluateHandle(({ name, b64 }) => {
      const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
      const transfer = new DataTransfer();
      transfer.items.add(new File([bytes], name, { type: 'model/gltf-binary' }));
      return transfer;
    }, { name: basename(opts.drop), b64: readFileSync(opts.drop).toString('base64') });
    await page.dispatchEvent('body', 'dragover', { dataTransfer });
    await page.dispatchEvent('body', 'drop', { dataTransfer });
  }
  try {
    await page.waitForFunction(
      () => window.__sideview && (window.__sideview.ready || window.__sideview.error),
      null, { timeout: Number(opts.timeoutMs) },
    );
  } catch {
    result.timedOut = true;
  }
  result.state = await page.evaluate(() => (window.__sideview ? { ...window.__sideview } : null));
  await page.screenshot({ path: opts.out });
} finally {
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}
console.log(JSON.stringify(result));
