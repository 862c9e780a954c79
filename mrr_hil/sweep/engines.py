"""Where a sweep's openings run: a process pool on this machine, or a Ray cluster.

Both engines run the same function, `mrr_hil.sweep.row.run_seed`, one seed per
task, and yield its rows as they finish (in any order).  Each opening is a
lockstep simulation of its own, independent of the others, and lockstep is
deterministic: a seed's row does not depend on the engine, the worker or what
ran there before (tests/test_sweep.py compares the engines row for row).
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Generator, Iterable, Iterator, Protocol

from mrr_hil.sweep.row import WORKER_ENV, run_seed
from mrr_hil.sweep.space import SweepSpace

RAY_INSTALL_HINT = ("--engine ray needs Ray, an optional extra: pip install 'mrr-hil[ray]' "
                    "(from a checkout: pip install -e '.[ray]')")


class EngineUnavailable(RuntimeError):
    """The engine asked for cannot run here (Ray not installed, no cluster at the address)."""


class Engine(Protocol):
    name: str

    def workers(self) -> int: ...

    def map(self, space: SweepSpace, seeds: Iterable[int]) -> Generator[dict[str, Any], None, None]: ...

    def close(self) -> None: ...


def _die_with_the_sweep() -> None:
    """A pool worker's initializer: SIGKILL when the sweep that started it dies (Linux's PR_SET_PDEATHSIG).
    Without it a sweep killed by a signal left its workers running their openings on to the end, for
    nobody (found with three killed sweeps' workers still busy an hour later)."""
    import ctypes
    import signal
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)          # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):                     # not Linux: the pool's own shutdown only
        return
    if os.getppid() == 1:                                 # the sweep died before the call took effect
        os._exit(1)


@contextlib.contextmanager
def _worker_environment() -> Iterator[None]:
    """WORKER_ENV in os.environ while worker processes start (they inherit it; keys already set win)."""
    added = {k: v for k, v in WORKER_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


class LocalEngine:
    """A process pool over this machine's cores (one opening per process at a time)."""

    name = "local"

    def __init__(self, jobs: int | None = None):
        self.jobs = max(1, jobs or os.cpu_count() or 1)

    def workers(self) -> int:
        return self.jobs

    def map(self, space: SweepSpace, seeds: Iterable[int]) -> Generator[dict[str, Any], None, None]:
        seeds = list(seeds)
        if not seeds:
            return
        # spawn, not fork: the parent has threads (the progress bar's, pyarrow's) and a fork copies
        # their locks mid-use; a fresh interpreter per worker is also what a Ray worker is.
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(max_workers=min(self.jobs, len(seeds)), mp_context=ctx,
                                   initializer=_die_with_the_sweep)
        try:
            # The pool starts its processes as work is submitted: they inherit the environment then.
            with _worker_environment():
                pending = {pool.submit(run_seed, space, s) for s in seeds}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield fut.result()
        finally:
            # On an interrupt the queued seeds are dropped; the ones running finish (at most one
            # opening per worker) and the interpreter waits for them at exit.
            pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        pass


class RayEngine:
    """Ray tasks, one per seed: on a cluster at `address` ("auto" or "ray://host:10001"), else a local
    Ray started with `num_cpus` (default: this machine's cores).  A Ray already initialised by the
    caller (ray.init in a notebook or a test) is used as it is and left running."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise EngineUnavailable(RAY_INSTALL_HINT) from None
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            env = {"env_vars": dict(WORKER_ENV)}
            try:
                if address:
                    ray.init(address=address, runtime_env=env, log_to_driver=False)
                else:
                    ray.init(num_cpus=num_cpus or os.cpu_count(), runtime_env=env, include_dashboard=False,
                             log_to_driver=False)
            except Exception as exc:      # ConnectionError, or the Ray Client's own errors for ray://
                where = f"the Ray cluster at {address!r}" if address else "a local Ray"
                raise EngineUnavailable(f"cannot start or reach {where}: {type(exc).__name__}: {exc}") from None
            self._started = True

    def workers(self) -> int:
        return max(1, int(self._ray.cluster_resources().get("CPU", 1)))

    def map(self, space: SweepSpace, seeds: Iterable[int]) -> Generator[dict[str, Any], None, None]:
        ray = self._ray
        task = ray.remote(num_cpus=1)(run_seed)
        space_ref = ray.put(space)
        todo = list(seeds)[::-1]
        # A bounded number in flight: a sweep of a million seeds should not queue a million tasks, and
        # seeds left unsubmitted at an interrupt are simply the ones a resume runs.
        limit = 2 * self.workers()
        pending: list = []
        try:
            while todo or pending:
                while todo and len(pending) < limit:
                    pending.append(task.remote(space_ref, todo.pop()))
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    yield ray.get(ref)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False


def make_engine(name: str, *, jobs: int | None = None, address: str | None = None) -> LocalEngine | RayEngine:
    if name == "local":
        return LocalEngine(jobs)
    if name == "ray":
        return RayEngine(address, num_cpus=jobs)
    raise EngineUnavailable(f"unknown engine {name!r} (local or ray)")
