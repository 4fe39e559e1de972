"""The paper-reproduction bench: table shape and numbers, pairing, censoring, scenarios.

Everything runs on the three-vehicle test mission with a tiny solver budget and a short
time limit; the committed results use the real defaults (see benchmarks/results/).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import wilcoxon

from commander import bench
from commander.cli import build_parser
from commander.mission import load_mission, parse_mission
from commander.sim import simulate

QUICK = str(Path(__file__).parent / "missions" / "quick_3.yaml")
FAST = {"iterations": 3, "time_limit": 8.0}


@pytest.fixture(scope="module")
def small_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    cfg = bench.BenchConfig(seeds=2, methods=("ivya-nash", "apf"), scenarios=(QUICK,),
                            out=out, json_path=out / "t2.json", workers=1, quiet=True,
                            overrides=dict(FAST))
    return bench.table2(cfg), out


def test_table2_json_and_markdown_have_the_paper_shape(small_table):
    data, out = small_table
    on_disk = json.loads((out / "t2.json").read_text())
    scen = on_disk["scenarios"]["quick_3"]
    assert set(scen["methods"]) == {"ivya-nash", "apf"}
    for table in scen["methods"].values():
        assert table["seeds"] == [1000, 1001]
        for m in bench.TABLE2_METRICS:
            s = table[m.key]
            assert len(s["values"]) == 2
            assert s["n"] + s["missing"] == 2
    assert set(scen["wilcoxon"]) == {"apf"}
    assert set(scen["wilcoxon"]["apf"]) == {m.key for m in bench.TABLE2_METRICS}
    md = (out / "table2.md").read_text()
    assert md == data["markdown"]
    for m in bench.TABLE2_METRICS:
        assert f"| {m.label} |" in md
    # The paper's figures stand beside ours.
    assert "| 27.05 |" in md and "| 25.7 |" in md
    assert (out / "table2_trajectories_quick_3.png").stat().st_size > 0
    assert (out / "table2_formation_error_quick_3.csv").read_text().startswith("method,")


def test_table2_numbers_are_mean_and_std_of_the_per_seed_metrics(small_table):
    data, _ = small_table
    table = data["scenarios"]["quick_3"]["methods"]["ivya-nash"]
    # Fly seed 1001 again, independently of the bench, under the same conditions.
    inst = bench.scenario_instances(QUICK, [1000, 1001], **FAST)[1]
    run = simulate(parse_mission(inst.mission), seed=1001, solver="ivya-nash")
    assert table["avg_path_length_m"]["values"][1] == pytest.approx(
        run.metrics["avg_path_length_m"], rel=1e-12)
    assert table["collisions"]["values"][1] == run.metrics["collisions"]
    for key in ("avg_path_length_m", "formation_accuracy_invariant_pct", "min_separation_m"):
        vals = np.array(table[key]["values"], float)
        assert table[key]["mean"] == pytest.approx(vals.mean())
        assert table[key]["std"] == pytest.approx(vals.std())
    s = table["avg_path_length_m"]
    assert f"{s['mean']:.2f} ± {s['std']:.2f}" in data["markdown"]


def _fake(scenario, method, index, recovery, path=10.0):
    return {"scenario": scenario, "method": method, "index": index, "seed": 1000 + index,
            "wall_s": 1.0, "metrics": {"recovery_time_s": recovery, "avg_path_length_m": path,
                                       "completed": True}}


def test_not_recovered_is_counted_not_averaged():
    metrics = [m for m in bench.TABLE2_METRICS if m.key in ("recovery_time_s",
                                                             "avg_path_length_m")]
    rec = [4.0, None, 6.0, None, 5.0]
    results = [_fake("s", "ivya-nash", k, r) for k, r in enumerate(rec)]
    results += [_fake("s", "apf", k, None) for k in range(5)]
    agg = bench.aggregate(results, metrics, ("ivya-nash", "apf"))["s"]
    s = agg["methods"]["ivya-nash"]["recovery_time_s"]
    assert (s["n"], s["missing"]) == (3, 2)
    assert s["mean"] == pytest.approx(5.0)
    assert s["values"] == rec
    m_rec = metrics[1] if metrics[1].key == "recovery_time_s" else metrics[0]
    assert bench.format_cell(s, m_rec) == f"5.00 ± {np.std([4, 6, 5]):.2f} (n/r 2/5)"
    assert bench.format_cell(agg["methods"]["apf"]["recovery_time_s"], m_rec) == "n/r 5/5"
    # Censored: ours recovered 3 times where APF never did -> ours ranks better there.
    t = agg["wilcoxon"]["apf"]["recovery_time_s"]
    assert t["nonzero"] == 3 and t["pairs"] == 5


def test_wilcoxon_pairs_runs_by_seed():
    rng = np.random.default_rng(3)
    theirs = list(rng.uniform(5.0, 50.0, 12))  # large spread between seeds
    ours = [v - 1.0 - 0.01 * k for k, v in enumerate(theirs)]  # lower on the same seed
    res = bench.paired_wilcoxon(ours, theirs)
    assert res["p"] == pytest.approx(2.0 / 2**12)  # exact two-sided: all 12 signs agree
    assert res["median_diff"] == pytest.approx(-1.055)
    # Unpaired (shuffled) the same values would show nothing like this.
    shuffled = bench.paired_wilcoxon(ours, theirs[::-1])
    assert shuffled["p"] > 0.01
    # Against scipy directly on the paired differences.
    a = np.array(ours[:6]) + np.array([0.3, -2.0, 1.0, -0.5, 0.7, -3.0])
    b = np.array(theirs[:6])
    assert bench.paired_wilcoxon(list(a), list(b))["p"] == pytest.approx(wilcoxon(a - b).pvalue)


def test_wilcoxon_censoring_ranks_missing_last():
    ours = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    theirs = [None] * 6  # never recovered
    res = bench.paired_wilcoxon(ours, theirs, censored=True)
    assert res["p"] == pytest.approx(wilcoxon(-np.arange(1.0, 7.0)).pvalue)
    assert res["median_diff"] is None
    uncensored = bench.paired_wilcoxon(ours, theirs, censored=False)
    assert uncensored["p"] is None and uncensored["pairs"] == 0


def test_verdict_reads_direction_of_better():
    agg = {"wilcoxon": {"apf": {
        "recovery_time_s": {"p": 0.001, "median_diff": -2.0, "direction": -1},
        "formation_accuracy_pct": {"p": 0.001, "median_diff": -2.0, "direction": -1},
        "avg_path_length_m": {"p": 0.2, "median_diff": 1.0, "direction": 1}}}}
    by = {m.key: m for m in bench.TABLE2_METRICS}
    assert bench.verdict(agg, by["recovery_time_s"], "apf") == "better"
    assert bench.verdict(agg, by["formation_accuracy_pct"], "apf") == "worse"
    assert bench.verdict(agg, by["avg_path_length_m"], "apf") == "no significant difference"


def test_random_family_is_deterministic_and_clear_of_the_start_layout():
    base = load_mission(bench.MISSIONS / "paper_20.yaml")
    start = base.initial_positions()
    a = bench.random_obstacle_mission(7, base)
    b = bench.random_obstacle_mission(7, base)
    assert a.to_dict() == b.to_dict()
    layouts = set()
    for seed in range(30):
        m = bench.random_obstacle_mission(seed, base)
        obs = m.to_dict()["obstacles"]
        layouts.add(json.dumps(obs))
        assert 3 <= len(obs) <= 5
        # Never on the start layout: 2 m from every vehicle's centre to the surface.
        hover = start.copy()
        hover[:, 2] = -1.5
        assert m.obstacle_set().clearance(hover).min() >= 2.0 - 1e-9
        c = np.array([o["center"] for o in obs])
        r = np.array([o["radius"] for o in obs])
        gaps = np.linalg.norm(c[:, None] - c[None], axis=-1) - r[:, None] - r[None]
        assert gaps[~np.eye(len(obs), dtype=bool)].min() >= 1.0 - 1e-2  # rounding of 1 mm
        # ... and in the swarm's path.
        assert np.all(np.abs(c[:, 1]) <= 2.5) and np.all((c[:, 0] >= 5) & (c[:, 0] <= 12))
    assert len(layouts) == 30


def test_scenario_instances_share_conditions_and_budget():
    insts = bench.scenario_instances("narrow_passage", [1000, 1001])
    assert [i.seed for i in insts] == [1000, 1001]
    for i in insts:
        assert i.mission["solver"]["population"] == 20
        assert i.mission["solver"]["iterations"] == 100
        assert i.mission["simulation"]["pos_noise"] == 0.05
        assert i.mission["simulation"]["delay"] == 0.02
        assert i.mission["metrics"]["eps_rec"] == 0.15
    rnd = bench.scenario_instances("random_obstacles", [3, 4])
    assert rnd[0].mission["obstacles"] != rnd[1].mission["obstacles"]
    assert rnd[0].mission["solver"]["iterations"] == 100


def test_progress_bar_is_silent_when_quiet():
    buf = io.StringIO()
    bar = bench.Progress(2, "x", quiet=True, stream=buf)
    bar.update()
    bar.update()
    assert buf.getvalue() == ""
    bar = bench.Progress(2, "x", stream=buf)
    bar.update("a")
    bar.update("b")
    assert "2/2" in buf.getvalue() and buf.getvalue().endswith("\n")


def test_cli_bench_parses_and_rebuilds_its_command():
    args = build_parser().parse_args(["bench", "table2", "--seeds", "3", "--methods", "apf",
                                      "ga", "--iterations", "5"])
    assert args.func.__name__ == "cmd_bench"
    bench.default_seeds(args)
    assert bench.command_line(args) == \
        "swarm bench table2 --seeds 3 --methods apf ga --iterations 5"
    args = build_parser().parse_args(["bench", "convergence"])
    bench.default_seeds(args)
    assert args.seeds == 10 and bench.command_line(args) == "swarm bench convergence"


def test_convergence_histories_are_relative_to_the_best_found(tmp_path):
    data = bench.convergence(QUICK, seeds=2, problems=2, methods=("ivya-nash", "ipso"),
                             out=tmp_path, iterations=6, quiet=True, workers=1)
    assert len(data["meta"]["problem_times_s"]) == 2
    assert set(data["modes"]) == {"joint", "per-vehicle"}
    for mode, by_method in data["modes"].items():
        for s in by_method.values():
            assert len(s["median"]) == 6
            assert min(s["p10"]) >= -1e-12  # nobody beats the best found in the mode
            assert min(s["final_phi_rel_excess"]) >= -1e-12
            if mode == "joint":  # the best individual is kept: Φ never rises
                assert np.all(np.diff(s["mean"]) <= 1e-9)
    # On every problem someone found the best Φ.
    wins = sum(s["best_on_problems"] for by in data["modes"].values() for s in by.values())
    assert wins >= 2
    rows = list(csv.DictReader((tmp_path / "convergence.csv").open()))
    assert len(rows) == 2 * 2 * 6
    assert {(r["mode"], r["method"]) for r in rows} == {
        (md, m) for md in ("joint", "per-vehicle") for m in ("ivya-nash", "ipso")}
    assert (tmp_path / "convergence.png").stat().st_size > 0


def test_solver_timing_table(tmp_path):
    data = bench.solver_timing(methods=["apf", "ipso"], sizes=[4, 6], repeats=1, out=tmp_path,
                               quiet=True)
    assert set(data["results"]) == {"apf", "ipso"}
    assert set(data["results"]["ipso"]) == {"joint", "per-vehicle"}
    for by_mode in data["results"].values():
        for by_n in by_mode.values():
            assert set(by_n) == {"4", "6"}
            assert all(row["ms_p50"] > 0 for row in by_n.values())
    md = (tmp_path / "solver.md").read_text()
    assert "| IPSO | per-vehicle |" in md and "N = 6" in md
    assert json.loads((tmp_path / "solver.json").read_text())["results"].keys() == \
        data["results"].keys()


def test_solver_tick_script_measures_what_the_bench_tabulates(tmp_path, capsys):
    import runpy

    script = Path(__file__).parents[1] / "benchmarks" / "solver_tick.py"
    main = runpy.run_path(str(script))["main"]
    out = main(["--methods", "apf,ipso", "--modes", "joint", "--sizes", "4,5", "--repeats",
                "1", "--iterations", "3", "--json", str(tmp_path / "tick.json")])
    # apf has no joint mode: measured in its own default, as ``swarm bench solver`` does.
    assert bench.timing_plan(["apf", "ipso"], ["joint"], [4, 5]) == [
        ("apf", "field", 4), ("apf", "field", 5), ("ipso", "joint", 4), ("ipso", "joint", 5)]
    assert {(m, md, n) for m, by in out.items() for md, by_n in by.items() for n in by_n} == \
        set(bench.timing_plan(["apf", "ipso"], ["joint"], [4, 5]))
    row = out["ipso"]["joint"][5]
    again = bench.time_tick("ipso", "joint", 5, 1, 20, 3, 0)
    assert (row["nash_gap"], row["nfev"]) == (again["nash_gap"], again["nfev"])
    assert json.loads((tmp_path / "tick.json").read_text())["ipso"]["joint"]["5"]["nfev"] == \
        row["nfev"]
    assert "ipso       joint" in capsys.readouterr().out


def test_solver_timing_refuses_a_scheduler(capsys):
    args = build_parser().parse_args(["bench", "solver", "--scheduler", "tcp://127.0.0.1:1"])
    assert bench.main(args) == 2
    assert "takes no --scheduler" in capsys.readouterr().err


def test_stacked_scenario_puts_the_lower_layer_in_downwash():
    inst = bench.scenario_instances("paper_20_stacked", [1000])[0]
    m = parse_mission(inst.mission)
    assert m.n == 20 and m.simulation.downwash.radius > 0
    r = np.array(m.formations[0].offsets)  # (20, 3) forward, right, down
    lower, upper = r[r[:, 2] == 0.0], r[r[:, 2] < 0.0]
    assert len(lower) == len(upper) == 10
    # every lower slot has an upper slot straight above it, within the downwash depth
    for p in lower:
        d = np.linalg.norm(upper[:, :2] - p[:2], axis=1)
        k = int(np.argmin(d))
        assert d[k] < m.simulation.downwash.radius
        assert 0 < p[2] - upper[k, 2] < m.simulation.downwash.depth


def test_direction_survives_ties_and_rerender_reproduces_the_markdown(small_table, tmp_path):
    # 14 ties and 6 pairs where ours is lower: the median difference is 0, ours still ahead.
    theirs = [62.0] * 20
    ours = [62.0] * 14 + [61.0, 61.5, 61.8, 61.9, 61.2, 61.7]
    res = bench.paired_wilcoxon(ours, theirs)
    assert res["median_diff"] == 0.0 and res["direction"] == -1 and res["p"] < 0.05
    agg = {"wilcoxon": {"ga": {"total_time_s": res}}}
    by = {m.key: m for m in bench.TABLE2_METRICS}
    assert bench.verdict(agg, by["total_time_s"], "ga") == "better"
    _, out = small_table
    copy = tmp_path / "t2.json"
    copy.write_text((out / "t2.json").read_text())
    assert bench.rerender(copy) == (out / "table2.md").read_text()


def test_decoupled_timing_is_the_ticks_solve():
    # The tick problem's pillar couples a vehicle or two of the front row; the others
    # take the closed form and contribute nothing to the Nash gap.
    assert ("ivya-nash", "decoupled", 12) in bench.timing_plan(["ivya-nash"], ["decoupled"],
                                                               [12])
    assert bench.timing_plan(["apf"], ["decoupled"], [12]) == [("apf", "field", 12)]
    row = bench.time_tick("ivya-nash", "decoupled", 12, 2, 20, 20, 0)
    full = bench.time_tick("ivya-nash", "per-vehicle", 12, 2, 20, 20, 0)
    assert 1 <= row["coupled"] < 12 and row["coupled"] == full["coupled"]
    assert row["nash_gap"] < 1e-3 and full["nash_gap"] < 1e-2
