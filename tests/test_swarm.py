"""The commander end to end: `swarm run` against the bundled emulator over real UDP."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from commander.mission import load_mission
from commander.sim import simulate
from commander.swarm import RunOptions, main
from sitl.faults import parse_faults

MISSION = Path(__file__).parent / "missions" / "quick_3.yaml"
SPEED = 2.0
"""Emulator and commander share one process and two cores in these tests: at 4x the
control ticks start overrunning (11 overruns, p99 lateness 54 ms of commander time on
quick_3), and the flight is then no longer the one ``simulate`` predicts; 3x held on an
idle machine but not beside another busy process, 2x holds beside one."""
SWARM = [sys.executable, "-m", "commander.cli"]
FAULT_AT = 16.0
"""[s] emulator time of mid-mission faults: inside quick_3's mission loop (PX4's 4 s until
ready to arm, spool-up and takeoff come first); each test checks that it was."""


def fly(tmp_path: Path, speed: float = SPEED, **opts):
    import asyncio

    mission = load_mission(MISSION)
    options = RunOptions(speed=speed, display="quiet", out_dir=tmp_path, plots=True, **opts)
    return mission, asyncio.run(main(mission, options))


@pytest.fixture(scope="module")
def completed_run(tmp_path_factory):
    # In real time: this flight is compared with ``simulate`` tick for tick, and a faster
    # clock makes its control ticks late whenever anything else uses the cores.
    return fly(tmp_path_factory.mktemp("runs"), speed=1.0)


def test_mission_completes_and_the_run_directory_is_complete(completed_run):
    mission, res = completed_run
    assert res.outcome == "completed", res.reason
    assert res.exit_code == 0
    m = res.summary["metrics"]
    assert m["collisions"] == 0
    assert m["formation_accuracy_invariant_pct"] > 85.0
    assert m["terminal_error_mean_m"] < 0.15
    assert m["min_separation_m"] > 2 * mission.vehicles.radius
    for name in ("mission.yaml", "telemetry.csv", "events.jsonl", "flight.tlog", "summary.json",
                 "trajectories.png", "trajectories_3d.png", "formation_error.png",
                 "separation.png", "solver_time.png"):
        assert (res.run_dir / name).stat().st_size > 0, name
    summary = json.loads((res.run_dir / "summary.json").read_text())
    assert summary["outcome"]["status"] == "completed"
    assert summary["metrics_source"] == "emulator true state"
    assert all(v["landed"] and not v["armed"] and v["status"] == "formation"
               for v in summary["vehicles"])
    assert summary["outcome"]["dropped"] == [] and summary["outcome"]["exit_code"] == 0
    filt = summary["safety_filter"]
    assert filt["kind"] == "cbf" and filt["interventions"] == m["safety_filter_interventions"]
    assert 0 <= filt["infeasible_ticks"] <= filt["qp_solves"]
    assert summary["link"]["malformed"] == 0 and summary["link"]["command_timeouts"] == 0
    events = [json.loads(line)["event"] for line in
              (res.run_dir / "events.jsonl").read_text().splitlines()]
    for phase in ("connect", "preflight", "arm", "takeoff", "offboard", "mission", "arrived",
                  "landed", "end"):
        assert phase in events, phase
    # The mission as flown parses back.
    assert load_mission(res.run_dir / "mission.yaml").n == 3


def test_tlog_parses_and_holds_setpoints_for_every_vehicle(completed_run):
    _, res = completed_run
    log = mavutil.mavlink_connection(str(res.run_dir / "flight.tlog"))
    targets, heartbeats = {}, set()
    while (msg := log.recv_match()) is not None:
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            targets[msg.target_system] = targets.get(msg.target_system, 0) + 1
        elif msg.get_type() == "HEARTBEAT":
            heartbeats.add(msg.get_srcSystem())
    assert set(targets) == {1, 2, 3} and min(targets.values()) > 100
    assert heartbeats == {1, 2, 3, 255}  # the vehicles' and our own


def test_telemetry_csv_has_a_row_per_vehicle_per_tick(completed_run):
    from commander.record import read_telemetry

    _, res = completed_run
    tel = read_telemetry(res.run_dir)
    assert tel["x"].shape[1] == 3
    mission = tel["phase"] == "mission"
    assert mission.sum() > 100
    assert np.all(np.isfinite(tel["true_x"][mission]))
    dt = np.diff(tel["t"][mission])
    assert np.median(dt) == pytest.approx(0.05, abs=1e-3)


def test_swarm_plot_redraws_the_figures(completed_run):
    _, res = completed_run
    (res.run_dir / "trajectories.png").unlink()
    out = subprocess.run([*SWARM, "plot", str(res.run_dir)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert (res.run_dir / "trajectories.png").stat().st_size > 0


def test_simulate_and_the_mavlink_run_agree(completed_run):
    """Same mission and seed, in-process lockstep vs MAVLink: metrics within tolerance.

    Stated tolerance: mean formation error over the mission within 4 cm, average path
    length within 15 %, terminal error of both below the arrival tolerance, the same
    collision count (0), both complete. (The runs differ in timing: the MAVLink run has a
    real takeoff, UDP scheduling and 1 Hz mode reporting, so single samples such as the
    last one are not comparable, but the run as a whole is.)
    """
    mission, res = completed_run
    sim = simulate(mission, seed=mission.simulation.seed).metrics
    net = res.summary["metrics"]
    assert sim["completed"] and net["completed"]
    assert sim["collisions"] == net["collisions"] == 0
    assert net["mean_formation_error_m"] == pytest.approx(sim["mean_formation_error_m"],
                                                          abs=0.04)
    tol = mission.simulation.arrival_tolerance
    assert net["terminal_error_mean_m"] < tol and sim["terminal_error_mean_m"] < tol
    assert net["avg_path_length_m"] == pytest.approx(sim["avg_path_length_m"], rel=0.15)


def test_link_cut_drops_one_vehicle_and_the_rest_finish(tmp_path):
    # Vehicle index 1 (system id 2) loses its link for 4 s in the middle of the mission.
    faults = parse_faults([{"vehicles": [1], "cut": [FAULT_AT, FAULT_AT + 4.0]}], 3)
    _, res = fly(tmp_path, faults=faults)
    # The formation arrived without it: a distinct outcome, naming the vehicle and why.
    assert res.outcome == "degraded", res.reason
    assert res.exit_code == 3
    assert "vehicle 2 no telemetry" in res.reason
    v2 = next(v for v in res.summary["vehicles"] if v["sysid"] == 2)
    assert v2["left_formation"]["why"].startswith("no telemetry")
    assert [d["sysid"] for d in res.summary["outcome"]["dropped"]] == [2]
    # Back in contact, it was sent to hold, and landed with the others at the end.
    assert all(v["landed"] and not v["armed"] for v in res.summary["vehicles"])
    events = [json.loads(x) for x in (res.run_dir / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "lost" and e.get("sysid") == 2 for e in events)
    assert any(e["event"] == "failsafe" and e.get("sysid") == 2 and e["action"] == "hold"
               for e in events)
    # One numbering: every text names system ids; there is no "vehicle 0" anywhere.
    assert not any("vehicle 0" in e["text"] for e in events)
    assert res.summary["metrics"]["collisions"] == 0


def test_sigint_lands_every_vehicle_and_exits_nonzero(tmp_path):
    proc = subprocess.Popen(
        [*SWARM, "run", str(MISSION), "--speed", str(SPEED), "--json", "--out", str(tmp_path),
         "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            if '"event": "mission"' in line:
                break
            assert time.monotonic() < deadline, "mission loop never started"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    final = json.loads(out.strip().splitlines()[-1])
    assert final["outcome"] == "aborted"
    run_dir = Path(final["run_dir"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["outcome"]["status"] == "aborted"
    assert all(v["landed"] and not v["armed"] for v in summary["vehicles"])
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert "abort" in kinds and kinds[-1] == "end"
    abort_t = next(e["t"] for e in events if e["event"] == "abort")
    log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    first_tries: dict[int, int] = {}
    while (msg := log.recv_match(type="COMMAND_LONG")) is not None:
        if msg.command == mavutil.mavlink.MAV_CMD_NAV_LAND and msg.confirmation == 0:
            first_tries[msg.target_system] = first_tries.get(msg.target_system, 0) + 1
    # LAND sent once to each vehicle (retries of that one command aside).
    assert first_tries == {1: 1, 2: 1, 3: 1}
    assert abort_t > 0


BAD_MISSIONS = [
    ("vehicles:\n  count: -3\n", "vehicles.count"),
    ("formations:\n  - {shape: hexagon, spacing: 1.0}\n", "formations[0].shape"),
    ("formations:\n  - {shape: line, spacing: -1.0}\n", "formations[0].spacing"),
    ("solver:\n  name: simplex\n", "solver"),
    ("leader:\n  waypoints: [[0, 0]]\n  speed: fast\n", "leader.speed"),
    ("colour: blue\n", "colour"),
]


@pytest.mark.parametrize("patch, field", BAD_MISSIONS)
def test_bad_missions_exit_2_naming_the_field(tmp_path, patch, field):
    import yaml

    data = yaml.safe_load(MISSION.read_text())
    data.update(yaml.safe_load(patch))
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    for cmd in ("check", "run"):
        out = subprocess.run([*SWARM, cmd, str(bad)], capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 2, (cmd, out.stdout, out.stderr)
        assert field in out.stderr, out.stderr


def test_yaml_syntax_error_names_the_line(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("name: x\nvehicles: [\n")
    out = subprocess.run([*SWARM, "check", str(bad)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "line" in out.stderr


def test_bad_connection_string_exits_2(tmp_path):
    out = subprocess.run([*SWARM, "run", str(MISSION), "--connect", "carrier-pigeon://x"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--connect" in out.stderr


def test_unreachable_vehicles_fail_within_the_connect_timeout(tmp_path, udp_ports):
    port = udp_ports(1)
    t0 = time.monotonic()
    out = subprocess.run([*SWARM, "run", str(MISSION), "--connect", f"udpin://127.0.0.1:{port}",
                          "--connect-timeout", "1.5", "--out", str(tmp_path), "-q"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "no heartbeat from system id(s) [1, 2, 3]" in out.stdout
    assert time.monotonic() - t0 < 20


def test_a_stall_of_the_commander_itself_does_not_lose_the_vehicles(tmp_path, monkeypatch):
    """The first mission tick blocks the event loop for about a stale timeout of commander
    time (as a cold solver once did): the in-process emulator falls behind and the
    datagrams wait unread, and the vehicles must not be declared lost for it. (Before the
    fix, all three were dropped and the mission aborted.)"""
    from commander import tick

    real_step = tick.FormationControl.step
    stalled = []
    controls: list = []

    def slow_first_step(self, t, positions, active, others=None, **latency):
        if self not in controls:
            controls.append(self)
        # The mission's control law is the second: the first is the warm-up's, flown
        # before any vehicle is connected.
        if not stalled and controls.index(self) == 1:
            stalled.append(t)
            time.sleep(1.0 / SPEED)  # ~1 s of commander time, as a cold solver once did
        return real_step(self, t, positions, active, others, **latency)

    monkeypatch.setattr(tick.FormationControl, "step", slow_first_step)
    _, res = fly(tmp_path)
    assert stalled
    assert res.outcome == "completed", res.reason
    assert all(v["status"] == "formation" for v in res.summary["vehicles"])
    assert res.summary["timing"]["overruns"] >= 1


# --- what real PX4 does mid-mission, reproduced by the emulator -----------------------------

def _events(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]


def _fleet_time_to_commander(events: list[dict]) -> float:
    """Commander time at which the bundled emulator's clock started (fault times are
    emulator times)."""
    return next(e["t"] for e in events if e["event"] == "emulator")


def _setpoints_to(run_dir: Path, sysid: int, after_wall: float) -> int:
    log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    count = 0
    while (msg := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        if msg.target_system == sysid and msg._timestamp > after_wall:
            count += 1
    return count


def _commands_to(run_dir: Path, sysid: int, command: int) -> int:
    log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    count = 0
    while (msg := log.recv_match(type="COMMAND_LONG")) is not None:
        if msg.target_system == sysid and msg.command == command:
            count += 1
    return count


def _px4_said(run_dir: Path, sysid: int, words: str) -> float:
    """Wall time [s] the ground station received the first STATUSTEXT of ``sysid``
    containing ``words`` (the emulator's clock may slip behind under load, so fault times
    are read from what the vehicle said, not from the fault's schedule)."""
    log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    while (msg := log.recv_match(type="STATUSTEXT")) is not None:
        if msg.get_srcSystem() == sysid and words in msg.text:
            return msg._timestamp
    raise AssertionError(f"vehicle {sysid} never said {words!r}")


def _heartbeats_between(run_dir: Path, sysid: int, t0: float, t1: float) -> int:
    log = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    count = 0
    while (msg := log.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcSystem() == sysid and t0 < msg._timestamp <= t1:
            count += 1
    return count


def _departure(events: list[dict], sysid: int) -> dict:
    return next(e for e in events if e.get("sysid") == sysid
                and e["event"] in ("lost", "failsafe"))


def _assert_inside_mission(events: list[dict], t_fault: float) -> None:
    start = next(e["t"] for e in events if e["event"] == "mission")
    arrived = next(e["t"] for e in events if e["event"] in ("arrived", "failed"))
    assert start < t_fault < arrived, (start, t_fault, arrived)


def _fly_with_fault(tmp_path: Path, entry: dict, sysid: int):
    """quick_3 with one fault entry at FAULT_AT; (result, the vehicle's departure event)."""
    _, res = fly(tmp_path, faults=parse_faults([entry], 3))
    events = _events(res.run_dir)
    _assert_inside_mission(events, _fleet_time_to_commander(events) + FAULT_AT)
    return res, _departure(events, sysid)


def test_false_landing_in_the_air_drops_the_vehicle_within_a_heartbeat(tmp_path):
    """PX4's land detector fires in the air and PX4 disarms: the vehicle leaves the
    formation within one heartbeat, is never commanded again, the rest arrive."""
    res, dep = _fly_with_fault(tmp_path, {"vehicles": [1], "false_landing": FAULT_AT}, 2)
    assert dep["event"] == "failsafe" and dep["status"] == "released"
    assert dep["text"].startswith("vehicle 2: landing detected") or "disarmed" in dep["text"]
    said = _px4_said(res.run_dir, 2, "Landing detected")
    # Out at the first heartbeat (or faster: EXTENDED_SYS_STATE comes at 2 Hz).
    assert _heartbeats_between(res.run_dir, 2, said, dep["wall"]) <= 1
    assert _setpoints_to(res.run_dir, 2, dep["wall"] + 0.1) == 0
    assert _commands_to(res.run_dir, 2, mavutil.mavlink.MAV_CMD_NAV_LAND) == 0
    assert res.outcome == "degraded" and res.exit_code == 3
    assert [d["sysid"] for d in res.summary["outcome"]["dropped"]] == [2]
    assert res.summary["metrics"]["collisions"] == 0


def test_a_pilot_taking_over_is_left_alone(tmp_path):
    """A pilot switches vehicle 3 to POSCTL: it leaves the formation, gets no setpoint and
    no LAND from us (not even at the end), and the outcome names it."""
    res, dep = _fly_with_fault(tmp_path, {"vehicles": [2], "pilot": FAULT_AT}, 3)
    assert "left OFFBOARD for POSCTL" in dep["text"] and dep["status"] == "released"
    said = _px4_said(res.run_dir, 3, "Pilot took over")
    # Out at the first heartbeat that shows the new mode (PX4 sends them at 1 Hz).
    assert _heartbeats_between(res.run_dir, 3, said, dep["wall"]) == 1
    assert _setpoints_to(res.run_dir, 3, dep["wall"] + 0.1) == 0
    assert _commands_to(res.run_dir, 3, mavutil.mavlink.MAV_CMD_NAV_LAND) == 0
    v3 = next(v for v in res.summary["vehicles"] if v["sysid"] == 3)
    assert v3["mode"] == "POSCTL" and v3["status"] == "released"
    assert res.outcome == "degraded" and "vehicle 3 left OFFBOARD" in res.reason


def test_a_hovering_vehicle_with_a_dead_link_is_flown_around(tmp_path):
    """The leading vehicle of a column loses its link for good and keeps hovering (PX4
    with a pilot's RC): the three behind pass round it, no pair of any vehicles comes
    within 2 x radius in the emulator's true state, and the outcome says it dropped."""
    import asyncio

    mission = load_mission(Path(__file__).parent / "missions" / "column_4.yaml")
    faults = parse_faults([{"vehicles": [0], "lose_link": FAULT_AT}], 4)
    res = asyncio.run(main(mission, RunOptions(speed=SPEED, display="quiet", out_dir=tmp_path,
                                               plots=False, faults=faults)))
    events = _events(res.run_dir)
    t_fault = _fleet_time_to_commander(events) + FAULT_AT
    _assert_inside_mission(events, t_fault)
    assert _departure(events, 1)["event"] == "lost"
    assert res.outcome == "degraded", res.reason
    m = res.summary["metrics"]
    assert m["collisions"] == 0
    assert m["min_separation_m"] > 2 * mission.vehicles.radius
    # It really kept hovering in the way: the others flew past it.
    final = np.array([v["position"] for v in res.summary["emulator"]["vehicles"]])
    assert final[0, 2] < -1.0  # still in the air (true state, NED)
    assert np.all(final[1:, 0] > final[0, 0] + 1.0)  # all three are north of it now


def test_a_vehicle_that_never_gets_ready_fails_preflight_with_px4s_reason(tmp_path):
    """PX4 keeps refusing to arm (its estimator never settles): the run fails before
    arming, names the vehicles and quotes PX4, and sends neither ARM nor LAND."""
    import asyncio

    mission = load_mission(MISSION).with_overrides(arm_timeout=3.0)
    res = asyncio.run(main(mission, RunOptions(
        speed=SPEED, display="quiet", out_dir=tmp_path, plots=False,
        emulator={"ready_after": 1e6})))
    assert res.outcome == "failed" and res.exit_code == 1
    assert res.reason.startswith("preflight: vehicle 1: pre-arm checks failing")
    assert 'PX4: "Preflight Fail' in res.reason or 'PX4: "Arming denied' in res.reason
    for sysid in (1, 2, 3):
        assert _commands_to(res.run_dir, sysid, mavutil.mavlink.MAV_CMD_NAV_LAND) == 0
        assert _commands_to(res.run_dir, sysid,
                            mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == 0


def test_home_moving_at_arming_is_followed_by_the_takeoff_and_the_frame(tmp_path):
    """PX4 moves home at arming by the estimator's drifted ground altitude (here up to
    1.5 m): the takeoff altitude and the frame's heights both follow the new home, so the
    takeoff check passes and the formation flies at the mission's height in truth."""
    import asyncio

    mission = load_mission(MISSION)
    res = asyncio.run(main(mission, RunOptions(
        speed=SPEED, display="quiet", out_dir=tmp_path, plots=False,
        emulator={"baro_drift_max": 1.5})))
    assert res.outcome == "completed", res.reason
    events = _events(res.run_dir)
    moved = next(e for e in events if "home moved at arming" in e["text"])
    assert "re-anchored" in moved["text"]
    # In truth (the emulator's state, metrics source) the vehicles flew on their slots.
    assert res.summary["metrics_source"] == "emulator true state"
    assert res.summary["metrics"]["terminal_error_mean_m"] < 0.2
