"""The station reads each vehicle's velocity-PID parameters (MPC_*_VEL_*_ACC) before flight.

PX4's velocity loop is the PID these six parameters tune; with ``controller.vehicle_model:
px4`` the station's prediction and safety filter model it with the mission's beliefs
(``controller.xy_vel_p_acc`` ...). Preflight asks every vehicle for them by name
(PARAM_REQUEST_READ), says who did not answer and whose gains differ from the beliefs, and
``summary.json`` keeps what each vehicle said (``vehicles[].velocity_pid``).
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import edited_mission

from commander.dialect import mavlink
from commander.dialect.px4 import VELOCITY_PID
from commander.link.params import decode_param_value, value_from_wire
from commander.link.protocol import VehicleLink
from commander.mission import load_mission
from commander.swarm.phases import PID_PARAMS, velocity_pid, velocity_pid_check
from commander.swarm.run import RunOptions, main
from sitl.autopilot import INT32, REAL32, param_to_wire

QUICK = Path(__file__).parent / "missions" / "quick_3.yaml"


def _mav() -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=2, srcComponent=1)


def _wire(msg, mav) -> mavlink.MAVLink_message:
    """The message as the station's decoder gives it after the wire."""
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(mav)))


def _param_value(mav, name: bytes, value: float, ptype: int):
    return _wire(mav.param_value_encode(name, value, ptype, 100, 7), mav)


# --- the link ---------------------------------------------------------------------------

def test_the_link_asks_by_name_with_index_minus_one():
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    lk = VehicleLink(2, gcs)
    lk.request_params(["MPC_XY_VEL_P_ACC", "MPC_Z_VEL_D_ACC"], now=3.5)
    out = lk.messages_to_send()
    assert [m.get_type() for m in out] == ["PARAM_REQUEST_READ"] * 2
    got = [_wire(m, gcs) for m in out]
    assert [(m.target_system, m.target_component, m.param_index) for m in got] == \
        [(2, 1, -1)] * 2
    assert [m.param_id for m in got] == ["MPC_XY_VEL_P_ACC", "MPC_Z_VEL_D_ACC"]
    assert lk.counters.param_requests == 2 and lk.params_asked["MPC_Z_VEL_D_ACC"] == 3.5
    with pytest.raises(ValueError, match="1 to 16"):
        lk.request_params(["A_NAME_LONGER_THAN_16"], now=4.0)


def test_param_value_reaches_the_vehicle_state_and_bad_ones_are_ignored():
    mav = _mav()
    lk = VehicleLink(2, mavlink.MAVLink(None, srcSystem=255, srcComponent=190))
    assert lk.missing_params(PID_PARAMS) == list(PID_PARAMS)
    # REAL32 as itself (the float32 nearest 1.8); INT32 bytewise, as PX4 and the emulator
    # send it (sitl.autopilot.param_to_wire).
    lk.receive(_param_value(mav, b"MPC_XY_VEL_P_ACC", 1.8, REAL32), now=1.0)
    lk.receive(_param_value(mav, b"MAV_SYS_ID", param_to_wire(2, INT32), INT32), now=1.5)
    lk.receive(_param_value(mav, b"COM_OBL_RC_ACT", param_to_wire(-1, INT32), INT32), now=1.6)
    t = lk.telemetry
    assert t.params["MPC_XY_VEL_P_ACC"] == pytest.approx(1.8, rel=1e-7)
    assert t.params["MAV_SYS_ID"] == 2.0 and t.params["COM_OBL_RC_ACT"] == -1.0
    assert t.t_params["MPC_XY_VEL_P_ACC"] == 1.0 and t.t_params["MAV_SYS_ID"] == 1.5
    assert lk.counters.param_values == 3 and lk.counters.rx_bad_params == 0
    assert "MPC_XY_VEL_P_ACC" not in lk.missing_params(PID_PARAMS)
    assert lk.missing_params(["MPC_XY_VEL_P_ACC"], since=1.2) == ["MPC_XY_VEL_P_ACC"]
    # Malformed: no name, a REAL32 that is not finite, a type that does not fit the float
    # (REAL64, INT64), a type MAVLink does not have. None raises, none changes the state.
    before = dict(t.params)
    for bad in (_param_value(mav, b"", 1.0, REAL32),
                _param_value(mav, b"MPC_XY_VEL_P_ACC", math.nan, REAL32),
                _param_value(mav, b"MPC_XY_VEL_P_ACC", math.inf, REAL32),
                _param_value(mav, b"MPC_XY_VEL_P_ACC", 2.0, mavlink.MAV_PARAM_TYPE_REAL64),
                _param_value(mav, b"MPC_XY_VEL_P_ACC", 2.0, mavlink.MAV_PARAM_TYPE_INT64),
                _param_value(mav, b"MPC_XY_VEL_P_ACC", 2.0, 0),
                _param_value(mav, b"MPC_XY_VEL_P_ACC", 2.0, 200)):
        lk.receive(bad, now=2.0)
    assert t.params == before and t.t_params["MPC_XY_VEL_P_ACC"] == 1.0
    assert lk.counters.rx_bad_params == 7 and lk.counters.param_values == 3


def test_names_and_values_that_are_not_parameters_decode_to_nothing():
    msg = SimpleNamespace(param_id=b"\xffBAD", param_value=1.0, param_type=REAL32)
    assert decode_param_value(msg) is None
    assert decode_param_value(SimpleNamespace(param_id="X\x01", param_value=1.0,
                                              param_type=REAL32)) is None
    assert decode_param_value(SimpleNamespace()) is None  # no fields at all
    assert decode_param_value(SimpleNamespace(param_id="X", param_value="1",
                                              param_type=REAL32)) is None
    # Bytewise integers narrower than 32 bits sit in the leading bytes.
    (as_float,) = struct.unpack("<f", struct.pack("<hxx", -300))
    assert value_from_wire(as_float, mavlink.MAV_PARAM_TYPE_INT16) == -300.0
    (as_float,) = struct.unpack("<f", struct.pack("<Bxxx", 200))
    assert value_from_wire(as_float, mavlink.MAV_PARAM_TYPE_UINT8) == 200.0


# --- the preflight's report, on links fed by hand ------------------------------------------

def _fake_run(mission, answers: dict[int, dict[str, float]]):
    """What ``velocity_pid_check`` reads of a run: its mission, links and events."""
    mav = _mav()
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    links = []
    for s in range(1, mission.n + 1):
        lk = VehicleLink(s, gcs)
        for name, value in answers.get(s, {}).items():
            lk.receive(_param_value(mav, name.encode(), value, REAL32), now=1.0)
        links.append(lk)
    events: list[tuple[str, str, dict]] = []
    return SimpleNamespace(mission=mission, sysids=[lk.sysid for lk in links],
                           links=lambda: links,
                           event=lambda kind, text, **f: events.append((kind, text, f))), events


def test_preflight_names_the_silent_and_says_what_the_lag_model_leaves_out(tmp_path):
    mission = load_mission(QUICK)
    assert mission.controller_params().vehicle_model == "lag"
    run, events = _fake_run(mission, {1: VELOCITY_PID, 3: {"MPC_XY_VEL_P_ACC": 1.8}})
    velocity_pid_check(run)
    assert [k for k, _, _ in events] == ["preflight", "preflight"]
    silent, lag = events
    assert silent[2]["sysids"] == [2, 3] and "did not send their velocity PID" in silent[1]
    assert "vehicle(s) [1]: MPC_XY_VEL_P_ACC 1.8, MPC_XY_VEL_I_ACC 0.4" in lag[1]
    assert "controller.vehicle_model: px4" in lag[1]
    assert velocity_pid(run.links()[2]) == {n: (1.8 if n == "MPC_XY_VEL_P_ACC" else None)
                                            for n in PID_PARAMS}
    assert velocity_pid(run.links()[1]) is None
    # No answer at all: only the note (nothing says they fly PX4's PID).
    run, events = _fake_run(mission, {})
    velocity_pid_check(run)
    assert len(events) == 1 and events[0][2]["sysids"] == [1, 2, 3]


def test_preflight_says_when_every_vehicle_flies_the_modelled_gains(tmp_path):
    mission = load_mission(edited_mission(QUICK, tmp_path / "px4.yaml", [(
        "rate: 20.0", "rate: 20.0\n  vehicle_model: px4")]))
    run, events = _fake_run(mission, dict.fromkeys((1, 2, 3), VELOCITY_PID))
    velocity_pid_check(run)
    assert len(events) == 1 and events[0][0] == "preflight"
    assert "[1, 2, 3] fly the velocity PID gains the mission models" in events[0][1]


# --- flights over UDP with the bundled emulator -------------------------------------------

def _fly(mission, tmp_path: Path, **emulator):
    options = RunOptions(speed=2.0, display="quiet", out_dir=tmp_path, plots=False,
                         emulator={"px4_quirks": False, **emulator})
    res = asyncio.run(main(mission, options))
    summary = json.loads((res.run_dir / "summary.json").read_text())
    events = [json.loads(line) for line in (res.run_dir / "events.jsonl").open()]
    return res, summary, events


def test_the_summary_holds_each_vehicles_velocity_pid(tmp_path):
    mission = load_mission(QUICK)
    res, summary, events = _fly(mission, tmp_path)
    assert res.outcome == "completed", res.reason
    for v in summary["vehicles"]:
        assert v["velocity_pid"] == VELOCITY_PID, v["sysid"]
    said = [e for e in events if "report PX4's velocity PID" in e.get("text", "")]
    assert len(said) == 1 and said[0]["event"] == "preflight"
    assert not [e for e in events if "did not send their velocity PID" in e.get("text", "")]
    assert summary["link"]["param_values"] >= len(PID_PARAMS) * mission.n
    assert summary["link"]["bad_params"] == 0


def test_gains_other_than_the_missions_beliefs_are_named(tmp_path):
    mission = load_mission(edited_mission(QUICK, tmp_path / "px4.yaml", [(
        "rate: 20.0", "rate: 20.0\n  vehicle_model: px4")]))
    assert mission.controller_params().xy_vel_p_acc == 1.8
    res, summary, events = _fly(mission, tmp_path / "run", params={"MPC_XY_VEL_P_ACC": 2.5})
    assert res.outcome == "completed", res.reason  # a warning, not a refusal to fly
    warned = [e for e in events if "other velocity PID gains" in e.get("text", "")]
    assert len(warned) == 1, [e["text"] for e in events]
    w = warned[0]
    assert w["event"] == "warning" and w["sysids"] == [1, 2, 3]
    assert "MPC_XY_VEL_P_ACC 2.5 on vehicle(s) [1, 2, 3]" in w["text"]
    assert "the mission's controller.xy_vel_p_acc 1.8" in w["text"]
    assert "set controller.xy_vel_p_acc to what the vehicles fly" in w["text"]
    assert list(w["params"]) == ["MPC_XY_VEL_P_ACC"]
    assert all(v["velocity_pid"]["MPC_XY_VEL_P_ACC"] == 2.5 for v in summary["vehicles"])
