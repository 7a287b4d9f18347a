'use strict';
// render_quality (env.proto, RenderQuality) through the Node client: the session echoes the
// quality it asked for, and FAST frames of the same seed differ from SUITE's.

const { after, before, describe, test } = require('node:test');
const assert = require('node:assert/strict');

const { EnvClient } = require('../src/index.js');
const { startServer } = require('./server.js');

describe('render quality', () => {
  let server;
  let client;

  before(async () => {
    server = await startServer(['--workers', '1', '--render-quality', 'suite']);
    client = new EnvClient(server.address, { timeoutMs: 60_000 });
  });

  after(async () => {
    if (client) client.close();
    if (server) await server.stop();
  });

  test('sessions echo their quality and FAST frames differ from SUITE frames', { timeout: 120_000 }, async () => {
    const first = {};
    for (const q of ['RENDER_QUALITY_SUITE', 'RENDER_QUALITY_FAST']) {
      const s = await client.openSession('dmc/cartpole_balance', { seed: 2, image_size: 16, render_quality: q });
      assert.equal(s.render_quality, q);
      const ts = await client.reset(s.session_id);
      first[q] = Buffer.from(ts[0].observation.pixels);
      await client.closeSession(s.session_id);
    }
    assert.equal(first.RENDER_QUALITY_SUITE.length, first.RENDER_QUALITY_FAST.length);
    assert.notDeepEqual(first.RENDER_QUALITY_SUITE, first.RENDER_QUALITY_FAST);
  });
});
