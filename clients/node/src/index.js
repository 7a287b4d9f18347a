'use strict';
// A small Node.js client for cp3er.env.v1.EnvService: loads ../../proto at run time with
// @grpc/proto-loader (field names as in the proto, snake_case), gives every call a deadline, and
// turns failed calls into RemoteError carrying the server's status code and message.

const path = require('node:path');
const grpc = require('@grpc/grpc-js');
const protoLoader = require('@grpc/proto-loader');

const PROTO_FILE = 'cp3er/env/v1/env.proto';
const PROTO_ROOT = process.env.CP3ER_PROTO_PATH || path.resolve(__dirname, '..', '..', '..', 'proto');
const DEFAULT_ADDRESS = process.env.CP3ER_ENV_ADDRESS || '127.0.0.1:50051';
const DEFAULT_TIMEOUT_MS = 60_000;
// gRPC's default receive limit (4 MiB) is smaller than one 64-env batch of 84x84 pixels.
const MAX_MESSAGE_BYTES = 512 * 1024 * 1024;

let cachedService = null;

/** The EnvService client constructor, from the proto (loaded once). */
function loadService() {
  if (cachedService === null) {
    const definition = protoLoader.loadSync(PROTO_FILE, {
      includeDirs: [PROTO_ROOT],
      keepCase: true,
      longs: String,
      enums: String,
      defaults: true,
      oneofs: true,
    });
    cachedService = grpc.loadPackageDefinition(definition).cp3er.env.v1.EnvService;
  }
  return cachedService;
}

/** A failed call: `code` (number) and `codeName` are the gRPC status, `details` the server's message. */
class RemoteError extends Error {
  constructor(method, error) {
    const codeName = Object.keys(grpc.status).find((k) => grpc.status[k] === error.code) || 'UNKNOWN';
    super(`${method}: ${codeName}: ${error.details || error.message}`);
    this.name = 'RemoteError';
    this.method = method;
    this.code = error.code;
    this.codeName = codeName;
    this.details = error.details || '';
  }
}

/** A connection to one environment server. */
class EnvClient {
  constructor(address = DEFAULT_ADDRESS, { timeoutMs = DEFAULT_TIMEOUT_MS } = {}) {
    const Service = loadService();
    this.address = address;
    this.timeoutMs = timeoutMs;
    this.stub = new Service(address, grpc.credentials.createInsecure(), {
      'grpc.max_receive_message_length': MAX_MESSAGE_BYTES,
      'grpc.max_send_message_length': MAX_MESSAGE_BYTES,
    });
  }

  call(method, request, timeoutMs = this.timeoutMs) {
    return new Promise((resolve, reject) => {
      const deadline = new Date(Date.now() + timeoutMs);
      this.stub[method](request, { deadline }, (error, response) => {
        if (error) reject(new RemoteError(method, error));
        else resolve(response);
      });
    });
  }

  /** TaskInfo objects of the tasks whose names start with `prefix`. */
  async listTasks(prefix = '') {
    return (await this.call('ListTasks', { prefix })).tasks;
  }

  /** Opens a session; options are the OpenSessionRequest fields (0 or '' for the default). */
  openSession(task, options = {}) {
    const request = { task, ...options };
    if (request.seed === undefined || request.seed === null) delete request.seed;
    else request.seed = String(request.seed);
    return this.call('OpenSession', request);
  }

  async reset(sessionId, { envIds = [], seeds = [] } = {}) {
    const request = { session_id: sessionId, env_ids: envIds, seeds: seeds.map(String) };
    return (await this.call('Reset', request)).timesteps;
  }

  /** Steps the envs (all when `envIds` is empty) with row-major actions [envs * action_dim]. */
  async step(sessionId, actions, { envIds = [] } = {}) {
    const request = { session_id: sessionId, env_ids: envIds, actions: Array.from(actions) };
    return (await this.call('Step', request)).timesteps;
  }

  async closeSession(sessionId) {
    await this.call('CloseSession', { session_id: sessionId });
  }

  close() {
    this.stub.close();
  }
}

/** A uniform random action within the spec's bounds ([-1, 1] where a bound is missing). */
function randomAction(spec, random = Math.random) {
  const size = spec.shape.reduce((a, d) => a * Number(d), 1);
  const action = new Array(size);
  for (let i = 0; i < size; i++) {
    const lo = spec.minimum.length ? spec.minimum[i] : -1;
    const hi = spec.maximum.length ? spec.maximum[i] : 1;
    action[i] = Math.min(hi, Math.max(lo, lo + random() * (hi - lo)));
  }
  return action;
}

/** A seeded generator of numbers in [0, 1) (mulberry32), for reproducible random actions. */
function seededRandom(seed) {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

/**
 * Opens a one-env session of `task`, runs one episode with random actions and closes it.
 * Returns { task, steps, return, terminated, truncated, truncationReason, info }.
 */
async function runEpisode(client, task, { seed, random, ...options } = {}) {
  const session = await client.openSession(task, { ...options, num_envs: 1, seed });
  const rng = random || (seed === undefined ? Math.random : seededRandom(Number(seed)));
  try {
    await client.reset(session.session_id);
    let total = 0;
    for (let steps = 1; ; steps++) {
      const [ts] = await client.step(session.session_id, randomAction(session.action_spec, rng));
      total += ts.reward;
      if (ts.terminated || ts.truncated) {
        return {
          task: session.task.name,
          steps,
          return: total,
          terminated: ts.terminated,
          truncated: ts.truncated,
          truncationReason: ts.truncation_reason,
          info: ts.info,
        };
      }
    }
  } finally {
    await client.closeSession(session.session_id);
  }
}

module.exports = {
  DEFAULT_ADDRESS,
  EnvClient,
  PROTO_FILE,
  PROTO_ROOT,
  RemoteError,
  loadService,
  randomAction,
  runEpisode,
  seededRandom,
};
