"""Packed timesteps (env.proto, `TimestepBatch`): a call's timesteps collected as plain lists,
with no protobuf message per env, and written into one `TimestepBatch` at the end.

A `Batch` holds references to the envs' numpy frames and states (no copy per env); `fill`
joins the frames into the one pixel buffer and the states into one packed array. With env worker
processes (pool.py) each shard sends its `Batch` compacted (`compact`: one bytes object per env's
frames, one array of states) and pickled, and the server concatenates them
(`Batch.merge`, in the request's order of env ids) before it fills the one message: serialized
messages cannot be concatenated here, since a concatenation keeps only the last `bytes` field.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

TERMINATED = 1
TRUNCATED = 2
HAS_RESET = 4
WHOLE_STACK = 8


class Batch:
    """The timesteps of one Step or Reset of (a shard of) a session, in call order."""

    __slots__ = ("discounts", "env_ids", "episode_steps", "flags", "infos", "pixels", "reasons",
                 "reset_pixels", "reset_states", "rewards", "states", "step_types")

    def __init__(self) -> None:
        self.env_ids: list[int] = []
        self.step_types: list[int] = []
        self.rewards: list[float] = []
        self.discounts: list[float] = []
        self.flags: list[int] = []
        self.episode_steps: list[int] = []
        # Per env: the frames of its observation pixels (one frame, or the stack's frames).
        self.pixels: list[tuple[np.ndarray, ...]] = []
        self.states: list[np.ndarray] = []
        # Per env: its reset observation's frames and state, or None.
        self.reset_pixels: list[tuple[np.ndarray, ...] | None] = []
        self.reset_states: list[np.ndarray | None] = []
        # Per env: its info (finite values only) or None when empty.
        self.infos: list[dict[str, float] | None] = []
        self.reasons: dict[int, str] = {}

    def __len__(self) -> int:
        return len(self.env_ids)

    def add(self, env_id: int, step_type: int, reward: float, discount: float, flags: int,
            episode_step: int, frames, state, info: dict[str, float] | None,
            reason: str) -> None:
        """One env's timestep (its reset observation, if any, follows with `add_reset`)."""
        self.env_ids.append(env_id)
        self.step_types.append(step_type)
        self.rewards.append(reward)
        self.discounts.append(discount)
        self.flags.append(flags)
        self.episode_steps.append(episode_step)
        if frames is not None:
            self.pixels.append(frames)
        if state is not None:
            self.states.append(state)
        self.reset_pixels.append(None)
        self.reset_states.append(None)
        self.infos.append(info or None)
        if reason:
            self.reasons[env_id] = reason

    def add_reset(self, frames, state) -> None:
        """The reset observation of the env added last."""
        self.flags[-1] |= HAS_RESET
        self.reset_pixels[-1] = frames
        self.reset_states[-1] = state

    def compact(self) -> Batch:
        """Joins each env's frames into one `bytes` (a 1-tuple, as `fill` takes it) and the
        states into one array, in place: what a worker process pickles. The server's gRPC
        process then unpickles one array per shard instead of one per env, and the frames are
        joined in the workers, in parallel, not in that process."""
        if self.pixels:
            self.pixels = [(b"".join(f),) for f in self.pixels]
        if self.states:
            self.states = np.stack(self.states)
        self.reset_pixels = [None if f is None else (b"".join(f),) for f in self.reset_pixels]
        return self

    @staticmethod
    def merge(parts: list[Batch], env_ids: list[int] | None = None) -> Batch:
        """The shards' batches as one, in the order of `env_ids` (None: as concatenated)."""
        if len(parts) == 1 and env_ids is None:
            return parts[0]
        out = Batch()
        for b in parts:
            out.env_ids += b.env_ids
            out.step_types += b.step_types
            out.rewards += b.rewards
            out.discounts += b.discounts
            out.flags += b.flags
            out.episode_steps += b.episode_steps
            out.pixels += b.pixels
            out.states += list(b.states)  # a compacted shard's array: its rows
            out.reset_pixels += b.reset_pixels
            out.reset_states += b.reset_states
            out.infos += b.infos
            out.reasons.update(b.reasons)
        if env_ids is None:
            return out
        where = {e: k for k, e in enumerate(out.env_ids)}
        order = [where[e] for e in env_ids]
        for name in ("env_ids", "step_types", "rewards", "discounts", "flags", "episode_steps",
                     "reset_pixels", "reset_states", "infos"):
            col = getattr(out, name)
            setattr(out, name, [col[k] for k in order])
        if out.pixels:
            out.pixels = [out.pixels[k] for k in order]
        if out.states:
            out.states = [out.states[k] for k in order]
        return out

    def fill(self, m) -> None:
        """Writes the batch into `m`, a TimestepBatch message (set once per field)."""
        m.SetInParent()
        m.env_ids.extend(self.env_ids)
        m.step_types = bytes(self.step_types)
        m.rewards.extend(self.rewards)
        m.discounts.extend(self.discounts)
        m.flags = bytes(self.flags)
        m.episode_steps.extend(self.episode_steps)
        if self.pixels:
            m.pixels = b"".join(itertools.chain.from_iterable(self.pixels))
        if len(self.states):  # a list of arrays, or one compacted (envs, dim) array
            m.states.extend(np.concatenate(self.states).tolist())
        resets = [k for k, f in enumerate(self.flags) if f & HAS_RESET]
        if resets:
            rp = [self.reset_pixels[k] for k in resets]
            if rp[0] is not None:
                m.reset_pixels = b"".join(itertools.chain.from_iterable(rp))
            rs = [self.reset_states[k] for k in resets]
            if rs[0] is not None:
                m.reset_states.extend(np.concatenate(rs).tolist())
        if any(self.infos):
            keys: dict[str, int] = {}
            for info in self.infos:
                if info:
                    for key in info:
                        keys.setdefault(key, len(keys))
            table = np.full((len(self.infos), len(keys)), np.nan)
            for k, info in enumerate(self.infos):
                if info:
                    for key, v in info.items():
                        table[k, keys[key]] = v
            m.info_keys.extend(keys)
            m.infos.extend(table.ravel().tolist())
        if self.reasons:
            reasons = m.truncation_reasons
            for e, r in self.reasons.items():
                reasons[e] = r


def finite_info(info: dict[str, float]) -> dict[str, float] | None:
    """The finite values of an env's info (as the unpacked `Timestep.info` keeps), or None."""
    if not info:
        return None
    out = {k: v for k, v in info.items() if math.isfinite(v)}
    return out or None
