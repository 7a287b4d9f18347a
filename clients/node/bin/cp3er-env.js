#!/usr/bin/env node
'use strict';
// cp3er-env: list a server's tasks, or run one episode with random actions and print its return.

const { parseArgs } = require('node:util');
const { DEFAULT_ADDRESS, EnvClient, runEpisode } = require('../src/index.js');

const USAGE = `usage:
  cp3er-env tasks [PREFIX] [--address HOST:PORT]
  cp3er-env episode TASK [--address HOST:PORT] [--seed N] [--image-size N] [--frame-stack N]
                         [--action-repeat N] [--camera NAME] [--observations pixels|state|pixels_and_state]
                         [--stream]
Both take [--tls-ca PEM_FILE] [--tls] [--token TOKEN] [--timeout-ms N].
The address defaults to $CP3ER_ENV_ADDRESS, else ${DEFAULT_ADDRESS}; the token to $CP3ER_ENV_TOKEN.
--seed is a uint64 (any of its 20 digits); --stream steps over StepStream.`;

const OBSERVATIONS = {
  pixels: 'OBSERVATION_KIND_PIXELS',
  state: 'OBSERVATION_KIND_STATE',
  pixels_and_state: 'OBSERVATION_KIND_PIXELS_AND_STATE',
};

function integer(name, value) {
  if (value === undefined) return 0;
  const n = Number(value);
  if (!Number.isInteger(n) || n < 0) throw new Error(`--${name} must be a non-negative integer, got ${value}`);
  return n;
}

async function main(argv) {
  const { values, positionals } = parseArgs({
    args: argv,
    allowPositionals: true,
    options: {
      address: { type: 'string', default: DEFAULT_ADDRESS },
      seed: { type: 'string' },
      'image-size': { type: 'string' },
      'frame-stack': { type: 'string' },
      'action-repeat': { type: 'string' },
      camera: { type: 'string', default: '' },
      observations: { type: 'string', default: 'pixels' },
      'timeout-ms': { type: 'string', default: '60000' },
      'tls-ca': { type: 'string' },
      tls: { type: 'boolean', default: false },
      token: { type: 'string' },
      stream: { type: 'boolean', default: false },
      help: { type: 'boolean', short: 'h' },
    },
  });
  const [command, arg] = positionals;
  if (values.help || !command) {
    console.log(USAGE);
    return values.help ? 0 : 2;
  }
  const client = new EnvClient(values.address, {
    timeoutMs: integer('timeout-ms', values['timeout-ms']),
    token: values.token,
    tls: values.tls,
    rootCertificates: values['tls-ca'],
  });
  try {
    if (command === 'tasks') {
      for (const task of await client.listTasks(arg || '')) {
        console.log(`${task.name}\taction_dim=${task.action.shape.join('x')}\tmax_episode_env_steps=${task.max_episode_env_steps}`);
      }
      return 0;
    }
    if (command === 'episode') {
      if (!arg) throw new Error('episode needs a TASK, e.g. dmc/cheetah_run');
      if (!(values.observations in OBSERVATIONS)) {
        throw new Error(`--observations must be one of ${Object.keys(OBSERVATIONS).join(', ')}`);
      }
      const result = await runEpisode(client, arg, {
        seed: values.seed, // a decimal string: toSeed checks it (uint64)
        stream: values.stream,
        image_size: integer('image-size', values['image-size']),
        frame_stack: integer('frame-stack', values['frame-stack']),
        action_repeat: integer('action-repeat', values['action-repeat']),
        camera: values.camera,
        observations: OBSERVATIONS[values.observations],
      });
      const end = result.terminated ? 'terminated' : `truncated: ${result.truncationReason || 'yes'}`;
      console.log(`${result.task}: return ${result.return.toFixed(3)} over ${result.steps} steps (${end})`);
      return 0;
    }
    throw new Error(`unknown command ${command}\n${USAGE}`);
  } finally {
    client.close();
  }
}

main(process.argv.slice(2)).then(
  (code) => { process.exitCode = code; },
  (error) => { console.error(`cp3er-env: ${error.message}`); process.exitCode = 1; },
);
