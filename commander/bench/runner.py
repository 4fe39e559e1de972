"""Flying the bench's jobs: one (instance, method) per :class:`Job`, run by
:func:`run_job`, spread over processes by :func:`run_jobs` with a progress bar, and a
record of the machine that measured them (:func:`machine_info`).

The executor is Dask (``dask.distributed``): a LocalCluster over this machine's cores by
default, or an existing cluster given by its scheduler's address (``swarm bench ...
--scheduler tcp://HOST:8786``). A process pool stands in only where Dask is not installed.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .scenarios import Instance, method_mission


@dataclass(frozen=True)
class Job:
    """One method flying one instance; ``keep_trajectory`` for the runs the figures draw."""

    instance: Instance
    method: str
    keep_trajectory: bool = False


def run_job(job: Job) -> dict:
    """Fly one (instance, method) and return what the tables and figures need.

    Module-level, so a Dask worker (or the process pool) finds it by name.
    """
    from commander.metrics import formation_error
    from commander.sim import simulate

    inst = job.instance
    mission, solver = method_mission(inst.mission, job.method)
    t0 = time.perf_counter()
    run = simulate(mission, seed=inst.seed, solver=solver)
    wall = time.perf_counter() - t0
    out = {
        "scenario": inst.scenario, "index": inst.index, "seed": inst.seed,
        "method": job.method, "metrics": run.metrics, "wall_s": wall,
        "mission_time_s": run.mission_time, "t": run.t.astype(np.float32),
        "formation_error": formation_error(run.record).astype(np.float32),
    }
    if job.keep_trajectory:
        out.update(pos=run.record.pos.astype(np.float32),
                   slots=run.record.slots.astype(np.float32), active=run.record.active)
    return out


def _worker_init() -> None:
    """One process per core: keep each worker's compiled kernels on one thread.

    numba's thread count is per calling thread, so a Dask worker calls this in the thread
    that runs the task (:func:`_on_worker`), not once at start-up as the process pool does.
    """
    try:
        import numba

        numba.set_num_threads(1)
    except Exception:  # numba absent or already fixed: nothing to do
        pass


def _on_worker(fn: Callable[[Any], Any], item: Any) -> Any:
    """``fn(item)`` on a Dask worker, its compiled kernels on one thread."""
    _worker_init()
    return fn(item)


class Progress:
    """A one-line progress bar on stderr (nothing when ``quiet``)."""

    def __init__(self, total: int, label: str, quiet: bool = False, stream=None):
        self.total, self.label, self.quiet = max(total, 1), label, quiet
        self.stream = sys.stderr if stream is None else stream
        self.done = 0
        self.t0 = time.perf_counter()

    def update(self, note: str = "") -> None:
        self.done += 1
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done)
        width = 30
        fill = int(width * self.done / self.total)
        bar = "#" * fill + "." * (width - fill)
        self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total} "
                          f"{_clock(el)} elapsed, ~{_clock(eta)} left {note:<24.24}")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def _clock(s: float) -> str:
    s = int(round(s))
    return f"{s // 60}:{s % 60:02d}"


WORKER_ENV = {"NUMBA_NUM_THREADS": "1"}
"""Environment of the local Dask workers: one worker per core, so none of them starts a
pool of numba threads that would fight the others for the cores (as :func:`_worker_init`).

It is set before each worker process is spawned (Dask's
``distributed.nanny.pre-spawn-environ``), not with ``LocalCluster(env=...)``: that one is
applied after the worker has imported numba, whose configuration then still says one
thread per core. Its first compilation re-reads the environment, finds the thread count
changed after :func:`_worker_init` had started the pool, and fails ("Cannot set
NUMBA_NUM_THREADS to a different value once the threads have been launched"), so every
run that needed a kernel not yet in numba's on-disk cache (a fresh install, an edited
source file) failed on a local cluster."""


@contextlib.contextmanager
def _environ_kept():
    """Keep this process's environment as it is: Dask's nanny puts its pre-spawn
    environment into ``os.environ`` here before it spawns a worker, and leaves it. Here
    that would be NUMBA_NUM_THREADS=1 in the process that started the cluster, whose
    next compilation (its numba pool started with another count) would then fail as the
    workers' did. Yields a function that puts it back at once (called once the workers are
    up); it is put back on exit too."""
    before = dict(os.environ)

    def restore() -> None:
        for k in [k for k in os.environ if k not in before]:
            del os.environ[k]
        for k, v in before.items():
            if os.environ.get(k) != v:
                os.environ[k] = v

    try:
        yield restore
    finally:
        restore()


def _spawn_environ() -> dict[str, str]:
    """Dask's pre-spawn environment of the workers with :data:`WORKER_ENV` added."""
    import dask

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    env.update(WORKER_ENV)
    return {k: str(v) for k, v in env.items()}


def _distributed():
    """``dask.distributed``, or None where it is not installed (then a process pool runs
    the jobs on this machine)."""
    try:
        import distributed
    except ImportError:
        return None
    return distributed


def run_map(fn: Callable[[Any], Any], items: Sequence[Any], notes: Sequence[str],
            workers: int | None = None, *, scheduler: str | None = None, quiet: bool = False,
            label: str = "bench",
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
    """``[fn(item) for item in items]``, in that order, spread over processes.

    ``scheduler`` is the address of a running Dask scheduler (``dask scheduler`` with its
    ``dask worker`` processes, on this machine or others), which runs the items on its
    workers. Without one, a Dask LocalCluster of ``workers`` single-threaded processes
    (default: one per core) runs them here and is shut down afterwards; ``workers`` = 1,
    or at most one item, runs in this process. Every item is a pure function of its
    arguments (a seed travels with it), so where it runs changes no number. ``fn`` must be
    importable by name on the workers (a module-level function of ``commander``);
    ``notes[k]`` is what the progress bar shows when item k is done.

    The local cluster's workers are fresh processes (Dask spawns them), so a script that
    calls this needs the usual ``if __name__ == "__main__":`` guard, and each worker pays
    its imports once: seconds, against the minutes of a table.

    ``on_result(k, result)`` is called here, in this process, as each item finishes (in
    the order they finish), e.g. to keep a journal that an interrupted campaign resumes
    from.
    """
    workers = (os.cpu_count() or 1) if workers is None else max(1, int(workers))
    bar = Progress(len(items), label, quiet)
    results: list[Any] = [None] * len(items)
    dd = _distributed()

    def done(k: int, result: Any) -> None:
        results[k] = result
        if on_result is not None:
            on_result(k, result)
        bar.update(notes[k])

    if scheduler is None and (workers == 1 or len(items) <= 1):
        for k, item in enumerate(items):
            done(k, fn(item))
        return results
    if dd is None:
        if scheduler is not None:
            raise RuntimeError(f"--scheduler {scheduler}: dask.distributed is not installed "
                               "(pip install 'dask[distributed]')")
        with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init) as pool:
            futures = {pool.submit(fn, item): k for k, item in enumerate(items)}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
        return results
    with contextlib.ExitStack() as stack:
        if scheduler is None:
            import dask

            restore = stack.enter_context(_environ_kept())
            stack.enter_context(dask.config.set(
                {"distributed.nanny.pre-spawn-environ": _spawn_environ()}))
            cluster = stack.enter_context(dd.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.ERROR,
                # no dashboard, and its HTTP endpoint on any free local port, not 8787
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}))
            restore()
            client = stack.enter_context(dd.Client(cluster))
        else:
            client = stack.enter_context(dd.Client(scheduler))
        futures = client.map(_on_worker, [fn] * len(items), items, pure=False)
        index = {fut.key: k for k, fut in enumerate(futures)}
        for fut in dd.as_completed(futures):
            result = fut.result()
            fut.release()  # the worker may forget a result once it is here
            done(index[fut.key], result)
    return results


def run_jobs(jobs: Sequence[Job], workers: int | None = None, *, quiet: bool = False,
             label: str = "bench", scheduler: str | None = None) -> list[dict]:
    """Fly ``jobs`` (see :func:`run_map`: here, on a local Dask cluster, or on the one at
    ``scheduler``); results in job order."""
    return run_map(run_job, jobs, [f"{j.method} {j.instance.scenario}" for j in jobs],
                   workers, scheduler=scheduler, quiet=quiet, label=label)


def code_digest() -> str:
    """SHA-256 of everything that decides how a simulated run flies: every Python source of
    the ``commander`` and ``sitl`` packages, and the versions of the numerical libraries.

    Deliberately coarse (an edited comment changes it too): a result stamped with it is
    only ever reused by exactly the code that produced it.
    """
    import importlib.metadata as md

    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for package in ("commander", "sitl"):
        for path in sorted((root / package).rglob("*.py")):
            h.update(path.relative_to(root).as_posix().encode() + b"\0")
            h.update(path.read_bytes() + b"\0")
    for dist in ("numpy", "scipy", "numba", "osqp"):
        try:
            version = md.version(dist)
        except md.PackageNotFoundError:
            version = "-"
        h.update(f"{dist}={version}\0".encode())
    return h.hexdigest()


def machine_info() -> dict:
    """What the numbers were measured on."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import scipy

    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__,
            "platform": platform.platform()}
    try:
        import numba

        info["numba"] = numba.__version__
    except ImportError:
        info["numba"] = None
    return info
