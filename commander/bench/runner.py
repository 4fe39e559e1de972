"""Flying the bench's jobs: one (instance, method) per :class:`Job`, run by
:func:`run_job`, spread over processes by :func:`run_jobs` with a progress bar, and a
record of the machine that measured them (:func:`machine_info`).
"""

from __future__ import annotations

import os
import platform
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scenarios import Instance, method_mission


@dataclass(frozen=True)
class Job:
    instance: Instance
    method: str
    keep_trajectory: bool = False


def run_job(job: Job) -> dict:
    """Fly one (instance, method) and return what the tables and figures need.

    Top-level so a process pool can pickle it.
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
    """One process per core: keep each worker's compiled kernels on one thread."""
    try:
        import numba

        numba.set_num_threads(1)
    except Exception:  # numba absent or already fixed: nothing to do
        pass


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


def run_jobs(jobs: Sequence[Job], workers: int | None = None, *, quiet: bool = False,
             label: str = "bench") -> list[dict]:
    """Run ``jobs`` over ``workers`` processes (default: every core); results in job order."""
    workers = (os.cpu_count() or 1) if workers is None else max(1, int(workers))
    bar = Progress(len(jobs), label, quiet)
    results: list[dict | None] = [None] * len(jobs)
    if workers == 1 or len(jobs) == 1:
        for k, job in enumerate(jobs):
            results[k] = run_job(job)
            bar.update(f"{job.method} {job.instance.scenario}")
        return results  # type: ignore[return-value]
    with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init) as pool:
        futures = {pool.submit(run_job, job): k for k, job in enumerate(jobs)}
        for fut in as_completed(futures):
            k = futures[fut]
            results[k] = fut.result()
            bar.update(f"{jobs[k].method} {jobs[k].instance.scenario}")
    return results  # type: ignore[return-value]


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
