"""Gymnasium ids for server tasks: ``cp3er/<suite>-<name>``, versioned like the task.

* ``dmc/cheetah_run`` -> ``cp3er/dmc-cheetah_run-v0`` (DMC tasks have no version; ours is v0)
* ``metaworld/hammer-v3`` -> ``cp3er/metaworld-hammer-v3`` (Meta-World's own version)
* ``gym/Hopper-v5`` -> ``cp3er/gym-Hopper-v5`` (the Gymnasium id's own version; a namespace
  separator "/" in the Gymnasium id becomes ".")

Each id makes a :class:`~cp3er_client.RemoteEnv` (``gymnasium.make``) or a
:class:`~cp3er_client.RemoteVectorEnv` (``gymnasium.make_vec``, its vector entry point), and needs
``address=`` (or ``$CP3ER_ENV_ADDRESS``). The ids below are registered when ``cp3er_client`` is
imported; :func:`register_server_tasks` adds whatever a running server lists.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import gymnasium as gym

NAMESPACE = "cp3er"
_VERSION = re.compile(r"-v\d+$")

DMC_TASKS = (
    "acrobot_swingup", "acrobot_swingup_sparse", "ball_in_cup_catch", "cartpole_balance",
    "cartpole_balance_sparse", "cartpole_swingup", "cartpole_swingup_sparse",
    "cartpole_three_poles", "cartpole_two_poles", "cheetah_run", "dog_fetch", "dog_run",
    "dog_stand", "dog_trot", "dog_walk", "finger_spin", "finger_turn_easy", "finger_turn_hard",
    "fish_swim", "fish_upright", "hopper_hop", "hopper_stand", "humanoid_CMU_run",
    "humanoid_CMU_stand", "humanoid_CMU_walk", "humanoid_run", "humanoid_run_pure_state",
    "humanoid_stand", "humanoid_walk", "lqr_lqr_2_1", "lqr_lqr_6_2", "manipulator_bring_ball",
    "manipulator_bring_peg", "manipulator_insert_ball", "manipulator_insert_peg",
    "pendulum_swingup", "point_mass_easy", "point_mass_hard", "quadruped_escape",
    "quadruped_fetch", "quadruped_run", "quadruped_walk", "reacher_easy", "reacher_hard",
    "stacker_stack_2", "stacker_stack_4", "swimmer_swimmer15", "swimmer_swimmer6", "walker_run",
    "walker_stand", "walker_walk",
)  # fmt: skip
METAWORLD_TASKS = tuple(
    f"{name}-v3"
    for name in (
        "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
        "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button",
        "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock",
        "door-open", "door-unlock", "drawer-close", "drawer-open", "faucet-close", "faucet-open",
        "hammer", "hand-insert", "handle-press-side", "handle-press", "handle-pull-side",
        "handle-pull", "lever-pull", "peg-insert-side", "peg-unplug-side", "pick-out-of-hole",
        "pick-place", "pick-place-wall", "plate-slide-back-side", "plate-slide-back",
        "plate-slide-side", "plate-slide", "push-back", "push", "push-wall", "reach",
        "reach-wall", "shelf-place", "soccer", "stick-pull", "stick-push", "sweep-into", "sweep",
        "window-close", "window-open",
    )
)  # fmt: skip
GYM_TASKS = (
    *(
        f"{name}-v5"
        for name in (
            "Ant", "HalfCheetah", "Hopper", "Humanoid", "HumanoidStandup",
            "InvertedDoublePendulum", "InvertedPendulum", "Pusher", "Reacher", "Swimmer",
            "Walker2d",
        )
    ),
    "Pendulum-v1",
    "MountainCarContinuous-v0",
    # Discrete actions (Gymnasium spaces.Discrete): classic control, no extra download.
    "CartPole-v1",
    "Acrobot-v1",
    "MountainCar-v0",
)  # fmt: skip

#: The server tasks registered on import.
DEFAULT_TASKS = (
    *(f"dmc/{t}" for t in DMC_TASKS),
    *(f"metaworld/{t}" for t in METAWORLD_TASKS),
    *(f"gym/{t}" for t in GYM_TASKS),
)


def env_id(task: str) -> str:
    """The Gymnasium id of a server task name, e.g. ``cp3er/dmc-cheetah_run-v0``."""
    suite, sep, name = task.partition("/")
    if not sep or not suite or not name:
        raise ValueError(f"a task name is '<suite>/<name>', got {task!r}")
    name = name.replace("/", ".")
    return f"{NAMESPACE}/{suite}-{name}" + ("" if _VERSION.search(name) else "-v0")


def register_tasks(tasks: Iterable[str]) -> list[str]:
    """Registers one Gymnasium id per task (ids already registered are left as they are)."""
    ids = []
    for task in tasks:
        id_ = env_id(task)
        if id_ not in gym.registry:
            gym.register(
                id=id_,
                entry_point="cp3er_client.env:RemoteEnv",
                vector_entry_point="cp3er_client.vector:RemoteVectorEnv",
                kwargs={"task": task},
                nondeterministic=False,
            )
        ids.append(id_)
    return ids


def register_server_tasks(address: str | None = None, prefix: str = "") -> list[str]:
    """Registers an id for each task the server at ``address`` lists, and returns the ids."""
    from .client import EnvClient

    with EnvClient(address) as client:
        return register_tasks(task.name for task in client.list_tasks(prefix))
