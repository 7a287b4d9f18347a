// Type declarations of @cp3er/env-client (src/index.js). Messages are plain objects with the
// proto's field names (snake_case); uint64 fields arrive as decimal strings, enums as their names.

import type { Metadata } from '@grpc/grpc-js';

/** A uint64 seed: a BigInt, a decimal string, or a Number up to Number.MAX_SAFE_INTEGER. */
export type Seed = bigint | string | number;

/** DTYPE_INT64: the integer actions of a Discrete / MultiDiscrete task (sent as `int_actions`). */
export type DType = 'DTYPE_INVALID' | 'DTYPE_UINT8' | 'DTYPE_FLOAT32' | 'DTYPE_INT64' | (string & {});

/**
 * Row-major actions [envs * action_dim]: Numbers for float32 action specs; safe integer Numbers
 * or BigInts (or an integer typed array) for int64 ones, whose every element lies in
 * [minimum[i], maximum[i]] (Discrete(n): a scalar in [0, n - 1]).
 */
export type Actions = ArrayLike<number> | ArrayLike<bigint> | ArrayLike<number | bigint>;
export type ObservationKind =
  | 'OBSERVATION_KIND_UNSPECIFIED'
  | 'OBSERVATION_KIND_PIXELS'
  | 'OBSERVATION_KIND_STATE'
  | 'OBSERVATION_KIND_PIXELS_AND_STATE';
export type RenderQuality = 'RENDER_QUALITY_UNSPECIFIED' | 'RENDER_QUALITY_SUITE' | 'RENDER_QUALITY_FAST';
export type StepType = 'STEP_TYPE_INVALID' | 'STEP_TYPE_FIRST' | 'STEP_TYPE_MID' | 'STEP_TYPE_LAST';

export interface TensorSpec {
  name: string;
  /** int64 dimensions, as decimal strings; [] for a scalar (a Discrete action). */
  shape: string[];
  dtype: DType;
  /** Inclusive bounds per element; integers for a DTYPE_INT64 action spec. */
  minimum: number[];
  maximum: number[];
  [field: string]: unknown;
}

export interface TaskInfo {
  name: string;
  suite: string;
  action: TensorSpec;
  state: TensorSpec;
  max_episode_env_steps: number;
  default_camera: string;
  info_keys: string[];
  [field: string]: unknown;
}

export interface OpenSessionOptions {
  num_envs?: number;
  seed?: Seed;
  frame_stack?: number;
  action_repeat?: number;
  image_size?: number;
  camera?: string;
  observations?: ObservationKind;
  /** One frame per observation on the wire, stacks rebuilt by the client (default true). */
  newest_frame_only?: boolean;
  /** Each reply one packed TimestepBatch, unpacked by the client into Timesteps (default true). */
  packed_timesteps?: boolean;
  /** How MuJoCo draws the frames: FAST has no shadows and no multisampling (the server's default when unset). */
  render_quality?: RenderQuality;
  [field: string]: unknown;
}

export interface OpenSessionResponse {
  session_id: string;
  num_envs: number;
  observation_specs: TensorSpec[];
  action_spec: TensorSpec;
  max_episode_steps: number;
  task: TaskInfo;
  frame_stack: number;
  action_repeat: number;
  image_size: number;
  camera: string;
  observations: ObservationKind;
  newest_frame_only: boolean;
  /** The replies carry `batch` (TimestepBatch); false from a server without the option. */
  packed_timesteps: boolean;
  /** The quality the frames are drawn with; UNSPECIFIED without pixels or from an older server. */
  render_quality: RenderQuality;
  [field: string]: unknown;
}

export interface Observation {
  /** uint8 [3 * frame_stack, H, W], channels first, oldest frame first. */
  pixels: Buffer;
  state: number[];
}

export interface Timestep {
  env_id: number;
  step_type: StepType;
  observation: Observation;
  reward: number;
  discount: number;
  terminated: boolean;
  truncated: boolean;
  info: Record<string, number>;
  /** Set on the step that ends an episode: the first observation of the next one. */
  reset_observation: Observation | null;
  episode_step: number;
  truncation_reason: string;
  [field: string]: unknown;
}

export interface EnvClientOptions {
  /** Milliseconds each call may take (default 60000). */
  timeoutMs?: number;
  /** Sent as `authorization: Bearer <token>`; default $CP3ER_ENV_TOKEN. */
  token?: string;
  /** TLS with the system's CAs. */
  tls?: boolean;
  /** TLS trusting this CA: PEM bytes, or the path of a PEM file. */
  rootCertificates?: Buffer | string;
}

/** A failed call: the gRPC status (`code`, `codeName`) and the server's message (`details`). */
export class RemoteError extends Error {
  readonly method: string;
  readonly code: number;
  readonly codeName: string;
  readonly details: string;
}

export class EnvClient {
  constructor(address?: string, options?: EnvClientOptions);
  readonly address: string;
  readonly timeoutMs: number;
  readonly metadata: Metadata;
  call(method: string, request: object, timeoutMs?: number): Promise<any>;
  listTasks(prefix?: string): Promise<TaskInfo[]>;
  openSession(task: string, options?: OpenSessionOptions): Promise<OpenSessionResponse>;
  reset(sessionId: string, options?: { envIds?: number[]; seeds?: Seed[] }): Promise<Timestep[]>;
  step(
    sessionId: string,
    actions: Actions,
    options?: { envIds?: number[] },
  ): Promise<Timestep[]>;
  stepStream(options?: { timeoutMs?: number }): StepStream;
  closeSession(sessionId: string): Promise<void>;
  close(): void;
}

/** One StepStream call; requests may be pipelined (answers come in order). */
export class StepStream {
  step(
    sessionId: string,
    actions: Actions,
    options?: { envIds?: number[] },
  ): Promise<Timestep[]>;
  /** Half-closes the stream and waits for the server to finish it. */
  end(): Promise<void>;
}

export interface EpisodeResult {
  task: string;
  steps: number;
  return: number;
  terminated: boolean;
  truncated: boolean;
  truncationReason: string;
  info: Record<string, number>;
}

export function runEpisode(
  client: EnvClient,
  task: string,
  options?: OpenSessionOptions & { random?: () => number; stream?: boolean },
): Promise<EpisodeResult>;
/** Uniform within the spec's bounds; uniform integers for a DTYPE_INT64 spec. */
export function randomAction(spec: TensorSpec, random?: () => number): number[];
/**
 * The StepRequest fields of `actions`: `{ actions }` (float32) or, when `integer` (default: an
 * integer typed array or BigInts), `{ int_actions }` as decimal strings. Throws a
 * TypeError/RangeError naming the index of a value that is not a safe integer or BigInt.
 */
export function encodeActions(
  actions: Actions,
  integer?: boolean,
): { actions: number[] } | { int_actions: string[] };
export function seededRandom(seed: number): () => number;
/** The seed env `envIndex` of a session opened with `seed` starts from (env.proto's env_seed). */
export function envSeed(seed: bigint | string | number, envIndex: bigint | string | number): bigint;
/** The decimal string of a uint64 seed; throws RangeError/TypeError naming `field`. */
export function toSeed(value: Seed, field?: string): string;
export function loadService(): any;

export const DEFAULT_ADDRESS: string;
export const PROTO_FILE: string;
export const PROTO_ROOT: string;
