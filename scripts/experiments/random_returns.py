"""Return distribution of uniformly random actions on DMC tasks, `synthetic/point_reach` and
Meta-World (the floor a learning test's threshold must clear). Actions are uniform in the action
box and repeated twice, as in the agent's exploration phase; whole episodes (1000 environment
steps on DMC, 100 on point_reach, 500 on Meta-World). On Meta-World it also prints the success
rate, an episode counting as a success when any step reports `success`, as `cp3er train` counts it.

    .venv/bin/python scripts/experiments/random_returns.py dmc/cartpole_swingup --episodes 200
    .venv/bin/python scripts/experiments/random_returns.py metaworld/reach-v3 --episodes 100
    .venv/bin/python scripts/experiments/random_returns.py synthetic/point_reach --episodes 1000 --group 10

`--group N` also reports the means of N consecutive episodes, the figure an evaluation of N
episodes reports. `--constant V` acts with V in every action component instead (clipped to the
box): the return of a policy collapsed onto one action, such as a corner (`--constant 1`).

    .venv/bin/python scripts/experiments/random_returns.py dmc/acrobot_swingup --constant -1 --episodes 20

`--gaussian S` acts with N(0, S^2) in every component, clipped to the box: a policy whose actions
spread as narrowly as a collapsed CP3ER's early ones (`action_std` about 0.1 in a run's train rows),
or as widely as DrQ-v2's clipped noise at S = 1. Each report also gives the share of episodes with a
nonzero return, the chance that an episode of a sparse-reward task (finger_spin) shows the reward
at all.

    .venv/bin/python scripts/experiments/random_returns.py dmc/finger_spin --gaussian 0.1 --episodes 100

`--csv` also records each task's figures in docs/data/random_returns.csv (replacing an earlier row
of the same task, policy, episodes, seed and action repeat), from where `scripts/results.py build`
puts them beside the pixel runs in docs/results.md's headline:

    .venv/bin/python scripts/experiments/random_returns.py dmc/cartpole_balance --episodes 100 --csv
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from pathlib import Path

import numpy as np
from dm_control import suite

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import results  # noqa: E402  (scripts/results.py)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tasks", nargs="+", help="dmc/<domain>_<task>")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--action-repeat", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--group", type=int, default=0, help="also report means of this many episodes")
    policy = p.add_mutually_exclusive_group()
    policy.add_argument("--constant", type=float, default=None,
                        help="act with this value in every component instead of uniform actions")
    policy.add_argument("--gaussian", type=float, default=None, metavar="STD",
                        help="act with N(0, STD^2) in every component (clipped to the box) instead")
    p.add_argument("--csv", action="store_true", help=f"record the figures in {results.FLOORS.name}")
    a = p.parse_args()
    if a.gaussian is not None and not a.gaussian > 0:
        p.error(f"--gaussian: the std must be > 0, not {a.gaussian}")
    kind = (f"constant {a.constant:g}" if a.constant is not None
            else f"gaussian {a.gaussian:g}" if a.gaussian is not None else "random")
    for task in a.tasks:
        rng = np.random.default_rng(a.seed)  # per task: its figures do not depend on the others
        if task.startswith("synthetic/"):
            report(task, point_reach_returns(a, rng), a, kind)
            continue
        if task.startswith("metaworld/"):
            returns, successes = metaworld_returns(task.removeprefix("metaworld/"), a, rng)
            report(task, returns, a, kind)
            print(f"{task}: success rate {np.mean(successes):.3f} over {len(successes)} episodes")
            continue
        # Domains may contain underscores (point_mass, ball_in_cup): match the suite's names.
        full = task.removeprefix("dmc/")
        domain, name = next((d, t) for d, t in suite.ALL_TASKS if f"{d}_{t}" == full)
        env = suite.load(domain, name, task_kwargs={"random": a.seed})
        spec = env.action_spec()
        returns = []
        for _ in range(a.episodes):
            ts = env.reset()
            total = 0.0
            while not ts.last():
                act = action(a, rng, spec.minimum, spec.maximum)
                for _ in range(a.action_repeat):
                    ts = env.step(act)
                    total += ts.reward or 0.0
                    if ts.last():
                        break
            returns.append(total)
        report(task, returns, a, kind)


def point_reach_returns(a: argparse.Namespace, rng: np.random.Generator) -> list[float]:
    """Random episodes of the server's own synthetic/point_reach env, seeded per episode."""
    from cp3er_env_server.synthetic import EPISODE_ENV_STEPS, PointReachEnv

    env = PointReachEnv()
    returns = []
    for ep in range(a.episodes):
        env.reset(a.seed * 1_000_003 + ep)
        total, t = 0.0, 0
        while t < EPISODE_ENV_STEPS:
            act = action(a, rng, -np.ones(2), np.ones(2))
            for _ in range(a.action_repeat):
                total += env.step(act).reward
                t += 1
        returns.append(total)
    return returns


def metaworld_returns(
    name: str, a: argparse.Namespace, rng: np.random.Generator
) -> tuple[list[float], list[bool]]:
    """Random episodes of the server's own Meta-World env (same camera, episode length, resets)."""
    from cp3er_env_server.tasks import METAWORLD_EPISODE_ENV_STEPS, MetaWorldEnv

    env = MetaWorldEnv(name)
    low, high = np.array(env.spec.action_low), np.array(env.spec.action_high)
    returns, successes = [], []
    for ep in range(a.episodes):
        env.reset(a.seed * 1_000_003 + ep)
        total, t, success = 0.0, 0, False
        while t < METAWORLD_EPISODE_ENV_STEPS:
            act = action(a, rng, low, high)
            for _ in range(a.action_repeat):
                r = env.step(act)
                total += r.reward
                success |= r.info.get("success", 0.0) > 0.5
                t += 1
        returns.append(total)
        successes.append(success)
    env.close()
    return returns, successes


def action(a: argparse.Namespace, rng: np.random.Generator, low: np.ndarray,
           high: np.ndarray) -> np.ndarray:
    """A uniform action in the box [low, high], or `--constant` in every component, or N(0,
    `--gaussian`^2) per component, clipped to the box."""
    if a.gaussian is not None:
        return np.clip(rng.normal(0.0, a.gaussian, np.shape(low)), low, high)
    if a.constant is None:
        return rng.uniform(low, high)
    return np.clip(np.full(np.shape(low), a.constant), low, high)


def report(task: str, returns: list[float], a: argparse.Namespace, kind: str) -> None:
    """Print the returns' figures (and the means of `--group` episodes); with `--csv`, replace (or
    add) the task's row for this policy, episode count, seed and action repeat."""
    r = np.array(returns)
    q = np.percentile(r, [50, 90, 99])
    print(
        f"{task}: {len(r)} {kind} episodes: mean {r.mean():.1f} ± {r.std():.1f}, "
        f"median {q[0]:.1f}, p90 {q[1]:.1f}, p99 {q[2]:.1f}, max {r.max():.1f}, "
        f"nonzero in {np.mean(r != 0):.2f} of episodes"
    )
    if a.group > 0 and len(r) >= a.group:
        g = r[: len(r) // a.group * a.group].reshape(-1, a.group).mean(axis=1)
        print(
            f"{task}: means of {a.group} episodes ({len(g)} groups): {g.mean():.1f} ± {g.std():.1f}, "
            f"max {g.max():.1f}"
        )
    if not a.csv:
        return
    row = {"task": task, "policy": kind, "episodes": str(len(r)), "seed": str(a.seed),
           "action_repeat": str(a.action_repeat), "mean": f"{r.mean():.2f}", "std": f"{r.std():.2f}",
           "max": f"{r.max():.2f}", "date": dt.date.today().isoformat()}
    results.write_rows(results.FLOORS, [row], results.FLOOR_COLUMNS, results.FLOOR_KEY)


if __name__ == "__main__":
    main()
