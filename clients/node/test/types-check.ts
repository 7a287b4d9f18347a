// Compiled (not run) by test/types.test.js with `tsc --noEmit --strict`: uses of the API that
// must type-check, and misuses that must not (each `@ts-expect-error` fails the compile if the
// line below it is accepted).
import {
  EnvClient,
  RemoteError,
  encodeActions,
  runEpisode,
  toSeed,
  type EpisodeResult,
  type OpenSessionResponse,
  type Timestep,
} from '../src/index';

async function use(): Promise<number> {
  const client = new EnvClient('localhost:50051', { rootCertificates: 'ca.pem', token: 't', timeoutMs: 1000 });
  const session: OpenSessionResponse = await client.openSession('dmc/cheetah_run', {
    seed: 18446744073709551615n,
    observations: 'OBSERVATION_KIND_STATE',
  });
  const first: Timestep[] = await client.reset(session.session_id, { seeds: ['1', 2n, 3] });
  const stream = client.stepStream({ timeoutMs: 500 });
  const [ts] = await stream.step(session.session_id, new Float32Array(6));
  // Integer actions (a Discrete / MultiDiscrete task): Numbers, BigInts or integer arrays.
  const isInt: boolean = session.action_spec.dtype === 'DTYPE_INT64';
  await client.step(session.session_id, [1n, 2n], { envIds: [0, 1] });
  await client.step(session.session_id, new Int32Array([0, 1]));
  const wire = encodeActions([1, 2], isInt);
  // @ts-expect-error: actions are numbers or BigInts, not strings
  await client.step(session.session_id, ['1']);
  await stream.end();
  const kind: 'STEP_TYPE_FIRST' | 'STEP_TYPE_MID' | 'STEP_TYPE_LAST' | 'STEP_TYPE_INVALID' = ts.step_type;
  const pixels: Buffer = first[0].observation.pixels;
  const result: EpisodeResult = await runEpisode(client, 'dmc/cheetah_run', { seed: 1n, stream: true });
  const seed: string = toSeed(5n);
  try {
    await client.listTasks('dmc/');
  } catch (e) {
    if (e instanceof RemoteError) return e.code + e.codeName.length + e.details.length;
  }
  // @ts-expect-error: an object is not a seed
  await client.openSession('dmc/cheetah_run', { seed: { value: 1 } });
  // @ts-expect-error: observations is the enum's name
  await client.openSession('dmc/cheetah_run', { observations: 'pixels' });
  // @ts-expect-error: the session id is a string
  await client.step(42, [0]);
  // @ts-expect-error: timeoutMs is a number
  new EnvClient('localhost:1', { timeoutMs: '5' });
  client.close();
  return result.steps + pixels.length + seed.length + kind.length + Object.keys(wire).length;
}

void use;
