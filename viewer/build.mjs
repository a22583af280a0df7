// Builds the viewer page into service/static/viewer (or the directory given as --outdir DIR).
// The bundle is committed, so `make serve` works on a machine without node; tests/test_viewer.py
// rebuilds into a temporary directory and compares byte for byte, so a stale bundle fails CI.
import * as esbuild from 'esbuild';
import { copyFileSync, existsSync, mkdirSync, readdirSync, rmSync } from 'node:fs';
import { dirname, join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const args = process.argv.slice(2);
const at = args.indexOf('--outdir');
const outdir = resolve(at >= 0 ? args[at + 1] : join(here, '..', 'service', 'static', 'viewer'));

// Remove what an older build left (it would still be served), and only that kind of file.
const built = (name) => /\.(html|css|js)$/.test(name);
if (existsSync(outdir)) {
  for (const name of readdirSync(outdir)) if (built(name)) rmSync(join(outdir, name));
}
mkdirSync(outdir, { recursive: true });

await esbuild.build({
  entryPoints: [join(here, 'src', 'main.js')],
  outfile: join(outdir, 'main.js'),
  bundle: true,          // three.js goes into the bundle: the page loads nothing from elsewhere
  format: 'esm',
  target: 'es2020',
  minify: true,
  legalComments: 'eof',  // keeps three.js's MIT notice in the bundle
  logLevel: 'warning',
});

// Static files are copied as they are.
for (const name of readdirSync(join(here, 'src'))) {
  if (built(name) && !name.endsWith('.js')) copyFileSync(join(here, 'src', name), join(outdir, name));
}
console.log(`viewer built into ${outdir}`);
