"""The vehicles' own estimator accuracy (ESTIMATOR_STATUS) in the separation margins.

PX4's EKF2 position is off the truth by a slowly varying offset (on PX4 SIH SITL 0.2 m
median, up to ~1 m, over tens of seconds), and PX4 says so: ``pos_horiz_accuracy``. The
station reads it, widens each vehicle's safety distances by the part the mission's white
noise does not cover, records what each tick was given, and says at preflight what that
costs the formation.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import CLOSE_PAIR_EDITS, edited_mission

from commander.dialect import mavlink
from commander.link.protocol import FleetView, VehicleLink
from commander.mission import load_mission, parse_mission
from commander.prediction import SIGMA_K, estimate_offset_sigma
from commander.replay import load_record, replay
from commander.swarm.run import RunOptions, main
from commander.tick import FormationControl
from sitl.faults import parse_faults

QUICK = Path(__file__).parent / "missions" / "quick_3.yaml"


def test_offset_sigma_is_what_the_white_noise_does_not_explain():
    sigma = 0.05
    acc = np.array([math.sqrt(2) * sigma, 0.0, np.nan, 0.29, np.inf, 0.5])
    got = estimate_offset_sigma(acc, sigma)
    # White noise alone reports sqrt(2) sigma (north and east variances): nothing to add;
    # no report (NaN, inf) and a better one than assumed add nothing either.
    assert got[:3].tolist() == [0.0, 0.0, 0.0] and got[4] == 0.0
    assert got[3] == pytest.approx(math.sqrt(0.29**2 / 2 - sigma**2))
    assert got[5] == pytest.approx(math.sqrt(0.5**2 / 2 - sigma**2))
    assert estimate_offset_sigma(np.array([0.3]), 0.0)[0] == pytest.approx(0.3 / math.sqrt(2))


def _tick(mission, accuracy):
    control = FormationControl(mission, mission.solver.name, np.random.default_rng(3))
    pos = mission.initial_positions() + np.array([0.0, 0.0, -1.5])
    active = np.ones(mission.n, dtype=bool)
    out = None
    for k in range(3):  # a few ticks: the predictor has seen samples
        out = control.step(k * mission.dt, pos, active, velocities=np.zeros((mission.n, 3)),
                           age=np.full(mission.n, 0.05), uplink=np.full(mission.n, 0.03),
                           accuracy=accuracy)
    return out


def test_the_tick_widens_the_margins_by_the_reported_accuracy():
    mission = load_mission(QUICK)
    n = mission.n
    base = _tick(mission, None)
    one = _tick(mission, np.array([0.6, np.nan, 0.8])[:n])
    two = _tick(mission, np.array([0.8, np.nan, 1.0])[:n])

    def extra(a: float) -> float:
        return SIGMA_K * estimate_offset_sigma(np.array(a), mission.simulation.pos_noise)

    assert np.all(one.margin[[0, 2]] > 0.0)  # above the filter's clip at 0
    # Each report widens its own vehicle's margin by SIGMA_K times the unexplained sigma.
    assert two.margin[0] - one.margin[0] == pytest.approx(extra(0.8) - extra(0.6), abs=1e-12)
    assert two.margin[2] - one.margin[2] == pytest.approx(extra(1.0) - extra(0.8), abs=1e-12)
    assert one.margin[1] == two.margin[1] == base.margin[1]  # no report: as before
    # No report at all is the same tick as no accuracy given: bit for bit.
    none = _tick(mission, np.full(n, np.nan))
    assert np.array_equal(none.v_cmd, base.v_cmd) and np.array_equal(none.margin, base.margin)


def test_estimator_accuracy_off_ignores_the_report():
    mission = load_mission(QUICK)
    data = mission.model_dump(mode="json", exclude_none=True)
    data.setdefault("controller", {})["estimator_accuracy"] = False
    off = parse_mission(data)
    acc = np.full(off.n, 0.6)
    assert np.array_equal(_tick(off, acc).margin, _tick(off, None).margin)


def _link():
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    view = FleetView([1, 2])
    lk = VehicleLink(2, mav)
    lk.view = (view, 1)
    return lk, view, mav


def _status(mav, h: float, v: float, flags: int = 0x3F):
    msg = mav.estimator_status_encode(123, flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, h, v)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(mav)))


def test_estimator_status_reaches_telemetry_and_the_fleet_arrays():
    lk, view, mav = _link()
    assert math.isnan(lk.telemetry.horizontal_accuracy) and np.isnan(view.horizontal_accuracy).all()
    lk.receive(_status(mav, 0.29, 0.03), now=1.0)
    assert lk.telemetry.horizontal_accuracy == pytest.approx(0.29)
    assert lk.telemetry.vertical_accuracy == pytest.approx(0.03)
    assert lk.telemetry.estimator_flags == 0x3F and lk.telemetry.t_estimator == 1.0
    assert view.horizontal_accuracy[1] == pytest.approx(0.29)
    assert np.isnan(view.horizontal_accuracy[0])
    # A report that says nothing (NaN, negative) leaves the last one standing.
    lk.receive(_status(mav, float("nan"), -1.0), now=2.0)
    assert view.horizontal_accuracy[1] == pytest.approx(0.29)
    assert lk.telemetry.vertical_accuracy == pytest.approx(0.03)
    assert lk.telemetry.t_estimator == 2.0


def _close_pair(tmp_path: Path, use_accuracy: bool):
    """Two vehicles whose formation holds them 0.6 m apart, with position estimates that
    sit 0.5 m (RMS) off the truth for the whole flight: PX4 SITL's EKF2, at its worst.
    Seed 22 draws offsets (``sitl.estimator``, the emulator's own stream) whose difference
    shows vehicle 1 0.63 m further west of vehicle 2 than it is: in the estimates it is so
    clearly the western one that no slot assignment swaps them, and with the estimates
    0.6 m apart the truth is 0.6 - 0.63 m."""
    edits = (*CLOSE_PAIR_EDITS, ("seed: 1", "seed: 22"), (
        "rate: 20.0", f"rate: 20.0\n  estimator_accuracy: {str(use_accuracy).lower()}"))
    mission = load_mission(edited_mission(QUICK, tmp_path / f"close_2_{use_accuracy}.yaml",
                                          edits))
    assert mission.controller_params().estimator_accuracy is use_accuracy
    faults = parse_faults([{"vehicles": "all", "estimate_error": {"sigma": 0.5, "tau": 1000.0}}],
                          mission.n)
    # At twice real time: a tick has 25 ms of wall time, room on a busy machine.
    options = RunOptions(speed=2.0, display="quiet", out_dir=tmp_path / str(use_accuracy),
                         plots=False, faults=faults, emulator={"px4_quirks": False})
    res = asyncio.run(main(mission, options))
    return mission, res, json.loads((res.run_dir / "summary.json").read_text())


def test_reported_accuracy_keeps_the_truth_apart_where_the_estimates_would_touch(tmp_path):
    """The emulator reproduces what PX4 SITL did: estimates held at the formation's 0.6 m
    while the truth, half a metre off, touches. Told the accuracy, the station keeps
    them apart in truth (and says beforehand that the formation will not close)."""
    mission, _, blind = _close_pair(tmp_path, False)
    contact = 2 * mission.vehicles.radius
    # Ignoring the report: the estimates keep their distance, the vehicles do not.
    assert blind["metrics"]["min_separation_m"] < contact, (blind["metrics"], blind["timing"])
    assert all(v["estimate"]["margin_m"]["max"] == 0.0 for v in blind["vehicles"])

    _, res, told = _close_pair(tmp_path, True)
    assert told["metrics"]["collisions"] == 0
    assert told["metrics"]["min_separation_m"] > contact + 0.2, told["metrics"]
    accuracy = math.sqrt(2 * 0.05**2 + 0.5**2)  # what the emulator reports (sitl.estimator)
    extra = SIGMA_K * math.sqrt(accuracy**2 / 2 - 0.05**2)
    for v in told["vehicles"]:
        est = v["estimate"]
        assert est["reported"] and est["horizontal_accuracy_m"]["p50"] == pytest.approx(
            accuracy, abs=1e-4)
        assert est["margin_m"]["p50"] == pytest.approx(extra, abs=1e-3)
    warned = [json.loads(line) for line in (res.run_dir / "events.jsonl").open()
              if "reports its position good to" in line]
    assert len(warned) == 1 and warned[0]["sysids"] == [1, 2]
    assert "the formation will not close" in warned[0]["text"]
    # What each tick was given is in ticks.npz, and the replay flies the same commands.
    report = replay(load_record(res.run_dir))
    assert report.max == 0.0, report.table()
