"""A thin typed client for ``cp3er.env.v1.EnvService``: channels, timeouts, errors, decoding,
and ``SessionOptions``, what a session is opened with.

``RemoteEnv``, ``RemoteVectorEnv`` and ``RemoteDmEnv`` are built on it; use it directly to drive
sessions without Gymnasium's or dm_env's API.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from . import _proto
from .errors import ProtocolError, from_rpc_error

pb, pb_grpc = _proto.load()

#: Seconds each call may take before it fails with DEADLINE_EXCEEDED, unless told otherwise.
DEFAULT_TIMEOUT_S = 60.0
#: Largest message the client sends or accepts (gRPC's default of 4 MiB is one 64-env batch).
DEFAULT_MAX_MESSAGE_BYTES = 512 * 1024 * 1024
#: Environment variable read when no address is given.
ADDRESS_ENV_VAR = "CP3ER_ENV_ADDRESS"
#: Environment variable read when no token is given (the server's ``CP3ER_ENV_TOKEN``).
TOKEN_ENV_VAR = "CP3ER_ENV_TOKEN"

_OBSERVATION_KINDS = {
    "pixels": pb.OBSERVATION_KIND_PIXELS,
    "state": pb.OBSERVATION_KIND_STATE,
    "pixels_and_state": pb.OBSERVATION_KIND_PIXELS_AND_STATE,
}


def _enum_value(field: str, names: dict[str, int], value: str | int) -> int:
    """`value`, a name of `names` (any case) or one of its values, as the enum's number; a
    ValueError names `field` and the allowed names or values."""
    if isinstance(value, str):
        try:
            return names[value.lower()]
        except KeyError:
            raise ValueError(f"{field} must be one of {sorted(names)}, got {value!r}") from None
    allowed = sorted(set(names.values()))
    if value not in allowed:
        raise ValueError(f"{field}: unknown value {value}; allowed "
                         f"{', '.join(map(str, allowed))}")
    return int(value)


def observation_kind(value: str | int) -> int:
    """``"pixels"``, ``"state"`` or ``"pixels_and_state"`` (or the enum value) as the enum."""
    return _enum_value("observations", _OBSERVATION_KINDS, value)


_RENDER_QUALITIES = {"": 0, "suite": 1, "fast": 2}


def render_quality_value(value: str | int) -> int:
    """``""`` (the server's default), ``"suite"`` or ``"fast"`` (or the enum value) as the
    RenderQuality enum (env.proto: FAST draws MuJoCo frames without shadows and multisampling,
    8-18x cheaper on a software renderer)."""
    return _enum_value("render_quality", _RENDER_QUALITIES, value)


def resolve_address(address: str | None) -> str:
    """The address given, else ``$CP3ER_ENV_ADDRESS``."""
    if address:
        return address
    env = os.environ.get(ADDRESS_ENV_VAR)
    if env:
        return env
    raise ValueError(f"no server address: pass address='host:port' or set ${ADDRESS_ENV_VAR}")


@dataclass(frozen=True, kw_only=True)
class SessionOptions:
    """How a session is opened and its calls made: the one place its options are documented.

    ``RemoteEnv``, ``RemoteVectorEnv`` and ``RemoteDmEnv`` take it as ``options=`` and each of
    its fields as a keyword argument too (a keyword wins over ``options``);
    :meth:`EnvClient.open_session` takes it the same way, with the session's fields only (the
    connection's are the client's). 0 or ``""`` means the server's default.

    Attributes:
        observations: ``"pixels"`` (uint8 ``[3*frame_stack, H, W]``), ``"state"`` (float32), or
            ``"pixels_and_state"`` (both: a Dict space in Gymnasium, a dict of specs in
            dm_env); or the ``ObservationKind`` value.
        frame_stack, action_repeat, image_size, camera: the frames stacked per observation,
            the env steps per agent step, the frame's height and width, the MuJoCo camera
            (server defaults 3, 2, 84 and the task's default camera).
        seed: the session seed, used by resets without a seed before the first seeded one
            (default: the server draws one). Env ``i`` of the session is seeded with a hash of
            (``seed``, ``i``) (``env_seed`` in env.proto), so nearby seeds share no env seed.
        newest_frame_only: receive one frame per observation and rebuild the stacks here (the
            default): the observations are the same, with a third of the bytes on the wire at
            frame_stack 3 (a server without the option sends whole stacks).
        packed_timesteps: receive each call's timesteps as one packed ``TimestepBatch`` (the
            default: one pixel buffer, packed arrays), decoded with numpy into the same
            :class:`Timestep` values (a server without the option sends ``Timestep``
            messages).
        render_quality: ``""`` (the server's default), ``"suite"`` or ``"fast"``: MuJoCo frames
            without shadows and multisampling, 8-18x cheaper on a machine without a GPU
            (``Session.render_quality`` says which the session got).
        timeout: seconds each call may take (:data:`DEFAULT_TIMEOUT_S`).
        token, tls, root_certificates: for a server with a token and TLS (see
            :class:`EnvClient`).
    """

    observations: str | int = "pixels"
    frame_stack: int = 0
    action_repeat: int = 0
    image_size: int = 0
    camera: str = ""
    seed: int | None = None
    newest_frame_only: bool = True
    packed_timesteps: bool = True
    render_quality: str | int = ""
    timeout: float = DEFAULT_TIMEOUT_S
    token: str | None = None
    tls: bool = False
    root_certificates: bytes | str | os.PathLike[str] | None = None

    @classmethod
    def merged(cls, options: SessionOptions | None, fields: Mapping[str, Any], caller: str,
               allowed: frozenset[str] | None = None) -> SessionOptions:
        """``options`` (the defaults when None) with ``fields``, the keyword arguments of
        ``caller``, on top; a TypeError names a keyword that is not a field (of ``allowed``)."""
        if options is not None and not isinstance(options, SessionOptions):
            raise TypeError(f"{caller}(): options must be a SessionOptions, "
                            f"got {type(options).__name__}")
        for name in fields:
            if name not in (ALL_FIELDS if allowed is None else allowed):
                raise TypeError(f"{caller}() got an unexpected keyword argument {name!r}")
        base = options if options is not None else cls()
        return dataclasses.replace(base, **fields) if fields else base

    def request(self, task: str, num_envs: int) -> Any:
        """The OpenSessionRequest of ``num_envs`` envs of ``task`` with these options."""
        request = pb.OpenSessionRequest(
            task=task,
            num_envs=num_envs,
            frame_stack=self.frame_stack,
            action_repeat=self.action_repeat,
            image_size=self.image_size,
            camera=self.camera,
            observations=observation_kind(self.observations),
            newest_frame_only=self.newest_frame_only,
            packed_timesteps=self.packed_timesteps,
            render_quality=render_quality_value(self.render_quality),
        )
        if self.seed is not None:
            request.seed = _seed(self.seed)
        return request

    def client(self, address: str | None) -> EnvClient:
        """A client of the server at ``address`` with these connection options."""
        return EnvClient(address, timeout=self.timeout, token=self.token, tls=self.tls,
                         root_certificates=self.root_certificates)


#: The fields of :class:`SessionOptions`.
ALL_FIELDS = frozenset(f.name for f in dataclasses.fields(SessionOptions))
#: Those that go into the OpenSessionRequest (the rest are the client's connection).
SESSION_FIELDS = ALL_FIELDS - {"timeout", "token", "tls", "root_certificates"}


@dataclass(frozen=True)
class Observation:
    """One env's decoded observation: pixels [3*frame_stack, H, W] uint8 and/or state float32."""

    pixels: np.ndarray | None
    state: np.ndarray | None


@dataclass(frozen=True)
class Timestep:
    """One env's decoded timestep (see ``Timestep`` in the proto)."""

    env_id: int
    first: bool
    observation: Observation
    reward: float
    discount: float
    terminated: bool
    truncated: bool
    info: dict[str, float]
    reset_observation: Observation | None
    episode_step: int
    truncation_reason: str


class EnvClient:
    """A connection to one environment server.

    Every call has a deadline (``timeout`` seconds, :data:`DEFAULT_TIMEOUT_S` by default) and
    fails with a :class:`~cp3er_client.errors.RemoteError` subclass carrying the server's
    status code and message.

    ``token`` (default ``$CP3ER_ENV_TOKEN``) is sent as ``authorization: Bearer <token>`` on
    every call. ``tls=True`` (implied by ``root_certificates``, PEM bytes or a file path) uses
    a TLS channel.
    """

    def __init__(
        self,
        address: str | None = None,
        *,
        timeout: float = DEFAULT_TIMEOUT_S,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        token: str | None = None,
        tls: bool = False,
        root_certificates: bytes | str | os.PathLike[str] | None = None,
    ) -> None:
        if not timeout > 0:
            raise ValueError(f"timeout must be positive, got {timeout}")
        self.address = resolve_address(address)
        self.timeout = float(timeout)
        token = token if token is not None else os.environ.get(TOKEN_ENV_VAR, "")
        self._metadata = (("authorization", f"Bearer {token}"),) if token else None
        options = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ]
        if tls or root_certificates is not None:
            if root_certificates is not None and not isinstance(root_certificates, bytes):
                with open(root_certificates, "rb") as f:
                    root_certificates = f.read()
            credentials = grpc.ssl_channel_credentials(root_certificates=root_certificates)
            self._channel = grpc.secure_channel(self.address, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(self.address, options=options)
        self._stub = pb_grpc.EnvServiceStub(self._channel)
        self.closed = False

    def call(self, method: str, request: Any, timeout: float | None = None) -> Any:
        """Calls the unary RPC ``method`` with a deadline, turning failures into RemoteError."""
        if self.closed:
            raise RuntimeError(f"{method}: the client for {self.address} is closed")
        try:
            return getattr(self._stub, method)(
                request, timeout=timeout or self.timeout, metadata=self._metadata
            )
        except grpc.RpcError as e:
            raise from_rpc_error(e, method) from None

    def list_tasks(self, prefix: str = "") -> list[Any]:
        """The server's tasks (``TaskInfo`` messages) whose names start with ``prefix``."""
        return list(self.call("ListTasks", pb.ListTasksRequest(prefix=prefix)).tasks)

    def open_session(
        self,
        task: str,
        options: SessionOptions | None = None,
        *,
        num_envs: int = 1,
        **fields: Any,
    ) -> Session:
        """Opens a session of ``num_envs`` envs of ``task``: the session's fields of
        ``options`` (:class:`SessionOptions`; its connection fields are this client's), each
        of which may be given as a keyword argument instead (``seed=3``, ...)."""
        opts = SessionOptions.merged(options, fields, "open_session", SESSION_FIELDS)
        return Session(self, self.call("OpenSession", opts.request(task, num_envs)))

    def close(self) -> None:
        """Closes the channel (sessions left open are closed by the server's own cleanup only)."""
        if not self.closed:
            self.closed = True
            self._channel.close()

    def __enter__(self) -> EnvClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connect_session(
    address: str | None,
    task: str,
    options: SessionOptions | None = None,
    *,
    num_envs: int = 1,
    **fields: Any,
) -> tuple[EnvClient, Session]:
    """A new client and one session of ``num_envs`` envs opened on it, both with ``options``
    (:class:`SessionOptions`, its fields also as keyword arguments); the client is closed
    again when the open fails, so no channel is left behind."""
    opts = SessionOptions.merged(options, fields, "connect_session")
    client = opts.client(address)
    try:
        return client, client.open_session(task, opts, num_envs=num_envs)
    except BaseException:
        client.close()
        raise


def _integers(values: np.ndarray) -> list[int] | None:
    """The values as int64s when they are integers (or floats holding integer values)."""
    if values.dtype.kind in "biu":
        return values.astype(np.int64).tolist()
    if values.dtype.kind == "f":
        whole = np.isfinite(values) & (values == np.round(values)) & (np.abs(values) < 2.0**62)
        if bool(np.all(whole)):
            return values.astype(np.int64).tolist()
    return None


class Session:
    """An open session: ``num_envs`` envs of one task, stepped together."""

    def __init__(self, client: EnvClient, response: Any) -> None:
        self.client = client
        self.response = response
        self.id: str = response.session_id
        self.num_envs: int = response.num_envs
        self.task = response.task
        self.action_spec = response.action_spec
        self.specs = {spec.name: spec for spec in response.observation_specs}
        self.action_dim = int(np.prod(self.action_spec.shape, dtype=np.int64))
        # Discrete / MultiDiscrete tasks: int64 actions, sent in StepRequest.int_actions.
        self.integer_actions = self.action_spec.dtype == pb.DTYPE_INT64
        self._pixels_shape = tuple(self.specs["pixels"].shape) if "pixels" in self.specs else None
        self._state_shape = tuple(self.specs["state"].shape) if "state" in self.specs else None
        # Each env's current stack, rebuilt from single frames (env.proto, Observation.pixels).
        self.newest_frame_only = bool(response.newest_frame_only)
        self._stacks: dict[int, np.ndarray] = {}
        # Replies carry a TimestepBatch (OpenSessionRequest.packed_timesteps, echoed).
        self.packed = bool(response.packed_timesteps)
        # "suite" or "fast"; "" without pixels or from a server that predates the option.
        self.render_quality = {1: "suite", 2: "fast"}.get(response.render_quality, "")
        self.closed = False

    @property
    def max_episode_steps(self) -> int:
        return int(self.response.max_episode_steps)

    def reset(self, env_ids: Sequence[int] = (), seeds: Sequence[int] = ()) -> list[Timestep]:
        """Resets the chosen envs (all when empty), with one seed each or none."""
        request = pb.ResetRequest(
            session_id=self.id, env_ids=list(env_ids), seeds=[_seed(s) for s in seeds]
        )
        response = self.client.call("Reset", request)
        return self._decode(response, len(env_ids) or self.num_envs, "Reset")

    def step(self, actions: np.ndarray, env_ids: Sequence[int] = ()) -> list[Timestep]:
        """Steps the chosen envs (all when empty) with row-major actions [len(env_ids), dim].

        With integer actions (``integer_actions``), integers (or floats holding integer values)
        go in ``int_actions``; other values are sent as they are, for the server to refuse
        with its message (``InvalidArgumentError`` naming the env, the value and the range).
        """
        request = pb.StepRequest(session_id=self.id, env_ids=list(env_ids))
        values = np.asarray(actions).reshape(-1)
        ints = _integers(values) if self.integer_actions else None
        if ints is not None:
            request.int_actions.extend(ints)
        else:
            request.actions.extend(values.astype(np.float32).tolist())
        response = self.client.call("Step", request)
        return self._decode(response, len(env_ids) or self.num_envs, "Step")

    def close(self) -> None:
        """Closes the session on the server; closing twice, or after the server lost it, is a
        no-op."""
        if self.closed:
            return
        self.closed = True
        if self.client.closed:
            return
        # Already gone (NOT_FOUND) or the server is down (UNAVAILABLE): nothing left to close.
        with contextlib.suppress(LookupError, ConnectionError):
            self.client.call("CloseSession", pb.CloseSessionRequest(session_id=self.id))

    def _decode(self, response: Any, expected: int, method: str) -> list[Timestep]:
        """The timesteps of a Step or Reset response: its batch (packed) or its messages."""
        if self.packed:
            if not response.HasField("batch"):
                raise ProtocolError(f"{method}: a packed session's reply has no batch")
            return self._decode_batch(response.batch, expected, method)
        timesteps = response.timesteps
        if len(timesteps) != expected:
            raise ProtocolError(f"{method}: expected {expected} timesteps, got {len(timesteps)}")
        out = []
        for ts in timesteps:
            ended = ts.step_type == pb.STEP_TYPE_LAST
            out.append(
                Timestep(
                    env_id=ts.env_id,
                    first=ts.step_type == pb.STEP_TYPE_FIRST,
                    observation=self._observation(ts.observation, ts.env_id, ts.step_type),
                    reward=float(ts.reward),
                    discount=float(ts.discount),
                    terminated=bool(ts.terminated),
                    truncated=bool(ts.truncated),
                    info={key: float(value) for key, value in ts.info.items()},
                    reset_observation=(
                        self._observation(ts.reset_observation, ts.env_id, pb.STEP_TYPE_FIRST)
                        if ended
                        else None
                    ),
                    episode_step=int(ts.episode_step),
                    truncation_reason=ts.truncation_reason,
                )
            )
        return out

    def _decode_batch(self, b: Any, expected: int, method: str) -> list[Timestep]:
        """A TimestepBatch (env.proto) decoded with numpy: its arrays are split per env, each
        env's pixels a view of the one buffer until the stack is built."""
        n = len(b.env_ids)
        if n != expected:
            raise ProtocolError(f"{method}: expected {expected} timesteps, got {n}")
        step_types = np.frombuffer(b.step_types, dtype=np.uint8)
        flags = np.frombuffer(b.flags, dtype=np.uint8)
        rewards = np.asarray(b.rewards, dtype=np.float32)
        discounts = np.asarray(b.discounts, dtype=np.float32)
        episode_steps = np.asarray(b.episode_steps, dtype=np.int64)
        for name, a in (("step_types", step_types), ("flags", flags), ("rewards", rewards),
                        ("discounts", discounts), ("episode_steps", episode_steps)):
            if a.size != n:
                raise ProtocolError(f"{method}: batch.{name} has {a.size} entries for {n} envs")
        has_reset = (flags & 4) != 0
        m = int(has_reset.sum())
        states = reset_states = None
        if self._state_shape is not None:
            dim = int(np.prod(self._state_shape))
            states = np.asarray(b.states, dtype=np.float32)
            reset_states = np.asarray(b.reset_states, dtype=np.float32)
            if states.size != n * dim or reset_states.size != m * dim:
                raise ProtocolError(
                    f"{method}: batch.states / reset_states of {states.size} / "
                    f"{reset_states.size} values, expected {n} / {m} x {dim}"
                )
            states = states.reshape(n, *self._state_shape)
            reset_states = reset_states.reshape(m, *self._state_shape)
        pixels = reset_pixels = None
        starts = reset_starts = np.zeros(n + 1, dtype=np.int64)
        if self._pixels_shape is not None:
            size = int(np.prod(self._pixels_shape))
            frame = size // max(int(self.response.frame_stack), 1)
            lengths = np.where((flags & 8) != 0, size, frame)
            starts = np.concatenate([[0], np.cumsum(lengths)])
            reset_len = frame if self.newest_frame_only else size
            reset_starts = np.arange(m + 1) * reset_len
            pixels, reset_pixels = memoryview(b.pixels), memoryview(b.reset_pixels)
            if len(pixels) != starts[-1] or len(reset_pixels) != reset_starts[-1]:
                raise ProtocolError(
                    f"{method}: batch.pixels / reset_pixels of {len(pixels)} / "
                    f"{len(reset_pixels)} bytes, the flags give {starts[-1]} / {reset_starts[-1]}"
                )
        keys = list(b.info_keys)
        infos = np.asarray(b.infos, dtype=np.float64)
        if infos.size != n * len(keys):
            raise ProtocolError(f"{method}: batch.infos of {infos.size} values for {n} envs "
                                f"x {len(keys)} keys")
        infos = infos.reshape(n, len(keys))
        present = ~np.isnan(infos)
        reasons = dict(b.truncation_reasons)
        out = []
        r = 0
        for k, env in enumerate(b.env_ids):
            st = int(step_types[k])
            obs = Observation(
                pixels=(self._pixels(pixels[starts[k]:starts[k + 1]], env, st)
                        if pixels is not None else None),
                state=states[k] if states is not None else None,
            )
            reset = None
            if has_reset[k]:
                reset = Observation(
                    pixels=(self._pixels(reset_pixels[reset_starts[r]:reset_starts[r + 1]], env,
                                         pb.STEP_TYPE_FIRST) if reset_pixels is not None else None),
                    state=reset_states[r] if reset_states is not None else None,
                )
                r += 1
            f = int(flags[k])
            out.append(Timestep(
                env_id=env,
                first=st == pb.STEP_TYPE_FIRST,
                observation=obs,
                reward=float(rewards[k]),
                discount=float(discounts[k]),
                terminated=bool(f & 1),
                truncated=bool(f & 2),
                info=({key: float(v) for key, v, p in zip(keys, infos[k], present[k],
                                                          strict=True) if p}
                      if keys else {}),
                reset_observation=reset,
                episode_step=int(episode_steps[k]),
                truncation_reason=reasons.get(env, ""),
            ))
        return out

    def _observation(self, message: Any, env: int, step_type: int) -> Observation:
        pixels = state = None
        if self._pixels_shape is not None:
            pixels = self._pixels(message.pixels, env, step_type)
        if self._state_shape is not None:
            state = np.asarray(message.state, dtype=np.float32)
            if state.size != int(np.prod(self._state_shape)):
                raise ProtocolError(
                    f"state of {state.size} elements, expected shape {list(self._state_shape)}"
                )
            state = state.reshape(self._state_shape)
        return Observation(pixels=pixels, state=state)

    def _pixels(self, data: bytes, env: int, step_type: int) -> np.ndarray:
        """The stack of ``env`` after an observation's pixel bytes: the whole stack as sent, or
        one frame that starts a new stack (FIRST, reset observations) or shifts into it."""
        shape = self._pixels_shape
        size = int(np.prod(shape))
        k = max(int(self.response.frame_stack), 1)
        frame = size // k
        if len(data) == size:
            # A copy, so callers get a writable array of their own.
            stack = np.frombuffer(data, dtype=np.uint8).reshape(shape).copy()
        elif self.newest_frame_only and len(data) == frame:
            new = np.frombuffer(data, dtype=np.uint8).reshape((shape[0] // k, *shape[1:]))
            old = self._stacks.get(env)
            if step_type == pb.STEP_TYPE_FIRST:
                stack = np.concatenate([new] * k, axis=0)
            elif old is None:
                raise ProtocolError(f"env {env}: one frame before the env's first observation")
            else:
                stack = np.concatenate([old[shape[0] // k :], new], axis=0)
        else:
            allowed = f"{size} (the stack)" + (f" or {frame} (one frame)" if k > 1 else "")
            raise ProtocolError(
                f"pixels of {len(data)} bytes, expected {allowed} for shape {list(shape)}"
            )
        if self.newest_frame_only:
            self._stacks[env] = stack
        return stack.copy() if self.newest_frame_only else stack


def _seed(seed: int) -> int:
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise ValueError(f"seeds are uint64 (0 <= seed < 2**64), got {seed}")
    return seed
