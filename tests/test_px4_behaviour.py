"""What real PX4 (v1.15 SITL, SIH) does that makes it hard to fly, as the emulator does it.

One group of tests per behaviour, each in memory (lockstep fleet, a pymavlink codec as the
ground station, no sockets): it is on by default, it shows on the wire the way PX4 shows
it, and it can be switched off. The wire-level counterparts over UDP are in
``test_fleet_udp.py`` and ``test_mavsdk.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_autopilot import DT, Harness

from commander.dialect import decode_custom_mode, mavlink
from sitl import estimator
from sitl.autopilot import (
    DEFAULT_RATES,
    NOT_READY,
    PARAMS,
    RESOLVE_FIRST,
    Mode,
    TakeoffState,
)
from sitl.faults import FaultSpecError, VehicleFaults, faults_from_flags, parse_faults

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
SLOW = {**DEFAULT_RATES, "LOCAL_POSITION_NED": 10.0}
"""Streams for tests that do not read positions at 50 Hz (decoding them is the cost)."""
QUIET = {**{name: 0.0 for name in DEFAULT_RATES}, "HEARTBEAT": 1.0, "SYS_STATUS": 1.0,
         "EXTENDED_SYS_STATE": 2.0}
"""Only the state streams, for long runs of several vehicles."""


def texts(h: Harness, i: int = 0) -> list[str]:
    """STATUSTEXTs received (and consumed), chunked ones joined as a client joins them."""
    out: list[str] = []
    chunks: dict[int, list[str]] = {}
    for m in h.take("STATUSTEXT", i):
        if m.id == 0:
            out.append(m.text)
            continue
        chunks.setdefault(m.id, []).append(m.text)
        if len(m.text) < 50:
            out.append("".join(chunks.pop(m.id)))
    return out


def ext_state(h: Harness, i: int = 0) -> int:
    return h.take("EXTENDED_SYS_STATE", i)[-1].landed_state


def hover(h: Harness, i: int = 0) -> None:
    """Arm when ready, take off to MIS_TAKEOFF_ALT, settle."""
    h.takeoff(i)
    h.run(2.0)


# --- 1. the height estimate drifts ------------------------------------------------------


def test_height_estimate_starts_at_zero_then_settles_to_a_bias_per_vehicle():
    h = Harness(n=4, rates=SLOW)
    h.run(0.1)
    for i in range(4):
        assert abs(h.take("LOCAL_POSITION_NED", i)[-1].z) < 0.05  # boot: z = 0 on the ground
    h.run(9.9)
    bias = h.fleet.height_bias()
    assert len(set(np.round(bias, 3))) == 4  # one bias per vehicle
    assert ((np.abs(bias) >= 0.26) & (np.abs(bias) <= 0.6)).all(), bias
    for i in range(4):
        lp = h.take("LOCAL_POSITION_NED", i)[-1]
        gp = h.take("GLOBAL_POSITION_INT", i)[-1]
        origin = h.ap(i).config.origin
        assert lp.z == pytest.approx(bias[i], abs=0.01)  # the estimate ...
        assert h.local(i)[2] == 0.0  # ... while in truth the vehicle stands on the ground
        assert gp.alt / 1000 == pytest.approx(origin.alt - bias[i], abs=0.01)
        assert gp.relative_alt / 1000 == pytest.approx(-bias[i], abs=0.01)  # home: boot spot


def test_height_bias_repeats_with_the_seed():
    a, b, c = (Harness(n=3, seed=s, rates=SLOW) for s in (7, 7, 8))
    for h in (a, b, c):
        h.run(3.0)
    np.testing.assert_array_equal(a.fleet.height_bias(), b.fleet.height_bias())
    assert not np.allclose(a.fleet.height_bias(), c.fleet.height_bias())


def test_the_vehicle_controls_on_its_estimate_so_truth_is_off_by_the_bias():
    h = Harness(rates=SLOW)
    hover(h)
    h.stream(0.2, (0, 0, 0))
    assert h.set_mode(Mode.OFFBOARD) == ACCEPTED
    for _ in range(30):
        h.send(h.mav.set_position_target_local_ned_encode(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b100111111000, 0.0, 0.0, -3.0,
            0, 0, 0, 0, 0, 0, 0.0, 0))
        h.run(0.25)
    b = h.fleet.height_bias()[0]
    assert abs(b) > 0.26
    assert h.est()[2] == pytest.approx(-3.0, abs=0.03)
    assert h.local()[2] == pytest.approx(-3.0 - b, abs=0.03)


def test_in_flight_random_walk_is_a_few_cm_per_minute_and_only_in_flight():
    params = estimator.DriftParams()
    rng = np.random.default_rng(1)
    n = 2000
    drift = estimator.initial_drift(n, params, rng)
    flying = np.arange(n) < n // 2
    for _ in range(int(60.0 / DT)):
        drift = estimator.advance(drift, DT, flying, params, rng)
    moved = drift.walk
    assert (moved[~flying] == 0.0).all()
    rms = float(np.sqrt(np.mean(moved[flying] ** 2)))
    assert 0.02 < rms < 0.06, rms  # sigma sqrt(60 s) = 3.9 cm
    settled = estimator.bias(drift, 1e6, params) - moved
    np.testing.assert_allclose(settled, drift.settled)
    assert (np.abs(drift.settled) <= params.max).all()


def test_drift_switched_off():
    h = Harness(rates=SLOW, baro_drift_max=0.0, baro_walk=0.0)
    hover(h)
    h.run(5.0)
    assert h.fleet.height_bias()[0] == 0.0
    assert h.take("LOCAL_POSITION_NED")[-1].z == pytest.approx(-2.5, abs=0.03)


# --- 2. home moves at arming -------------------------------------------------------------


def test_home_moves_to_the_estimate_at_arming_and_is_sent_at_once():
    h = Harness(rates=SLOW)
    h.run(2.5)
    boot_home = h.take("HOME_POSITION")[-1]
    origin = h.take("GPS_GLOBAL_ORIGIN")[-1]
    assert boot_home.z == 0.0
    h.wait_ready()
    h.take("HOME_POSITION")
    h.fleet.outbox.clear()
    # No tick in between: the HOME_POSITION comes with the ACK, right after it.
    h.send(h.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    kinds = [m.get_type() for v, m, _ in h.inbox if m.get_type() in ("COMMAND_ACK",
                                                                     "HOME_POSITION")]
    assert kinds == ["COMMAND_ACK", "HOME_POSITION"]
    home = h.take("HOME_POSITION")[-1]
    b = h.fleet.height_bias()[0]
    assert home.z == pytest.approx(b, abs=1e-6) and abs(home.z - boot_home.z) > 0.26
    assert home.altitude == pytest.approx(boot_home.altitude - 1000 * b, abs=2)
    assert (home.latitude, home.longitude) == (boot_home.latitude, boot_home.longitude)
    h.run(5.0)
    # GPS_GLOBAL_ORIGIN does not move; the heights that follow are relative to the new home.
    assert h.take("GPS_GLOBAL_ORIGIN")[-1].altitude == origin.altitude
    assert h.take("GLOBAL_POSITION_INT")[-1].relative_alt == pytest.approx(0, abs=20)


def test_home_stays_with_com_home_en_off():
    h = Harness(rates=SLOW, params={"COM_HOME_EN": 0})
    h.arm()
    assert h.take("HOME_POSITION")[-1].z == 0.0  # the periodic one, still at the boot spot
    h.run(2.1)
    assert h.take("HOME_POSITION")[-1].z == 0.0


# --- 3. not ready to arm right after boot ---------------------------------------------


def test_arming_right_after_boot_is_temporarily_rejected_with_px4s_reasons():
    h = Harness(rates=SLOW)
    h.run(1.5)
    assert h.command(ARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert not h.ap().armed
    said = h.take("STATUSTEXT")
    assert all(m.severity == mavlink.MAV_SEVERITY_CRITICAL for m in said)
    # PX4's 51-character text comes in two chunks of one message id.
    chunks = [m for m in said if m.id]
    assert [(m.text, m.chunk_seq) for m in chunks] == [(RESOLVE_FIRST[:50], 0), ("t", 1)]
    h.command(ARM, 1)
    assert texts(h) == [NOT_READY, RESOLVE_FIRST]
    # SYS_STATUS says why, the way PX4 fills it from its health report.
    ss = h.sys_status[0]
    present, enabled, health = (ss.onboard_control_sensors_present,
                                ss.onboard_control_sensors_enabled,
                                ss.onboard_control_sensors_health)
    prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    gps = mavlink.MAV_SYS_STATUS_SENSOR_GPS
    lpos = mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    assert not health & prearm and not present & prearm  # PX4 sets PREARM in health only
    assert present & gps and enabled & gps and not health & gps
    assert not present & lpos and enabled & lpos and not health & lpos
    assert h.ap().counters["refused_arming"] == 2
    # Ready after ready_after (4 s) from boot.
    h.wait_ready()
    assert h.t() == pytest.approx(4.0, abs=1.05)
    ss = h.sys_status[0]
    assert ss.onboard_control_sensors_health & (prearm | gps | lpos) == prearm | gps | lpos
    assert h.command(ARM, 1) == ACCEPTED
    assert h.sys_status[0].onboard_control_sensors_health & prearm  # healthy when armed


def test_ready_after_zero_arms_at_once():
    h = Harness(rates=SLOW, ready_after=0.0)
    h.run(0.1)
    assert h.command(ARM, 1) == ACCEPTED


def test_other_arming_refusals_say_why():
    # Critical battery: DENIED, with PX4's preflight text.
    h = Harness(rates=SLOW)
    h.wait_ready()
    h.ap().battery = 0.05
    h.run(1.0)
    assert not h.sys_status[0].onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert h.command(ARM, 1) == mavlink.MAV_RESULT_DENIED
    assert texts(h) == ["Preflight Fail: low battery", RESOLVE_FIRST]
    # Motor failure.
    h = Harness(rates=SLOW, faults=[VehicleFaults(fail_at=4.5)])
    h.run(5.0)
    texts(h)
    assert h.command(ARM, 1) == mavlink.MAV_RESULT_DENIED
    assert texts(h) == ["Arming denied: motor failure"]
    # Falling after a kill: not landed.
    h = Harness(rates=SLOW)
    hover(h)
    assert h.command(ARM, 0, 21196) == ACCEPTED
    h.run(0.2)
    texts(h)
    assert h.command(ARM, 1) == mavlink.MAV_RESULT_DENIED
    assert texts(h) == ["Arming denied: not landed"]
    # Disarming in the air.
    h = Harness(rates=SLOW)
    hover(h)
    texts(h)
    assert h.command(ARM, 0) == mavlink.MAV_RESULT_DENIED
    assert texts(h) == ["Disarming denied! Not landed"]


# --- 4. spool-up and the takeoff ramp ----------------------------------------------------


def test_params_are_px4s():
    assert PARAMS["COM_SPOOLUP_TIME"].default == 1.0
    assert PARAMS["MPC_TKO_RAMP_T"].default == 3.0
    assert PARAMS["LNDMC_TRIG_TIME"].default == 1.0
    assert PARAMS["COM_HOME_EN"].default == 1


def _climb_after_arming(h: Harness, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """(time since arming [s], true height [m]) each tick for ``seconds`` (N,)."""
    t_arm = h.t()
    t, z = [], []
    for _ in range(int(round(seconds / DT))):
        h.fleet.tick(DT)
        h._collect()
        t.append(h.t() - t_arm)
        z.append(-h.local()[2])
    return np.array(t), np.array(z)


def test_takeoff_waits_for_spool_up_then_ramps_its_climb_speed():
    h = Harness(rates=SLOW)
    h.arm()
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == ACCEPTED
    t, z = _climb_after_arming(h, 6.0)
    spool = t < 1.0 - 1e-9
    assert (z[spool] == 0.0).all()  # COM_SPOOLUP_TIME: nothing lifts
    assert h.ap().takeoff_state is TakeoffState.FLIGHT
    lift = t[np.argmax(z > 0.1)]
    assert 1.6 < lift < 2.5, lift  # ~2 s from arming to a noticeable climb
    # The climb speed never beats the ramp: 0 to MPC_TKO_SPEED over MPC_TKO_RAMP_T.
    vz = np.diff(z) / DT
    ramp = 1.5 * np.clip((t[1:] - 1.0) / 3.0, 0.0, 1.0)
    assert (vz <= ramp + 0.02).all()


def test_offboard_setpoints_do_not_lift_during_spool_up():
    h = Harness(rates=SLOW)
    h.wait_ready()
    h.stream(0.3, (0.0, 0.0, -2.0))
    assert h.set_mode(Mode.OFFBOARD) == ACCEPTED
    h.arm()
    t_arm = h.t()
    t, z = [], []
    for k in range(int(4.0 / DT)):
        if k % 2 == 0:
            h.velocity((0.0, 0.0, -2.0))
        h.fleet.tick(DT)
        h._collect()
        t.append(h.t() - t_arm)
        z.append(-h.local()[2])
    t, z = np.array(t), np.array(z)
    assert (z[t < 1.0 - 1e-9] == 0.0).all()
    # Then the climb limit ramps from 0 to MPC_Z_VEL_MAX_UP over MPC_TKO_RAMP_T.
    vz = np.diff(z) / DT
    assert (vz <= 3.0 * np.clip((t[1:] - 1.0) / 3.0, 0.0, 1.0) + 0.02).all()
    assert z[-1] > 1.0


def test_spool_up_and_ramp_switched_off_lift_at_once():
    h = Harness(rates=SLOW, params={"COM_SPOOLUP_TIME": 0, "MPC_TKO_RAMP_T": 0})
    h.arm()
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == ACCEPTED
    t, z = _climb_after_arming(h, 1.0)
    assert t[np.argmax(z > 0.1)] < 0.7


# --- 5. the armed flag lags the ACK ------------------------------------------------------


FLAG_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def _arm_after_heartbeat(h: Harness, after_heartbeat: float) -> list:
    """Arm ``after_heartbeat`` s after a regular heartbeat; the messages that came with the
    ACK, in order."""
    h.wait_ready()
    h.take("HEARTBEAT")
    assert h.run(1.1, until=lambda: bool(h.take("HEARTBEAT")))
    h.run(after_heartbeat)
    h.inbox.clear()
    h.send(h.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    with_ack = [m for _, m, _ in h.inbox]
    h.inbox.clear()
    return with_ack


@pytest.mark.parametrize("after_heartbeat", [0.02, 0.5, 0.96])
def test_armed_flag_shows_only_with_the_next_regular_heartbeat(after_heartbeat):
    h = Harness(rates=SLOW)
    with_ack = _arm_after_heartbeat(h, after_heartbeat)
    kinds = [m.get_type() for m in with_ack]
    assert "COMMAND_ACK" in kinds and "HEARTBEAT" not in kinds
    assert with_ack[kinds.index("COMMAND_ACK")].result == ACCEPTED
    t_ack = h.t()
    for _ in range(int(1.1 / DT)):
        h.fleet.tick(DT)
        h._collect()
        hbs = h.take("HEARTBEAT")
        if hbs:
            break
    assert len(hbs) == 1 and hbs[0].base_mode & FLAG_ARMED
    delay = h.t() - t_ack
    assert 0.0 < delay <= 1.05
    assert delay == pytest.approx(1.0 - after_heartbeat, abs=DT + 1e-9)  # the 1 Hz cadence


def test_idealised_vehicle_sends_its_heartbeat_with_the_ack():
    h = Harness(rates=SLOW, px4_quirks=False)
    with_ack = _arm_after_heartbeat(h, 0.5)
    hbs = [m for m in with_ack if m.get_type() == "HEARTBEAT"]
    assert hbs and hbs[-1].base_mode & FLAG_ARMED


# --- 6. PX4's land detector and auto-disarm --------------------------------------------


def test_preflight_vehicle_is_on_the_ground_from_the_start():
    h = Harness(rates=SLOW)
    h.run(0.6)
    assert [m.landed_state for m in h.take("EXTENDED_SYS_STATE")] == [
        mavlink.MAV_LANDED_STATE_ON_GROUND] * 2


def test_land_from_1_5_m_disarms_12_to_26_s_after_the_command():
    n = 6
    h = Harness(n=n, rates=QUIET, params={"MIS_TAKEOFF_ALT": 1.5})
    for i in range(n):
        h.wait_ready(i)
        h.arm(i)
        assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7, i=i) == ACCEPTED
    assert h.run(20.0, until=lambda: all(h.ap(i).mode is Mode.HOLD for i in range(n)))
    h.run(2.0)
    for i in range(n):
        texts(h, i)
        h.take("EXTENDED_SYS_STATE", i)
        assert h.command(mavlink.MAV_CMD_NAV_LAND, i=i) == ACCEPTED
    t_cmd = h.t()
    touch, detected, disarmed = [math.nan] * n, [math.nan] * n, [math.nan] * n
    states: list[set[int]] = [set() for _ in range(n)]
    for _ in range(int(30.0 / DT)):
        h.fleet.tick(DT)
        h._collect()
        for i in range(n):
            if math.isnan(touch[i]) and h.fleet.state.on_ground[i]:
                touch[i] = h.t()
            if math.isnan(detected[i]) and h.ap(i).landed:
                detected[i] = h.t()
            for m in h.take("EXTENDED_SYS_STATE", i):
                if math.isnan(detected[i]):
                    states[i].add(m.landed_state)
            if math.isnan(disarmed[i]) and not h.ap(i).armed:
                disarmed[i] = h.t()
        if not np.isnan(disarmed).any():
            break
    since_cmd = np.array(disarmed) - t_cmd
    assert ((since_cmd >= 12.0) & (since_cmd <= 26.0)).all(), since_cmd
    assert len(set(np.round(since_cmd, 1))) > 1  # drawn per landing
    delay = np.array(detected) - np.array(touch)
    assert (delay >= 1.0 + 7.0 - DT).all(), delay  # LNDMC_TRIG_TIME + the extra
    np.testing.assert_allclose(np.array(disarmed) - detected, 2.0, atol=DT + 1e-9)
    for i in range(n):
        # Descending and while the detector makes up its mind: LANDING, never ON_GROUND.
        assert states[i] == {mavlink.MAV_LANDED_STATE_LANDING}, states[i]
        said = texts(h, i)
        assert said.index("Landing detected") < said.index("Disarmed by landing")


def test_disarm_is_refused_after_touchdown_and_accepted_once_landing_is_detected():
    h = Harness(rates=SLOW, params={"MIS_TAKEOFF_ALT": 1.5, "COM_DISARM_LAND": -1})
    hover(h)
    assert h.command(mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
    assert h.run(10.0, until=lambda: bool(h.fleet.state.on_ground[0]))
    h.run(0.5)
    assert h.command(ARM, 0) == mavlink.MAV_RESULT_DENIED  # touched down, not detected
    assert h.run(25.0, until=lambda: h.ap().landed)
    h.run(0.6)
    assert ext_state(h) == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert h.ap().armed  # COM_DISARM_LAND -1: no auto-disarm
    assert h.command(ARM, 0) == ACCEPTED


def test_land_detector_extra_switched_off_leaves_lndmc_trig_time():
    h = Harness(rates=SLOW, land_detect_extra=(0.0, 0.0))
    hover(h)
    assert h.command(mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
    assert h.run(10.0, until=lambda: bool(h.fleet.state.on_ground[0]))
    t_touch = h.t()
    assert h.run(5.0, until=lambda: h.ap().landed)
    assert h.t() - t_touch == pytest.approx(1.0, abs=2 * DT)


def test_killed_vehicle_counts_as_landed_after_lndmc_trig_time_even_in_the_air():
    h = Harness(rates=SLOW, params={"MIS_TAKEOFF_ALT": 12.0})
    hover(h)
    assert h.command(ARM, 0, 21196) == ACCEPTED
    t_kill = h.t()
    assert h.run(3.0, until=lambda: h.ap().landed)
    assert h.t() - t_kill == pytest.approx(1.0, abs=2 * DT)
    assert -h.local()[2] > 3.0  # PX4: "when not armed, consider landed"


# --- 7. injected faults -------------------------------------------------------------------


def test_false_landing_in_the_air_disarms_and_drops_the_vehicle():
    h = Harness(rates=SLOW, faults=[VehicleFaults(false_landing_at=15.0)])
    hover(h)
    texts(h)
    assert h.run(10.0, until=lambda: h.ap().landed)
    t_false = h.t()
    assert t_false == pytest.approx(15.0, abs=DT + 1e-9)
    assert -h.local()[2] > 2.0  # in the air
    h.run(0.6)
    assert ext_state(h) == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert "Landing detected" in texts(h)
    assert h.run(3.0, until=lambda: not h.ap().armed)
    assert h.t() - t_false == pytest.approx(2.0, abs=DT + 1e-9)  # COM_DISARM_LAND
    assert -h.local()[2] > 2.0  # it kept flying until the disarm ...
    assert "Disarmed by landing" in texts(h)
    falling = []
    assert h.run(3.0, until=lambda: falling.append(h.fleet.state.vel[0, 2]) or bool(
        h.fleet.state.on_ground[0]))
    assert max(falling) > 3.0  # ... then fell


def test_false_landing_due_before_takeoff_fires_once_airborne():
    h = Harness(rates=SLOW, faults=[VehicleFaults(false_landing_at=1.0)])
    h.arm()
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == ACCEPTED
    assert h.run(10.0, until=lambda: not h.ap().armed)
    said = texts(h)
    k = said.index("Takeoff detected")
    assert said[k + 1:k + 3] == ["Landing detected", "Disarmed by landing"]
    assert h.run(3.0, until=lambda: bool(h.fleet.state.on_ground[0]))


def _offboard_cruise(h: Harness, seconds: float, v=(1.0, 0.0, 0.0)) -> None:
    hover(h)
    h.stream(0.3, v)
    assert h.set_mode(Mode.OFFBOARD) == ACCEPTED
    h.stream(seconds, v)


def test_pilot_takes_over_in_posctl_and_holds_position_ignoring_offboard():
    t_pilot = 17.0
    h = Harness(faults=[VehicleFaults(pilot_at=t_pilot)])
    _offboard_cruise(h, 1.0)
    texts(h)
    h.take("HEARTBEAT")
    k = int(round((t_pilot + 1.0 - h.t()) / DT))
    h.stream(k * DT, (1.0, 0.0, 0.0))  # the ground keeps streaming through the takeover
    assert h.ap().mode is Mode.POSCTL and h.ap().pilot
    assert "Pilot took over using sticks" in texts(h)
    assert decode_custom_mode(h.take("HEARTBEAT")[-1].custom_mode) == (3, 0)
    x = h.local()[0]
    h.stream(5.0, (1.0, 0.0, 0.0))
    assert abs(h.local()[0] - x) < 0.3  # sticks centred: it holds, the setpoints do nothing
    assert np.linalg.norm(h.fleet.state.vel[0]) < 0.1
    h.velocity((1.0, 0.0, 0.0))
    assert h.set_mode(Mode.OFFBOARD) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert h.ap().mode is Mode.POSCTL


@pytest.mark.parametrize(("mode", "main_sub"), [("HOLD", (4, 3)), ("LAND", (4, 6))])
def test_pilot_rc_switch_to_hold_or_land(mode, main_sub):
    h = Harness(rates=SLOW, faults=[VehicleFaults(pilot_at=17.0, pilot_mode=mode)])
    _offboard_cruise(h, 1.0)
    h.stream(17.5 - h.t(), (1.0, 0.0, 0.0))
    h.run(1.0)
    assert decode_custom_mode(h.take("HEARTBEAT")[-1].custom_mode) == main_sub
    assert any("Pilot took over" in t for t in texts(h))
    if mode == "LAND":
        assert h.run(30.0, until=lambda: not h.ap().armed)


def test_lose_link_keeps_the_vehicle_hovering_in_position_mode():
    t_lost = 16.0
    h = Harness(rates=QUIET, faults=[VehicleFaults(lose_link_at=t_lost)])
    hover(h)
    h.stream(0.3, (0.5, 0, 0))
    assert h.set_mode(Mode.OFFBOARD) == ACCEPTED
    h.stream(t_lost + 0.5 - h.t(), (0.5, 0.0, 0.0))
    h.inbox.clear()
    h.stream(30.0, (0.5, 0.0, 0.0), hz=5.0)  # the ground keeps sending; nothing arrives
    assert not h.inbox  # and nothing comes back
    ap = h.ap()
    # Offboard lost; with the pilot's RC present PX4's failsafe flies position mode: it
    # hovers where it is, long after a vehicle without RC would have landed (a plain cut).
    assert ap.mode is Mode.POSCTL and ap.armed and not ap.landed
    assert -h.local()[2] > 2.0
    assert np.linalg.norm(h.fleet.state.vel[0]) < 0.1
    assert h.fleet.dropped["cut"] > 0


# --- all at once ------------------------------------------------------------------------


def test_px4_quirks_off_gives_the_idealised_vehicle():
    h = Harness(rates=SLOW, px4_quirks=False)
    h.run(0.1)
    assert h.fleet.height_bias()[0] == 0.0
    assert h.command(ARM, 1) == ACCEPTED  # ready at once
    h.take("HOME_POSITION")
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == ACCEPTED
    t, z = _climb_after_arming(h, 1.0)
    assert t[np.argmax(z > 0.1)] < 0.7  # no spool-up, no ramp
    assert h.run(10.0, until=lambda: h.ap().mode is Mode.HOLD)
    h.run(2.0)
    assert h.command(mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
    assert h.run(10.0, until=lambda: bool(h.fleet.state.on_ground[0]))
    t_touch = h.t()
    assert h.run(1.0, until=lambda: h.ap().landed)
    assert h.t() - t_touch <= DT + 1e-9  # an instant land detector
    assert h.ap().home_local[2] == 0.0  # home stayed where it booted


# --- the new fault kinds as YAML and flags -----------------------------------------------


def test_new_fault_kinds_parse_combine_and_name_bad_fields():
    faults = parse_faults([
        {"vehicles": [0], "false_landing": 20},
        {"vehicles": [0, 1], "pilot": 30.0},
        {"vehicles": 1, "pilot": {"at": 25, "mode": "HOLD"}},
        {"vehicles": "all", "lose_link": 40},
        {"vehicles": 2, "lose_link": 12.5, "false_landing": 50},
    ], 3)
    assert faults[0].false_landing_at == 20.0 and faults[0].pilot_at == 30.0
    assert faults[0].pilot_mode == "POSCTL"
    assert (faults[1].pilot_at, faults[1].pilot_mode) == (25.0, "HOLD")  # earlier wins
    assert [f.lose_link_at for f in faults] == [40.0, 40.0, 12.5]
    assert faults[2].link_cut(12.5) and faults[2].link_cut(1e9) and not faults[2].link_cut(12)
    assert all(f.rc_present and f.any_link_fault for f in faults)
    with pytest.raises(FaultSpecError) as e:
        parse_faults([
            {"false_landing": -1},
            {"pilot": {"at": 3, "mode": "ACRO"}},
            {"pilot": {"mode": "HOLD"}},
            {"pilot": {"at": 3, "stick": 1}},
            {"lose_link": "soon"},
        ], 2, path="m.yaml: faults")
    assert e.value.problems == [
        "m.yaml: faults[0].false_landing: must be a time >= 0 [s] (got -1)",
        "m.yaml: faults[1].pilot.mode: must be one of POSCTL, HOLD, LAND (got 'ACRO')",
        "m.yaml: faults[2].pilot.at: missing (the time [s] the pilot takes over)",
        "m.yaml: faults[3].pilot.stick: unknown key (got 1)",
        "m.yaml: faults[4].lose_link: must be a time >= 0 [s] (got 'soon')",
    ]


def test_new_fault_flags():
    entries = faults_from_flags(3, false_landings=["0:20"], pilots=["1:30", "all:40:land"],
                                lose_links=["2:12"])
    assert entries == [
        {"vehicles": [0], "false_landing": 20.0},
        {"vehicles": [2], "lose_link": 12.0},
        {"vehicles": [1], "pilot": 30.0},
        {"vehicles": "all", "pilot": {"at": 40.0, "mode": "LAND"}},
    ]
    faults = parse_faults(entries, 3)
    assert [(f.pilot_at, f.pilot_mode) for f in faults] == [
        (40.0, "LAND"), (30.0, "POSCTL"), (40.0, "LAND")]
    for bad, flag in ((["0:1:ACRO"], "--pilot"), (["0"], "--pilot")):
        with pytest.raises(FaultSpecError, match=flag):
            faults_from_flags(1, pilots=bad)
    with pytest.raises(FaultSpecError, match="--lose-link"):
        faults_from_flags(1, lose_links=["0:x"])
