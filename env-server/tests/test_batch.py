"""`Batch.compact` (what a worker process pickles) changes how a shard travels, not what the
reply says: the TimestepBatch filled from compacted, pickled shards equals the one filled from
the shards as they were built, merged in order and out of order; and a compacted shard pickles
one states array, not one per env."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from envserver_testlib import pb2

from cp3er_env_server.batch import WHOLE_STACK, Batch

FRAME = (3, 4, 4)


def shard(first: int, n: int, rng: np.random.Generator) -> Batch:
    """n envs from env id `first`: random states, one frame or a whole 3-frame stack, a reset
    observation for every third env, infos and a truncation reason for some."""
    b = Batch()
    for k in range(n):
        e = first + k
        whole = k % 2 == 1
        frames = tuple(rng.integers(0, 255, FRAME, dtype=np.uint8)
                       for _ in range(3 if whole else 1))
        b.add(e, 1 + k % 2, float(rng.normal()), 1.0, WHOLE_STACK if whole else 0, 7 + k,
              frames, rng.normal(size=5), {"success": float(k % 2)} if k % 3 else None,
              "time_limit" if k % 4 == 3 else "")
        if k % 3 == 0:
            b.add_reset(tuple(rng.integers(0, 255, FRAME, dtype=np.uint8) for _ in range(3)),
                        rng.normal(size=5))
    return b


def filled(b: Batch) -> bytes:
    m = pb2.StepResponse()
    b.fill(m.batch)
    return m.SerializeToString(deterministic=True)


@pytest.mark.parametrize("order", [None, [5, 0, 6, 1, 2, 4, 3], [3, 4, 5, 6, 0, 1, 2]])
def test_compacted_shards_fill_the_same_message(order) -> None:
    rng = np.random.default_rng(0)
    a, b = shard(0, 3, rng), shard(3, 4, rng)
    want = filled(Batch.merge([a, b], order))
    sent = [pickle.loads(pickle.dumps(x.compact(), protocol=5)) for x in (a, b)]
    assert filled(Batch.merge(sent, order)) == want
    if order is None:
        single = pickle.loads(pickle.dumps(shard(0, 3, np.random.default_rng(0)).compact()))
        assert filled(single) == filled(shard(0, 3, np.random.default_rng(0)))
    got = pb2.StepResponse.FromString(want).batch
    assert list(got.env_ids) == (order or list(range(7)))


def test_a_compacted_shard_pickles_one_states_array() -> None:
    b = shard(0, 32, np.random.default_rng(1)).compact()
    assert isinstance(b.states, np.ndarray) and b.states.shape == (32, 5)
    assert all(len(f) == 1 and type(f[0]) is bytes for f in b.pixels)
    assert all(f is None or (len(f) == 1 and type(f[0]) is bytes) for f in b.reset_pixels)
