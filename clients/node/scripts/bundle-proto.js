#!/usr/bin/env node
'use strict';
// `npm pack` / `npm publish` run this (prepack): copies the repository's proto/ files that the
// client loads into the package's own proto/ folder, so the tarball carries the contract and
// works outside this repository. `--remove` (postpack) deletes the copy again, so that a source
// checkout always loads the repository's proto/ itself.

const fs = require('node:fs');
const path = require('node:path');

const PROTO_FILE = 'cp3er/env/v1/env.proto';
const PACKAGE = path.resolve(__dirname, '..');
const SOURCE = path.resolve(PACKAGE, '..', '..', 'proto', PROTO_FILE);
const BUNDLE = path.join(PACKAGE, 'proto');

if (process.argv.includes('--remove')) {
  fs.rmSync(BUNDLE, { recursive: true, force: true });
} else {
  if (!fs.existsSync(SOURCE)) {
    console.error(`bundle-proto: ${SOURCE} not found: pack the package from the repository`);
    process.exit(1);
  }
  fs.mkdirSync(path.dirname(path.join(BUNDLE, PROTO_FILE)), { recursive: true });
  fs.copyFileSync(SOURCE, path.join(BUNDLE, PROTO_FILE));
}
