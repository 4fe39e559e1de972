"""``swarm bench convergence`` (Figure 9's analogue): best fitness against iteration of
every solver on tick games recorded from one flight."""

from __future__ import annotations

import csv
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .conditions import BUDGET, CONVERGENCE_METHODS, DEFAULT_OUT, SEED_BASE
from .report import CONVERGENCE_LABELS, jsonable, method_label
from .runner import machine_info, run_map
from .scenarios import apply_common, mission_path

if TYPE_CHECKING:
    from commander.mission import Mission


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


@dataclass(frozen=True)
class SolveJob:
    """One method in one search mode on every recorded tick game, with every solver seed."""

    mission: dict
    """Mission.to_dict() of the recorded mission (the games' parameters and obstacles)."""
    problems: tuple[TickProblem, ...]
    mode: str
    method: str
    seeds: int
    iterations: int


def solve_recorded(job: SolveJob) -> tuple[np.ndarray, np.ndarray]:
    """(history (P, S, iterations), final Φ (P, S)) of ``job``: problem p with solver seed
    s draws from ``[SEED_BASE, p, s]``, so the numbers do not depend on where it runs; a
    history shorter than the budget is held at its last value."""
    from commander.game import FormationGame
    from commander.mission import parse_mission
    from commander.solvers import solve

    m = parse_mission(job.mission)
    iters, seeds, probs, method = job.iterations, job.seeds, job.problems, job.method
    params, dt, obstacles = m.game_params(), m.dt, m.obstacle_set()
    games = [FormationGame(p.positions, p.v_prev, p.slots, obstacles, dt=dt, params=params)
             for p in probs]
    opts = {k: v for k, v in m.solver_options(method).items() if v is not None}
    opts.update(iterations=iters, mode=job.mode)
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
    return h, f


def convergence(mission: str = "paper_20", *, seeds: int = 10, problems: int = 8,
                methods: Sequence[str] = CONVERGENCE_METHODS,
                modes: Sequence[str] = ("joint", "per-vehicle"), out: Path | None = DEFAULT_OUT,
                iterations: int | None = None, quiet: bool = False,
                record_seed: int = SEED_BASE, workers: int | None = None,
                scheduler: str | None = None) -> dict:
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

    The recording flight runs here; each (mode, method) is one :class:`SolveJob` for the
    executor (``workers``, ``scheduler``: see :func:`commander.bench.runner.run_map`).
    """
    from commander.mission import load_mission
    from commander.solvers import REGISTRY

    m = apply_common(load_mission(mission_path(mission)))
    iters = BUDGET["iterations"] if iterations is None else int(iterations)
    probs = record_tick_problems(m, record_seed, problems)
    plan = [(mode, method) for mode in modes for method in methods
            if mode in REGISTRY[method].modes]
    recorded = m.to_dict()
    jobs = [SolveJob(recorded, tuple(probs), mode, method, seeds, iters)
            for mode, method in plan]
    t0 = time.perf_counter()
    solved = run_map(solve_recorded, jobs, [f"{method} {mode}" for mode, method in plan],
                     workers, scheduler=scheduler, quiet=quiet, label="convergence")
    hist: dict[tuple[str, str], np.ndarray] = {}
    phi: dict[tuple[str, str], np.ndarray] = {}
    for key, (h, f) in zip(plan, solved, strict=True):
        hist[key], phi[key] = h, f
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
        _write_convergence(Path(out), summary, probs, m.name, seeds=seeds, problems=problems,
                           record_seed=record_seed, iters=iters)
    return jsonable(data)


def _write_convergence(out: Path, summary: dict, probs: Sequence[TickProblem], name: str, *,
                       seeds: int, problems: int, record_seed: int, iters: int) -> None:
    """``convergence.png``, ``convergence.csv`` and ``convergence.md`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    _convergence_png(out / "convergence.png", summary, probs, name)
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
             f"{problems}`. {len(probs)} tick games recorded from `{name}` (seed "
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
                f"| {mode} | {method_label(method, CONVERGENCE_LABELS)} | "
                f"{'not reached' if it is None else it} | "
                f"{s['final_phi_rel_excess_median']:.3g} | "
                f"{s['final_phi_rel_excess_mean']:.3g} | "
                f"{s['best_on_problems']}/{len(probs)} |")
    (out / "convergence.md").write_text("\n".join(lines) + "\n")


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
                    label=method_label(method, CONVERGENCE_LABELS))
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
            labels.append(f"{method_label(method, CONVERGENCE_LABELS)}\n{mode}")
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
