'use strict';
// env.proto's env_seed, checked against the fixed vectors that the server (Python) and the agent
// (Rust) are tested on too: proto/testdata/env_seed_vectors.csv.

const { test } = require('node:test');
const assert = require('node:assert/strict');
const fs = require('node:fs');
const path = require('node:path');

const { envSeed } = require('../src/index.js');

const VECTORS = path.join(__dirname, '..', '..', '..', 'proto', 'testdata', 'env_seed_vectors.csv');

test('envSeed gives the protocol\'s fixed vectors', () => {
  const rows = fs
    .readFileSync(VECTORS, 'utf8')
    .split('\n')
    .filter((line) => line && !line.startsWith('#') && !line.startsWith('seed,'));
  assert.ok(rows.length >= 8);
  for (const row of rows) {
    const [seed, index, want] = row.split(',');
    assert.equal(envSeed(seed, index), BigInt(want), `env_seed(${seed}, ${index})`);
  }
});

test('envSeed refuses what is not a uint64', () => {
  assert.throws(() => envSeed(-1, 0), RangeError);
  assert.throws(() => envSeed(0, 2 ** 60), RangeError);
});
