'use strict';
// The Node client against a real server: tasks, one episode, pixels, errors and the CLI.

const { after, before, describe, test } = require('node:test');
const assert = require('node:assert/strict');
const { execFile } = require('node:child_process');
const net = require('node:net');
const path = require('node:path');
const { promisify } = require('node:util');

const { EnvClient, RemoteError, randomAction, runEpisode } = require('../src/index.js');
const { startServer } = require('./server.js');

const CLI = path.join(__dirname, '..', 'bin', 'cp3er-env.js');
const FAST = { observations: 'OBSERVATION_KIND_STATE', action_repeat: 8 }; // 125 agent steps

describe('cp3er env client', () => {
  let server;
  let client;

  before(async () => {
    server = await startServer();
    client = new EnvClient(server.address, { timeoutMs: 60_000 });
  });

  after(async () => {
    if (client) client.close();
    if (server) await server.stop();
  });

  test('lists tasks with their specs', async () => {
    const tasks = await client.listTasks('dmc/cheetah');
    assert.deepEqual(tasks.map((t) => t.name), ['dmc/cheetah_run']);
    const [task] = tasks;
    assert.equal(task.suite, 'dmc');
    assert.equal(task.max_episode_env_steps, 1000);
    assert.deepEqual(task.action.shape.map(Number), [6]);
    assert.equal(task.action.dtype, 'DTYPE_FLOAT32');
    assert.deepEqual(await client.listTasks('nope/'), []);
  });

  test('runs one episode with random actions to the time limit', async () => {
    const result = await runEpisode(client, 'dmc/cheetah_run', { ...FAST, seed: 3 });
    assert.equal(result.task, 'dmc/cheetah_run');
    assert.equal(result.steps, 125);
    assert.equal(result.truncated, true);
    assert.equal(result.terminated, false);
    assert.equal(result.truncationReason, 'time_limit');
    assert.ok(Number.isFinite(result.return) && result.return >= 0 && result.return <= 1000);
    // Same seed, same (seeded) random actions: the same return.
    const again = await runEpisode(client, 'dmc/cheetah_run', { ...FAST, seed: 3 });
    assert.equal(again.return, result.return);
    const other = await runEpisode(client, 'dmc/cheetah_run', { ...FAST, seed: 4 });
    assert.notEqual(other.return, result.return);
  });

  test('a Meta-World episode reports success', async () => {
    const session = await client.openSession('metaworld/reach-v3', {
      observations: 'OBSERVATION_KIND_STATE', seed: 0,
    });
    try {
      await client.reset(session.session_id);
      const [ts] = await client.step(session.session_id, randomAction(session.action_spec));
      assert.ok(ts.info.success === 0 || ts.info.success === 1, JSON.stringify(ts.info));
    } finally {
      await client.closeSession(session.session_id);
    }
  });

  test('pixels are [3 * frame_stack, H, W] uint8 bytes', async () => {
    const session = await client.openSession('dmc/cheetah_run', { image_size: 16, frame_stack: 2, seed: 1 });
    try {
      assert.deepEqual(session.observation_specs.map((s) => s.name), ['pixels']);
      assert.deepEqual(session.observation_specs[0].shape.map(Number), [6, 16, 16]);
      const [first] = await client.reset(session.session_id);
      assert.equal(first.step_type, 'STEP_TYPE_FIRST');
      assert.ok(Buffer.isBuffer(first.observation.pixels));
      assert.equal(first.observation.pixels.length, 6 * 16 * 16);
      const [ts] = await client.step(session.session_id, new Array(6).fill(0));
      assert.equal(ts.step_type, 'STEP_TYPE_MID');
      assert.equal(ts.episode_step, 1);
    } finally {
      await client.closeSession(session.session_id);
    }
  });

  test('newest-frame sessions (the default) give the stacks of whole-stack ones', async () => {
    const opts = { image_size: 16, frame_stack: 3, action_repeat: 16, num_envs: 2, seed: 7 };
    const whole = await client.openSession('dmc/cartpole_balance', { ...opts, newest_frame_only: false });
    const newest = await client.openSession('dmc/cartpole_balance', opts);
    const stream = client.stepStream();
    try {
      assert.equal(whole.newest_frame_only, false);
      assert.equal(newest.newest_frame_only, true);
      const same = (a, b) => {
        assert.equal(b.observation.pixels.length, 9 * 16 * 16);
        assert.ok(a.observation.pixels.equals(b.observation.pixels));
        assert.equal(a.reset_observation === null, b.reset_observation === null);
        if (a.reset_observation) assert.ok(a.reset_observation.pixels.equals(b.reset_observation.pixels));
        return a.reset_observation ? 1 : 0;
      };
      const [w0, n0] = [await client.reset(whole.session_id), await client.reset(newest.session_id)];
      w0.forEach((t, i) => same(t, n0[i]));
      let ends = 0;
      for (let n = 0; n < 65; n++) { // 63-step episodes: one autoreset per env
        const act = [Math.sin(n), Math.cos(n)];
        const w = await client.step(whole.session_id, act);
        // every other step over the stream: both paths rebuild
        const m = n % 2 ? await stream.step(newest.session_id, act) : await client.step(newest.session_id, act);
        w.forEach((t, i) => { ends += same(t, m[i]); });
      }
      assert.equal(ends, 2);
    } finally {
      await stream.end();
      await client.closeSession(whole.session_id);
      await client.closeSession(newest.session_id);
    }
  });

  test('server errors carry the status code and message', async () => {
    await assert.rejects(client.openSession('dmc/cheetah_rn'), (error) => {
      assert.ok(error instanceof RemoteError);
      assert.equal(error.codeName, 'NOT_FOUND');
      assert.equal(error.code, 5);
      assert.match(error.details, /dmc\/cheetah_run/);
      return true;
    });
    const session = await client.openSession('dmc/cheetah_run', FAST);
    try {
      await assert.rejects(client.step(session.session_id, new Array(6).fill(0)), { codeName: 'FAILED_PRECONDITION' });
      await client.reset(session.session_id);
      await assert.rejects(client.step(session.session_id, new Array(6).fill(2)), (error) => {
        assert.equal(error.codeName, 'INVALID_ARGUMENT');
        assert.match(error.details, /2/);
        return true;
      });
    } finally {
      await client.closeSession(session.session_id);
    }
    await assert.rejects(client.closeSession(session.session_id), { codeName: 'NOT_FOUND' });
  });

  test('calls have a deadline', async () => {
    // A peer that accepts connections and never answers: the call ends at its deadline.
    const sockets = [];
    const silent = net.createServer((socket) => sockets.push(socket));
    await new Promise((resolve) => silent.listen(0, '127.0.0.1', resolve));
    const hasty = new EnvClient(`127.0.0.1:${silent.address().port}`, { timeoutMs: 500 });
    const started = Date.now();
    try {
      await assert.rejects(hasty.listTasks(), { codeName: 'DEADLINE_EXCEEDED', code: 4 });
      assert.ok(Date.now() - started < 10_000);
    } finally {
      hasty.close();
      for (const socket of sockets) socket.destroy();
      silent.close();
    }
  });

  test('the CLI lists tasks and prints an episode return', async () => {
    const run = promisify(execFile);
    const tasks = await run(process.execPath, [CLI, 'tasks', 'dmc/cheetah', '--address', server.address]);
    assert.match(tasks.stdout, /^dmc\/cheetah_run\taction_dim=6\tmax_episode_env_steps=1000\n$/);
    const episode = await run(process.execPath, [
      CLI, 'episode', 'dmc/cheetah_run', '--address', server.address,
      '--observations', 'state', '--action-repeat', '8', '--seed', '1',
    ]);
    assert.match(episode.stdout, /^dmc\/cheetah_run: return \d+\.\d{3} over 125 steps \(truncated: time_limit\)\n$/);
    await assert.rejects(
      run(process.execPath, [CLI, 'episode', 'dmc/nope', '--address', server.address]),
      (error) => { assert.equal(error.code, 1); assert.match(error.stderr, /NOT_FOUND/); return true; },
    );
  });
});
