'use strict';
// Integer (Discrete / MultiDiscrete) actions against a real server: gym/CartPole-v1 stepped with
// integer actions (Step, StepStream, runEpisode), int64 encoding of negative values, and the
// errors. The MultiDiscrete / start-offset ids are Gymnasium ids of the test tasks module
// (TEST_TASKS: env-server/tests/fixtures/test_tasks.py): their state echoes the action they got.

const { after, before, describe, test } = require('node:test');
const assert = require('node:assert/strict');

const { EnvClient, encodeActions, randomAction, runEpisode, seededRandom } = require('../src/index.js');
const { TEST_TASKS, startServer } = require('./server.js');

const STATE = { observations: 'OBSERVATION_KIND_STATE', action_repeat: 1 };

describe('integer actions', () => {
  let server;
  let client;

  before(async () => {
    server = await startServer(TEST_TASKS);
    client = new EnvClient(server.address, { timeoutMs: 60_000 });
  });

  after(async () => {
    if (client) client.close();
    if (server) await server.stop();
  });

  test('encodeActions puts integers in int_actions', () => {
    assert.deepEqual(encodeActions([1, -2], true), { int_actions: ['1', '-2'] });
    assert.deepEqual(encodeActions([0.5, 1], false), { actions: [0.5, 1] });
    assert.deepEqual(encodeActions(new Int32Array([3, -4])), { int_actions: ['3', '-4'] });
    assert.deepEqual(encodeActions([2n ** 62n]), { int_actions: ['4611686018427387904'] });
    assert.deepEqual(encodeActions([0.25, 1]), { actions: [0.25, 1] });
    assert.throws(() => encodeActions([0, 0.5], true), /actions\[1\] = 0\.5 is not an integer/);
    assert.throws(() => encodeActions([2n ** 63n], true), /outside int64/);
  });

  test('CartPole: an int64 Discrete(2) spec, stepped to the end of an episode', async () => {
    const session = await client.openSession('gym/CartPole-v1', { ...STATE, seed: 1 });
    try {
      const spec = session.action_spec;
      assert.equal(spec.dtype, 'DTYPE_INT64');
      assert.deepEqual(spec.shape, []);
      assert.deepEqual([spec.minimum, spec.maximum], [[0], [1]]);
      await client.reset(session.session_id);
      let ts;
      for (let n = 0; n < 600; n++) {
        [ts] = await client.step(session.session_id, [n % 2]);
        assert.equal(ts.truncation_reason === '' || ts.truncation_reason === 'time_limit', true, ts.truncation_reason);
        if (ts.step_type === 'STEP_TYPE_LAST') break;
      }
      assert.equal(ts.step_type, 'STEP_TYPE_LAST');
      assert.equal(ts.reset_observation.state.length, 4);
      // Out of range: the server's INVALID_ARGUMENT names the env, the value and the range.
      await assert.rejects(client.step(session.session_id, [2]), (error) => {
        assert.equal(error.codeName, 'INVALID_ARGUMENT');
        assert.match(error.details, /env 0: action = 2 is outside the allowed range \[0, 1\]/);
        return true;
      });
      await assert.rejects(client.step(session.session_id, [0.5]), /actions\[0\] = 0\.5 is not an integer/);
    } finally {
      await client.closeSession(session.session_id);
    }
  });

  test('CartPole over StepStream and runEpisode with random integer actions', async () => {
    const result = await runEpisode(client, 'gym/CartPole-v1', { ...STATE, seed: 2, stream: true });
    assert.equal(result.task, 'gym/CartPole-v1');
    assert.equal(result.terminated || result.truncated, true);
    assert.equal(result.return, result.steps); // reward 1 per step
    const spec = { shape: [], dtype: 'DTYPE_INT64', minimum: [0], maximum: [1] };
    const random = seededRandom(7);
    const drawn = new Set(Array.from({ length: 50 }, () => randomAction(spec, random)[0]));
    assert.deepEqual([...drawn].sort(), [0, 1]);
  });

  test('MultiDiscrete with negative starts reaches the env exactly', async () => {
    const session = await client.openSession('gym/Cp3erTestMultiDiscrete-v0', { ...STATE, num_envs: 2, seed: 0 });
    try {
      const spec = session.action_spec;
      assert.equal(spec.dtype, 'DTYPE_INT64');
      assert.deepEqual(spec.shape.map(Number), [2]);
      assert.deepEqual([spec.minimum, spec.maximum], [[1, -2], [3, 1]]);
      await client.reset(session.session_id);
      const ts = await client.step(session.session_id, [1, -2, 3n, 1n]);
      assert.deepEqual(ts.map((t) => t.truncation_reason), ['', '']);
      assert.deepEqual(ts.map((t) => t.observation.state.slice(0, 2)), [[1, -2], [3, 1]]);
      await assert.rejects(client.step(session.session_id, [1, -3, 3, 1]), (error) => {
        assert.equal(error.codeName, 'INVALID_ARGUMENT');
        assert.match(error.details, /env 0: action element 1 = -3 is outside the allowed range \[-2, 1\]/);
        return true;
      });
    } finally {
      await client.closeSession(session.session_id);
    }
  });
});
