"""The server's resource budget: envs across sessions and bytes of resident memory.

An OpenSession's plan (`Plan`: its envs and bytes, made by `tasks.Registry.plan`) is placed
(`place`: its shards on the env worker processes, and what the workers new to the task take once)
and then admitted or refused in one call (`Budget.admit`), which counts as in use the larger of an
account and the live RSS. The account is the resident memory the process had when it started
serving plus the estimated cost of every admitted session (its envs times the task's measured bytes
per env, plus its frame buffers); the RSS covers what the account misses (allocator slack, leaks of
a simulator). The live RSS also guards the build itself (`Budget.check_build`): a build whose next
env would take the process over the budget is abandoned. Closing a session returns the allocator's
free memory to the OS (`release_free_memory`), so the RSS falls back after a close. With env worker
processes (`--workers N`, pool.py) the RSS is the server's plus its workers' (`set_worker_rss`).

Costs are measured while sessions are built (the growth of the RSS per env after the first one,
which also carries one-time costs such as imports) and kept with the task specs in the
registry's cache file, so a server learns them once per software version. Before a task's cost
is measured, a session of it is admitted against a lower bound instead: the MuJoCo model and
data buffers of one bare env of the task (`tasks.Registry.env_floor`), which every env holds a
copy of; what cannot fit even at that is refused before any env is built (a cold 256-env
Meta-World open that does not fit is refused in about 0.5 s; building and measuring two envs
first takes about 3 s).
What fits the lower bound is built, measured on its envs 1 and 2 (not 1 alone: one DMC env with
pixels grew up to 27% less than the mean of the next ones) and re-checked (`Budget.resize`).
"""

from __future__ import annotations

import os
import resource
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

# The default memory budget is this fraction of the memory the process may use: the rest is
# headroom for what the account does not see (gRPC buffers, allocator slack, imports).
DEFAULT_MEMORY_FRACTION = 0.75
# A task whose cost is not known yet is charged this much per env until it is measured.
FLOOR_ENV_BYTES = 1 << 20
# Admission charges the measured cost times this: the build's measurement does not see what the
# first reset, render and steps allocate (about 5 MiB per DMC env with pixels).
COST_MARGIN = 1.25
# Headroom kept free of the memory budget (or 1% of the budget, whichever is larger): admission
# leaves it free, and the readiness check reports NOT_SERVING when less is left.
MIN_HEADROOM_BYTES = 32 << 20
_UNLIMITED = 1 << 60


# The resident memory of the server's env worker processes (pool.py), when it has them.
_extra_rss: Callable[[], int] | None = None


def set_worker_rss(fn: Callable[[], int] | None) -> None:
    """Makes `rss_bytes` count `fn()` too: the RSS of the env worker processes."""
    global _extra_rss
    _extra_rss = fn


def rss_bytes() -> int:
    """The resident set size of this process now, plus its env worker processes' (if any)."""
    try:
        with open("/proc/self/statm") as f:
            own = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    extra = _extra_rss
    return own + (extra() if extra is not None else 0)


_libc = None


def release_free_memory() -> None:
    """Returns the allocator's free memory to the OS (glibc malloc_trim, every arena), so that
    the RSS drops after a session is closed; a no-op elsewhere."""
    global _libc
    try:
        if _libc is None:
            import ctypes

            _libc = ctypes.CDLL("libc.so.6")
        _libc.malloc_trim(0)
    except (OSError, AttributeError):
        _libc = False


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    if text == "max":
        return None
    try:
        v = int(text)
    except ValueError:
        return None
    return v if 0 < v < _UNLIMITED else None


def _cgroup_limits(proc_cgroup: Path, root: Path) -> list[tuple[int, str]]:
    """Memory limits of this process's cgroup and its ancestors (v2 and v1)."""
    out: list[tuple[int, str]] = []
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        rel = path.lstrip("/")
        if controllers == "":  # v2 unified hierarchy
            base, name = root, "memory.max"
        elif "memory" in controllers.split(","):
            base, name = root / "memory", "memory.limit_in_bytes"
        else:
            continue
        d = base / rel if rel else base
        while True:
            v = _read_int(d / name)
            if v is not None:
                out.append((v, f"cgroup {name}"))
            if d == base or base not in d.parents:
                break
            d = d.parent
    return out


def memory_limit(
    proc_cgroup: Path = Path("/proc/self/cgroup"), root: Path = Path("/sys/fs/cgroup")
) -> tuple[int, str]:
    """(bytes, what) of the memory this process may use: the smallest of physical memory, the
    cgroup limit and RLIMIT_AS. (0, "unknown") when none can be read."""
    found: list[tuple[int, str]] = []
    try:
        phys = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        if phys > 0:
            found.append((phys, "physical memory"))
    except (OSError, ValueError):
        pass
    found += _cgroup_limits(proc_cgroup, root)
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if 0 < soft < _UNLIMITED and soft != resource.RLIM_INFINITY:
        found.append((soft, "RLIMIT_AS"))
    if not found:
        return 0, "unknown"
    return min(found)


def fmt_bytes(n: int) -> str:
    return f"{n} bytes ({n / 2**20:.0f} MiB)"


@dataclass
class Reservation:
    envs: int
    bytes: int


class BudgetError(Exception):
    """A request does not fit the budget (RESOURCE_EXHAUSTED); `on_floor`: refused on the lower
    bound of a task's cost, before anything was built."""

    def __init__(self, message: str, on_floor: bool = False) -> None:
        super().__init__(message)
        self.code = "RESOURCE_EXHAUSTED"
        self.message = message
        self.on_floor = on_floor


# Plan.basis: where a plan's cost per env comes from.
MEASURED = "measured"  # the task's measured cost (this process or the cache) x COST_MARGIN
UNKNOWN = "unknown"  # not measured, no lower bound above FLOOR_ENV_BYTES
LOWER_BOUND = "lower bound"  # not measured: the MuJoCo buffers of one bare env (env_floor)
FLOOR_BASIS = ("not measured yet: at least the MuJoCo model and data buffers of one env of the "
               "task, measured on a bare env")


@dataclass
class Plan:
    """What an OpenSession will hold, planned by the registry (`tasks.Registry.plan`) and
    admitted, or refused, in one call (`Budget.admit`)."""

    task: str
    envs: int
    cost_key: str  # tasks.Registry.cost_key: the task, pixels or state, render quality
    per_env: int  # bytes per env: see `basis`
    basis: str  # MEASURED, UNKNOWN or LOWER_BOUND
    frames: int = 0  # bytes per env beyond the measured cost: frame stack, copies, buffers
    once: int = 0  # bytes once for `fresh` env worker processes that have not run the task yet
    fresh: int = 0
    # Held while this open is the one that measures the task's cost (released, and set to None,
    # once it did).
    measuring: threading.Lock | None = None
    # The task's tasks.TaskEntry (what an in-process build makes its envs with).
    entry: object = None

    def need(self, per_env: int | None = None) -> int:
        """Bytes the session needs at `per_env` bytes per env (the plan's own by default)."""
        return self.envs * ((self.per_env if per_env is None else per_env) + self.frames) \
            + self.once

    def what(self, per_env: int | None = None, note: str = "") -> str:
        """What `need(per_env)` is made of, for the messages (`note` after the envs)."""
        per = (self.per_env if per_env is None else per_env) + self.frames
        once = (f" + {self.fresh} x {fmt_bytes(self.once // self.fresh)} once for env worker "
                f"processes that have not run {self.task} yet" if self.fresh else "")
        return f"{self.envs} envs x {fmt_bytes(per)} per env of {self.task}{note}{once}"


# What a worker process's first env of a task takes beyond the env, until measured (the
# first growth of a fresh worker: about 60 MiB with pixels, a GL context and llvmpipe's state).
FIRST_ENV_PIXELS_BYTES = 96 << 20
FIRST_ENV_STATE_BYTES = 16 << 20


@dataclass
class Placement:
    """Where a session's shards go: their sizes and (with env worker processes) their workers;
    `first_fresh`: shard 0's worker has not run the task yet."""

    sizes: list[int]
    workers: list
    first_fresh: bool = False


def shard_sizes(num_envs: int, n: int) -> list[int]:
    """Envs of each of a session's min(num_envs, n) contiguous shards (sizes differ by <= 1)."""
    k = min(num_envs, n)
    base, extra = divmod(num_envs, k)
    return [base + (1 if j < extra else 0) for j in range(k)]


def place(pool, plan: Plan, pixels: bool) -> Placement:
    """Where the shards of a planned session go, as part of its admission (what it costs depends
    on where it runs): one in-process session without env worker processes (`pool` None), else
    min(n, N) contiguous shards from the least loaded worker on (`pool.ring()`, pool.py). Sets
    the plan's `fresh` and `once`: what the workers that have not run the task yet will take
    once (imports, a first GL context; it stays in them)."""
    if pool is None:
        return Placement([plan.envs], [])
    ring = pool.ring()
    sizes = shard_sizes(plan.envs, len(ring))
    workers = ring[:len(sizes)]
    fresh = [w for w in workers if plan.cost_key not in w.warm]
    plan.fresh = len(fresh)
    plan.once = len(fresh) * pool.first_growth.get(
        plan.cost_key, FIRST_ENV_PIXELS_BYTES if pixels else FIRST_ENV_STATE_BYTES)
    return Placement(sizes, workers, workers[0] in fresh)


class Budget:
    """Envs and bytes of the admitted sessions; thread-safe."""

    def __init__(self, max_envs: int, budget_bytes: int, source: str, limit: int) -> None:
        self.max_envs = max_envs
        self.budget_bytes = budget_bytes
        self.source = source
        self.limit_bytes = limit
        self.base_rss = rss_bytes()
        self._lock = threading.Lock()
        self._held: dict[str, Reservation] = {}
        self.refused = 0

    @property
    def envs(self) -> int:
        with self._lock:
            return sum(r.envs for r in self._held.values())

    def accounted(self) -> int:
        with self._lock:
            return self.base_rss + sum(r.bytes for r in self._held.values())

    def in_use(self, rss: int | None = None) -> int:
        """What usage reports: the larger of the account and the live RSS (`rss`, one reading
        taken by the caller, so that a report's two figures agree; read now when None)."""
        return max(self.accounted(), rss_bytes() if rss is None else rss)

    def headroom(self) -> int:
        return max(MIN_HEADROOM_BYTES, self.budget_bytes // 100)

    def full(self) -> bool:
        """At the budget: no env, or less than the headroom of memory, left."""
        return self.envs >= self.max_envs or (
            self.in_use() + self.headroom() > self.budget_bytes
        )

    def admit(self, key: str, plan: Plan) -> None:
        """Reserves the plan's envs and bytes under `key`, or raises BudgetError naming what
        does not fit: the envs (--max-envs), else the memory. In use is the larger of the
        account and the live RSS (memory the account does not see counts). A plan on a lower
        bound (LOWER_BOUND) is refused as not measured yet when even FLOOR_ENV_BYTES per env
        does not fit, else on its lower bound, before anything is built."""
        rss = rss_bytes()
        with self._lock:
            held_envs = sum(r.envs for r in self._held.values())
            used = max(rss, self.base_rss + sum(r.bytes for r in self._held.values()))
            if held_envs + plan.envs > self.max_envs:
                self.refused += 1
                raise BudgetError(
                    f"num_envs: the server holds {held_envs} of its {self.max_envs} envs "
                    f"(--max-envs) and the request needs {plan.envs} more; use fewer envs or "
                    "another server"
                )
            lowest = FLOOR_ENV_BYTES if plan.basis == LOWER_BOUND else plan.per_env
            if self._over(used, plan.need(lowest)):
                self.refused += 1
                what = plan.what(lowest, "" if plan.basis == MEASURED else ", not measured yet")
                raise BudgetError(
                    f"num_envs: memory budget {fmt_bytes(self.budget_bytes)} "
                    f"({self.source}); in use {fmt_bytes(used)}; the request needs "
                    f"{fmt_bytes(plan.need(lowest))} ({what}) and "
                    f"{fmt_bytes(self.headroom())} of headroom must stay free; use fewer envs, "
                    "a smaller image_size, or another server"
                )
            if self._over(used, plan.need()):
                self.refused += 1
                raise BudgetError(self._refusal(used, plan.need(), plan.what(), FLOOR_BASIS,
                                                "nothing was built"), on_floor=True)
            self._held[key] = Reservation(plan.envs, plan.need())

    def _over(self, used: int, need: int) -> bool:
        return used + need + self.headroom() > self.budget_bytes

    def _refusal(self, used: int, need: int, what: str, basis: str, outcome: str) -> str:
        return (f"num_envs: memory budget {fmt_bytes(self.budget_bytes)} ({self.source}); in "
                f"use {fmt_bytes(used)}; the request needs {fmt_bytes(need)} ({what}, {basis}) "
                f"and {fmt_bytes(self.headroom())} of headroom must stay free; {outcome}; use "
                "fewer envs or another server")

    def resize(self, key: str, need: int, what: str,
               basis: str = "measured while building it",
               outcome: str = "the build was abandoned") -> None:
        """Re-checks a reservation with a better estimate (`basis`: where it comes from); raises
        BudgetError (releasing it) when it no longer fits; `outcome` says what became of the
        build."""
        with self._lock:
            r = self._held.get(key)
            if r is None:
                return
            others = self.base_rss + sum(x.bytes for k, x in self._held.items() if k != key)
            others = max(others, rss_bytes() - r.bytes)
            if self._over(others, need):
                del self._held[key]
                self.refused += 1
                raise BudgetError(self._refusal(others, need, what, basis, outcome))
            r.bytes = need

    def check_build(self, key: str, built: int, total: int, next_env_bytes: int) -> None:
        """During a build: abandons it (BudgetError) when the next env would take the live RSS
        over the budget (with a margin: twice the estimate, or the headroom if larger)."""
        rss = rss_bytes()
        if rss + max(2 * next_env_bytes, self.headroom()) > self.budget_bytes:
            self.release(key)
            with self._lock:
                self.refused += 1
            raise BudgetError(
                f"num_envs: building the session overshot the memory budget "
                f"{fmt_bytes(self.budget_bytes)} ({self.source}): in use {fmt_bytes(rss)} "
                f"(resident) after {built} of {total} envs, and the next env needs "
                f"{fmt_bytes(next_env_bytes)}; the build was abandoned; use fewer envs or "
                "another server"
            )

    def release(self, key: str) -> None:
        with self._lock:
            self._held.pop(key, None)

    def rebase(self) -> None:
        """Raises the resident memory at start to what the process holds now beyond the
        reservations, when that is more: called once the env worker processes have imported
        their simulators, so that what they hold counts as the server's own, not a session's."""
        with self._lock:
            held = sum(r.bytes for r in self._held.values())
            self.base_rss = max(self.base_rss, rss_bytes() - held)


def default_budget(fraction: float = DEFAULT_MEMORY_FRACTION) -> tuple[int, str, int]:
    """(budget bytes, where it came from, the limit it is a fraction of)."""
    limit, what = memory_limit()
    if limit <= 0:
        return 0, "no memory limit found: memory unbounded", 0
    return int(limit * fraction), f"{fraction:g} x {what}", limit
