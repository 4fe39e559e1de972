"""``swarm bench faults`` and the two in-process faults it flies (link cuts, false landings).

Everything flies the three-vehicle test mission with a tiny solver budget and a time limit
of a few seconds; the committed campaign uses the real missions and 200 seeds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from commander import bench
from commander.bench import faults as fb
from commander.cli import build_parser
from commander.mission import MissionError, load_mission, parse_mission
from commander.sim import simulate

QUICK = str(Path(__file__).parent / "missions" / "quick_3.yaml")
FAST = ["--iterations", "3", "--time-limit", "4"]
RUN_KEYS = {"mission", "profile", "index", "seed", "method", "vehicles", "completed",
            "degraded", "vehicles_lost", "out_of_formation", "pair_contacts",
            "obstacle_contacts", "min_separation_m", "min_obstacle_clearance_m",
            "mean_formation_error_m", "terminal_error_mean_m", "total_time_s",
            "mission_time_s", "safety_filter_interventions", "setpoints_lost", "events",
            "wall_s"}
SUMMARY_KEYS = {"runs", "pair_contacts", "obstacle_contacts", "runs_with_contact",
                "min_separation_m", "min_obstacle_clearance_m", "completed", "degraded",
                "failed", "vehicles_lost", "mean_formation_error_m",
                "mean_formation_error_std_m", "wall_s_mean"}


def _bench(argv: list[str]) -> int:
    args = build_parser().parse_args(["bench", "faults", *argv])
    return args.func(args)


def _without_times(runs: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in runs]


@pytest.fixture(scope="module")
def small_campaign(tmp_path_factory):
    """Two profiles x one seed on quick_3, through the command line, in this process."""
    out = tmp_path_factory.mktemp("faults")
    rc = _bench(["--mission", QUICK, "--seeds", "1", "--profiles", "defaults", "loss20",
                 *FAST, "--workers", "1", "--quiet", "--out", str(out)])
    return rc, out


# -- profiles ---------------------------------------------------------------------------


def test_the_profile_file_holds_the_built_in_profiles():
    built_in = bench.builtin_profiles()
    assert bench.load_profiles(bench.PROFILE_FILE).to_dict() == built_in.to_dict()
    assert built_in.default == bench.DEFAULT_PROFILES == (
        "defaults", "loss20", "delay100", "noise10", "loss20_delay100_noise10",
        "delay150_loss30")
    every = [p.name for p in built_in.select(["all"])]
    assert every[:6] == list(bench.DEFAULT_PROFILES)
    assert set(every[6:]) == {"gusts", "downwash", "dropouts", "false_landing", "link_cut",
                              "station_lag", "estimate_error", "px4_loop",
                              "px4_loop_delay150_loss30"}
    sim = {p.name: p.conditions["simulation"] for p in built_in.select(["all"])}
    assert sim["loss20_delay100_noise10"] == {"delay": 0.1, "packet_loss": 0.2,
                                              "pos_noise": 0.1}
    assert sim["delay150_loss30"] == {"delay": 0.15, "packet_loss": 0.3, "pos_noise": 0.05}
    assert sim["downwash"]["downwash"] == bench.DOWNWASH
    assert sim["estimate_error"] == {"delay": 0.02, "packet_loss": 0.0, "pos_noise": 0.05,
                                     "estimate_error": 0.3, "estimate_error_tau": 20.0}


def test_every_built_in_profile_applies_to_the_bench_missions():
    profiles = bench.builtin_profiles().select(["all"])
    for name in ("paper_20", "narrow_passage"):
        base = bench.apply_common(load_mission(bench.mission_path(name)))
        for p in profiles:
            m = bench.apply_profile(base, p)
            for key, value in p.conditions["simulation"].items():
                got = m.to_dict()["simulation"][key]
                if isinstance(value, dict):
                    assert {k: got[k] for k in value} == value
                else:
                    assert got == value
            assert m.simulation.vel_noise == bench.COMMON["simulation"]["vel_noise"]


def test_a_profile_merges_nested_sections_key_by_key():
    base = bench.apply_common(load_mission(QUICK)).with_overrides(
        simulation={"wind": {"mean": [1.0, 0.0, 0.0], "gust_tau": 3.0}})
    p = bench.builtin_profiles().profiles["gusts"]
    m = bench.apply_profile(base, p, {"time_limit": 5.0})
    assert m.simulation.wind.gust_sigma == fb.GUST_SIGMA
    assert m.simulation.wind.mean == [1.0, 0.0, 0.0] and m.simulation.wind.gust_tau == 3.0
    assert m.simulation.time_limit == 5.0


def test_jobs_pair_profiles_by_seed_and_draw_a_layout_per_seed():
    profiles = bench.builtin_profiles().select(["defaults", "loss20"])
    jobs = bench.campaign_jobs(["random_obstacles"], profiles, [1000, 1001])
    assert [(j.profile, j.seed) for j in jobs] == [("defaults", 1000), ("defaults", 1001),
                                                  ("loss20", 1000), ("loss20", 1001)]
    assert jobs[0].data["obstacles"] != jobs[1].data["obstacles"]
    assert jobs[0].data["obstacles"] == jobs[2].data["obstacles"]
    assert jobs[2].data["simulation"]["packet_loss"] == 0.2


# -- the command ------------------------------------------------------------------------


def test_small_campaign_writes_json_and_markdown(small_campaign):
    rc, out = small_campaign
    assert rc == 0
    data = json.loads((out / "faults.json").read_text())
    assert set(data) == {"meta", "runs", "summary", "contacts"}
    meta = data["meta"]
    assert meta["seeds"] == [bench.SEED_BASE]
    assert meta["missions"] == ["quick_3"]
    assert list(meta["profiles"]) == ["defaults", "loss20"]
    assert meta["profiles"]["loss20"]["conditions"]["simulation"]["packet_loss"] == 0.2
    assert "degraded_definition" in meta and meta["command"].startswith("swarm bench faults")
    assert "--workers" not in meta["command"] and "--profiles defaults loss20" in meta["command"]
    runs = data["runs"]
    assert [(r["profile"], r["seed"]) for r in runs] == [("defaults", 1000), ("loss20", 1000)]
    for r in runs:
        assert set(r) == RUN_KEYS
        assert r["mission"] == "quick_3" and r["vehicles"] == 3
        assert r["pair_contacts"] == 0 and r["obstacle_contacts"] == 0
        assert r["min_separation_m"] > 0.3 and r["min_obstacle_clearance_m"] > 0.0
        assert r["mission_time_s"] == pytest.approx(4.0)
        assert not r["completed"] and not r["degraded"]
    assert runs[0]["setpoints_lost"] == 0 and runs[1]["setpoints_lost"] > 0
    for summary in (data["summary"]["profiles"], data["summary"]["missions"]["quick_3"]):
        assert list(summary) == ["defaults", "loss20"]
        for s in summary.values():
            assert set(s) == SUMMARY_KEYS and s["runs"] == 1
    s = data["summary"]["profiles"]["loss20"]
    assert s["min_separation_m"] == runs[1]["min_separation_m"]
    assert s["mean_formation_error_m"] == pytest.approx(runs[1]["mean_formation_error_m"])
    assert data["contacts"] == {"runs": 2, "runs_with_contact": 0, "pair_contacts": 0,
                                "obstacle_contacts": 0}
    md = (out / "faults.md").read_text()
    assert "| Profile | Runs | Pair contacts | Obstacle contacts | Min separation [m] |" in md
    assert "#### Every mission" in md and "#### Mission `quick_3`" in md
    assert "| `loss20` | 1 | 0 | 0 |" in md
    assert "Degraded:" in md
    tp = meta["throughput"]
    assert tp["runs"] == 2 and tp["mission_s"] == pytest.approx(8.0)
    assert tp["per_core"] == pytest.approx(8.0 / sum(r["wall_s"] for r in runs))
    assert 0 < tp["campaign"] <= tp["per_core"] * 1.01  # one worker: no faster than a core
    assert "mission-seconds per wall-second per core" in md


def test_a_run_is_the_same_flown_alone(small_campaign):
    _, out = small_campaign
    run = json.loads((out / "faults.json").read_text())["runs"][1]
    job = bench.campaign_jobs([QUICK], bench.builtin_profiles().select(["loss20"]), [1000],
                              {"iterations": 3, "time_limit": 4.0})[0]
    again = simulate(parse_mission(job.data), seed=1000)
    assert run["min_separation_m"] == pytest.approx(again.metrics["min_separation_m"],
                                                    rel=1e-12)
    assert run["mean_formation_error_m"] == pytest.approx(
        again.metrics["mean_formation_error_m"], rel=1e-12)


def test_local_dask_cluster_flies_the_same_numbers_as_serial(small_campaign, tmp_path):
    _, out = small_campaign
    serial = json.loads((out / "faults.json").read_text())
    cfg = bench.FaultConfig(seeds=1, missions=(QUICK,), profiles=["defaults", "loss20"],
                            out=None, json_path=tmp_path / "dask.json", workers=2,
                            quiet=True, overrides={"iterations": 3, "time_limit": 4.0})
    data = bench.fault_campaign(cfg)
    assert _without_times(data["runs"]) == _without_times(serial["runs"])
    on_disk = json.loads((tmp_path / "dask.json").read_text())
    assert _without_times(on_disk["runs"]) == _without_times(serial["runs"])


STORM = {"profiles": [{"name": "storm", "description": "20 m/s east wind",
                       "conditions": {"simulation": {"wind": {"mean": [0.0, 20.0, 0.0]}}}}]}


def _walled(tmp_path: Path) -> str:
    """quick_3 with a wall 1.8 m east of the line."""
    data = load_mission(QUICK).to_dict()
    data["name"] = "walled_3"
    data["obstacles"] = [{"type": "shelf", "center": [2.5, 3.0], "size": [8.0, 1.0, 3.0],
                          "name": "east wall"}]
    path = tmp_path / "walled_3.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(path)


def test_exit_status_is_1_when_a_profile_makes_contact(tmp_path, capsys):
    mission = _walled(tmp_path)
    (tmp_path / "storm.yaml").write_text(yaml.safe_dump(STORM))
    out = tmp_path / "out"
    rc = _bench(["--mission", mission, "--seeds", "1", "--profile-file",
                 str(tmp_path / "storm.yaml"), *FAST, "--workers", "1", "--quiet",
                 "--out", str(out)])
    assert rc == 1
    data = json.loads((out / "faults.json").read_text())
    assert [r["profile"] for r in data["runs"]] == ["storm"]  # the file's default: its own
    assert data["runs"][0]["obstacle_contacts"] > 0
    assert data["runs"][0]["min_obstacle_clearance_m"] < 0
    assert data["contacts"]["runs_with_contact"] == 1
    # The same mission in calm air: no contact, exit 0.
    rc = _bench(["--mission", mission, "--seeds", "1", "--profiles", "defaults", *FAST,
                 "--workers", "1", "--quiet", "--out", str(tmp_path / "calm")])
    assert rc == 0


def test_exit_status_counts_pair_contacts_too():
    row = {"pair_contacts": 1, "obstacle_contacts": 0}
    assert fb.exit_status({"contacts": {"runs_with_contact": 1}}) == 1
    assert fb.exit_status({"contacts": {"runs_with_contact": 0}}) == 0
    assert fb.summarize_runs([{**row, "completed": True, "degraded": False,
                               "vehicles_lost": 0, "min_separation_m": 0.2,
                               "min_obstacle_clearance_m": None,
                               "mean_formation_error_m": 0.1, "wall_s": 1.0}]
                             )["runs_with_contact"] == 1


# -- bad input --------------------------------------------------------------------------


def _bad(tmp_path: Path, capsys, argv: list[str]) -> str:
    out = tmp_path / "out"
    rc = _bench(["--mission", QUICK, "--seeds", "1", *FAST, "--workers", "1", "--quiet",
                 "--out", str(out), *argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert not (out / "faults.json").exists()  # nothing flown, nothing written
    return err


def test_unknown_profile_name_is_bad_input(tmp_path, capsys):
    err = _bad(tmp_path, capsys, ["--profiles", "defaults", "loss99"])
    assert "--profiles: unknown profile 'loss99'" in err and "link_cut" in err


@pytest.mark.parametrize("profile, expected", [
    ({"name": "p", "conditions": {"simulation": {"packet_los": 0.2}}},
     "profiles[0] (p).conditions.simulation.packet_los: unknown field (got 0.2)"),
    ({"name": "p", "descripton": "x"}, "profiles[0] (p).descripton: unknown field (got 'x')"),
    ({"name": "p", "conditions": {"vehicles": {"count": 2}}},
     "profiles[0] (p).conditions.vehicles: unknown field"),
    ({"name": "p", "conditions": {"simulation": {"delay": "fast"}}},
     "profiles[0] (p).conditions.simulation.delay: must be a number (got 'fast')"),
    ({"name": "p", "conditions": {"simulation": {"wind": 5}}},
     "profiles[0] (p).conditions.simulation.wind: must be a mapping (got 5)"),
    ({"name": "p", "conditions": ["loss"]},
     "profiles[0] (p).conditions: must be a mapping of mission sections (got ['loss'])"),
    ({"name": 7}, "profiles[0].name: must be a name of letters, digits and _.+- (got 7)"),
    ({"description": "x"}, "profiles[0].name: required field missing"),
    ({"name": "p", "conditions": {"simulation": {"packet_loss": 1.5}}},
     "profiles[0] (p).conditions.simulation.packet_loss: must be < 1 (got 1.5)"),
    ({"name": "p", "conditions": {"simulation": {"delay": -0.1}}},
     "profiles[0] (p).conditions.simulation.delay: must be >= 0 (got -0.1)"),
    ({"name": "p", "conditions": {"simulation": {"dropouts": [{"vehicle": 5, "time": 1.0}]}}},
     "profiles[0] (p).conditions.simulation.dropouts[0].vehicle: no such vehicle among 3 "
     "(got 5) [mission quick_3"),
    ({"name": "p", "conditions": {"simulation": {
        "link_cuts": [{"vehicle": 1, "start": 3.0, "end": 2.0}]}}},
     "profiles[0] (p).conditions.simulation.link_cuts[0].end: must be > start (3) (got 2.0)"),
    ({"name": "p", "conditions": {"simulation": {"estimate_error": -0.3}}},
     "profiles[0] (p).conditions.simulation.estimate_error: must be >= 0 (got -0.3)"),
    ({"name": "p", "conditions": {"simulation": {"estimate_error_tau": 0}}},
     "profiles[0] (p).conditions.simulation.estimate_error_tau: must be > 0 (got 0)"),
])
def test_malformed_profile_file_names_the_field_and_value(tmp_path, capsys, profile, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"profiles": [profile]}))
    err = _bad(tmp_path, capsys, ["--profile-file", str(path)])
    assert expected in err
    assert str(path) in err


@pytest.mark.parametrize("text, expected", [
    ("profiles: [\n", "YAML syntax error at line"),
    ("profile: []\n", "profile: unknown field (got [])"),
    ("profiles: {name: p}\n", "profiles: must be a list of profiles (got {'name': 'p'})"),
    ("profiles: [{name: p}, {name: p}]\n", "profiles[1] (p).name: duplicate profile name"),
    ("default: [nope]\nprofiles: [{name: p}]\n", "default[0]: unknown profile (got 'nope')"),
    ("- 3\n", "profiles[0]: must be a mapping (got 3)"),
])
def test_malformed_profile_file_structure(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert expected in _bad(tmp_path, capsys, ["--profile-file", str(path)])


def test_missing_profile_file_is_bad_input(tmp_path, capsys):
    assert "cannot read" in _bad(tmp_path, capsys, ["--profile-file",
                                                    str(tmp_path / "none.yaml")])


def test_one_solver_at_a_time(tmp_path, capsys):
    assert "one solver" in _bad(tmp_path, capsys, ["--methods", "ivya-nash", "apf"])


def test_command_line_round_trip():
    args = build_parser().parse_args(["bench", "faults"])
    bench.default_seeds(args)
    assert args.seeds == bench.FAULT_SEEDS == 200
    assert bench.command_line(args) == "swarm bench faults"
    args = build_parser().parse_args(["bench", "faults", "--seeds", "3", "--profiles", "all",
                                      "--profile-file", "p.yaml", "--time-limit", "9"])
    assert bench.command_line(args) == ("swarm bench faults --seeds 3 --time-limit 9 "
                                        "--profiles all --profile-file p.yaml")


# -- the in-process faults --------------------------------------------------------------


def _fly(**simulation) -> object:
    return simulate(QUICK, seed=1000, iterations=3,
                    simulation={"time_limit": 20.0, **simulation})


def _at(run, t: float) -> int:
    return int(np.argmin(np.abs(run.t - t)))


@pytest.fixture(scope="module")
def link_cut_run():
    return _fly(link_cuts=[{"vehicle": 2, "start": 2.0, "end": 4.0}])


def test_link_cut_vehicle_holds_then_lands_and_the_station_drops_it(link_cut_run):
    run = link_cut_run
    mission = run.mission
    delay, dt = mission.simulation.delay, mission.dt
    events = dict((e, t) for t, e in run.events)
    # The last setpoint reached it at 1.95 + delay; PX4 waits COM_OF_LOSS_T = 1 s.
    last = np.floor((2.0 - 1e-9) / dt) * dt + delay
    assert events["vehicle 3: no offboard setpoint, hold"] == pytest.approx(last + 1.0)
    assert events["vehicle 3: failsafe action, land"] == pytest.approx(last + 1.0 + 5.0)
    # The ground station holds its last sample (taken before 2.0), growing older ...
    held = run.meas_pos[_at(run, 2.5):_at(run, 4.0), 2]
    assert np.all(held == held[0])
    assert not np.all(run.meas_pos[_at(run, 4.5), 2] == held[0])  # fresh after the cut
    # ... and drops it from the formation when that is older than stale_timeout.
    gone = run.t[np.flatnonzero(~run.record.active[:, 2])[0]]
    assert gone - (np.floor((2.0 - delay - 1e-9) / dt) * dt + delay) > \
        mission.safety.stale_timeout
    assert gone == pytest.approx(3.0)
    assert not run.record.active[_at(run, gone):, 2].any()  # it does not rejoin
    # Hold: it brakes back to where it was at the timeout and stays there (no setpoint
    # moves it) until the land action, then lands in place.
    pos = run.record.pos[:, 2]
    start = events["vehicle 3: no offboard setpoint, hold"]
    hold = pos[_at(run, start):_at(run, 7.9)]
    assert np.ptp(hold[:, :2], axis=0).max() < 0.2
    assert np.linalg.norm(hold[-1] - hold[0]) < 0.03
    assert np.abs(hold[:, 2] - hold[0, 2]).max() < 0.05
    assert np.linalg.norm(pos[-1, :2] - hold[-1, :2]) < 0.05
    assert pos[-1, 2] == pytest.approx(0.0, abs=0.05)


def test_link_cut_formation_flies_on(link_cut_run):
    run = link_cut_run
    assert run.completed
    assert run.record.active[-1].tolist() == [True, True, False]
    err = np.linalg.norm(run.record.pos[-1, :2] - run.record.slots[-1, :2], axis=-1)
    assert err.max() < 0.3
    assert run.metrics["collisions"] == 0
    assert run.metrics["min_separation_m"] > 2 * run.mission.vehicles.radius


def test_link_cut_is_deterministic_per_seed(link_cut_run):
    again = _fly(link_cuts=[{"vehicle": 2, "start": 2.0, "end": 4.0}])
    assert np.array_equal(again.record.pos, link_cut_run.record.pos)
    assert again.events == link_cut_run.events


@pytest.fixture(scope="module")
def false_landing_run():
    return _fly(false_landings=[{"vehicle": 2, "time": 2.0}])


def test_false_landing_disarms_two_seconds_later_and_the_vehicle_falls(false_landing_run):
    run = false_landing_run
    delay = run.mission.simulation.delay
    events = dict((e, t) for t, e in run.events)
    assert events["vehicle 3: disarmed in the air"] == pytest.approx(4.0)
    # The ground sees the report with the first sample taken at or after 2.0.
    left = events["vehicle 3 reports landed in the air, out of the formation"]
    assert left - delay >= 2.0 - 1e-9 and left - delay < 2.0 + run.mission.dt
    assert run.record.active[_at(run, left) - 1, 2]
    assert not run.record.active[_at(run, left):, 2].any()
    z = run.record.pos[:, 2, 2]
    assert z[_at(run, 3.95)] < -1.2  # still flying until PX4 disarms it
    fall = z[_at(run, 4.0):_at(run, 4.6)]
    assert np.all(np.diff(fall) >= -1e-9)  # falling (NED: z grows)
    assert z[_at(run, 4.7)] == pytest.approx(0.0, abs=0.02)  # on the ground
    assert np.abs(run.record.pos[_at(run, 4.7):, 2] - run.record.pos[-1, 2]).max() < 1e-9


def test_a_run_that_completes_without_a_vehicle_is_degraded():
    cut = fb.FaultProfile("cut", conditions={"simulation": {
        "link_cuts": [{"vehicle": 2, "start": 2.0, "end": 4.0}], "time_limit": 20.0}})
    job = bench.campaign_jobs([QUICK], [cut], [1000], {"iterations": 3})[0]
    row = bench.fly_fault_job(job)
    assert row["completed"] and row["degraded"]
    assert row["vehicles_lost"] == 1 and row["out_of_formation"] == 0
    assert any("no offboard setpoint" in e for _, e in row["events"])


def test_false_landing_formation_flies_on(false_landing_run):
    run = false_landing_run
    assert run.completed
    assert run.record.active[-1].tolist() == [True, True, False]
    assert run.metrics["collisions"] == 0


def test_new_faults_are_validated_against_the_fleet():
    m = load_mission(QUICK)
    with pytest.raises(MissionError) as e:
        m.with_overrides(simulation={"link_cuts": [{"vehicle": 3, "start": 1.0, "end": 2.0}],
                                     "false_landings": [{"vehicle": 4, "time": 1.0}]})
    assert "simulation.link_cuts[0].vehicle: no such vehicle among 3 (got 3)" in str(e.value)
    assert "simulation.false_landings[0].vehicle: no such vehicle among 3 (got 4)" in \
        str(e.value)
    with pytest.raises(MissionError, match=r"false_landings\[0\]\.time: must be >= 0"):
        m.with_overrides(simulation={"false_landings": [{"vehicle": 1, "time": -1.0}]})


# -- resuming an interrupted campaign ---------------------------------------------------


def _counting(monkeypatch, stop_after: int | None = None) -> list:
    """Make the campaign fly through a wrapper that records each job (and, with
    ``stop_after``, is interrupted like Ctrl-C once that many runs are in)."""
    flown: list = []
    real = fb.fly_fault_job

    def fly(job):
        if stop_after is not None and len(flown) >= stop_after:
            raise KeyboardInterrupt
        flown.append((job.profile, job.seed))
        return real(job)

    monkeypatch.setattr(fb, "fly_fault_job", fly)
    return flown


CAMPAIGN = ["--mission", QUICK, "--seeds", "2", "--profiles", "defaults", "loss20", *FAST,
            "--workers", "1", "--quiet"]


def test_an_interrupted_campaign_resumes_from_its_journal(small_campaign, tmp_path,
                                                          monkeypatch):
    out = tmp_path / "out"
    flown = _counting(monkeypatch, stop_after=3)
    with pytest.raises(KeyboardInterrupt):
        _bench([*CAMPAIGN, "--out", str(out)])
    journal = out / fb.JOURNAL
    assert not (out / "faults.json").exists()
    lines = journal.read_text().splitlines()
    assert json.loads(lines[0])["code"] == fb.code_digest() and len(lines) == 1 + 3
    monkeypatch.undo()
    again = _counting(monkeypatch)
    assert _bench([*CAMPAIGN, "--out", str(out)]) == 0
    assert again == [("loss20", 1001)]  # only the run the journal did not hold
    assert not journal.exists()
    data = json.loads((out / "faults.json").read_text())
    assert data["meta"]["resumed_runs"] == 3
    assert [(r["profile"], r["seed"]) for r in data["runs"]] == [
        ("defaults", 1000), ("defaults", 1001), ("loss20", 1000), ("loss20", 1001)]
    # The same numbers as a campaign flown in one go (small_campaign flew seed 1000).
    one_go = json.loads((small_campaign[1] / "faults.json").read_text())["runs"]
    assert _without_times([data["runs"][0], data["runs"][2]]) == _without_times(one_go)
    assert flown == [("defaults", 1000), ("defaults", 1001), ("loss20", 1000)]


def test_a_journal_of_other_code_or_fresh_flies_everything(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _counting(monkeypatch, stop_after=2)
    with pytest.raises(KeyboardInterrupt):
        _bench([*CAMPAIGN, "--out", str(out)])
    monkeypatch.undo()
    flown = _counting(monkeypatch)
    assert _bench([*CAMPAIGN, "--out", str(out), "--fresh"]) == 0
    assert len(flown) == 4
    # A journal written by other code is set aside, not reused.
    _counting(monkeypatch, stop_after=2)
    with pytest.raises(KeyboardInterrupt):
        _bench([*CAMPAIGN, "--out", str(out)])
    monkeypatch.undo()
    monkeypatch.setattr(fb, "code_digest", lambda: "other code")
    flown = _counting(monkeypatch)
    assert _bench([*CAMPAIGN, "--out", str(out)]) == 0
    assert len(flown) == 4
    assert (out / "faults.partial.other-code.jsonl").exists()


# -- the estimate error -------------------------------------------------------------------


def test_the_estimate_error_profile_flies_by_name(tmp_path):
    """Not in the default set (the committed campaign stays what it was); chosen by name."""
    assert "estimate_error" not in bench.DEFAULT_PROFILES
    out = tmp_path / "out"
    rc = _bench(["--mission", QUICK, "--seeds", "1", "--profiles", "estimate_error", *FAST,
                 "--workers", "1", "--quiet", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "faults.json").read_text())
    (row,) = data["runs"]
    assert row["profile"] == "estimate_error" and row["pair_contacts"] == 0
    assert row["mission_time_s"] == pytest.approx(4.0)
    cond = data["meta"]["profiles"]["estimate_error"]["conditions"]["simulation"]
    assert cond["estimate_error"] == fb.ESTIMATE_ERROR == 0.3
    assert "`estimate_error`: PX4 SITL's EKF2" in (out / "faults.md").read_text()
    # The run is the simulator's with the profile's conditions: the bias is on.
    job = bench.campaign_jobs([QUICK], bench.builtin_profiles().select(["estimate_error"]),
                              [1000], {"iterations": 3, "time_limit": 4.0})[0]
    assert job.data["simulation"]["estimate_error"] == 0.3
    run = simulate(parse_mission(job.data), seed=job.seed)
    assert run.estimate_bias is not None and np.abs(run.estimate_bias).max() > 0.0
