'use strict';
// Starts a real cp3er env server on a free loopback port for the tests: $CP3ER_ENV_SERVER if set,
// else <repo>/.venv/bin/cp3er-env-server. Resolves with { address, process, output(), stop() }.

const { spawn } = require('node:child_process');
const fs = require('node:fs');
const path = require('node:path');

const REPO = path.resolve(__dirname, '..', '..', '..');
const STARTUP_TIMEOUT_MS = 120_000;
// The server flags that add the tasks that fail on purpose (test/faulty, ...) and the integer
// action Gymnasium ids: env-server's tests' tasks module.
const TEST_TASKS = ['--tasks-module', path.join(REPO, 'env-server', 'tests', 'fixtures', 'test_tasks.py')];

function serverCommand() {
  if (process.env.CP3ER_ENV_SERVER) return process.env.CP3ER_ENV_SERVER;
  const venv = path.join(REPO, '.venv', 'bin', 'cp3er-env-server');
  if (fs.existsSync(venv)) return venv;
  return 'cp3er-env-server';
}

function startServer(extraArgs = []) {
  const command = serverCommand();
  // FAST frames unless a test chooses (env-server/tests/envserver_testlib.py says why)
  const quality = extraArgs.includes('--render-quality') ? [] : ['--render-quality', 'fast'];
  const args = ['--listen', '127.0.0.1', '--port', '0', ...extraArgs, ...quality];
  const child = spawn(command, args, {
    env: { ...process.env, PYTHONUNBUFFERED: '1' }, // the server picks its render backend
    stdio: ['ignore', 'pipe', 'pipe'],
  });
  let log = '';
  const stop = () =>
    new Promise((resolve) => {
      if (child.exitCode !== null || child.signalCode !== null) return resolve();
      const timer = setTimeout(() => child.kill('SIGKILL'), 15_000);
      child.once('exit', () => { clearTimeout(timer); resolve(); });
      child.kill('SIGTERM');
    });
  return new Promise((resolve, reject) => {
    const timer = setTimeout(() => {
      stop();
      reject(new Error(`the env server did not start in time (${command}):\n${log}`));
    }, STARTUP_TIMEOUT_MS);
    const onData = (chunk) => {
      log += chunk;
      const match = /listening on (\S+:\d+)/.exec(log);
      if (match) {
        clearTimeout(timer);
        resolve({ address: match[1], process: child, output: () => log, stop });
      }
    };
    child.stdout.setEncoding('utf8').on('data', onData);
    child.stderr.setEncoding('utf8').on('data', onData);
    child.once('error', (error) => { clearTimeout(timer); reject(error); });
    child.once('exit', (code, signal) => {
      clearTimeout(timer);
      reject(new Error(`the env server exited (${code ?? signal}) before listening:\n${log}`));
    });
  });
}

module.exports = { REPO, TEST_TASKS, serverCommand, startServer };
