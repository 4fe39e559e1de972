"""Failsafe rules, one by one (commander.failsafe), and the pieces that keep a vehicle that
left the formation in the control law as an obstacle."""

from __future__ import annotations

import numpy as np
import pytest

from commander.arrival import ArrivalJudge, ArrivalRule
from commander.controller import separation_filter
from commander.failsafe import (
    DroppedObstacleParams,
    FleetState,
    SafetySettings,
    Status,
    dropped_obstacles,
    failsafe_actions,
    still_flying,
)

OFFBOARD = 6 << 16
POSCTL = 3 << 16
IN_AIR, ON_GROUND = 2, 1
N = 4


def fleet(**changes) -> FleetState:
    base = dict(
        t_position=np.full(N, 10.0), position=np.zeros((N, 3)) + np.array([0.0, 0.0, -2.0]),
        armed=np.ones(N, bool), custom_mode=np.full(N, OFFBOARD),
        landed_state=np.full(N, IN_AIR), battery=np.full(N, 0.9))
    base.update(changes)
    return FleetState(**base)


def formation() -> np.ndarray:
    return np.full(N, Status.FORMATION)


def only(decision, index: int):
    assert [a.index for a in decision.actions] == [index], decision.actions
    return decision.actions[0]


def test_nothing_happens_to_a_healthy_fleet():
    d = failsafe_actions(10.05, fleet(), formation(), SafetySettings())
    assert d.actions == [] and d.abort is None


def test_stale_telemetry_marks_the_vehicle_lost_and_sends_nothing():
    t = np.full(N, 10.0)
    t[2] = 8.9
    a = only(failsafe_actions(10.0, fleet(t_position=t), formation(), SafetySettings()), 2)
    assert a.status is Status.LOST and a.command is None and a.sysid == 3


def test_silence_during_our_own_stall_is_not_the_vehicles_fault():
    t = np.full(N, 5.0)
    d = failsafe_actions(10.0, fleet(t_position=t), formation(), SafetySettings(),
                         listening_since=9.5)
    assert d.actions == []


@pytest.mark.parametrize("policy", ["hold", "land"])
def test_a_returning_link_gets_the_link_loss_action(policy):
    st = formation()
    st[1] = Status.LOST
    a = only(failsafe_actions(10.0, fleet(), st, SafetySettings(link_loss=policy)), 1)
    assert a.status is Status.OUT and a.command == policy


def test_a_returning_vehicle_on_the_ground_is_not_sent_land():
    st = formation()
    st[1] = Status.LOST
    armed = np.ones(N, bool)
    armed[1] = False
    landed = np.full(N, IN_AIR)
    landed[1] = ON_GROUND
    pos = np.zeros((N, 3)) + np.array([0.0, 0.0, -2.0])
    pos[1, 2] = 0.0
    a = only(failsafe_actions(10.0, fleet(armed=armed, landed_state=landed, position=pos), st,
                              SafetySettings(link_loss="land")), 1)
    assert a.status is Status.DOWN and a.command is None


def test_disarmed_in_the_air_is_released_and_never_commanded():
    armed = np.ones(N, bool)
    armed[0] = False
    a = only(failsafe_actions(10.0, fleet(armed=armed), formation(), SafetySettings()), 0)
    assert a.status is Status.RELEASED and a.command is None
    assert "disarmed" in a.reason


def test_a_landing_detection_releases_the_vehicle():
    landed = np.full(N, IN_AIR)
    landed[3] = ON_GROUND
    a = only(failsafe_actions(10.0, fleet(landed_state=landed), formation(),
                              SafetySettings()), 3)
    assert a.status is Status.RELEASED and a.command is None and "landing" in a.reason


@pytest.mark.parametrize("policy, status, command",
                         [("release", Status.RELEASED, None), ("land", Status.OUT, "land")])
def test_leaving_offboard_follows_the_mode_change_policy(policy, status, command):
    modes = np.full(N, OFFBOARD)
    modes[2] = POSCTL
    a = only(failsafe_actions(10.0, fleet(custom_mode=modes), formation(),
                              SafetySettings(mode_change=policy)), 2)
    assert a.status is status and a.command == command and "POSCTL" in a.reason


def test_offboard_with_a_sub_mode_bit_pattern_is_still_offboard():
    # Only the main mode (bits 16..23) says OFFBOARD; other bits are not a mode change.
    modes = np.full(N, OFFBOARD | 0x1F)
    assert failsafe_actions(10.0, fleet(custom_mode=modes), formation(),
                            SafetySettings()).actions == []


def test_geofence_breach_holds_the_vehicle():
    pos = np.zeros((N, 3)) + np.array([0.0, 0.0, -2.0])
    pos[1, 0] = 20.0
    box = ((-5.0, -5.0, -4.0), (5.0, 5.0, 0.0))
    a = only(failsafe_actions(10.0, fleet(position=pos), formation(),
                              SafetySettings(geofence=box)), 1)
    assert a.status is Status.OUT and a.command == "hold"


def test_low_battery_takes_the_battery_action():
    batt = np.full(N, 0.9)
    batt[0] = 0.15
    a = only(failsafe_actions(10.0, fleet(battery=batt), formation(),
                              SafetySettings(low_battery_action="rtl")), 0)
    assert a.command == "rtl" and "15%" in a.reason


def test_unknown_battery_is_not_low():
    assert failsafe_actions(10.0, fleet(battery=np.full(N, np.nan)), formation(),
                            SafetySettings()).actions == []


def test_too_few_vehicles_left_aborts():
    armed = np.ones(N, bool)
    armed[:2] = False
    d = failsafe_actions(10.0, fleet(armed=armed), formation(), SafetySettings(min_vehicles=3))
    assert len(d.actions) == 2 and "only 2 vehicle(s)" in d.abort


def test_one_action_per_vehicle_and_tick():
    armed = np.ones(N, bool)
    armed[0] = False
    landed = np.full(N, IN_AIR)
    landed[0] = ON_GROUND
    d = failsafe_actions(10.0, fleet(armed=armed, landed_state=landed), formation(),
                         SafetySettings())
    assert [a.index for a in d.actions] == [0]


def test_a_released_vehicle_is_down_once_it_is_on_the_ground():
    st = formation()
    st[0] = Status.RELEASED
    landed = np.full(N, IN_AIR)
    a = failsafe_actions(10.0, fleet(landed_state=landed), st, SafetySettings())
    assert a.actions == []
    # A landing detection 2 m up (a false one: PX4 disarms it only later) is not "down".
    landed[0] = ON_GROUND
    assert failsafe_actions(10.0, fleet(landed_state=landed), st, SafetySettings()).actions \
        == []
    pos = np.zeros((N, 3)) + np.array([0.0, 0.0, -2.0])
    pos[0, 2] = -0.05  # reported at the ground
    a = only(failsafe_actions(10.0, fleet(landed_state=landed, position=pos), st,
                              SafetySettings()), 0)
    assert a.status is Status.DOWN
    st[0] = Status.DOWN
    assert not still_flying(st)[0]
    assert still_flying(np.array([Status.LOST, Status.OUT, Status.RELEASED])).all()


def test_dropped_obstacle_is_extrapolated_briefly_and_grows_bounded():
    p = DroppedObstacleParams(extrapolate=0.5, growth=0.25, base=0.05, max_radius=1.0)  # wide cap
    c, r = dropped_obstacles(np.zeros((3, 3)), np.tile([1.0, 0.0, 0.0], (3, 1)),
                             np.array([0.0, 0.2, 10.0]), p)
    np.testing.assert_allclose(c[:, 0], [0.0, 0.2, 0.5])  # extrapolated 0.5 s at most
    np.testing.assert_allclose(r, [0.05, 0.10, 1.0])


def test_separation_filter_keeps_off_a_fixed_vehicle_and_takes_the_whole_cut():
    pos = np.array([[0.0, 0.0, -2.0]])
    v = np.array([[1.0, 0.0, 0.0]])
    fixed = (np.array([[0.9, 0.0, -2.0]]), np.array([0.2]))
    out, hit = separation_filter(pos, v, 0.5, 0.3, None, 5, fixed)
    assert hit[0]
    # Allowed closing speed: (0.9 - 0.7) / 0.3.
    np.testing.assert_allclose(out[0], [(0.9 - 0.7) / 0.3, 0.0, 0.0])
    away = np.array([[-1.0, 0.0, 0.0]])
    out, hit = separation_filter(pos, away, 0.5, 0.3, None, 5, fixed)
    assert not hit[0] and np.allclose(out, away)


def test_tick_avoids_a_vehicle_outside_the_formation():
    """A hovering vehicle on the line to a slot: the commands keep off it."""
    from commander.mission import load_mission
    from commander.tick import FormationControl

    m = load_mission("tests/missions/quick_3.yaml")
    ctl = FormationControl(m, "ivya-nash", np.random.default_rng(0))
    active = np.array([True, True, False])
    pos = m.initial_positions() + np.array([0.0, 0.0, -1.5])
    ctl.step(0.0, pos, active)  # assigns the slots of the two vehicles in the formation
    pos = np.where(active[:, None], ctl.slots(0.0), pos)
    # Vehicle 2 (index 1) starts 2 m south of its slot; a hovering obstacle sits between.
    pos[1, 0] -= 2.0
    blocker = (pos[1] + [1.0, 0.0, 0.0])[None, :]

    def fly(others) -> float:
        c = FormationControl(m, "ivya-nash", np.random.default_rng(0))
        c.step(0.0, m.initial_positions() + np.array([0.0, 0.0, -1.5]), active)
        p = pos.copy()
        closest = np.inf
        for k in range(60):  # 3 s at 20 Hz, integrating the commands exactly
            out = c.step(k * c.dt, p, active, others)
            p[active] += c.dt * out.v_cmd[active]
            closest = min(closest, float(np.linalg.norm(p[1] - blocker[0])))
        return closest

    # Ignored, the vehicle flies straight through the hovering one ...
    assert fly(None) < 0.3
    # ... kept as an obstacle, it stays min_separation + the uncertainty away (to first
    # order in the tick: the filter cuts the closing speed, a curved path can cut 1-2 cm).
    assert fly((blocker, np.array([0.1]))) >= m.safety.min_separation + 0.1 - 0.02


def test_arrival_judges_low_passed_errors_with_a_share_of_the_window():
    rule = ArrivalRule(tolerance=0.2, hold=1.0, share=0.9, tau=0.5)
    dt = 0.05
    j = ArrivalJudge(3, dt, rule, arrival_time=0.0)
    rng = np.random.default_rng(0)
    arrived_at = None
    for k in range(200):
        # Noise spikes well above the tolerance on single ticks do not stop the arrival.
        err = np.full(3, 0.1) + (rng.random(3) < 0.05) * 0.5
        if j.update(k * dt, err, np.ones(3, bool)):
            arrived_at = k * dt
            break
    assert arrived_at is not None and arrived_at < 2.5
    assert j.end_time == pytest.approx(arrived_at - (j.window - 1) * dt)


def test_arrival_waits_for_a_steadily_off_vehicle_and_the_leader():
    rule = ArrivalRule()
    j = ArrivalJudge(2, 0.05, rule, arrival_time=3.0)
    for k in range(200):
        t = k * 0.05
        if j.update(t, np.array([0.05, 0.3 if t < 5.0 else 0.05]), np.ones(2, bool)):
            break
    # Vehicle 2 settles at t = 5 s; its low-passed error needs ~0.5 s, then the 1 s window.
    assert 6.0 <= t <= 7.0
    # A vehicle out of the formation does not count.
    j2 = ArrivalJudge(2, 0.05, rule, arrival_time=0.0)
    done = [j2.update(k * 0.05, np.array([0.05, 9.0]), np.array([True, False]))
            for k in range(30)]
    assert any(done)


def test_fleet_modes_decode_as_one_array_like_each_heartbeat():
    """The rules decode the fleet's modes at once with the dialect's decoder; it must agree
    with decoding each vehicle's heartbeat alone (sub mode bits do not leak into the main)."""
    from commander.dialect.px4 import MODE_IDS, decode_custom_mode, encode_custom_mode

    modes = np.array([encode_custom_mode(*ids) for ids in MODE_IDS.values()], dtype=np.int64)
    main, sub = decode_custom_mode(modes)
    assert [(int(a), int(b)) for a, b in zip(main, sub, strict=True)] == [
        decode_custom_mode(int(c)) for c in modes]
    assert [(int(a), int(b)) for a, b in zip(main, sub, strict=True)] == list(MODE_IDS.values())
