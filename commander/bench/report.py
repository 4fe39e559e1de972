"""What a table run writes: Markdown tables and Wilcoxon verdicts, the trajectory and
formation-error figures with their CSV, the JSON, and :func:`rerender`, which rebuilds a
table's Markdown from its JSON without flying again.

Everything here is a function of results already computed; nothing flies.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .scenarios import Instance
from .statistics import TABLE2_METRICS, TABLE3_METRICS, Metric, paired_wilcoxon

LABELS = {"ivya-nash": "IVYA-Nash", "apf": "Improved APF", "ipso": "IPSO", "aco": "ACO",
          "ga": "GA", "ivya": "IVYA"}

CONVERGENCE_LABELS = {**LABELS, "ivya-nash": "IVYA-C"}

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


def method_label(method: str, labels: dict | None = None) -> str:
    """A method's name in tables and legends; ``name@mode`` reads "Label (mode)"."""
    name, _, mode = method.partition("@")
    base = (labels or LABELS).get(name, name)
    return f"{base} ({mode})" if mode else base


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
        head.append(method_label(method))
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
             "| Metric | " + " | ".join(f"vs {method_label(o)}" for o in others) + " |",
             "|---|" + "---:|" * len(others)]
    for m in metrics:
        row = [m.label]
        for o in others:
            t = tests[o][m.key]
            row.append(f"{_fmt_p(t['p'])} {_verdict(t, m, reference, o)}".strip())
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", f"p: two-sided Wilcoxon signed-rank over paired seeds; "
              f"**+** {method_label(reference)} better, **−** worse (p < 0.05; direction from the "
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
        ax.set_title(f"{method_label(r['method'])}\n{rec_text}, {met.get('collisions')} coll.",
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
        series[f"{method_label(method)} ({len(runs)} seeds)"] = (t, mean)
    return plot.formation_error(path, series, title=title)


def table_figures(out: Path, methods: Sequence[str], results: Sequence[dict],
                  instances: Sequence[Instance], prefix: str) -> list[str]:
    """Per scenario: every method's trajectories of the first instance (the runs that kept
    them), the mean formation error over seeds, and that error as CSV every 0.5 s; returns
    the file names written in ``out``."""
    from commander.mission import parse_mission

    out = Path(out)
    files = []
    for name in dict.fromkeys(i.scenario for i in instances):
        first = next(i for i in instances if i.scenario == name and i.index == 0)
        obstacles = parse_mission(first.mission).obstacle_set()
        runs0 = [r for r in results if r["scenario"] == name and r["index"] == 0 and "pos" in r]
        runs0.sort(key=lambda r: list(methods).index(r["method"]))
        if runs0:
            p = out / f"{prefix}_trajectories_{name}.png"
            trajectories_figure(p, runs0, obstacles,
                                f"{name}: every method, seed {first.seed}")
            files.append(p.name)
        by_method = {m: [r for r in results if r["scenario"] == name and r["method"] == m]
                     for m in methods}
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
    write_json(json_path, data)
    return md


def write_json(path: Path | None, data: dict) -> None:
    """``data`` as indented JSON (numpy scalars and arrays as plain numbers); None: nothing."""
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


def jsonable(o: Any) -> Any:
    """``o`` with arrays as lists and non-finite floats as None (JSON has no NaN)."""
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return [jsonable(v) for v in o.tolist()]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, np.generic):
        return jsonable(o.item())
    return o
