"""The data path against a real server: determinism, frame stacking, action repeat, autoreset,
Meta-World success and image isolation, physics failures, concurrency, idle timeout, SIGTERM."""

from __future__ import annotations

import signal
import threading
import time

import grpc
import numpy as np
import pytest
from envserver_testlib import SMALL, ServerProcess, code_of, open_session, pb2, record

from cp3er_env_server.session import env_seed

STATE = pb2.OBSERVATION_KIND_STATE
BOTH = pb2.OBSERVATION_KIND_PIXELS_AND_STATE


def actions_for(seed: int, steps: int, n: int, dim: int, low=-1.0, high=1.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(low, high, (steps, n, dim)).astype(np.float32)


def run(stub, task, steps, seed=3, num_envs=2, acts=None, reset_seeds=(), **kw):
    """Opens, resets and steps a session; returns (reset timesteps, list of step timesteps)."""
    s = open_session(stub, task, num_envs=num_envs, seed=seed, **kw)
    dim = s.action_spec.shape[0]
    first = list(stub.Reset(pb2.ResetRequest(session_id=s.session_id,
                                             seeds=reset_seeds)).timesteps)
    out = []
    for a in acts if acts is not None else actions_for(seed, steps, num_envs, dim):
        out.append(list(stub.Step(pb2.StepRequest(session_id=s.session_id,
                                                  actions=a.ravel())).timesteps))
    stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id))
    return first, out


def flat(result) -> list:
    """All timesteps of a `run` result, reset first."""
    first, steps = result
    return first + [ts for step in steps for ts in step]


def pixels(obs, stack, size=SMALL) -> np.ndarray:
    return np.frombuffer(obs.pixels, dtype=np.uint8).reshape(3 * stack, size, size)


def test_determinism_across_processes(server):
    other = ServerProcess()
    try:
        for task in ("dmc/cheetah_run", "metaworld/hammer-v3"):
            a = run(server.stub(), task, 4, observations=BOTH)
            b = run(other.stub(), task, 4, observations=BOTH)
            fa, fb = flat(a), flat(b)
            assert len(fa) == len(fb) == 10
            for x, y in zip(fa, fb, strict=True):
                assert x.observation.pixels == y.observation.pixels
                assert len(x.observation.pixels) == 9 * SMALL * SMALL
                assert list(x.observation.state) == list(y.observation.state)
                assert x.reward == y.reward
            # the two envs of a session are seeded differently (env_seed(seed, i))
            assert fa[0].observation.state != fa[1].observation.state
    finally:
        assert other.stop() == 0


def test_frame_stacking(stub):
    k = 4
    first, steps = run(stub, "dmc/walker_walk", 5, num_envs=1, frame_stack=k)
    prev = pixels(first[0].observation, k)
    for i in range(1, k):  # at a reset: the first frame repeated
        assert np.array_equal(prev[3 * i: 3 * i + 3], prev[:3])
    for (ts,) in steps:
        cur = pixels(ts.observation, k)
        assert np.array_equal(cur[:-3], prev[3:])  # shifted by one frame, oldest first
        assert not np.array_equal(cur[-3:], prev[-3:])  # and a new frame at the end
        prev = cur


def test_action_repeat_matches_in_process_dm_control(stub):
    from dm_control import suite

    seed, repeat, steps = 11, 3, 6
    s = open_session(stub, "dmc/cheetah_run", num_envs=2, seed=seed, action_repeat=repeat,
                     observations=STATE)
    first = stub.Reset(pb2.ResetRequest(session_id=s.session_id)).timesteps
    acts = actions_for(seed, steps, 2, 6)
    remote = [stub.Step(pb2.StepRequest(session_id=s.session_id, actions=a.ravel())).timesteps
              for a in acts]
    for i in range(2):
        env = suite.load("cheetah", "run", task_kwargs={
            "random": np.random.RandomState(np.random.MT19937(env_seed(seed, i)))})
        ts = env.reset()
        flat = np.concatenate([np.asarray(v, np.float32).ravel() for v in ts.observation.values()])
        assert np.array_equal(flat, np.asarray(first[i].observation.state, np.float32))
        for k in range(steps):
            total = 0.0
            for _ in range(repeat):
                ts = env.step(acts[k, i])
                total += ts.reward
            assert remote[k][i].reward == np.float32(total)
            assert remote[k][i].episode_step == k + 1
            flat = np.concatenate(
                [np.asarray(v, np.float32).ravel() for v in ts.observation.values()])
            assert np.array_equal(flat, np.asarray(remote[k][i].observation.state, np.float32))


def test_gymnasium_rewards_match_in_process(stub):
    import gymnasium as gym

    seed = 5
    s = open_session(stub, "gym/Hopper-v5", num_envs=1, seed=seed, action_repeat=2,
                     observations=BOTH)
    assert s.action_spec.shape == [3] and s.task.max_episode_env_steps == 1000
    first = stub.Reset(pb2.ResetRequest(session_id=s.session_id)).timesteps[0]
    assert len(first.observation.pixels) == 9 * SMALL * SMALL
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=env_seed(seed, 0))
    assert np.array_equal(np.asarray(obs, np.float32), np.asarray(first.observation.state))
    for a in actions_for(seed, 4, 1, 3):
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=a.ravel())).timesteps[0]
        total = 0.0
        for _ in range(2):
            obs, r, term, _trunc, _ = env.step(a[0])
            total += r
            if term:
                break
        assert ts.reward == np.float32(total)
        assert ts.terminated == term
        if ts.step_type == pb2.STEP_TYPE_LAST:
            break


def test_metaworld_success_reported(stub):
    from metaworld.policies import ENV_POLICY_MAP

    s = open_session(stub, "metaworld/reach-v3", seed=2, action_repeat=1, observations=STATE)
    assert "success" in s.task.info_keys and s.max_episode_steps == 500
    assert s.task.default_camera == "corner2"
    ts = stub.Reset(pb2.ResetRequest(session_id=s.session_id)).timesteps[0]
    policy = ENV_POLICY_MAP["reach-v3"]()
    successes = []
    for _ in range(120):
        a = np.clip(policy.get_action(np.asarray(ts.observation.state, np.float64)), -1, 1)
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=a)).timesteps[0]
        assert "success" in ts.info
        successes.append(ts.info["success"])
        if ts.info["success"] == 1.0:
            break
    assert successes[0] == 0.0 and successes[-1] == 1.0


def test_metaworld_episode_length_and_autoreset(stub):
    s = open_session(stub, "metaworld/reach-v3", seed=2, action_repeat=16, observations=STATE)
    assert s.max_episode_steps == 32  # ceil(500 / 16)
    stub.Reset(pb2.ResetRequest(session_id=s.session_id))
    for k in range(32):
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * 4)).timesteps[0]
        if k < 31:
            assert ts.step_type == pb2.STEP_TYPE_MID
    assert ts.step_type == pb2.STEP_TYPE_LAST and ts.truncated and not ts.terminated
    assert ts.truncation_reason == "time_limit" and ts.discount == 1.0
    assert len(ts.reset_observation.state) == 39
    assert list(ts.reset_observation.state) != list(ts.observation.state)


def test_autoreset_delivers_final_and_reset_observation(stub):
    repeat, k = 16, 3
    s = open_session(stub, "dmc/cartpole_balance", seed=4, action_repeat=repeat,
                     observations=BOTH)
    assert s.max_episode_steps == 63  # ceil(1000 / 16)
    first = stub.Reset(pb2.ResetRequest(session_id=s.session_id)).timesteps[0]
    prev = first
    for n in range(1, 64):
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0])).timesteps[0]
        assert ts.episode_step == n
        if n < 63:
            assert ts.step_type == pb2.STEP_TYPE_MID and not ts.HasField("reset_observation")
            prev = ts
    assert ts.step_type == pb2.STEP_TYPE_LAST and ts.truncated and not ts.terminated
    assert ts.truncation_reason == "time_limit"
    final = pixels(ts.observation, k)
    assert np.array_equal(final[:-3], pixels(prev.observation, k)[3:])  # still the old episode
    reset = pixels(ts.reset_observation, k)
    assert np.array_equal(reset[:3], reset[3:6]) and np.array_equal(reset[:3], reset[6:])
    assert list(ts.reset_observation.state) != list(ts.observation.state)
    # the new episode's first obs is a fresh draw from env 0's seed stream, not the first seed
    assert list(ts.reset_observation.state) != list(first.observation.state)
    nxt = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0])).timesteps[0]
    assert nxt.step_type == pb2.STEP_TYPE_MID and nxt.episode_step == 1
    assert np.array_equal(pixels(nxt.observation, k)[:-3], reset[3:])


def test_seeded_reset_restarts_the_stream(stub):
    a = open_session(stub, "dmc/cheetah_run", num_envs=2, seed=100, observations=STATE)
    b = open_session(stub, "dmc/cheetah_run", num_envs=1, seed=0, observations=STATE)
    ra = stub.Reset(pb2.ResetRequest(session_id=a.session_id)).timesteps
    rb = stub.Reset(pb2.ResetRequest(session_id=b.session_id,
                                     seeds=[env_seed(100, 1)])).timesteps
    assert list(ra[1].observation.state) == list(rb[0].observation.state)
    again = stub.Reset(pb2.ResetRequest(session_id=a.session_id, env_ids=[1])).timesteps
    assert again[0].env_id == 1
    assert list(again[0].observation.state) != list(ra[1].observation.state)


def test_metaworld_envs_do_not_corrupt_each_others_images(stub):
    """Meta-World issue 448: several envs rendering in one process. Each env of a 3-env session,
    in two such sessions stepped at once, must give exactly the images it gives alone."""
    task, seed, n, steps = "metaworld/hammer-v3", 20, 3, 1
    acts = actions_for(seed, steps, n, 4)
    alone = [flat(run(stub, task, steps, num_envs=1, acts=acts[:, i:i + 1],
                      reset_seeds=[env_seed(seed, i)])) for i in range(n)]
    results = {}

    def many(key):
        results[key] = flat(run(stub, task, steps, seed=seed, num_envs=n, acts=acts))

    threads = [threading.Thread(target=many, args=(k,)) for k in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for key in ("a", "b"):
        got = results[key]
        assert len(got) == n * (steps + 1)
        for k, ts in enumerate(got):
            solo = alone[ts.env_id][k // n]
            assert ts.observation.pixels == solo.observation.pixels, (key, k)
    assert results["a"][0].observation.pixels != results["a"][1].observation.pixels


def test_physics_failure_truncates_one_env(stub):
    s = open_session(stub, "test/unstable", num_envs=2, seed=0, action_repeat=1,
                     observations=BOTH)
    stub.Reset(pb2.ResetRequest(session_id=s.session_id, seeds=[0, 1]))
    for _ in range(4):
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0, 0.0])).timesteps
        assert [t.step_type for t in ts] == [pb2.STEP_TYPE_MID] * 2
    # env 1 (odd seed) blows up at its 5th env step; env 0 (even seed) goes on
    ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0, 0.0])).timesteps
    assert ts[1].step_type == pb2.STEP_TYPE_LAST and ts[1].truncated and not ts[1].terminated
    assert ts[1].truncation_reason.startswith("physics:")
    assert ts[1].HasField("reset_observation")
    assert ts[0].step_type == pb2.STEP_TYPE_MID and ts[0].truncation_reason == ""
    assert all(np.isfinite(ts[1].observation.state))
    ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0, 0.0])).timesteps
    assert ts[1].step_type == pb2.STEP_TYPE_MID and ts[1].episode_step == 1


def test_stream_equals_unary(stub):
    kw = {"num_envs": 2, "seed": 9, "observations": BOTH}
    a = open_session(stub, "dmc/hopper_hop", **kw)
    b = open_session(stub, "dmc/hopper_hop", **kw)
    for s in (a, b):
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
    acts = actions_for(1, 6, 2, 4)
    unary = [stub.Step(pb2.StepRequest(session_id=a.session_id, actions=x.ravel()))
             for x in acts]
    streamed = list(stub.StepStream(iter([pb2.StepRequest(session_id=b.session_id,
                                                          actions=x.ravel()) for x in acts])))
    assert [r.SerializeToString() for r in unary] == [r.SerializeToString() for r in streamed]
    # a stream the client half-closes (ends its requests) leaves its session open
    more = stub.Step(pb2.StepRequest(session_id=b.session_id, actions=acts[0].ravel()))
    assert more.timesteps[0].episode_step == 7


def test_two_clients_two_sessions(server):
    def client(out, key):
        stub = server.stub()  # its own channel: a second client
        out[key] = run(stub, "dmc/reacher_hard", 8, seed=42, observations=BOTH)

    out = {}
    threads = [threading.Thread(target=client, args=(out, k)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for x, y in zip(flat(out[0]), flat(out[1]), strict=True):
        assert x.SerializeToString() == y.SerializeToString()


def test_idle_timeout_frees_session():
    srv = ServerProcess("--idle-timeout", "1", "--max-sessions", "1")
    try:
        stub = srv.stub()
        s = open_session(stub, "dmc/cartpole_balance", observations=STATE)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        time.sleep(2.5)
        code, _ = code_of(lambda: stub.Step(pb2.StepRequest(session_id=s.session_id,
                                                            actions=[0.0])))
        assert code == grpc.StatusCode.NOT_FOUND
        # its slot is free again
        open_session(stub, "dmc/cartpole_balance", observations=STATE)
        assert "idle for over" in srv.log()
    finally:
        assert srv.stop() == 0


def test_sigterm_drains_and_exits_zero():
    srv = ServerProcess()
    stub = srv.stub()
    s = open_session(stub, "metaworld/hammer-v3", num_envs=2, image_size=32)
    stub.Reset(pb2.ResetRequest(session_id=s.session_id))
    fut = stub.Step.future(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * 8))
    time.sleep(0.05)
    srv.proc.send_signal(signal.SIGTERM)
    assert len(fut.result(timeout=30).timesteps) == 2  # the in-flight call finished
    assert srv.proc.wait(30) == 0
    assert "draining" in srv.log()
    srv.stop()


def test_sigterm_ends_open_streams_at_once_with_unavailable():
    # A StepStream lives as long as its session; a drain that waited for it to end would take
    # the whole --drain-seconds. The server answers what it took and ends the stream at once.
    import queue

    srv = ServerProcess("--drain-seconds", "30")
    stub = srv.stub()
    s = open_session(stub, "dmc/cartpole_balance", num_envs=2, observations=STATE)
    stub.Reset(pb2.ResetRequest(session_id=s.session_id))
    reqs: queue.Queue = queue.Queue()
    stream = stub.StepStream(iter(reqs.get, None))
    for _ in range(3):
        reqs.put(pb2.StepRequest(session_id=s.session_id, actions=[0.0, 0.0]))
        assert len(next(stream).timesteps) == 2
    t0 = time.monotonic()
    srv.proc.send_signal(signal.SIGTERM)
    with pytest.raises(grpc.RpcError) as e:
        next(stream)  # the client sends nothing more: the server ends the idle stream itself
    ended_s = time.monotonic() - t0
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE, e.value
    assert "draining" in e.value.details()
    assert ended_s < 5, f"the stream ended {ended_s:.1f} s after SIGTERM"
    assert srv.proc.wait(15) == 0  # far inside --drain-seconds 30
    exit_s = time.monotonic() - t0
    assert exit_s < 10, f"exited {exit_s:.1f} s after SIGTERM"
    reqs.put(None)
    srv.stop()


@pytest.mark.parametrize("task", ["dmc/quadruped_run", "metaworld/assembly-v3"])
def test_default_cameras(stub, task):
    s = open_session(stub, task, observations=STATE)
    assert s.camera == ("2" if "quadruped" in task else "corner2")
    stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id))


def test_list_tasks(stub):
    dmc = {t.name: t for t in stub.ListTasks(pb2.ListTasksRequest(prefix="dmc/")).tasks}
    assert len(dmc) == 51
    for n in ("acrobot_swingup", "cheetah_run", "finger_turn_hard", "hopper_hop",
              "quadruped_run", "quadruped_walk", "reacher_hard", "walker_walk", "dog_run",
              "dog_stand", "dog_trot", "dog_walk", "humanoid_run", "humanoid_stand",
              "humanoid_walk"):
        assert f"dmc/{n}" in dmc
    c = dmc["dmc/cheetah_run"]
    assert list(c.action.shape) == [6] and list(c.action.minimum) == [-1.0] * 6
    assert c.max_episode_env_steps == 1000 and c.state.shape == [17]
    gym = [t.name for t in stub.ListTasks(pb2.ListTasksRequest(prefix="gym/")).tasks]
    assert gym == ["gym/HalfCheetah-v5", "gym/Hopper-v5", "gym/Walker2d-v5"]
    assert stub.ListTasks(pb2.ListTasksRequest(prefix="nothing/")).tasks == []


@pytest.mark.timeout(120)
def test_an_idle_stream_survives_the_clients_keepalive_pings(server):
    """A client that pings every 6 s (the agent: every 20 s) while its StepStream sits idle, as
    during an evaluation, keeps the stream: with gRPC's default (one ping per 5 minutes, then
    GOAWAY "too_many_pings" after 2 more) the third ping of an idle connection ended it with
    UNAVAILABLE."""
    from envserver_testlib import pb2_grpc

    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}", options=[
        ("grpc.keepalive_time_ms", 6000),
        ("grpc.keepalive_timeout_ms", 10000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
    ])
    try:
        stub = pb2_grpc.EnvServiceStub(channel)
        s = open_session(stub, "dmc/cartpole_balance", num_envs=1,
                         observations=pb2.OBSERVATION_KIND_STATE)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id), timeout=60)
        req = pb2.StepRequest(session_id=s.session_id, actions=[0.1])
        second = threading.Event()

        def requests():
            yield req
            second.wait(60)  # idle: no data either way while the client pings
            yield req

        stream = stub.StepStream(requests(), timeout=90)
        got = [next(stream)]
        time.sleep(27)  # four pings 6 s apart: the old server's third strike
        second.set()
        got += list(stream)
        assert len(got) == 2 and all(len(r.timesteps) == 1 for r in got)
        record("keepalive", "a client pinging every 6 s while its StepStream sits idle for 27 s "
               "(as the agent's does, every 20 s, during an evaluation)", "1",
               "the stream steps on after the wait (before: GOAWAY too_many_pings at the 3rd "
               "ping, the stream ended with UNAVAILABLE)")
    finally:
        channel.close()
