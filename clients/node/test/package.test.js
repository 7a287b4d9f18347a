'use strict';
// The packed package: `npm pack` gives a tarball that carries the proto and the type
// declarations; installed into a temporary folder (outside the repository), it runs an episode
// over StepStream against a server with TLS (a test CA) and a token, with a BigInt seed.

const { after, before, describe, test } = require('node:test');
const assert = require('node:assert/strict');
const { execFile } = require('node:child_process');
const fs = require('node:fs');
const os = require('node:os');
const path = require('node:path');
const { promisify } = require('node:util');

const { startServer } = require('./server.js');

const run = promisify(execFile);
const PACKAGE = path.resolve(__dirname, '..');
const NPM = process.platform === 'win32' ? 'npm.cmd' : 'npm';

async function makeCertificates(dir) {
  // A CA and a leaf certificate for localhost signed by it.
  const f = (name) => path.join(dir, name);
  fs.writeFileSync(f('ext'), 'subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n');
  const commands = [
    ['req', '-x509', '-newkey', 'rsa:2048', '-nodes', '-days', '2', '-subj', '/CN=cp3er-test-ca', '-keyout', f('ca.key'), '-out', f('ca.pem')],
    ['req', '-newkey', 'rsa:2048', '-nodes', '-subj', '/CN=localhost', '-keyout', f('key.pem'), '-out', f('req.csr')],
    ['x509', '-req', '-in', f('req.csr'), '-CA', f('ca.pem'), '-CAkey', f('ca.key'), '-CAcreateserial', '-days', '2', '-out', f('cert.pem'), '-extfile', f('ext')],
  ];
  for (const args of commands) await run('openssl', args);
  return { ca: f('ca.pem'), cert: f('cert.pem'), key: f('key.pem') };
}

// What a user of the installed package writes (run with the temporary folder as its cwd).
const APP = `
const { EnvClient, runEpisode, PROTO_ROOT } = require('@cp3er/env-client');
const [address, ca] = process.argv.slice(2);
(async () => {
  const client = new EnvClient(address, { rootCertificates: ca, token: 's3cret', timeoutMs: 60000 });
  const options = { observations: 'OBSERVATION_KIND_STATE', action_repeat: 8 };
  const streamed = await runEpisode(client, 'dmc/cheetah_run', { ...options, seed: 7n, stream: true });
  const unary = await runEpisode(client, 'dmc/cheetah_run', { ...options, seed: '7' });
  // Seeds above 2^53: as a BigInt or a string they keep every bit; a Number has lost them.
  const first = async (seed) => {
    const session = await client.openSession('dmc/cheetah_run', { ...options, seed });
    const [ts] = await client.reset(session.session_id);
    await client.closeSession(session.session_id);
    return ts.observation.state;
  };
  const big = await first(2n ** 53n + 1n);
  const asString = await first('9007199254740993');
  const below = await first(2n ** 53n);
  const numberError = await first(2 ** 53 + 1).catch((e) => e.constructor.name + ': ' + e.message);
  const denied = new EnvClient(address, { rootCertificates: ca, token: 'wrong' });
  const error = await denied.listTasks().catch((e) => e);
  client.close();
  denied.close();
  console.log(JSON.stringify({
    module: require.resolve('@cp3er/env-client'), PROTO_ROOT, streamed, unary, big, asString,
    below, numberError, denied: error.codeName,
  }));
})().catch((e) => { console.error(e); process.exit(1); });
`;

describe('the packed package', { timeout: 600_000 }, () => {
  let dir;
  let server;
  let certificates;

  before(async () => {
    dir = fs.mkdtempSync(path.join(os.tmpdir(), 'cp3er-node-package-'));
    certificates = await makeCertificates(dir);
    fs.writeFileSync(path.join(dir, 'token'), 's3cret\n');
    server = await startServer([
      '--tls-cert', certificates.cert, '--tls-key', certificates.key,
      '--token-file', path.join(dir, 'token'),
    ]);
  });

  after(async () => {
    if (server) await server.stop();
    if (dir) fs.rmSync(dir, { recursive: true, force: true });
  });

  test('installs from its tarball and runs an episode over TLS with a token', async () => {
    const { stdout } = await run(NPM, ['pack', '--silent', '--pack-destination', dir], { cwd: PACKAGE });
    const tarball = path.join(dir, stdout.trim().split('\n').pop());
    assert.ok(fs.existsSync(tarball), stdout);
    // postpack removed the copy again: the checkout keeps loading the repository's proto.
    assert.ok(!fs.existsSync(path.join(PACKAGE, 'proto')));
    const { stdout: listing } = await run('tar', ['tzf', tarball]);
    const files = listing.split('\n');
    for (const file of ['package/proto/cp3er/env/v1/env.proto', 'package/src/index.js',
      'package/src/index.d.ts', 'package/bin/cp3er-env.js', 'package/package.json']) {
      assert.ok(files.includes(file), `${file} not in the tarball:\n${listing}`);
    }
    assert.ok(!files.some((f) => f.startsWith('package/test/')), listing);

    const app = path.join(dir, 'app');
    fs.mkdirSync(app);
    fs.writeFileSync(path.join(app, 'package.json'), '{"name": "app", "private": true}\n');
    await run(NPM, ['install', '--silent', '--no-audit', '--no-fund', '--prefer-offline', tarball], {
      cwd: app, timeout: 300_000,
    });
    const installed = path.join(app, 'node_modules', '@cp3er', 'env-client');
    const proto = path.join(installed, 'proto', 'cp3er', 'env', 'v1', 'env.proto');
    assert.equal(fs.readFileSync(proto, 'utf8'),
      fs.readFileSync(path.join(PACKAGE, '..', '..', 'proto', 'cp3er', 'env', 'v1', 'env.proto'), 'utf8'));
    fs.writeFileSync(path.join(app, 'episode.js'), APP);

    const env = { ...process.env };
    delete env.CP3ER_PROTO_PATH;
    delete env.CP3ER_ENV_TOKEN;
    delete env.NODE_PATH;
    const port = server.address.split(':').pop();
    const { stdout: out } = await run(process.execPath, ['episode.js', `localhost:${port}`, certificates.ca], {
      cwd: app, env, timeout: 300_000,
    });
    const result = JSON.parse(out);
    assert.ok(result.module.startsWith(installed), result.module);
    assert.equal(fs.realpathSync(result.PROTO_ROOT), fs.realpathSync(path.join(installed, 'proto')));
    assert.equal(result.streamed.steps, 125);
    assert.equal(result.streamed.truncationReason, 'time_limit');
    // StepStream and Step give the same episode (same seed, same seeded actions).
    assert.deepEqual(result.unary, result.streamed);
    assert.deepEqual(result.big, result.asString);
    assert.notDeepEqual(result.big, result.below);
    assert.match(result.numberError, /^RangeError: seed 9007199254740992 is above Number.MAX_SAFE_INTEGER/);
    assert.equal(result.denied, 'UNAUTHENTICATED');

    // The installed CLI, with the CA, the token, the largest uint64 seed and StepStream.
    const { stdout: line } = await run(path.join(app, 'node_modules', '.bin', 'cp3er-env'), [
      'episode', 'dmc/cheetah_run', '--address', `localhost:${port}`, '--tls-ca', certificates.ca,
      '--token', 's3cret', '--observations', 'state', '--action-repeat', '8',
      '--seed', '18446744073709551615', '--stream',
    ], { cwd: app, env, timeout: 300_000 });
    assert.match(line, /^dmc\/cheetah_run: return \d+\.\d{3} over 125 steps \(truncated: time_limit\)\n$/);
  });

  test('the type declarations cover the exports', () => {
    const declared = fs.readFileSync(path.join(PACKAGE, 'src', 'index.d.ts'), 'utf8');
    const exported = Object.keys(require('../src/index.js'));
    for (const name of exported) {
      assert.match(declared, new RegExp(`export (declare )?(class|function|const|type|interface) ${name}\\b`), name);
    }
  });
});
