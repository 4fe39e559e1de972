"""The numbers of a table from the runs: per-run metric values, mean ± std with the
runs that have no value counted apart, and the Wilcoxon signed-rank test of paired seeds.

Honesty rules kept here, not left to the reader: a run that never recovers or never
completes is left out of the mean and counted; for censored metrics a missing value
ranks worse than every present one in the signed-rank test (it is censored at +inf).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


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
