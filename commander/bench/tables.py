"""``swarm bench table2`` and ``table3``: the pipeline scenarios -> jobs -> runs ->
statistics -> report for the paper's two tables."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .conditions import (
    BUDGET,
    COMMON,
    DEFAULT_OUT,
    DOWNWASH,
    SCENARIOS,
    SEED_BASE,
    TABLE2_METHODS,
    TABLE3_METHODS,
    TABLE3_SCENARIOS,
)
from .report import (
    PAPER_TABLE2,
    PAPER_TABLE3,
    table2_markdown,
    table3_markdown,
    table_figures,
    write_json,
)
from .runner import Job, machine_info, run_jobs
from .scenarios import Instance, scenario_instances, scenario_name
from .statistics import TABLE2_METRICS, TABLE3_METRICS, Metric, aggregate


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
    """Local worker processes (default: one per core; 1 flies in this process)."""
    scheduler: str | None = None
    """Address of a running Dask scheduler whose workers fly the jobs instead
    (``tcp://host:8786``); None: a local cluster of ``workers`` processes."""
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
    results = run_jobs(jobs, cfg.workers, quiet=cfg.quiet, label=label,
                       scheduler=cfg.scheduler)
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


def table2(cfg: BenchConfig | None = None, command: str = "swarm bench table2") -> dict:
    """Seed Table 2 on every scenario: every method, the same seeds, mean ± std.

    Writes ``table2.md`` (and figures) to ``cfg.out`` and the JSON to ``cfg.json_path``;
    returns the JSON: {"meta", "paper", "scenarios": {name: {"methods": {method: {metric:
    {mean, std, median, n, missing, values}}}, "wilcoxon": {baseline: {metric: {p, ...}}}}}}.
    """
    return _table(cfg or BenchConfig(), command, "table2", TABLE2_METRICS, PAPER_TABLE2,
                  table2_markdown)


def table3(cfg: BenchConfig | None = None, command: str = "swarm bench table3") -> dict:
    """Seed Table 3 and Figure 14: threshold accuracy and terminal error, IVYA-Nash vs APF.

    The paper mission with position noise σ = 5 cm and the downwash model on (the seed
    blames APF's real-flight failures on aerodynamic interference), in one layer and in
    two stacked layers (TABLE3_SCENARIOS). Writes ``table3.md``.
    """
    cfg = cfg or BenchConfig(methods=TABLE3_METHODS, scenarios=TABLE3_SCENARIOS)
    cfg.overrides = {**cfg.overrides,
                     "simulation": {**cfg.overrides.get("simulation", {}), "pos_noise": 0.05,
                                    "downwash": dict(DOWNWASH)}}
    return _table(cfg, command, "table3", TABLE3_METRICS, PAPER_TABLE3, table3_markdown)


def _table(cfg: BenchConfig, command: str, kind: str, metrics: Sequence[Metric],
           paper: dict, markdown: Callable[[dict], str]) -> dict:
    """Fly ``cfg``, aggregate with ``metrics`` and write ``{kind}.md``, the figures and the
    JSON; returns the JSON with its Markdown under "markdown"."""
    instances, results, agg, wall = _run_tables(cfg, metrics, kind)
    data = {"meta": _meta(cfg, command, wall, instances), "paper": paper, "scenarios": agg}
    md = markdown(data)
    if cfg.out is not None:
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        if cfg.figures:
            data["meta"]["figures"] = table_figures(out, cfg.methods, results, instances, kind)
        (out / f"{kind}.md").write_text(md)
    write_json(cfg.json_path, data)
    data["markdown"] = md
    return data
