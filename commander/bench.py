"""Reproduction of the paper's comparison (seed Tables 2 and 3, Figures 9 and 10).

Every number comes from the in-process simulator (:func:`commander.sim.simulate`): each
method flies the same missions with the same seeds, the same measurement noise and link
delay, and the same solver budget (population 20, 100 iterations). Nothing is tuned per
method; the controller gains are the missions' own and identical for every method.

    swarm bench table2 [--seeds 20] [--methods ...] [--mission ...] [--out DIR] [--json F]
    swarm bench table3 [--seeds 20]
    swarm bench convergence [--seeds 10] [--problems 8]
    swarm bench solver [--sizes 20,100,500,1000]

Python use: :func:`table2`, :func:`table3`, :func:`convergence`, :func:`solver_timing`
return plain dicts (the JSON written by ``--json``) and write Markdown/PNG/CSV to ``out``.

Honesty rules kept here, not left to the reader:

* A run that never recovers (``recovery_time_s`` None) or never completes
  (``total_time_s`` None) is counted as such: it is left out of the mean, and the cell
  says how many runs it concerns (``n/r 3/20``). It is never replaced by a number.
* The Wilcoxon signed-rank test pairs runs by seed (same mission instance, same seed).
  For the censored metrics a not-recovered run ranks worse than every recovered one
  (it is censored at +inf, which a rank test can use); two censored runs tie.
* Test seeds start at :data:`SEED_BASE` (1000), away from the seeds used while the
  missions were written (0 and a few more), so nothing was tuned on them.

Scenarios (DESIGN §6): ``paper_20`` (the 20-vehicle reconstruction of the real-flight
setup), ``narrow_passage`` (grid -> column -> grid through a corridor) and
``random_obstacles``, a family built from ``paper_20`` by :func:`random_obstacle_mission`:
instance k has its own pillar layout drawn from seed k, so no single layout decides the
ranking. Table 3 adds ``paper_20_stacked`` (:func:`stacked_mission`), two layers one above
the other, where the downwash model acts.

Methods are registry names; ``name@mode`` flies a method in the other search mode
(``ivya-nash@joint``, ``ipso@per-vehicle``: the ablation of benchmarks/results/ablation).
:func:`rerender` rebuilds a table's Markdown from its JSON without flying again.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from commander.mission import Mission

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = ROOT / "missions"
DEFAULT_OUT = Path("benchmarks") / "results"

SEED_BASE = 1000
"""First test seed. Seeds below it were used while writing the missions and the code."""

TABLE2_METHODS = ("ivya-nash", "apf", "ipso", "aco", "ga")
"""The paper's Table 2 columns, in its order."""
TABLE3_METHODS = ("ivya-nash", "apf")
CONVERGENCE_METHODS = ("ivya-nash", "ivya", "ipso", "ga", "aco")
"""Figure 9: IVYA-C (``ivya-nash``), the original IVYA and the population baselines."""
SCENARIOS = ("paper_20", "narrow_passage", "random_obstacles")
TABLE3_SCENARIOS = ("paper_20", "paper_20_stacked")
"""Table 3: the reconstruction as flown (one layer) and in two stacked layers, where the
downwash model acts (see :func:`stacked_mission`)."""

LABELS = {"ivya-nash": "IVYA-Nash", "apf": "Improved APF", "ipso": "IPSO", "aco": "ACO",
          "ga": "GA", "ivya": "IVYA"}
CONVERGENCE_LABELS = {**LABELS, "ivya-nash": "IVYA-C"}

BUDGET = {"population": 20, "iterations": 100}
"""Solver budget of every game method (seed Table 1)."""
COMMON = {
    "simulation": {"pos_noise": 0.05, "vel_noise": 0.05, "delay": 0.02, "arrival_hold": 3.0},
    "metrics": {"eps_rec": 0.15, "rec_hold": 1.0},
}
"""Conditions applied to every scenario: the paper's noise and delay (App. A.2), one
recovery tolerance (0.15 m: above the slot-error floor that 5 cm position noise leaves,
see missions/paper_20.yaml), and a 3 s arrival hold. The run ends by the arrival rule of
``commander.arrival`` (the one ``swarm run`` uses): over the hold, every vehicle's
low-passed slot error, as the ground station sees it, within 0.2 m in at least 90 % of the
ticks; with the missions' 1 s a method that closes the last few centimetres only when the
leader stops (APF, which lags its slot in steady flight) would be cut off before its 1 s
recovery hold could be observed."""

PAPER_TABLE2: dict[str, dict[str, float]] = {
    "avg_path_length_m": {"ivya-nash": 27.05, "apf": 25.70, "ipso": 25.91, "aco": 29.21,
                          "ga": 26.10},
    "formation_accuracy_pct": {"ivya-nash": 95.63, "apf": 96.51, "ipso": 92.91, "aco": 94.51,
                               "ga": 92.42},
    "recovery_time_s": {"ivya-nash": 6.4, "apf": 7.6, "ipso": 7.2, "aco": 7.8, "ga": 7.1},
    "total_time_s": {"ivya-nash": 15.42, "apf": 17.89, "ipso": 17.51, "aco": 16.80,
                     "ga": 17.22},
}
"""Seed Table 2 (simulation, MATLAB)."""
PAPER_TABLE3: dict[str, dict[str, float | None]] = {
    "0.1": {"ivya-nash": 85.0, "apf": 45.0},
    "0.15": {"ivya-nash": 95.0, "apf": 60.0},
    "0.3": {"ivya-nash": 100.0, "apf": 75.0},
    "terminal_error_mean_cm": {"ivya-nash": 5.39, "apf": 99.1},
    "terminal_error_median_cm": {"ivya-nash": 5.12, "apf": None},
}
"""Seed Table 3 and Figure 14 (real flight, 20 vehicles)."""


@dataclass(frozen=True)
class Metric:
    """One row of a table: which metrics key, how to print it, which way is better."""

    key: str
    label: str
    digits: int = 2
    scale: float = 1.0
    better: str = "lower"
    """"lower" or "higher" (for the verdicts); "none" for descriptive rows."""
    missing: str = ""
    """Short tag of a run without a value ("n/r": not recovered, "n/c": not completed)."""
    censored: bool = False
    """A missing value is the worst outcome (ranks last in the signed-rank test)."""
    paper: str | None = None
    """Key of PAPER_TABLE2 / PAPER_TABLE3 shown beside it."""


TABLE2_METRICS = (
    Metric("avg_path_length_m", "Average path length [m]", paper="avg_path_length_m"),
    Metric("formation_accuracy_pct", "Formation accuracy, seed form [%]", better="higher",
           paper="formation_accuracy_pct"),
    Metric("formation_accuracy_invariant_pct", "Formation accuracy, frame-invariant [%]",
           better="higher"),
    Metric("recovery_time_s", "Recovery time [s]", missing="n/r", censored=True,
           paper="recovery_time_s"),
    Metric("total_time_s", "Total time [s]", missing="n/c", censored=True,
           paper="total_time_s"),
    Metric("collisions", "Collisions (pair contacts)", digits=1),
    Metric("min_separation_m", "Minimum separation [m]", better="higher"),
    Metric("min_obstacle_clearance_m", "Minimum obstacle clearance [m]", better="higher"),
    Metric("terminal_error_mean_m", "Terminal error, mean [cm]", digits=1, scale=100.0),
    Metric("nash_gap_mean", "Nash gap (mean per tick)", digits=4),
    Metric("solver_ms_p50", "Solver time per tick, median [ms]", better="none"),
)
TABLE3_METRICS = (
    Metric("within_0.1", "T = 0.1 m [%]", digits=1, better="higher", paper="0.1"),
    Metric("within_0.15", "T = 0.15 m [%]", digits=1, better="higher", paper="0.15"),
    Metric("within_0.3", "T = 0.3 m [%]", digits=1, better="higher", paper="0.3"),
    Metric("terminal_error_mean_m", "Terminal error, mean [cm]", digits=2, scale=100.0,
           paper="terminal_error_mean_cm"),
    Metric("terminal_error_median_m", "Terminal error, median [cm]", digits=2, scale=100.0,
           paper="terminal_error_median_cm"),
    Metric("collisions", "Collisions (pair contacts)", digits=1),
    Metric("min_separation_m", "Minimum separation [m]", better="higher"),
)


# ---------------------------------------------------------------------------------------
# Scenarios


def _mission_path(name: str) -> Path:
    p = Path(name)
    return p if p.suffix in (".yaml", ".yml") else MISSIONS / f"{name}.yaml"


def random_obstacle_mission(layout_seed: int, base: Mission | None = None, *,
                            count: tuple[int, int] = (3, 5),
                            radius: tuple[float, float] = (0.2, 0.35),
                            north: tuple[float, float] = (5.0, 12.0),
                            east: tuple[float, float] = (-2.5, 2.5),
                            gap: float = 1.0, start_clearance: float = 2.0) -> Mission:
    """Instance ``layout_seed`` of the randomized-obstacle family.

    The paper mission (``paper_20``) with its three pillars replaced by 3-5 pillars of
    radius 0.2-0.35 m, centres uniform in north 5-12 m and east -2.5..2.5 m (the grid is
    4 m wide, so every pillar stands in the swarm's path). Pillars are drawn one by one and
    redrawn until they keep ``gap`` (1 m) of free space to every other pillar (a vehicle
    of 0.3 m fits between any two) and ``start_clearance`` (2 m) from every vehicle of
    the start layout; the final slots (north 16.2-19.8 m) are far behind the last one.
    The layout depends on ``layout_seed`` only, through its own generator.
    """
    from commander.mission import load_mission, parse_mission

    base = load_mission(MISSIONS / "paper_20.yaml") if base is None else base
    rng = np.random.default_rng([0x0B57AC1E, int(layout_seed)])
    start = base.initial_positions()[:, :2]  # (N, 2) north, east
    k = int(rng.integers(count[0], count[1] + 1))
    pillars: list[tuple[float, float, float]] = []
    for _ in range(10_000):  # rejection sampling; a layout needs a few dozen draws at most
        if len(pillars) == k:
            break
        r = float(rng.uniform(*radius))
        c = np.array([rng.uniform(*north), rng.uniform(*east)])
        far_from_start = np.min(np.linalg.norm(start - c, axis=1)) - r >= start_clearance
        apart = all(np.hypot(c[0] - n0, c[1] - e0) - r - r0 >= gap for n0, e0, r0 in pillars)
        if far_from_start and apart:
            pillars.append((float(c[0]), float(c[1]), r))
    else:  # pragma: no cover - the region holds 5 pillars easily
        raise RuntimeError(f"no obstacle layout for seed {layout_seed}")
    data = base.to_dict()
    data["name"] = f"random_obstacles_{layout_seed}"
    data["description"] = (f"paper_20 with {k} random pillars (layout seed {layout_seed})")
    data["obstacles"] = [
        {"type": "pillar", "center": [round(n0, 3), round(e0, 3)], "radius": round(r0, 3),
         "height": 3.0, "name": f"pillar {j}"}
        for j, (n0, e0, r0) in enumerate(sorted(pillars))
    ]
    return parse_mission(data, source=data["name"])


def stacked_mission(base: Mission | None = None, *, layer_gap: float = 0.8) -> Mission:
    """``paper_20_stacked``: the paper mission flown as two layers of 2 x 5 vehicles, the
    upper layer ``layer_gap`` (0.8 m) straight above the lower one.

    The seed blames APF's real-flight failures on aerodynamic interference "especially
    among vertically stacked drones" and flies a dual-layer formation (its Fig. 12c); in
    the single-layer reconstruction no vehicle is ever under another, so the downwash
    model has nothing to act on. Here every lower vehicle sits in the downwash of the one
    above it (radius 0.3 m, depth 1.5 m, 2 m/s^2 at the rotor fading to 0 at 1.5 m: ~0.9
    m/s^2 at 0.8 m). The vehicles take off from the same 4 x 5 ground grid and assemble
    into the layers during a 6 s hover before the leader moves.
    """
    from commander.mission import load_mission, parse_mission

    base = load_mission(MISSIONS / "paper_20.yaml") if base is None else base
    data = base.to_dict()
    offsets = [[fwd, right, down] for down in (0.0, -layer_gap) for fwd in (0.6, -0.6)
               for right in (-2.0, -1.0, 0.0, 1.0, 2.0)]
    data["name"] = "paper_20_stacked"
    data["description"] = "paper_20 as two stacked layers of 2 x 5 (downwash acts)"
    data["formations"] = [{"shape": "custom", "offsets": offsets, "spacing": 1.0,
                           "at": "start"}]
    data["leader"] = {**data["leader"], "start_delay": 6.0}
    data["simulation"] = {**data["simulation"],
                          "downwash": {"radius": 0.3, "depth": 1.5, "accel": 2.0}}
    return parse_mission(data, source=data["name"])


def apply_common(mission: Mission, **overrides: Any) -> Mission:
    """The mission under the bench's common conditions (COMMON, BUDGET) plus overrides."""
    merged: dict[str, Any] = {k: dict(v) for k, v in COMMON.items()}
    merged["solver"] = {**mission.to_dict().get("solver", {}), **BUDGET, "warm_start": False}
    for key, value in overrides.items():
        if key in ("population", "iterations", "mode"):
            merged["solver"][key] = value
        elif key in ("time_limit", "pos_noise", "vel_noise", "delay"):
            merged["simulation"][key] = value
        elif isinstance(value, dict) and key in merged:
            merged[key].update(value)
        else:
            merged[key] = value
    return mission.with_overrides(**merged)


@dataclass(frozen=True)
class Instance:
    """One mission instance of a scenario flown with one seed by every method."""

    scenario: str
    index: int
    seed: int
    mission: dict
    """Mission.to_dict() (picklable, parsed again in the worker)."""


def scenario_instances(scenario: str, seeds: Sequence[int], **overrides: Any) -> list[Instance]:
    """The instances of ``scenario`` for ``seeds``.

    Fixed missions (a name in ``missions/``, a YAML path or ``paper_20_stacked``, see
    :func:`stacked_mission`) are the same mission with each seed; ``random_obstacles``
    instance k is layout ``seeds[k]`` flown with seed ``seeds[k]``.
    """
    from commander.mission import load_mission

    out = []
    if scenario == "random_obstacles":
        base = load_mission(MISSIONS / "paper_20.yaml")
        for k, s in enumerate(seeds):
            m = apply_common(random_obstacle_mission(s, base), **overrides)
            out.append(Instance(scenario, k, int(s), m.to_dict()))
        return out
    base = stacked_mission() if scenario == "paper_20_stacked" else \
        load_mission(_mission_path(scenario))
    data = apply_common(base, **overrides).to_dict()
    return [Instance(scenario, k, int(s), data) for k, s in enumerate(seeds)]


def scenario_name(spec: str) -> str:
    """Short name of a scenario given by name or YAML path."""
    return Path(spec).stem if spec.endswith((".yaml", ".yml")) else spec


# ---------------------------------------------------------------------------------------
# Running


@dataclass(frozen=True)
class Job:
    instance: Instance
    method: str
    keep_trajectory: bool = False


def method_mission(mission: dict, method: str) -> tuple[Mission, str]:
    """The mission a method flies, and its registry name.

    ``name@mode`` (e.g. ``ivya-nash@joint``, ``ipso@per-vehicle``) flies registry method
    ``name`` in search mode ``mode`` instead of its default (an ablation, same budget): the
    mission's solver section is replaced by that method with the same population and
    iterations (IVYA-C keeps the mission's p_chaos).
    """
    from commander.mission import parse_mission

    if "@" not in method:
        return parse_mission(mission, source=mission.get("name", "bench")), method
    name, mode = method.split("@", 1)
    data = dict(mission)
    old = dict(mission.get("solver", {}))
    new = {"name": name, "mode": mode, "population": old.get("population", 20),
           "iterations": old.get("iterations", 100), "warm_start": False}
    if name == old.get("name") and "p_chaos" in old:
        new["p_chaos"] = old["p_chaos"]
    data["solver"] = new
    return parse_mission(data, source=f"{mission.get('name', 'bench')} ({method})"), name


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


# ---------------------------------------------------------------------------------------
# Statistics


def metric_value(metrics: dict, key: str) -> float | None:
    """A metric of one run as a float, or None when the run has none (n/r, n/c)."""
    if key.startswith("within_"):
        v = (metrics.get("accuracy_within_pct") or {}).get(key[len("within_"):])
    else:
        v = metrics.get(key)
    return None if v is None else float(v)


def summarize(values: Sequence[float | None]) -> dict:
    """mean, std (population, ddof 0), count of runs with and without a value, per-seed."""
    vals = [None if v is None or not math.isfinite(v) else float(v) for v in values]
    have = np.array([v for v in vals if v is not None], float)
    return {
        "mean": float(have.mean()) if have.size else None,
        "std": float(have.std()) if have.size else None,
        "median": float(np.median(have)) if have.size else None,
        "n": int(have.size),
        "missing": int(len(vals) - have.size),
        "values": vals,
    }


def paired_wilcoxon(ours: Sequence[float | None], theirs: Sequence[float | None], *,
                    censored: bool = False) -> dict:
    """Two-sided Wilcoxon signed-rank test of paired runs (same instance, same seed).

    Missing values: with ``censored`` (the missing value is the worst outcome, +inf) a
    pair with one missing value gets a difference larger in magnitude than any finite one,
    with its sign; a pair with both missing ties (difference 0, dropped as scipy's
    'wilcox' zero method does). Without ``censored`` pairs with a missing value are left
    out. Returns p (None if fewer than 2 informative pairs), the number of pairs used and
    the median paired difference ours - theirs over the pairs with both values, and the
    direction of the test: the sign of R+ - R- (the signed-rank sum of ours - theirs),
    which still says who is ahead when most pairs tie and the median difference is 0.
    """
    from scipy.stats import rankdata, wilcoxon

    a = np.array([np.nan if v is None else v for v in ours], float)
    b = np.array([np.nan if v is None else v for v in theirs], float)
    both = np.isfinite(a) & np.isfinite(b)
    d = np.where(both, a - b, np.nan)
    finite = np.abs(d[both])
    big = (finite.max() if finite.size else 0.0) * 2.0 + 1.0
    if censored:
        d = np.where(np.isnan(a) & np.isfinite(b), big, d)  # ours missing: ours worse
        d = np.where(np.isfinite(a) & np.isnan(b), -big, d)
        d = np.where(np.isnan(a) & np.isnan(b), 0.0, d)
    d = d[np.isfinite(d)]
    used = int(d.size)
    med = float(np.median(a[both] - b[both])) if both.any() else None
    nz = d[d != 0]
    ranks = rankdata(np.abs(nz))
    direction = int(np.sign(np.sum(np.sign(nz) * ranks))) if nz.size else 0
    out = {"p": None, "pairs": used, "nonzero": int(nz.size), "median_diff": med,
           "direction": direction}
    if nz.size >= 2:
        out["p"] = float(wilcoxon(nz, zero_method="wilcox", alternative="two-sided").pvalue)
    return out


def aggregate(results: Sequence[dict], metrics: Sequence[Metric], methods: Sequence[str],
              reference: str = "ivya-nash") -> dict:
    """Per scenario: method -> metric -> summary, and reference vs each other -> Wilcoxon.

    Values are listed in instance order, so index k of every method is the same seed.
    """
    scen: dict[str, dict] = {}
    for r in results:
        scen.setdefault(r["scenario"], {}).setdefault(r["method"], {})[r["index"]] = r
    out: dict[str, dict] = {}
    for name, by_method in scen.items():
        idx = sorted(set().union(*(set(v) for v in by_method.values())))
        table: dict[str, dict] = {}
        raw: dict[str, dict[str, list]] = {}
        for method in methods:
            runs = by_method.get(method)
            if runs is None:
                continue
            table[method] = {}
            raw[method] = {}
            for m in metrics:
                vals = [metric_value(runs[k]["metrics"], m.key) if k in runs else None
                        for k in idx]
                raw[method][m.key] = vals
                table[method][m.key] = summarize(vals)
            table[method]["seeds"] = [runs[k]["seed"] for k in idx if k in runs]
            table[method]["completed"] = int(sum(bool(runs[k]["metrics"].get("completed"))
                                                 for k in idx if k in runs))
            table[method]["wall_s_mean"] = float(np.mean([runs[k]["wall_s"] for k in idx
                                                          if k in runs]))
        tests: dict[str, dict] = {}
        if reference in raw:
            for method in raw:
                if method == reference:
                    continue
                tests[method] = {m.key: paired_wilcoxon(raw[reference][m.key],
                                                        raw[method][m.key], censored=m.censored)
                                 for m in metrics}
        out[name] = {"methods": table, "wilcoxon": tests, "instances": len(idx)}
    return out


# ---------------------------------------------------------------------------------------
# Formatting


def format_cell(s: dict, m: Metric) -> str:
    """``mean ± std``; runs without a value are counted beside it, never averaged."""
    total = s["n"] + s["missing"]
    tag = f"{m.missing or 'n/a'} {s['missing']}/{total}"
    if s["n"] == 0:
        return tag
    mean, std = s["mean"] * m.scale, s["std"] * m.scale
    text = f"{mean:.{m.digits}f} ± {std:.{m.digits}f}"
    return f"{text} ({tag})" if s["missing"] else text


def _fmt_p(p: float | None) -> str:
    if p is None:
        return "–"
    return f"{p:.1e}" if p < 1e-3 else f"{p:.3f}"


def markdown_table(agg: dict, metrics: Sequence[Metric], methods: Sequence[str],
                   paper: dict | None, title: str) -> str:
    """One scenario's table: metrics as rows (as the paper), ours and the paper's per method."""
    table = agg["methods"]
    methods = [m for m in methods if m in table]
    head = ["Metric"]
    for method in methods:
        head.append(_lbl(method))
        if paper is not None:
            head.append("paper")
    lines = [f"#### {title}", "", "| " + " | ".join(head) + " |",
             "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for m in metrics:
        row = [m.label]
        for method in methods:
            row.append(format_cell(table[method][m.key], m))
            if paper is not None:
                pv = paper.get(m.paper, {}).get(method) if m.paper else None
                row.append("" if pv is None else f"{pv:g}")
        lines.append("| " + " | ".join(row) + " |")
    row = ["Completed runs"]
    for method in methods:
        row.append(f"{table[method]['completed']}/{agg['instances']}")
        if paper is not None:
            row.append("")
    lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def markdown_wilcoxon(agg: dict, metrics: Sequence[Metric], title: str,
                      reference: str = "ivya-nash") -> str:
    """p-values of the reference against each baseline, with who is better where p < 0.05."""
    tests = agg["wilcoxon"]
    if not tests:
        return ""
    others = list(tests)
    lines = [f"#### {title}", "",
             "| Metric | " + " | ".join(f"vs {_lbl(o)}" for o in others) + " |",
             "|---|" + "---:|" * len(others)]
    for m in metrics:
        row = [m.label]
        for o in others:
            t = tests[o][m.key]
            row.append(f"{_fmt_p(t['p'])} {_verdict(t, m, reference, o)}".strip())
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", f"p: two-sided Wilcoxon signed-rank over paired seeds; "
              f"**+** {_lbl(reference)} better, **−** worse (p < 0.05; direction from the "
              "signed-rank sum); censored metrics rank n/r and n/c runs last; – : no "
              "informative pairs (all tied)."]
    return "\n".join(lines) + "\n"


def _verdict(t: dict, m: Metric, reference: str, other: str) -> str:
    if t["p"] is None or t["p"] >= 0.05 or m.better == "none":
        return ""
    d = t.get("direction", 0)
    if d == 0:
        return ""
    ours_better = (d < 0) if m.better == "lower" else (d > 0)
    return "**+**" if ours_better else "**−**"


def verdict(agg: dict, metric: Metric, other: str, reference: str = "ivya-nash") -> str:
    """"better" / "worse" / "no difference" of the reference against ``other`` (p < 0.05)."""
    t = agg["wilcoxon"].get(other, {}).get(metric.key)
    if t is None:
        return "n/a"
    v = _verdict(t, metric, reference, other)
    return {"**+**": "better", "**−**": "worse"}.get(v, "no significant difference")


# ---------------------------------------------------------------------------------------
# Figures


def _lbl(method: str, labels: dict | None = None) -> str:
    name, _, mode = method.partition("@")
    base = (labels or LABELS).get(name, name)
    return f"{base} ({mode})" if mode else base


def trajectories_figure(path: Path, runs: Sequence[dict], obstacles, title: str) -> Path:
    """Figure 10's analogue: top views of every method's run of the same seed."""
    import matplotlib.pyplot as plt

    from commander.plot import draw_obstacles_top

    n = len(runs)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 5.2), sharey=True, squeeze=False)
    for ax, r in zip(axes[0], runs, strict=True):
        draw_obstacles_top(ax, obstacles)
        pos, act, slots = r["pos"], r["active"], r["slots"]
        cmap = plt.get_cmap("viridis", max(pos.shape[1], 2))
        for i in range(pos.shape[1]):
            m = act[:, i] & np.isfinite(pos[:, i, 0])
            ax.plot(pos[m, i, 1], pos[m, i, 0], lw=0.7, color=cmap(i))
        ax.scatter(slots[-1, :, 1], slots[-1, :, 0], marker="^", s=12, facecolor="none",
                   edgecolor="crimson", label="final slots")
        met = r["metrics"]
        rec = met.get("recovery_time_s")
        rec_text = ("no obstacle met" if not met.get("obstacle_encountered", True)
                    else "recovery n/r" if rec is None else f"recovery {rec:.1f} s")
        ax.set_title(f"{_lbl(r['method'])}\n{rec_text}, {met.get('collisions')} coll.",
                     fontsize=9)
        ax.set_xlabel("east [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("north [m]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def error_series(runs: Sequence[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (T,), mean (T,), std (T,)) of the formation error over runs, on the longest time
    grid; a run that has ended no longer counts (NaN)."""
    longest = max(runs, key=lambda r: len(r["t"]))
    t = np.asarray(longest["t"], float)
    mat = np.full((len(runs), t.size), np.nan)
    for k, r in enumerate(runs):
        e = np.asarray(r["formation_error"], float)
        mat[k, : e.size] = e
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return t, np.nanmean(mat, axis=0), np.nanstd(mat, axis=0)


def formation_error_figure(path: Path, by_method: dict[str, list[dict]], title: str) -> Path:
    """Mean formation error over time per method (mean over seeds)."""
    from commander import plot

    series = {}
    for method, runs in by_method.items():
        t, mean, _ = error_series(runs)
        series[f"{_lbl(method)} ({len(runs)} seeds)"] = (t, mean)
    return plot.formation_error(path, series, title=title)


# ---------------------------------------------------------------------------------------
# Machine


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


def _write_json(path: Path | None, data: dict) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


# ---------------------------------------------------------------------------------------
# Table 2


@dataclass
class BenchConfig:
    """What a table run does; the defaults are the committed results."""

    seeds: int = 20
    seed_base: int = SEED_BASE
    methods: Sequence[str] = TABLE2_METHODS
    scenarios: Sequence[str] = SCENARIOS
    out: Path | None = DEFAULT_OUT
    json_path: Path | None = None
    workers: int | None = None
    quiet: bool = False
    figures: bool = True
    overrides: dict = field(default_factory=dict)
    """Extra mission overrides for every instance (tests: iterations, time_limit)."""

    def seed_list(self) -> list[int]:
        return list(range(self.seed_base, self.seed_base + self.seeds))


def _run_tables(cfg: BenchConfig, metrics: Sequence[Metric], label: str
                ) -> tuple[list[Instance], list[dict], dict, float]:
    instances: list[Instance] = []
    for spec in cfg.scenarios:
        insts = scenario_instances(spec, cfg.seed_list(), **cfg.overrides)
        name = scenario_name(spec)
        instances += [Instance(name, i.index, i.seed, i.mission) for i in insts]
    jobs = [Job(inst, method, keep_trajectory=cfg.figures and inst.index == 0)
            for inst in instances for method in cfg.methods]
    t0 = time.perf_counter()
    results = run_jobs(jobs, cfg.workers, quiet=cfg.quiet, label=label)
    wall = time.perf_counter() - t0
    return instances, results, aggregate(results, metrics, cfg.methods), wall


def _meta(cfg: BenchConfig, command: str, wall: float, instances: Sequence[Instance]) -> dict:
    scen = {}
    for inst in instances:
        if inst.index == 0:
            m = inst.mission
            scen[inst.scenario] = {"description": m.get("description", ""),
                                   "vehicles": m["vehicles"]["count"],
                                   "obstacles_first_instance": m.get("obstacles", [])}
    return {"command": command, "seeds": cfg.seed_list(), "methods": list(cfg.methods),
            "budget": BUDGET, "common_conditions": COMMON, "overrides": cfg.overrides,
            "scenarios": scen, "wall_time_s": wall, "machine": machine_info(),
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}


def _budget_text(instances: Sequence[Instance]) -> str:
    pairs = sorted({(i.mission["solver"]["population"], i.mission["solver"]["iterations"])
                    for i in instances})
    return "; ".join(f"Budget population {p}, {it} iterations" for p, it in pairs)


def _figures(cfg: BenchConfig, results: Sequence[dict], instances: Sequence[Instance],
             prefix: str) -> list[str]:
    from commander.mission import parse_mission

    out = Path(cfg.out)
    files = []
    for name in dict.fromkeys(i.scenario for i in instances):
        first = next(i for i in instances if i.scenario == name and i.index == 0)
        obstacles = parse_mission(first.mission).obstacle_set()
        runs0 = [r for r in results if r["scenario"] == name and r["index"] == 0 and "pos" in r]
        runs0.sort(key=lambda r: list(cfg.methods).index(r["method"]))
        if runs0:
            p = out / f"{prefix}_trajectories_{name}.png"
            trajectories_figure(p, runs0, obstacles,
                                f"{name}: every method, seed {first.seed}")
            files.append(p.name)
        by_method = {m: [r for r in results if r["scenario"] == name and r["method"] == m]
                     for m in cfg.methods}
        by_method = {m: v for m, v in by_method.items() if v}
        p = out / f"{prefix}_formation_error_{name}.png"
        formation_error_figure(p, by_method, f"{name}: mean slot error (mean over seeds)")
        files.append(p.name)
        p = out / f"{prefix}_formation_error_{name}.csv"
        with p.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["method", "t_s", "mean_error_m", "std_error_m"])
            for m, runs in by_method.items():
                t, mean, std = error_series(runs)
                step = max(1, int(round(0.5 / max(float(t[1] - t[0]) if t.size > 1 else 1, 1e-9))))
                for k in range(0, t.size, step):  # every 0.5 s keeps the CSV small
                    if np.isfinite(mean[k]):
                        w.writerow([m, f"{t[k]:.2f}", f"{mean[k]:.4f}", f"{std[k]:.4f}"])
        files.append(p.name)
    return files


def _seed_text(meta: dict) -> str:
    seeds = meta["seeds"]
    return f"{len(seeds)} seeds per scenario, seeds {seeds[0]}-{seeds[-1]}"


def _budget_of(meta: dict) -> str:
    over = meta.get("overrides", {})
    pop = over.get("population", meta["budget"]["population"])
    its = over.get("iterations", meta["budget"]["iterations"])
    return f"Budget population {pop}, {its} iterations"


def _tables_markdown(data: dict, title: str, intro: str, metrics, paper,
                     versus: str) -> str:
    """Heading, intro and, per scenario, the table and its Wilcoxon p values."""
    meta = data["meta"]
    parts = [f"### {title} reproduction ({_seed_text(meta)})", "",
             f"Regenerate: `{meta['command']}`. {_budget_of(meta)}{intro}", ""]
    for name, agg in data["scenarios"].items():
        parts.append(markdown_table(agg, metrics, meta["methods"], paper,
                                    f"Scenario `{name}`"))
        parts.append(markdown_wilcoxon(agg, metrics, f"Scenario `{name}`: IVYA-Nash vs {versus}"))
    return "\n".join(parts)


def table2_markdown(data: dict) -> str:
    """The Markdown of a table2 JSON (what ``table2.md`` holds)."""
    return _tables_markdown(
        data, "Table 2",
        " for every game method; noise σ 5 cm / 5 cm/s, delay 20 ms; recovery tolerance "
        "0.15 m (1 s hold); runs end after a 3 s window in which every vehicle's low-passed "
        "slot error, as the ground sees it, was within 0.2 m in 90 % of the ticks. Cells: "
        "mean ± std over seeds; `n/r k/N`: k runs not recovered (left out of "
        "the mean); `n/c`: not completed. Paper columns: seed Table 2 (its own scenario, "
        "unpublished).", TABLE2_METRICS, PAPER_TABLE2, "the others")


def table3_markdown(data: dict) -> str:
    """The Markdown of a table3 JSON (what ``table3.md`` holds)."""
    return _tables_markdown(
        data, "Table 3",
        ". Share of vehicles within T of their slot at the end of the run, mean ± std over "
        "seeds; position noise σ 5 cm, downwash model on. Paper columns: seed Table 3 and "
        "Figure 14 (real flight).", TABLE3_METRICS, PAPER_TABLE3, "APF")


def rerender(json_path: Path, kind: str = "table2") -> str:
    """Recompute the tests from the per-seed values of a saved table JSON and write its
    Markdown beside it (``table2.md`` / ``table3.md``): the tables again without flying."""
    json_path = Path(json_path)
    data = json.loads(json_path.read_text())
    metrics = TABLE2_METRICS if kind == "table2" else TABLE3_METRICS
    for agg in data["scenarios"].values():
        table = agg["methods"]
        if "ivya-nash" in table:
            agg["wilcoxon"] = {
                o: {m.key: paired_wilcoxon(table["ivya-nash"][m.key]["values"],
                                           table[o][m.key]["values"], censored=m.censored)
                    for m in metrics}
                for o in table if o != "ivya-nash"}
    md = table2_markdown(data) if kind == "table2" else table3_markdown(data)
    (json_path.parent / f"{kind}.md").write_text(md)
    _write_json(json_path, data)
    return md


def table2(cfg: BenchConfig | None = None, command: str = "swarm bench table2") -> dict:
    """Seed Table 2 on every scenario: every method, the same seeds, mean ± std.

    Writes ``table2.md`` (and figures) to ``cfg.out`` and the JSON to ``cfg.json_path``;
    returns the JSON: {"meta", "paper", "scenarios": {name: {"methods": {method: {metric:
    {mean, std, median, n, missing, values}}}, "wilcoxon": {baseline: {metric: {p, ...}}}}}}.
    """
    cfg = cfg or BenchConfig()
    instances, results, agg, wall = _run_tables(cfg, TABLE2_METRICS, "table2")
    data = {"meta": _meta(cfg, command, wall, instances), "paper": PAPER_TABLE2,
            "scenarios": agg}
    md = table2_markdown(data)
    if cfg.out is not None:
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        if cfg.figures:
            data["meta"]["figures"] = _figures(cfg, results, instances, "table2")
        (out / "table2.md").write_text(md)
    _write_json(cfg.json_path, data)
    data["markdown"] = md
    return data


# ---------------------------------------------------------------------------------------
# Table 3


def table3(cfg: BenchConfig | None = None, command: str = "swarm bench table3") -> dict:
    """Seed Table 3 and Figure 14: threshold accuracy and terminal error, IVYA-Nash vs APF.

    The paper mission with position noise σ = 5 cm and the downwash model on (the seed
    blames APF's real-flight failures on aerodynamic interference), in one layer and in
    two stacked layers (TABLE3_SCENARIOS). Writes ``table3.md``.
    """
    cfg = cfg or BenchConfig(methods=TABLE3_METHODS, scenarios=TABLE3_SCENARIOS)
    cfg.overrides = {**cfg.overrides,
                     "simulation": {**cfg.overrides.get("simulation", {}), "pos_noise": 0.05,
                                    "downwash": {"radius": 0.3, "depth": 1.5, "accel": 2.0}}}
    instances, results, agg, wall = _run_tables(cfg, TABLE3_METRICS, "table3")
    data = {"meta": _meta(cfg, command, wall, instances), "paper": PAPER_TABLE3,
            "scenarios": agg}
    md = table3_markdown(data)
    if cfg.out is not None:
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        if cfg.figures:
            data["meta"]["figures"] = _figures(cfg, results, instances, "table3")
        (out / "table3.md").write_text(md)
    _write_json(cfg.json_path, data)
    data["markdown"] = md
    return data


# ---------------------------------------------------------------------------------------
# Figure 9: convergence on recorded tick problems


@dataclass(frozen=True)
class TickProblem:
    """The inputs of one recorded control tick's game."""

    t: float
    positions: np.ndarray  # (N, 3) measured positions
    v_prev: np.ndarray  # (N, 3) previous command
    slots: np.ndarray  # (N, 3) P_i(t + dt)


def record_tick_problems(mission: Mission, seed: int, count: int,
                         method: str = "ivya-nash") -> list[TickProblem]:
    """``count`` tick games from one run of ``mission``, spread over the time some vehicle
    is within the obstacles' influence (where the game has something to solve), else
    over the whole run. Slots at t + dt are the recorded slots of the next tick (the
    mission's one formation keeps its assignment)."""
    from commander.sim import simulate

    run = simulate(mission, seed=seed, solver=method)
    rec = run.record
    from commander.metrics import centre_clearance

    near = np.flatnonzero(np.any(centre_clearance(rec) <= rec.influence_distance, axis=1))
    near = near[(near >= 1) & (near < len(run.t) - 1)]
    pool = near if near.size >= count else np.arange(1, len(run.t) - 1)
    ks = np.unique(np.linspace(pool[0], pool[-1], count).round().astype(int))
    ks = [int(pool[np.argmin(np.abs(pool - k))]) for k in ks]
    return [TickProblem(float(run.t[k]), run.meas_pos[k].copy(), run.v_cmd[k - 1].copy(),
                        rec.slots[k + 1].copy()) for k in ks]


def convergence(mission: str = "paper_20", *, seeds: int = 10, problems: int = 8,
                methods: Sequence[str] = CONVERGENCE_METHODS,
                modes: Sequence[str] = ("joint", "per-vehicle"), out: Path | None = DEFAULT_OUT,
                iterations: int | None = None, quiet: bool = False,
                record_seed: int = SEED_BASE) -> dict:
    """Figure 9's analogue: best fitness against iteration on recorded tick problems.

    Each method solves each problem with ``seeds`` solver seeds (population 20, 100
    iterations) in each search mode. In ``joint`` mode (the paper's formulation) the
    history is the best potential Φ per iteration; in ``per-vehicle`` mode it is the sum
    of the vehicles' best costs against the current context, a different quantity, so
    the two modes are summarised separately. Both are shown relative to the best value
    any method found on that problem in that mode, ``(f - f_best) / |f_best|``, so
    problems of different size average. The final Φ of every solve (``res.fun``) is
    comparable across modes and is reported relative to the best Φ found by anyone.
    Writes ``convergence.png``, ``convergence.csv`` (mode, method, iteration, mean, std,
    median, p10, p90 of the relative excess over problems x seeds) and ``convergence.md``.
    """
    from commander.game import FormationGame
    from commander.mission import load_mission
    from commander.solvers import REGISTRY, solve

    m = apply_common(load_mission(_mission_path(mission)))
    iters = BUDGET["iterations"] if iterations is None else int(iterations)
    probs = record_tick_problems(m, record_seed, problems)
    params, dt, obstacles = m.game_params(), 1.0 / m.controller.rate, m.obstacle_set()
    games = [FormationGame(p.positions, p.v_prev, p.slots, obstacles, dt=dt, params=params)
             for p in probs]
    plan = [(mode, method) for mode in modes for method in methods
            if mode in REGISTRY[method].modes]
    hist: dict[tuple[str, str], np.ndarray] = {}
    phi: dict[tuple[str, str], np.ndarray] = {}
    bar = Progress(len(plan), "convergence", quiet)
    t0 = time.perf_counter()
    for mode, method in plan:
        opts = {k: v for k, v in m.solver_options(method).items() if v is not None}
        opts.update(iterations=iters, mode=mode)
        h = np.full((len(probs), seeds, iters), np.nan)  # (P, S, iters)
        f = np.full((len(probs), seeds), np.nan)  # (P, S) final Φ
        for pi, game in enumerate(games):
            for s in range(seeds):
                res = solve(game, method, np.random.default_rng([SEED_BASE, pi, s]),
                            compute_gap=False, **opts)
                hh = np.asarray(res.history, float)[:iters]
                h[pi, s, : hh.size] = hh
                h[pi, s, hh.size:] = hh[-1] if hh.size else np.nan
                f[pi, s] = game.potential(np.asarray(res.x, float))
        hist[mode, method], phi[mode, method] = h, f
        bar.update(f"{method} {mode}")
    wall = time.perf_counter() - t0
    best_phi = np.min(np.stack([v.min(axis=1) for v in phi.values()]), axis=0)  # (P,)
    phi_scale = np.maximum(np.abs(best_phi), 1e-12)
    summary: dict[str, dict[str, dict]] = {}
    for mode in dict.fromkeys(md for md, _ in plan):
        keys = [k for k in hist if k[0] == mode]
        best = np.min(np.stack([np.nanmin(hist[k], axis=(1, 2)) for k in keys]), axis=0)
        scale = np.maximum(np.abs(best), 1e-12)  # (P,)
        for k in keys:
            rel = ((hist[k] - best[:, None, None]) / scale[:, None, None]).reshape(-1, iters)
            fin = ((phi[k] - best_phi[:, None]) / phi_scale[:, None]).ravel()
            summary.setdefault(mode, {})[k[1]] = {
                "mean": np.nanmean(rel, 0), "std": np.nanstd(rel, 0),
                "median": np.nanmedian(rel, 0), "p10": np.nanpercentile(rel, 10, 0),
                "p90": np.nanpercentile(rel, 90, 0),
                "iter_to_1pct_median": _iterations_to(rel, 0.01),
                "final_phi_rel_excess": fin,
                "final_phi_rel_excess_median": float(np.median(fin)),
                "final_phi_rel_excess_mean": float(np.mean(fin)),
                "best_on_problems": int(np.sum(np.isclose(phi[k].min(axis=1), best_phi,
                                                          rtol=1e-9, atol=0.0))),
            }
    data = {"meta": {"mission": m.name, "record_seed": record_seed, "seeds": seeds,
                     "problem_times_s": [p.t for p in probs], "iterations": iters,
                     "population": BUDGET["population"], "modes": list(summary),
                     "wall_time_s": wall, "machine": machine_info()},
            "best_phi": best_phi, "modes": summary}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        _convergence_png(out / "convergence.png", summary, probs, m.name)
        with (out / "convergence.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["mode", "method", "iteration", "mean_rel_excess", "std_rel_excess",
                        "median_rel_excess", "p10_rel_excess", "p90_rel_excess"])
            for mode, by_method in summary.items():
                for method, s in by_method.items():
                    for k in range(iters):
                        w.writerow([mode, method, k + 1] + [
                            f"{s[q][k]:.6g}" for q in ("mean", "std", "median", "p10", "p90")])
        lines = ["### Convergence (Figure 9 analogue)", "",
                 f"Regenerate: `swarm bench convergence --seeds {seeds} --problems "
                 f"{problems}`. {len(probs)} tick games recorded from `{m.name}` (seed "
                 f"{record_seed}, IVYA-Nash flying) while vehicles pass the obstacles; "
                 f"{seeds} solver seeds each; population {BUDGET['population']}, {iters} "
                 "iterations. Excess = (f − best found) / |best found|: the iteration "
                 "columns use each mode's own history, the Φ columns the final potential, "
                 "comparable across modes.", "",
                 "| Mode | Method | iterations to < 1 % (median) | final Φ excess, median | "
                 "mean | problems where best Φ |", "|---|---|---:|---:|---:|---:|"]
        for mode, by_method in summary.items():
            for method, s in by_method.items():
                it = s["iter_to_1pct_median"]
                lines.append(
                    f"| {mode} | {_lbl(method, CONVERGENCE_LABELS)} | "
                    f"{'not reached' if it is None else it} | "
                    f"{s['final_phi_rel_excess_median']:.3g} | "
                    f"{s['final_phi_rel_excess_mean']:.3g} | "
                    f"{s['best_on_problems']}/{len(probs)} |")
        (out / "convergence.md").write_text("\n".join(lines) + "\n")
    return _jsonable(data)


def _iterations_to(flat: np.ndarray, level: float) -> int | None:
    """Median over runs of the first iteration (1-based) with relative excess < level;
    None if the median run never gets there."""
    hit = flat < level
    first = np.where(hit.any(1), hit.argmax(1) + 1, np.iinfo(np.int64).max)
    med = np.median(first)
    return None if med >= np.iinfo(np.int64).max else int(med)


def _convergence_png(path: Path, summary: dict, probs, name: str) -> None:
    import matplotlib.pyplot as plt

    modes = list(summary)
    fig, axes = plt.subplots(1, len(modes) + 1, figsize=(5.2 * (len(modes) + 1), 4.2),
                             squeeze=False)
    axes = axes[0]
    for ax, mode in zip(axes, modes, strict=False):
        for method, s in summary[mode].items():
            x = np.arange(1, len(s["median"]) + 1)
            ax.plot(x, np.maximum(s["median"], 1e-9), lw=1.2,
                    label=_lbl(method, CONVERGENCE_LABELS))
            ax.fill_between(x, np.maximum(s["p10"], 1e-9), np.maximum(s["p90"], 1e-9),
                            alpha=0.15)
        what = "best Φ" if mode == "joint" else "Σ best J_i vs context"
        ax.set_title(f"{mode} search: {what}, excess over best found\n"
                     f"median and p10-p90 over {len(probs)} ticks x seeds", fontsize=9)
        ax.set_xlabel("iteration")
        ax.set_ylabel("(f − f_best) / |f_best|")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    ax = axes[-1]
    labels, data = [], []
    for mode in modes:
        for method, s in summary[mode].items():
            labels.append(f"{_lbl(method, CONVERGENCE_LABELS)}\n{mode}")
            data.append(np.maximum(np.asarray(s["final_phi_rel_excess"], float), 1e-9))
    ax.boxplot(data, showfliers=True)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=6, rotation=60)
    ax.set_yscale("log")
    ax.set_ylabel("(Φ − Φ_best) / |Φ_best| after 100 iterations")
    ax.set_title("final potential, all modes", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"Convergence on recorded tick games of {name}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return [_jsonable(v) for v in o.tolist()]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, np.generic):
        return _jsonable(o.item())
    return o


# ---------------------------------------------------------------------------------------
# Solver timing


def _solver_tick_module():
    path = ROOT / "benchmarks" / "solver_tick.py"
    spec = importlib.util.spec_from_file_location("_bench_solver_tick", path)
    if spec is None or spec.loader is None or not path.exists():
        raise FileNotFoundError(f"{path}: the solver benchmark ships with the source tree")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def solver_timing(*, methods: Sequence[str] | None = None,
                  modes: Sequence[str] = ("joint", "per-vehicle"),
                  sizes: Sequence[int] = (20, 100, 500, 1000), repeats: int = 3,
                  out: Path | None = DEFAULT_OUT, quiet: bool = False) -> dict:
    """Per-tick time of every solver and search mode for N vehicles (the tick problem of
    ``benchmarks/solver_tick.py``), budget population 20 x 100 iterations.

    Returns {method: {mode: {N: {ms_p50, ms_p90, nash_gap, gap_ms, nfev}}}} and writes
    ``solver.json`` / ``solver.md``.
    """
    from commander.solvers import REGISTRY, available

    mod = _solver_tick_module()
    methods = list(methods or available())
    plan = []
    for method in methods:
        spec = REGISTRY[method]
        for mode in [m for m in modes if m in spec.modes] or [spec.default_mode]:
            plan += [(method, mode, n) for n in sizes]
    bar = Progress(len(plan), "solver", quiet)
    res: dict = {}
    t0 = time.perf_counter()
    for method, mode, n in plan:
        row = mod.run(method, mode, int(n), repeats, BUDGET["population"],
                      BUDGET["iterations"], SEED_BASE)
        res.setdefault(method, {}).setdefault(mode, {})[str(n)] = row
        bar.update(f"{method} {mode} N={n}")
    data = {"meta": {"sizes": list(sizes), "repeats": repeats, "budget": BUDGET,
                     "wall_time_s": time.perf_counter() - t0, "machine": machine_info()},
            "results": res}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        _write_json(out / "solver.json", data)
        lines = ["### Solver time per control tick", "",
                 f"Regenerate: `swarm bench solver`. One tick = building the game + one "
                 f"solve, population {BUDGET['population']} x {BUDGET['iterations']} "
                 f"iterations; median (p90) of {repeats} ticks [ms]; Nash gap of the "
                 "result (median).", "",
                 "| Method | Mode | " + " | ".join(f"N = {n}" for n in sizes) + " |",
                 "|---|---|" + "---:|" * len(sizes)]
        for method, by_mode in res.items():
            for mode, by_n in by_mode.items():
                cells = [f"{by_n[str(n)]['ms_p50']:.1f} ({by_n[str(n)]['ms_p90']:.1f}); "
                         f"gap {by_n[str(n)]['nash_gap']:.2g}" for n in sizes]
                lines.append(f"| {_lbl(method)} | {mode} | " + " | ".join(cells) + " |")
        (out / "solver.md").write_text("\n".join(lines) + "\n")
    return data


# ---------------------------------------------------------------------------------------
# CLI entry (commander.cli parses, this runs)


def main(args: Any) -> int:
    """Run ``swarm bench WHAT`` from parsed arguments; prints the Markdown it writes."""
    default_seeds(args)
    what = args.what
    out = None if getattr(args, "no_out", False) else Path(args.out)
    cmd = command_line(args)
    if what in ("table2", "table3"):
        overrides = {k: v for k, v in (("iterations", args.iterations),
                                       ("time_limit", args.time_limit)) if v is not None}
        cfg = BenchConfig(
            seeds=args.seeds, seed_base=args.seed_base,
            methods=tuple(args.methods) if args.methods else
            (TABLE2_METHODS if what == "table2" else TABLE3_METHODS),
            scenarios=tuple(args.mission) if args.mission else
            (SCENARIOS if what == "table2" else TABLE3_SCENARIOS),
            out=out, json_path=Path(args.json) if args.json else
            (out / f"{what}.json" if out is not None else None),
            workers=args.workers, quiet=args.quiet, figures=not args.no_figures,
            overrides=overrides)
        data = table2(cfg, cmd) if what == "table2" else table3(cfg, cmd)
        print(data["markdown"])
        return 0
    if what == "convergence":
        data = convergence(args.mission[0] if args.mission else "paper_20", seeds=args.seeds,
                           modes=args.modes.split(","),
                           problems=args.problems, methods=args.methods or CONVERGENCE_METHODS,
                           out=out, iterations=args.iterations, quiet=args.quiet)
        if args.json:
            _write_json(Path(args.json), data)
        if out is not None:
            print((out / "convergence.md").read_text())
        return 0
    if what == "solver":
        data = solver_timing(methods=args.methods or None, modes=args.modes.split(","),
                             sizes=[int(s) for s in args.sizes.split(",")],
                             repeats=args.repeats, out=out, quiet=args.quiet)
        if args.json:
            _write_json(Path(args.json), data)
        if out is not None:
            print((out / "solver.md").read_text())
        return 0
    raise ValueError(f"unknown bench {what!r}")


def add_arguments(p: Any) -> None:
    """The ``swarm bench`` arguments (kept here so the CLI stays a thin parser)."""
    p.add_argument("what", choices=["table2", "table3", "convergence", "solver"],
                   help="table2 / table3: the paper's tables; convergence: Figure 9; "
                        "solver: per-tick timing")
    p.add_argument("--seeds", type=int, default=None,
                   help="seeds per scenario (default 20; convergence: solver seeds, 10)")
    p.add_argument("--seed-base", type=int, default=SEED_BASE,
                   help=f"first seed (default {SEED_BASE})")
    p.add_argument("--methods", nargs="+", default=None, help="methods (registry names)")
    p.add_argument("--mission", nargs="+", default=None,
                   help="scenarios: names in missions/, YAML paths or random_obstacles")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="output directory")
    p.add_argument("--no-out", action="store_true", help="write nothing but --json")
    p.add_argument("--json", default=None, help="JSON file of every number (default "
                   "OUT/table2.json, OUT/table3.json)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--iterations", type=int, default=None,
                   help="solver iterations (for quick checks only; committed results use 100)")
    p.add_argument("--time-limit", type=float, default=None, help="mission time limit [s]")
    p.add_argument("--problems", type=int, default=8, help="convergence: tick problems")
    p.add_argument("--sizes", default="20,100,500,1000", help="solver: vehicle counts")
    p.add_argument("--modes", default="joint,per-vehicle",
                   help="convergence, solver: search modes")
    p.add_argument("--repeats", type=int, default=3, help="solver: ticks per size")


def command_line(args: Any) -> str:
    """The ``swarm bench`` command that reproduces a run with these arguments."""
    parts = ["swarm", "bench", args.what]
    if args.seeds != (10 if args.what == "convergence" else 20):
        parts += ["--seeds", str(args.seeds)]
    if args.seed_base != SEED_BASE:
        parts += ["--seed-base", str(args.seed_base)]
    for flag, value in (("--methods", args.methods), ("--mission", args.mission)):
        if value:
            parts += [flag, *value]
    if args.out != str(DEFAULT_OUT):
        parts += ["--out", args.out]
    for flag, value in (("--iterations", args.iterations), ("--time-limit", args.time_limit)):
        if value is not None:
            parts += [flag, f"{value:g}"]
    return " ".join(parts)


def default_seeds(args: Any) -> None:
    """Fill the per-command default of --seeds."""
    if args.seeds is None:
        args.seeds = 10 if args.what == "convergence" else 20
