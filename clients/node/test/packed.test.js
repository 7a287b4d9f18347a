'use strict';
// Packed timesteps (the default): a session whose replies are one TimestepBatch gives the same
// Timestep objects as one sent Timestep messages, with the same seed and actions: across
// autoresets, per-env faults (test/faulty), newest-frame mode, out-of-order env ids, the
// stream, and a server whose sessions are split over 2 worker processes.

const { after, before, describe, test } = require('node:test');
const assert = require('node:assert/strict');

const { EnvClient } = require('../src/index.js');
const { TEST_TASKS, startServer } = require('./server.js');

const FAULT_BASE = 7_000_000; // env-server/tests/fixtures/test_tasks.py

describe('packed timesteps', () => {
  let server;
  let client;

  before(async () => {
    server = await startServer([...TEST_TASKS, '--workers', '2']);
    client = new EnvClient(server.address, { timeoutMs: 60_000 });
  });

  after(async () => {
    if (client) client.close();
    if (server) await server.stop();
  });

  for (const newest of [false, true]) {
    test(`packed replies unpack into the unpacked timesteps (newest_frame_only ${newest})`, { timeout: 240_000 }, async () => {
      const opts = {
        num_envs: 4, seed: 5, frame_stack: 3, image_size: 16, action_repeat: 16,
        observations: 'OBSERVATION_KIND_PIXELS_AND_STATE', newest_frame_only: newest,
      };
      const plain = await client.openSession('test/faulty', { ...opts, packed_timesteps: false });
      const packed = await client.openSession('test/faulty', opts);
      const stream = client.stepStream();
      try {
        assert.equal(plain.packed_timesteps, false);
        assert.equal(packed.packed_timesteps, true);
        const seeds = [5, FAULT_BASE + 103, FAULT_BASE + 216, FAULT_BASE + 407];
        assert.deepStrictEqual(await client.reset(packed.session_id, { seeds }),
          await client.reset(plain.session_id, { seeds }));
        let ends = 0;
        const reasons = new Set();
        for (let n = 0; n < 66; n++) { // 63-step episodes: every env reaches the time limit
          const envIds = n % 10 === 5 ? [3, 0, 1] : []; // across the shards, out of order
          const act = (envIds.length ? envIds : [0, 1, 2, 3]).map((e) => Math.sin(n * 4 + e));
          const w = await client.step(plain.session_id, act, { envIds });
          // every other step over the stream: both paths unpack
          const p = n % 2
            ? await stream.step(packed.session_id, act, { envIds })
            : await client.step(packed.session_id, act, { envIds });
          assert.deepStrictEqual(p, w, `step ${n}`);
          for (const t of p) {
            if (t.reset_observation) ends++;
            reasons.add(t.truncation_reason.split(':')[0]);
          }
          if (envIds.length) assert.deepEqual(p.map((t) => t.env_id), envIds);
        }
        assert.ok(ends >= 6, `${ends} autoresets`);
        assert.ok(reasons.has('error') && reasons.has('time_limit'), [...reasons].join());
      } finally {
        await stream.end();
        await client.closeSession(plain.session_id);
        await client.closeSession(packed.session_id);
      }
    });
  }

  test('info values survive packing', { timeout: 120_000 }, async () => {
    const opts = { num_envs: 2, seed: 1, observations: 'OBSERVATION_KIND_STATE' };
    const plain = await client.openSession('gym/Hopper-v5', { ...opts, packed_timesteps: false });
    const packed = await client.openSession('gym/Hopper-v5', opts);
    try {
      await client.reset(plain.session_id);
      await client.reset(packed.session_id);
      let keys = 0;
      for (let n = 0; n < 10; n++) {
        const act = new Array(6).fill(Math.sin(n));
        const w = await client.step(plain.session_id, act);
        const p = await client.step(packed.session_id, act);
        assert.deepStrictEqual(p, w);
        for (const t of p) keys += Object.keys(t.info).length;
      }
      assert.ok(keys >= 10 * 2 * 5, `${keys} info values`);
    } finally {
      await client.closeSession(plain.session_id);
      await client.closeSession(packed.session_id);
    }
  });
});
