'use strict';
// The TypeScript declarations (src/index.d.ts) compile under --strict against a program that
// uses the API, and reject its misuses (test/types-check.ts).

const { test } = require('node:test');
const assert = require('node:assert/strict');
const { execFile } = require('node:child_process');
const path = require('node:path');
const { promisify } = require('node:util');

const PACKAGE = path.resolve(__dirname, '..');

test('src/index.d.ts type-checks its uses and refuses misuses', { timeout: 120_000 }, async () => {
  const tsc = path.join(PACKAGE, 'node_modules', 'typescript', 'bin', 'tsc');
  const args = [tsc, '--noEmit', '--strict', '--target', 'es2022', '--module', 'commonjs',
    '--moduleResolution', 'node10', '--types', 'node', path.join('test', 'types-check.ts')];
  const done = await promisify(execFile)(process.execPath, args, { cwd: PACKAGE }).catch((e) => e);
  assert.equal(done.code ?? 0, 0, `${done.stdout}${done.stderr}`);
});
