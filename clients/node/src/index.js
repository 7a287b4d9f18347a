'use strict';
// A Node.js client for cp3er.env.v1.EnvService: loads the proto with @grpc/proto-loader (field
// names as in the proto, snake_case), gives every call a deadline, speaks TLS (a CA) and the
// server's token, steps over StepStream, takes uint64 seeds as BigInt or strings, and turns
// failed calls into RemoteError carrying the server's status code and message.
//
// The proto is the package's own copy (`proto/`, put in the tarball by `npm pack`), else the
// repository's `proto/` (a source checkout), else $CP3ER_PROTO_PATH when set.

const fs = require('node:fs');
const path = require('node:path');
const grpc = require('@grpc/grpc-js');
const protoLoader = require('@grpc/proto-loader');

const PROTO_FILE = 'cp3er/env/v1/env.proto';
const BUNDLED_PROTO_ROOT = path.resolve(__dirname, '..', 'proto');
const REPO_PROTO_ROOT = path.resolve(__dirname, '..', '..', '..', 'proto');

function findProtoRoot() {
  if (process.env.CP3ER_PROTO_PATH) return process.env.CP3ER_PROTO_PATH;
  for (const root of [BUNDLED_PROTO_ROOT, REPO_PROTO_ROOT]) {
    if (fs.existsSync(path.join(root, PROTO_FILE))) return root;
  }
  throw new Error(
    `@cp3er/env-client: ${PROTO_FILE} not found in ${BUNDLED_PROTO_ROOT} (an installed package) ` +
      `or ${REPO_PROTO_ROOT} (the repository); set CP3ER_PROTO_PATH to a folder holding it`,
  );
}

const PROTO_ROOT = findProtoRoot();
const DEFAULT_ADDRESS = process.env.CP3ER_ENV_ADDRESS || '127.0.0.1:50051';
const DEFAULT_TIMEOUT_MS = 60_000;
// gRPC's default receive limit (4 MiB) is smaller than one 64-env batch of 84x84 pixels.
const MAX_MESSAGE_BYTES = 512 * 1024 * 1024;
const UINT64_MAX = (1n << 64n) - 1n;

/**
 * A uint64 seed as the decimal string the wire takes: a BigInt, a string of decimal digits, or
 * a safe integer Number (larger Numbers have already lost digits, so they are refused).
 */
function toSeed(value, field = 'seed') {
  let big;
  if (typeof value === 'bigint') big = value;
  else if (typeof value === 'string' && /^[0-9]+$/.test(value)) big = BigInt(value);
  else if (typeof value === 'number' && Number.isSafeInteger(value)) big = BigInt(value);
  else if (typeof value === 'number' && Number.isInteger(value)) {
    throw new RangeError(
      `${field} ${value} is above Number.MAX_SAFE_INTEGER (2^53 - 1) and has lost precision; ` +
        'pass it as a BigInt or a decimal string',
    );
  } else {
    throw new TypeError(
      `${field} must be a BigInt, a decimal string or a safe integer Number, got ${typeof value} ${String(value)}`,
    );
  }
  if (big < 0n || big > UINT64_MAX) {
    throw new RangeError(`${field} must be in [0, 2^64 - 1], got ${big}`);
  }
  return big.toString();
}

const INT_ARRAYS = [Int8Array, Int16Array, Int32Array, Uint8Array, Uint8ClampedArray, Uint16Array,
  Uint32Array, BigInt64Array, BigUint64Array];
const INT64_MIN = -(1n << 63n);
const INT64_MAX = (1n << 63n) - 1n;

/**
 * The StepRequest fields of row-major actions: `{ actions }` (float32) for a float32 action
 * spec, `{ int_actions }` (int64, as decimal strings) for an int64 one (Discrete /
 * MultiDiscrete tasks). `integer` says which; when it is not known (a session this client did
 * not open), integer typed arrays (Int32Array, BigInt64Array, ...) and BigInts are taken as
 * integer actions. An integer action must be a BigInt or a safe integer Number; anything else
 * throws a TypeError/RangeError naming its index (nothing is sent).
 */
function encodeActions(actions, integer) {
  const values = Array.from(actions);
  const isInt = integer ?? (INT_ARRAYS.some((T) => actions instanceof T) || values.some((v) => typeof v === 'bigint'));
  if (!isInt) return { actions: values.map(Number) };
  return {
    int_actions: values.map((v, i) => {
      let big;
      if (typeof v === 'bigint') big = v;
      else if (typeof v === 'number' && Number.isSafeInteger(v)) big = BigInt(v);
      else {
        throw new (typeof v === 'number' ? RangeError : TypeError)(
          `actions[${i}] = ${String(v)} is not an integer; this task has integer actions ` +
            '(DTYPE_INT64): pass safe integer Numbers or BigInts',
        );
      }
      if (big < INT64_MIN || big > INT64_MAX) {
        throw new RangeError(`actions[${i}] = ${big} is outside int64`);
      }
      return big.toString();
    }),
  };
}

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
  /**
   * @param {string} address host:port
   * @param {object} options timeoutMs (per call), token (default $CP3ER_ENV_TOKEN; sent as
   *   `authorization: Bearer <token>`), tls (true for TLS with the system's CAs),
   *   rootCertificates (a PEM Buffer, or a file path: TLS trusting that CA)
   */
  constructor(address = DEFAULT_ADDRESS, options = {}) {
    const { timeoutMs = DEFAULT_TIMEOUT_MS, token, tls = false, rootCertificates } = options;
    if (!(Number.isFinite(timeoutMs) && timeoutMs > 0)) {
      throw new RangeError(`timeoutMs must be a positive number, got ${timeoutMs}`);
    }
    const Service = loadService();
    this.address = address;
    this.timeoutMs = timeoutMs;
    const secret = token !== undefined ? token : process.env.CP3ER_ENV_TOKEN || '';
    this.metadata = new grpc.Metadata();
    if (secret) this.metadata.set('authorization', `Bearer ${secret}`);
    let credentials;
    if (tls || rootCertificates !== undefined) {
      let pem = rootCertificates;
      if (typeof pem === 'string') pem = fs.readFileSync(pem);
      credentials = grpc.credentials.createSsl(pem || null);
    } else {
      credentials = grpc.credentials.createInsecure();
    }
    // session id -> whether its action spec is int64 (sessions opened by this client).
    this.integerActions = new Map();
    // session id -> FrameStacks, for the sessions opened in newest-frame mode.
    this.stacks = new Map();
    // session id -> BatchLayout, for the sessions whose replies are packed (TimestepBatch).
    this.packed = new Map();
    this.stub = new Service(address, credentials, {
      'grpc.max_receive_message_length': MAX_MESSAGE_BYTES,
      'grpc.max_send_message_length': MAX_MESSAGE_BYTES,
    });
  }

  call(method, request, timeoutMs = this.timeoutMs) {
    return new Promise((resolve, reject) => {
      const deadline = new Date(Date.now() + timeoutMs);
      this.stub[method](request, this.metadata, { deadline }, (error, response) => {
        if (error) reject(new RemoteError(method, error));
        else resolve(response);
      });
    });
  }

  /** TaskInfo objects of the tasks whose names start with `prefix`. */
  async listTasks(prefix = '') {
    return (await this.call('ListTasks', { prefix })).tasks;
  }

  /**
   * Opens a session; options are the OpenSessionRequest fields (0 or '' for the default).
   * `seed`: a BigInt, a decimal string or a safe integer (uint64). `newest_frame_only` defaults
   * to true: the server sends one frame per observation and this client rebuilds the stacks,
   * so timesteps carry whole stacks either way (a third of the bytes at frame_stack 3).
   * `packed_timesteps` defaults to true: each reply is one TimestepBatch (one pixel buffer,
   * packed arrays), unpacked here into the same Timestep objects (a server without the option
   * sends Timestep messages; `response.packed_timesteps` says which).
   */
  async openSession(task, options = {}) {
    const request = { task, newest_frame_only: true, packed_timesteps: true, ...options };
    if (request.seed === undefined || request.seed === null) delete request.seed;
    else request.seed = toSeed(request.seed);
    const response = await this.call('OpenSession', request);
    this.integerActions.set(response.session_id, response.action_spec.dtype === 'DTYPE_INT64');
    if (response.newest_frame_only) this.stacks.set(response.session_id, new FrameStacks(response));
    if (response.packed_timesteps) this.packed.set(response.session_id, new BatchLayout(response));
    return response;
  }

  /**
   * The timesteps of a Step or Reset reply: its batch unpacked (a packed session) or its
   * timesteps, with whole stacks (rebuilt for a newest-frame session).
   */
  stacked(sessionId, response) {
    const layout = this.packed.get(sessionId);
    let timesteps = response.timesteps;
    if (layout) {
      if (!response.batch) throw new Error('a packed session\'s reply has no TimestepBatch');
      timesteps = layout.unpack(response.batch);
    }
    const stacks = this.stacks.get(sessionId);
    if (stacks) for (const ts of timesteps) stacks.take(ts);
    return timesteps;
  }

  /** Resets the envs (all when `envIds` is empty), with one seed each (BigInt/string) or none. */
  async reset(sessionId, { envIds = [], seeds = [] } = {}) {
    const request = {
      session_id: sessionId,
      env_ids: envIds,
      seeds: seeds.map((seed, i) => toSeed(seed, `seeds[${i}]`)),
    };
    return this.stacked(sessionId, await this.call('Reset', request));
  }

  /**
   * Steps the envs (all when `envIds` is empty) with row-major actions [envs * action_dim]:
   * Numbers for float32 actions; safe integer Numbers or BigInts for the int64 actions of a
   * Discrete / MultiDiscrete task (sent as `int_actions`, see encodeActions).
   */
  async step(sessionId, actions, { envIds = [] } = {}) {
    const encoded = encodeActions(actions, this.integerActions.get(sessionId));
    const request = { session_id: sessionId, env_ids: envIds, ...encoded };
    return this.stacked(sessionId, await this.call('Step', request));
  }

  /** A StepStream: `await stream.step(sessionId, actions)` per step, `await stream.end()`. */
  stepStream(options = {}) {
    return new StepStream(this, options);
  }

  async closeSession(sessionId) {
    await this.call('CloseSession', { session_id: sessionId });
    this.integerActions.delete(sessionId);
    this.stacks.delete(sessionId);
    this.packed.delete(sessionId);
  }

  close() {
    this.stub.close();
  }
}

/**
 * The stacks of a newest-frame session's envs, rebuilt by the rule of env.proto's
 * Observation.pixels: whole-stack bytes replace the stack; one frame starts a new stack (FIRST
 * observations, reset observations) or is shifted in (MID, LAST).
 */
class FrameStacks {
  constructor(session) {
    const spec = session.observation_specs.find((s) => s.name === 'pixels');
    this.k = Math.max(session.frame_stack, 1);
    this.size = spec ? spec.shape.reduce((a, d) => a * Number(d), 1) : 0;
    this.frame = this.size / this.k;
    this.envs = new Map();
  }

  rebuild(env, obs, newEpisode) {
    if (!obs || !this.size) return;
    const px = obs.pixels;
    let stack;
    if (px.length === this.size) stack = px;
    else if (px.length !== this.frame) throw new Error(`env ${env}: pixels of ${px.length} bytes, expected ${this.size} or ${this.frame}`);
    else if (newEpisode) stack = Buffer.concat(new Array(this.k).fill(px));
    else {
      const old = this.envs.get(env);
      if (!old) throw new Error(`env ${env}: one frame before the env's first observation`);
      stack = Buffer.concat([old.subarray(this.frame), px]);
    }
    this.envs.set(env, stack);
    obs.pixels = stack;
  }

  take(ts) {
    this.rebuild(ts.env_id, ts.observation, ts.step_type === 'STEP_TYPE_FIRST');
    if (ts.reset_observation) this.rebuild(ts.env_id, ts.reset_observation, true);
  }
}

const STEP_TYPES = ['STEP_TYPE_INVALID', 'STEP_TYPE_FIRST', 'STEP_TYPE_MID', 'STEP_TYPE_LAST'];

/**
 * What a packed session's TimestepBatch holds per env (env.proto): `unpack` gives the Timestep
 * objects its unpacked replies would (the same fields and values), or throws naming the field
 * whose length breaks the layout.
 */
class BatchLayout {
  constructor(session) {
    const size = (name) => {
      const spec = session.observation_specs.find((s) => s.name === name);
      return spec ? spec.shape.reduce((a, d) => a * Number(d), 1) : null;
    };
    this.stack = size('pixels') || 0;
    this.frame = this.stack / Math.max(session.frame_stack, 1);
    this.reset = session.newest_frame_only ? this.frame : this.stack;
    const dim = size('state');
    this.hasState = dim !== null;
    this.dim = dim || 0;
  }

  unpack(b) {
    const n = b.env_ids.length;
    for (const name of ['step_types', 'rewards', 'discounts', 'flags', 'episode_steps']) {
      if (b[name].length !== n) throw new Error(`TimestepBatch.${name}: ${b[name].length} entries for ${n} envs`);
    }
    let m = 0;
    for (const f of b.flags) if (f & 4) m++;
    const d = this.dim;
    if (this.hasState && (b.states.length !== n * d || b.reset_states.length !== m * d)) {
      throw new Error(`TimestepBatch.states / reset_states: ${b.states.length} / ${b.reset_states.length} values, expected ${n} / ${m} x ${d}`);
    }
    if (b.reset_pixels.length !== m * this.reset) {
      throw new Error(`TimestepBatch.reset_pixels: ${b.reset_pixels.length} bytes for ${m} reset observations of ${this.reset}`);
    }
    const keys = b.info_keys;
    if (b.infos.length !== n * keys.length) {
      throw new Error(`TimestepBatch.infos: ${b.infos.length} values, expected ${n} x ${keys.length}`);
    }
    const reasons = b.truncation_reasons || {};
    const out = new Array(n);
    let px = 0;
    let r = 0;
    for (let k = 0; k < n; k++) {
      const f = b.flags[k];
      const len = this.stack ? (f & 8 ? this.stack : this.frame) : 0;
      if (px + len > b.pixels.length) throw new Error(`TimestepBatch.pixels: ${b.pixels.length} bytes end inside env ${k}'s observation`);
      const observation = {
        pixels: b.pixels.subarray(px, px + len),
        state: this.hasState ? b.states.slice(k * d, (k + 1) * d) : [],
      };
      px += len;
      let resetObservation = null;
      if (f & 4) {
        resetObservation = {
          pixels: b.reset_pixels.subarray(r * this.reset, (r + 1) * this.reset),
          state: this.hasState ? b.reset_states.slice(r * d, (r + 1) * d) : [],
        };
        r++;
      }
      const info = {};
      for (let j = 0; j < keys.length; j++) {
        const v = b.infos[k * keys.length + j];
        if (!Number.isNaN(v)) info[keys[j]] = v;
      }
      const envId = b.env_ids[k];
      out[k] = {
        env_id: envId,
        step_type: STEP_TYPES[b.step_types[k]] || b.step_types[k],
        observation,
        reward: b.rewards[k],
        discount: b.discounts[k],
        terminated: (f & 1) !== 0,
        truncated: (f & 2) !== 0,
        info,
        reset_observation: resetObservation,
        episode_step: b.episode_steps[k],
        truncation_reason: reasons[envId] || '',
      };
    }
    if (px !== b.pixels.length) throw new Error(`TimestepBatch.pixels: ${b.pixels.length} bytes, the observations take ${px}`);
    return out;
  }
}

/**
 * One `StepStream` call: each `step()` sends a StepRequest and resolves with its timesteps (the
 * server answers every request, in order, so several may be in flight). A failed request ends
 * the stream: it and every later one reject with a RemoteError (the session stays open). Each
 * step has `timeoutMs` (default: the client's); past it the stream is cancelled. `end()`
 * half-closes the stream and resolves once the server has finished it.
 */
class StepStream {
  constructor(client, { timeoutMs = client.timeoutMs } = {}) {
    this.timeoutMs = timeoutMs;
    this.client = client;
    this.pending = [];
    this.error = null;
    this.call = client.stub.StepStream(client.metadata);
    this.done = new Promise((resolve) => {
      this.call.on('status', resolve);
    });
    this.call.on('data', (response) => {
      const next = this.pending.shift();
      if (next) {
        clearTimeout(next.timer);
        next.resolve(response);
      }
    });
    this.call.on('error', (error) => this.fail(new RemoteError('StepStream', error)));
    this.call.on('end', () => {
      if (this.pending.length) {
        this.fail(new RemoteError('StepStream', { code: grpc.status.INTERNAL, details: 'the stream ended with requests unanswered' }));
      }
    });
  }

  fail(error) {
    if (!this.error) this.error = error;
    for (const p of this.pending.splice(0)) {
      clearTimeout(p.timer);
      p.reject(this.error);
    }
  }

  step(sessionId, actions, { envIds = [] } = {}) {
    if (this.error) return Promise.reject(this.error);
    let encoded;
    try {
      encoded = encodeActions(actions, this.client.integerActions.get(sessionId));
    } catch (error) {
      return Promise.reject(error);
    }
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => {
        this.fail(new RemoteError('StepStream', { code: grpc.status.DEADLINE_EXCEEDED, details: `no answer in ${this.timeoutMs} ms` }));
        this.call.cancel();
      }, this.timeoutMs);
      this.pending.push({
        resolve: (response) => {
          try {
            resolve(this.client.stacked(sessionId, response));
          } catch (error) {
            reject(error);
          }
        },
        reject,
        timer,
      });
      this.call.write({ session_id: sessionId, env_ids: envIds, ...encoded });
    });
  }

  async end() {
    this.call.end();
    await this.done;
  }
}

/**
 * A uniform random action within the spec's bounds ([-1, 1] where a bound is missing); for an
 * int64 spec (Discrete / MultiDiscrete), uniform integers of [minimum, maximum].
 */
function randomAction(spec, random = Math.random) {
  const size = spec.shape.reduce((a, d) => a * Number(d), 1);
  const integer = spec.dtype === 'DTYPE_INT64';
  const action = new Array(size);
  for (let i = 0; i < size; i++) {
    const lo = spec.minimum.length ? spec.minimum[i] : -1;
    const hi = spec.maximum.length ? spec.maximum[i] : 1;
    action[i] = integer
      ? Math.min(hi, lo + Math.floor(random() * (hi - lo + 1)))
      : Math.min(hi, Math.max(lo, lo + random() * (hi - lo)));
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
async function runEpisode(client, task, { seed, random, stream = false, ...options } = {}) {
  const session = await client.openSession(task, { ...options, num_envs: 1, seed });
  // The action generator's seed: the low 32 bits of the session seed.
  const rng = random || (seed === undefined ? Math.random : seededRandom(Number(BigInt(toSeed(seed)) & 0xffffffffn)));
  const steps = stream ? client.stepStream() : null;
  const step = (actions) => (steps ? steps.step(session.session_id, actions) : client.step(session.session_id, actions));
  try {
    await client.reset(session.session_id);
    let total = 0;
    for (let n = 1; ; n++) {
      const [ts] = await step(randomAction(session.action_spec, rng));
      total += ts.reward;
      if (ts.terminated || ts.truncated) {
        return {
          task: session.task.name,
          steps: n,
          return: total,
          terminated: ts.terminated,
          truncated: ts.truncated,
          truncationReason: ts.truncation_reason,
          info: ts.info,
        };
      }
    }
  } finally {
    if (steps) await steps.end();
    await client.closeSession(session.session_id);
  }
}

const MASK64 = (1n << 64n) - 1n;

/** One SplitMix64 step on a BigInt: the output for state `z` (env.proto's mix). */
function splitmix64(z) {
  z = (z + 0x9e3779b97f4a7c15n) & MASK64;
  z = ((z ^ (z >> 30n)) * 0xbf58476d1ce4e5b9n) & MASK64;
  z = ((z ^ (z >> 27n)) * 0x94d049bb133111ebn) & MASK64;
  return z ^ (z >> 31n);
}

/**
 * The seed env `envIndex` of a session opened with `seed` starts from (env.proto,
 * OpenSessionRequest.seed): mix(mix(0x63703365725F7365 ^ mix(seed)) ^ mix(i)), as a BigInt.
 * The server and the Rust agent compute the same (proto/testdata/env_seed_vectors.csv).
 */
function envSeed(seed, envIndex) {
  let h = 0x63703365725f7365n;
  for (const part of [BigInt(toSeed(seed)), BigInt(toSeed(envIndex, 'envIndex'))]) {
    h = splitmix64(h ^ splitmix64(part));
  }
  return h;
}

module.exports = {
  DEFAULT_ADDRESS,
  EnvClient,
  PROTO_FILE,
  PROTO_ROOT,
  RemoteError,
  StepStream,
  encodeActions,
  envSeed,
  loadService,
  randomAction,
  runEpisode,
  seededRandom,
  toSeed,
};
