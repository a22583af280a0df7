#!/usr/bin/env node
// Validate one or more .glb/.gltf files with the Khronos glTF-Validator (npm "gltf-validator").
//
// Usage: node validate.mjs [--json] FILE [FILE ...]
//
// Prints one summary line per file (errors / warnings / infos / hints, then the error messages)
// and exits 1 when any file has a validator error or cannot be read, 2 on bad usage, else 0.
// With --json, prints instead one JSON array of {file, errors, warnings, infos, hints, messages}
// on stdout (the exit code is the same), which the Python tests parse.
import { readFileSync } from 'node:fs';
import { validateBytes, version } from 'gltf-validator';

const args = process.argv.slice(2);
const asJson = args.includes('--json');
const files = args.filter((a) => a !== '--json');
if (files.length === 0) {
  console.error('usage: node validate.mjs [--json] FILE.glb [FILE.glb ...]');
  process.exit(2);
}

const SEVERITY = ['error', 'warning', 'info', 'hint'];
const results = [];
let failed = false;
for (const file of files) {
  let report;
  try {
    report = await validateBytes(new Uint8Array(readFileSync(file)), {
      uri: file, maxIssues: 0, writeTimestamp: false,
    });
  } catch (err) {
    // Unreadable file or undetectable format: count as an error, keep going with the others.
    failed = true;
    results.push({ file, errors: 1, warnings: 0, infos: 0, hints: 0,
      messages: [{ severity: 'error', code: 'UNREADABLE', message: String(err), pointer: '' }] });
    continue;
  }
  const issues = report.issues;
  const messages = issues.messages.map((m) => ({
    severity: SEVERITY[m.severity] ?? String(m.severity), code: m.code, message: m.message,
    pointer: m.pointer ?? '',
  }));
  if (issues.numErrors > 0) failed = true;
  results.push({ file, errors: issues.numErrors, warnings: issues.numWarnings,
    infos: issues.numInfos, hints: issues.numHints, messages });
}

if (asJson) {
  console.log(JSON.stringify({ validator: version(), results }));
} else {
  for (const r of results) {
    console.log(`${r.errors === 0 ? 'OK  ' : 'FAIL'} ${r.file}: ${r.errors} errors, ` +
      `${r.warnings} warnings, ${r.infos} infos, ${r.hints} hints`);
    for (const m of r.messages.filter((m) => m.severity === 'error' || m.severity === 'warning')) {
      console.log(`     ${m.severity} ${m.code} ${m.pointer}: ${m.message}`);
    }
  }
  const bad = results.filter((r) => r.errors > 0).length;
  console.log(`glTF-Validator ${version()}: ${results.length} file(s), ${bad} with errors`);
}
process.exit(failed ? 1 : 0);
