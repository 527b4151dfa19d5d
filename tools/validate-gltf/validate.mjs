#!/usr/bin/env node
// Runs the Khronos glTF-Validator on each GLB/glTF path given on the command line and
// prints one summary line per file: issue counts by severity and the first messages.
//
// Exit status: 0 when every file has 0 errors and 0 warnings; 1 when any file has an
// error or a warning (infos and hints are printed but do not fail); 2 on bad usage or
// a file that cannot be read or recognised.
//
// Usage: node tools/validate-gltf/validate.mjs FILE.glb [FILE.glb ...]
// (after `npm ci` in tools/validate-gltf).

import { readFile } from "node:fs/promises";
import path from "node:path";
import validator from "gltf-validator";

// How many messages to show after each summary line.
const SHOWN_MESSAGES = 5;

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node validate.mjs FILE.glb [FILE.glb ...]");
  process.exit(2);
}

let status = 0;
for (const file of files) {
  let report;
  try {
    const bytes = await readFile(file);
    report = await validator.validateBytes(new Uint8Array(bytes), {
      uri: path.basename(file),
      maxIssues: 0,
      writeTimestamp: false,
      // External resources are resolved next to the file, so `.gltf` input works too.
      externalResourceFunction: (uri) =>
        readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then(
          (data) => new Uint8Array(data),
        ),
    });
  } catch (error) {
    console.log(`${file}: FAILED to validate: ${error}`);
    status = Math.max(status, 2);
    continue;
  }
  const issues = report.issues;
  const failed = issues.numErrors > 0 || issues.numWarnings > 0;
  console.log(
    `${file}: ${failed ? "FAIL" : "ok"} errors=${issues.numErrors} warnings=${issues.numWarnings} ` +
      `infos=${issues.numInfos} hints=${issues.numHints}`,
  );
  // Most severe first (a stable sort keeps the validator's order within a severity).
  const messages = [...issues.messages].sort((a, b) => a.severity - b.severity);
  for (const m of messages.slice(0, SHOWN_MESSAGES)) {
    const severity = ["error", "warning", "info", "hint"][m.severity] ?? m.severity;
    console.log(`  ${severity} ${m.code} at ${m.pointer ?? "(file)"}: ${m.message}`);
  }
  if (messages.length > SHOWN_MESSAGES) {
    console.log(`  ... and ${messages.length - SHOWN_MESSAGES} more`);
  }
  if (failed) {
    status = Math.max(status, 1);
  }
}
process.exit(status);
