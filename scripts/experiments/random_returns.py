"""Return distribution of uniformly random actions on DMC tasks (the floor the learning test's
threshold must clear). Actions are uniform in the action box and repeated twice, as in the agent's
exploration phase; episodes of 1000 environment steps.

    .venv/bin/python scripts/experiments/random_returns.py dmc/cartpole_swingup --episodes 200
"""

import argparse

import numpy as np
from dm_control import suite


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tasks", nargs="+", help="dmc/<domain>_<task>")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--action-repeat", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    rng = np.random.default_rng(a.seed)
    for task in a.tasks:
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
                act = rng.uniform(spec.minimum, spec.maximum)
                for _ in range(a.action_repeat):
                    ts = env.step(act)
                    total += ts.reward or 0.0
                    if ts.last():
                        break
            returns.append(total)
        r = np.array(returns)
        q = np.percentile(r, [50, 90, 99])
        print(
            f"{task}: {len(r)} random episodes: mean {r.mean():.1f} ± {r.std():.1f}, "
            f"median {q[0]:.1f}, p90 {q[1]:.1f}, p99 {q[2]:.1f}, max {r.max():.1f}"
        )


if __name__ == "__main__":
    main()
