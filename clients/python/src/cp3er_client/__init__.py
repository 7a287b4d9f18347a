"""Gymnasium and dm_env clients for the cp3er environment server (``cp3er.env.v1.EnvService``).

import gymnasium as gym
import cp3er_client  # registers the cp3er/... ids

env = gym.make("cp3er/dmc-cheetah_run-v0", address="127.0.0.1:50051")
"""

from .client import EnvClient, Session, SessionOptions, Timestep
from .env import RemoteEnv
from .errors import (
    DeadlineExceededError,
    FailedPreconditionError,
    InvalidArgumentError,
    NotFoundError,
    ProtocolError,
    RemoteError,
    ResourceExhaustedError,
    UnavailableError,
)
from .registration import DEFAULT_TASKS, env_id, register_server_tasks, register_tasks
from .vector import RemoteVectorEnv

register_tasks(DEFAULT_TASKS)


def __getattr__(name: str) -> object:
    # RemoteDmEnv needs dm-env (the `dm` extra): imported on first use only.
    if name == "RemoteDmEnv":
        try:
            from .dm import RemoteDmEnv
        except ImportError as e:
            raise ImportError(
                "cp3er_client.RemoteDmEnv needs dm-env: pip install 'cp3er-client[dm]'"
            ) from e
        return RemoteDmEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_TASKS",
    "DeadlineExceededError",
    "EnvClient",
    "FailedPreconditionError",
    "InvalidArgumentError",
    "NotFoundError",
    "ProtocolError",
    "RemoteDmEnv",
    "RemoteEnv",
    "RemoteError",
    "RemoteVectorEnv",
    "ResourceExhaustedError",
    "Session",
    "SessionOptions",
    "Timestep",
    "UnavailableError",
    "env_id",
    "register_server_tasks",
    "register_tasks",
]
