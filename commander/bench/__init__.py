"""Reproduction of the paper's comparison (seed Tables 2 and 3, Figures 9 and 10).

Layout. The bench is a pipeline; each stage is a module and imports only the stages
before it (and ``conditions``), never the other way:

    conditions        fixed facts: missions dir, SEED_BASE, BUDGET, COMMON, DOWNWASH,
                      the default methods and scenarios
    scenarios         scenario name -> mission Instances (one per seed); method_mission
    runner            Job -> run_job (one simulate); run_map / run_jobs on Dask (a local
                      cluster, or the one at --scheduler); Progress; machine_info
    statistics        Metric rows; per-run values -> summarize, paired_wilcoxon, aggregate
    report            Markdown tables and verdicts, figures and their CSV, JSON, rerender
    tables            ``table2`` / ``table3``: scenarios -> runner -> statistics -> report
    tick_convergence  ``convergence`` (Figure 9) on tick games recorded from one flight,
                      one SolveJob per (mode, method) through the runner
    tick_timing       ``solver_timing``: the per-tick solver benchmark
                      (``benchmarks/solver_tick.py`` is a script over it)
    faults            ``fault_campaign``: missions x fault profiles x seeds through the runner;
                      profiles (built in, benchmarks/faults/profiles.yaml, --profile-file)
    cli               ``swarm bench`` arguments (add_arguments) and dispatch (main)

The modules are named after what they hold, not after the command functions, so that
``commander.bench.convergence`` is always the function. Every public name is importable
from ``commander.bench`` itself.

Every number comes from the in-process simulator (:func:`commander.sim.simulate`): each
method flies the same missions with the same seeds, the same measurement noise and link
delay, and the same solver budget (population 20, 100 iterations). Nothing is tuned per
method; the controller gains are the missions' own and identical for every method.

    swarm bench table2 [--seeds 20] [--methods ...] [--mission ...] [--out DIR] [--json F]
    swarm bench table3 [--seeds 20]
    swarm bench convergence [--seeds 10] [--problems 8]
    swarm bench solver [--sizes 20,100,500,1000]
    swarm bench faults [--seeds 200] [--profiles NAME ...|all] [--profile-file F]
                       [--mission ...] [--time-limit S] [--workers W] [--scheduler ADDR]

Python use: :func:`table2`, :func:`table3`, :func:`convergence`, :func:`solver_timing`,
:func:`fault_campaign` return plain dicts (the JSON written by ``--json``) and write
Markdown/PNG/CSV to ``out``.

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

from .cli import add_arguments, command_line, default_seeds, main
from .conditions import (
    BUDGET,
    COMMON,
    CONVERGENCE_METHODS,
    DEFAULT_OUT,
    DOWNWASH,
    MISSIONS,
    ROOT,
    SCENARIOS,
    SEED_BASE,
    TABLE2_METHODS,
    TABLE3_METHODS,
    TABLE3_SCENARIOS,
)
from .faults import (
    BUILTIN_PROFILES,
    DEFAULT_PROFILES,
    FAULT_SEEDS,
    OUT_OF_FORMATION_M,
    PROFILE_FILE,
    FaultConfig,
    FaultJob,
    FaultProfile,
    ProfileError,
    ProfileSet,
    apply_profile,
    builtin_profiles,
    campaign_jobs,
    exit_status,
    fault_campaign,
    faults_markdown,
    fly_fault_job,
    load_profiles,
    parse_profiles,
    profile_set,
    profiles_yaml,
    summarize_runs,
)
from .report import (
    CONVERGENCE_LABELS,
    LABELS,
    PAPER_TABLE2,
    PAPER_TABLE3,
    error_series,
    format_cell,
    formation_error_figure,
    jsonable,
    markdown_table,
    markdown_wilcoxon,
    method_label,
    rerender,
    table2_markdown,
    table3_markdown,
    table_figures,
    trajectories_figure,
    verdict,
    write_json,
)
from .runner import Job, Progress, machine_info, run_job, run_jobs
from .scenarios import (
    Instance,
    apply_common,
    method_mission,
    mission_path,
    random_obstacle_mission,
    scenario_instances,
    scenario_name,
    stacked_mission,
)
from .statistics import (
    TABLE2_METRICS,
    TABLE3_METRICS,
    Metric,
    aggregate,
    metric_value,
    paired_wilcoxon,
    summarize,
)
from .tables import BenchConfig, table2, table3
from .tick_convergence import TickProblem, convergence, record_tick_problems
from .tick_timing import solver_timing, tick_problem, time_tick, timing_plan

__all__ = [
    "BUDGET",
    "BUILTIN_PROFILES",
    "COMMON",
    "CONVERGENCE_LABELS",
    "CONVERGENCE_METHODS",
    "DEFAULT_OUT",
    "DEFAULT_PROFILES",
    "DOWNWASH",
    "FAULT_SEEDS",
    "LABELS",
    "MISSIONS",
    "OUT_OF_FORMATION_M",
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "PROFILE_FILE",
    "ROOT",
    "SCENARIOS",
    "SEED_BASE",
    "TABLE2_METHODS",
    "TABLE2_METRICS",
    "TABLE3_METHODS",
    "TABLE3_METRICS",
    "TABLE3_SCENARIOS",
    "BenchConfig",
    "FaultConfig",
    "FaultJob",
    "FaultProfile",
    "Instance",
    "Job",
    "Metric",
    "ProfileError",
    "ProfileSet",
    "Progress",
    "TickProblem",
    "add_arguments",
    "aggregate",
    "apply_common",
    "apply_profile",
    "builtin_profiles",
    "campaign_jobs",
    "command_line",
    "convergence",
    "default_seeds",
    "error_series",
    "exit_status",
    "fault_campaign",
    "faults_markdown",
    "fly_fault_job",
    "format_cell",
    "formation_error_figure",
    "jsonable",
    "load_profiles",
    "machine_info",
    "main",
    "markdown_table",
    "markdown_wilcoxon",
    "method_label",
    "method_mission",
    "metric_value",
    "mission_path",
    "paired_wilcoxon",
    "parse_profiles",
    "profile_set",
    "profiles_yaml",
    "random_obstacle_mission",
    "record_tick_problems",
    "rerender",
    "run_job",
    "run_jobs",
    "scenario_instances",
    "scenario_name",
    "solver_timing",
    "stacked_mission",
    "summarize",
    "summarize_runs",
    "table2",
    "table2_markdown",
    "table3",
    "table3_markdown",
    "table_figures",
    "tick_problem",
    "time_tick",
    "timing_plan",
    "trajectories_figure",
    "verdict",
    "write_json",
]
