"""Data age and link delay: the TIMESYNC estimator on a fake clock, the station's TIMESYNC
traffic and fallback, the emulator's clock, and one `swarm run` over UDP with a 150 ms link.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import edited_mission

from commander.dialect import Codec
from commander.dialect.constants import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from commander.link.events import TimesyncUnanswered
from commander.link.protocol import Station
from commander.link.timesync import (
    RTT_QUANTILE,
    TIMESYNC_TIMEOUT,
    TIMESYNC_WINDOW,
    UNANSWERED_AFTER,
    TimeSync,
    ns,
)
from commander.link.transport import mav_factory
from commander.mission import load_mission
from commander.replay import load_record, replay
from commander.swarm import RunOptions, main
from sitl.autopilot import Sense
from sitl.faults import parse_faults
from sitl.fleet import Fleet, FleetConfig
from sitl.physics import PhysicsParams

OFFSET = 1234.5678
"""[s] commander time minus vehicle time of the fake vehicle's clock."""


def exchange(ts: TimeSync, t0: float, up: float, down: float, offset: float = OFFSET):
    """One request sent at ``t0``, stamped by the vehicle ``up`` later on its clock (commander
    time minus ``offset``), answered ``down`` after that."""
    ts1 = ts.request(t0)
    tc1 = ns(t0 + up - offset)
    return ts.answer(tc1, ts1, t0 + up + down)


# --- the estimator, on a fake clock -------------------------------------------------------


def test_a_vehicle_clock_at_another_rate_is_followed_by_its_drift():
    """PX4 SITL short of CPU ran its clock at 0.77x the wall clock (measured against PX4
    v1.15 SIH on a loaded 2-core machine): the offset then changes by 0.23 s every second,
    and an offset held between answers makes the data look up to a quarter of a second
    too old or too young. The estimate follows the drift: a sample's age is right."""
    rng = np.random.default_rng(5)
    rate = 0.77
    ts = TimeSync()

    def vehicle(t: float) -> float:  # the vehicle's clock at commander time t
        return rate * t - 40.0

    worst = []
    for k in range(40):
        t0 = 100.0 + k + rng.uniform(0.0, 0.1)
        up, down = 0.004 + abs(rng.normal(0, 0.002)), 0.004 + abs(rng.normal(0, 0.002))
        if k % 7 == 3:
            down += 0.08  # an answer that waited behind a control tick
        ts1 = ts.request(t0)
        ts.answer(ns(vehicle(t0 + up)), ts1, t0 + up + down)
        if k >= 8:  # a sample measured 50 ms before a tick at t0 + 0.9
            t_meas, now = t0 + 0.85, t0 + 0.9
            age = now - ts.to_commander_time(vehicle(t_meas))
            worst.append(abs(age - 0.05))
    assert ts.rate == pytest.approx(rate, abs=0.005)
    assert max(worst) < 0.01  # within 10 ms; with a held offset it was off by up to 0.2 s
    assert ts.stats()["clock_rate"] == pytest.approx(rate, abs=0.005)


def test_the_same_rate_keeps_no_drift_and_a_jump_is_not_taken_for_one():
    ts = TimeSync()
    for k in range(12):
        exchange(ts, 10.0 + k, 0.01, 0.01)
    assert ts.drift == 0.0 or abs(ts.drift) < 1e-9
    assert ts.to_commander_time(5.0) == pytest.approx(5.0 + OFFSET, abs=1e-6)
    for k in range(12, 20):  # the vehicle restarted: its clock 300 s behind
        exchange(ts, 10.0 + k, 0.01, 0.01, offset=OFFSET + 300.0)
    assert abs(ts.drift) < 1e-9 and ts.offset == pytest.approx(OFFSET + 300.0, abs=1e-6)


def test_asymmetric_jittered_delays_give_the_least_delayed_exchanges_offset_and_rtt():
    rng = np.random.default_rng(3)
    ts = TimeSync()
    n = TIMESYNC_WINDOW
    up = 0.020 + np.abs(rng.normal(0.0, 0.004, n))  # [s] uplink, 20 ms + jitter
    down = 0.035 + np.abs(rng.normal(0.0, 0.004, n))  # downlink slower: 35 ms + jitter
    for k in range(n):
        exchange(ts, 10.0 + k, up[k], down[k])
    rtt = up + down
    best = int(np.argmin(rtt))
    assert ts.answered and ts.answers == n and ts.pending == {}
    assert ts.best_rtt == pytest.approx(rtt[best], abs=1e-8)
    assert ts.rtt == pytest.approx(np.percentile(rtt, RTT_QUANTILE), abs=1e-8)
    # The offset is the least-delayed exchange's: exact up to the delay asymmetry, which no
    # two-timestamp exchange can see ((down - up) / 2), and inside its bracket.
    assert ts.offset == pytest.approx(OFFSET + (down[best] - up[best]) / 2, abs=1e-8)
    assert abs(ts.offset - OFFSET) <= rtt[best] / 2
    # Median of every round trip, and the minimum, for the run's statistics.
    st = ts.stats()
    assert st["rtt_ms_min"] == pytest.approx(1e3 * rtt.min(), abs=1e-5)
    assert st["rtt_ms_p50"] == pytest.approx(1e3 * np.median(rtt), abs=1e-5)
    assert st["timesync"] is True and st["samples"] == n


def test_symmetric_delays_give_the_offset_exactly():
    ts = TimeSync()
    for k, d in enumerate([0.05, 0.03, 0.2, 0.04]):
        exchange(ts, float(k), d, d)
    assert ts.offset == pytest.approx(OFFSET, abs=1e-8)
    assert ts.best_rtt == pytest.approx(0.06, abs=1e-9)


def test_the_least_rtt_rule_rejects_a_delayed_answer():
    ts = TimeSync()
    for k in range(10):
        exchange(ts, float(k), 0.05, 0.05)
    offset = ts.offset
    assert offset == pytest.approx(OFFSET, abs=1e-8)
    # An answer held up 0.85 s on the way back, another on the way out: each alone would put
    # the offset 0.425 s off (a mean of the eleven, 39 ms); the estimate does not move.
    late = exchange(ts, 10.0, 0.05, 0.9)
    assert late is not None and late.offset == pytest.approx(OFFSET + 0.425, abs=1e-8)
    assert ts.offset == offset
    exchange(ts, 11.0, 0.9, 0.05)
    assert ts.offset == offset
    assert ts.rtt == pytest.approx(0.1, abs=1e-9)  # the round trip neither
    assert ts.resets == 0  # its bracket holds the true offset: no clock jump either
    assert ts.stats()["rtt_ms_p95"] > 400.0  # ... but the run's statistics show it


def test_an_answer_after_the_timeout_is_not_believed():
    ts = TimeSync()
    ts1 = ts.request(0.0)
    ts.request(TIMESYNC_TIMEOUT + 0.5)  # gives the first one up
    assert ts.lost == 1
    assert ts.answer(ns(1.0 - OFFSET), ts1, TIMESYNC_TIMEOUT + 0.6) is None
    assert ts.unmatched == 1 and not ts.answered and math.isnan(ts.offset)
    assert ts.answer(ns(1.0), ts1 + 12345, 1.0) is None  # an answer to someone else's


def test_a_clock_that_jumps_is_learnt_again():
    ts = TimeSync()
    for k in range(5):
        exchange(ts, float(k), 0.05, 0.05)
    # The vehicle's clock goes back 2 s (as the emulator's when it re-anchors): the answer's
    # bracket misses the estimate's, which no steady clock can do.
    exchange(ts, 5.0, 0.05, 0.05, offset=OFFSET + 2.0)
    assert ts.resets == 1 and ts.offset == pytest.approx(OFFSET + 2.0, abs=1e-8)
    exchange(ts, 6.0, 0.05, 0.05, offset=OFFSET + 2.0)
    assert ts.offset == pytest.approx(OFFSET + 2.0, abs=1e-8) and len(ts.exchanges) == 2


# --- the station: requests on its timer, answers, its fallback ----------------------------

def from_vehicle(*build, sysid: int = 1) -> list:
    """Messages as the station receives them from vehicle ``sysid`` (encoded, decoded)."""
    tx, rx = Codec(sysid, 1), Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    return [m for b in build for m in rx.decode(tx.encode(b(tx.mav)))]


def position(boot_ms: int):
    return lambda mav: mav.local_position_ned_encode(boot_ms, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0)


def run_station(st: Station, since: float, until: float, vehicle=None) -> list:
    """Drive the station's timer from ``since`` to ``until``; every message it sends goes to
    ``vehicle(msg, t)`` (None: lost). Returns the messages sent, with their times."""
    sent = []
    t = since
    while (t := max(t, st.get_timer())) <= until:
        st.handle_timer(t)
        for msg, sysid in st.messages_to_send(t):
            sent.append((t, msg, sysid))
            if vehicle is not None:
                vehicle(msg, t)
    return sent


def test_requests_go_once_a_second_from_the_first_message_and_answers_set_the_age():
    st = Station(mav_factory(), timesync_interval=1.0)
    view = st.expect([1])
    sent = run_station(st, 0.0, 3.0)
    assert sent[0][1].get_type() == "HEARTBEAT"
    assert not any(m.get_type() == "TIMESYNC" for _, m, _ in sent)  # nothing before heard
    st.receive(from_vehicle(position(1000))[0], 3.2)
    delay = 0.15  # each way

    def vehicle(msg, t):
        if msg.get_type() == "TIMESYNC":
            assert msg.tc1 == 0 and msg.ts1 == ns(t)
            boot_ns = ns(t + delay - OFFSET)
            (answer,) = from_vehicle(lambda mav: mav.timesync_encode(boot_ns, msg.ts1))
            answers.append((t + 2 * delay, answer))

    answers: list = []
    sent = run_station(st, 3.2, 3.2 + 4.5, vehicle)
    times = [t for t, m, s in sent if m.get_type() == "TIMESYNC"]
    assert times == pytest.approx([3.2, 4.2, 5.2, 6.2, 7.2]) and {
        s for _, m, s in sent if m.get_type() == "TIMESYNC"} == {1}
    for t, answer in answers:
        st.receive(answer, t)
    assert view.clock_offset[0] == pytest.approx(OFFSET, abs=1e-8)
    assert view.rtt[0] == pytest.approx(0.3, abs=1e-8)
    # A position measured at vehicle time 20.0 s, received 0.15 s later: its age at the
    # tick 0.02 s after that is 0.17 s; a setpoint sent then arrives 0.15 s later.
    t_meas = 20.0 + OFFSET
    st.receive(from_vehicle(position(20_000))[0], t_meas + delay)
    age, uplink = view.latency(t_meas + delay + 0.02)
    assert age[0] == pytest.approx(0.17, abs=1e-9) and uplink[0] == pytest.approx(0.15)
    # Never younger than the time since it arrived (an offset off by the links' asymmetry).
    view.clock_offset[0] += 0.5
    age, _ = view.latency(t_meas + delay + 0.02)
    assert age[0] == pytest.approx(0.02)


def test_the_vehicles_own_request_is_answered_at_once_with_the_commanders_clock():
    st = Station(mav_factory())
    lk = st.receive(from_vehicle(lambda mav: mav.timesync_encode(0, 987654321))[0], 12.5)
    assert lk is not None and lk.has_output
    ((reply, sysid),) = [(m, s) for m, s in st.messages_to_send(12.5)
                         if m.get_type() == "TIMESYNC"]
    assert sysid == 1 and reply.tc1 == ns(12.5) and reply.ts1 == 987654321
    assert lk.timesync.answers == 0  # a request is not an answer


def test_a_vehicle_that_never_answers_falls_back_to_receive_times_and_is_named_once():
    st = Station(mav_factory(), timesync_interval=1.0)
    view = st.expect([1])
    st.receive(from_vehicle(position(500))[0], 0.0)
    run_station(st, 0.0, 20.0)
    events = []
    while (ev := st.next_event()) is not None:
        events.append(ev)
    (notice,) = [e for e in events if isinstance(e, TimesyncUnanswered)]
    # Named once the first UNANSWERED_AFTER requests have timed out unanswered: the third
    # (sent at 2 s) is given up more than TIMESYNC_TIMEOUT later, at the request of 6 s.
    assert (UNANSWERED_AFTER, TIMESYNC_TIMEOUT) == (3, 3.0)
    assert notice.t == 6.0 and notice.requests == 7
    assert "vehicle 1" in notice.text and "receive times" in notice.text
    lk = st.links[1]
    assert lk.timesync.requests == 21 and not lk.timesync.answered
    st.receive(from_vehicle(position(20_500))[0], 20.3)
    age, uplink = view.latency(20.35)
    assert age[0] == pytest.approx(0.05) and uplink[0] == 0.0
    assert np.isnan(view.clock_offset[0])


# --- the emulator: TIMESYNC on the clock of its telemetry ---------------------------------

def test_the_emulators_answer_and_its_telemetry_share_one_clock():
    """In lockstep the commander's clock is the emulator's: the offset from TIMESYNC puts
    every position at the instant it was measured (its receive time), to the millisecond
    time_boot_ms is rounded to."""
    fleet = Fleet(FleetConfig(count=1, physics=PhysicsParams(pos_noise=0.0, vel_noise=0.0)))
    st = Station(mav_factory(), timesync_interval=1.0)
    view = st.expect([1])
    tx, rx = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID), Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    ages = []

    def deliver(now: float) -> None:
        for _, data, _ in fleet.outbox:
            for m in rx.decode(data):
                st.receive(m, now)
        fleet.outbox.clear()

    for _ in range(200):
        fleet.tick(0.02)
        now = fleet.sim_time
        deliver(now)
        if st.get_timer() <= now:
            st.handle_timer(now)
        for msg, _ in st.messages_to_send(now):
            fleet.receive(0, tx.encode(msg))
        deliver(now)  # answered at once: no delay either way
        if np.isfinite(view.clock_offset[0]) and view.t_position[0] == now:
            ages.append(view.latency(now)[0][0])
    assert st.links[1].timesync.answers >= 3
    assert view.rtt[0] == 0.0
    assert len(ages) > 50 and 0.0 <= min(ages) and max(ages) < 0.001


def test_the_emulators_answer_does_not_run_ahead_of_a_late_physics_step():
    """Datagrams reach the autopilot at the fleet's clock, which runs on from the wall; when
    the physics is late, an answer on that clock would make every sample look older."""
    fleet = Fleet(FleetConfig(count=1))
    ap = fleet.autopilots[0]
    sense = Sense(pos=np.zeros(3), vel=np.zeros(3), yaw=0.0)
    ap.update(1.00, sense)
    ap.update(1.02, sense)
    tx = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    rx = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    for now, expect in ((1.03, 1.03), (1.5, 1.04)):  # in time; 0.48 s late: one step at most
        ap.receive_datagram(tx.encode(tx.mav.timesync_encode(0, 42)), "gcs", now)
        # The answer; the vehicle's own requests (its TIMESYNC stream) have tc1 = 0.
        (reply,) = [m for data, _ in ap.datagrams_to_send() for m in rx.decode(data)
                    if m.get_type() == "TIMESYNC" and m.tc1 != 0]
        assert reply.ts1 == 42 and reply.tc1 == ns(expect - ap.boot_time)


# --- over UDP: a 150 ms link each way -------------------------------------------------------

MISSION = Path(__file__).parent / "data" / "replay_3.yaml"


def _quick_link_edits(leg_end: str) -> tuple[tuple[str, str], ...]:
    """replay_3 with a leg ending at ``leg_end``, a small solver budget and time to arrive:
    flights whose link is measured, not the flight."""
    return (("time_limit: 6.0", "time_limit: 20.0"), ("population: 20", "population: 8"),
            ("iterations: 30", "iterations: 8"), ("[2.0, 0.0]]", leg_end))
LATENCY = 0.15
SPEED = 1.0
"""Real time. Emulator and commander share one process: when the machine is busy (these
tests beside other work on two cores) the emulator's physics falls behind its own clock,
and its samples then really are older than the link makes them, by up to the 0.25 s after
which it re-anchors its clock (and the TIMESYNC offset is learnt again). At 2x that showed
in the median age under load (280..320 ms); in real time it did not (176 ms)."""


def test_swarm_run_measures_a_150_ms_link_as_uplink_and_data_age(tmp_path):
    """The bundled emulator delays every datagram 150 ms each way (its ``latency`` fault);
    summary.json must say so.

    Tolerances, in commander time: ``uplink`` is half the lower-quartile TIMESYNC round
    trip, 150 ms plus half of what the two event loops add to the exchange (a few ms when
    the answer does not wait behind a control tick): 145..175 ms.
    ``age`` is the downlink's 150 ms plus how long the newest sample had been waiting when
    the tick read it: positions stream at 20 Hz from 50 Hz physics steps, so 40 or 60 ms
    apart, and the tick runs at 20 Hz on its own phase: 0..60 ms, plus the same loop delays
    and under 1 ms of time_boot_ms rounding: median 145..225 ms. (The commander's
    receive-time age alone would say 0..60 ms: the link's delay is invisible to it.)
    """
    mission = load_mission(edited_mission(MISSION, tmp_path / "latency_3.yaml",
                                          _quick_link_edits("[1.0, 0.0]]")))
    faults = parse_faults([{"vehicles": "all", "latency": LATENCY}], mission.n)
    # PX4's spool-up, takeoff ramp and slow land detector only cost wall time here.
    options = RunOptions(speed=SPEED, display="quiet", out_dir=tmp_path, plots=False,
                         faults=faults, emulator={"px4_quirks": False})
    res = asyncio.run(main(mission, options))
    assert res.outcome == "completed", res.reason
    summary = json.loads((res.run_dir / "summary.json").read_text())
    fleet = summary["latency"]
    assert fleet["timesync"] == 3 and fleet["without_timesync"] == []
    for v in summary["vehicles"]:
        lat = v["latency"]
        assert lat["timesync"] is True and lat["samples"] >= 3, v["sysid"]
        assert 300.0 <= lat["rtt_ms"]["min"] <= lat["rtt_ms"]["p50"] <= lat["rtt_ms"]["p95"]
        assert 145.0 <= lat["link_uplink_ms"] <= 175.0, json.dumps(lat)
        # The ticks were told the link's delay plus the station's own lag.
        assert lat["uplink_ms"] >= 145.0, json.dumps(lat)
        assert 145.0 <= lat["age_ms"]["p50"] <= 225.0, json.dumps(lat)
        assert lat["ticks"] > 50
    assert 145.0 <= fleet["age_ms"]["p50"] <= 225.0 and fleet["uplink_ms"]["p50"] >= 145.0
    timing = summary["timing"]
    assert 0.0 < timing["station_lag_ms_p50"] <= timing["station_lag_ms_p95"]
    # What the ticks were given is the link's delay and the station's lag together.
    assert fleet["uplink_ms"]["p50"] == pytest.approx(
        np.median([v["latency"]["link_uplink_ms"] for v in summary["vehicles"]])
        + timing["station_lag_ms_p50"], abs=15.0)
    # The tick was given what summary.json reports, and ticks.npz keeps it for replay.
    with np.load(res.run_dir / "ticks.npz") as z:
        age, uplink, active = z["age"], z["uplink"], z["active"]
        assert json.loads(str(z["meta"]))["format"] == 3
        # Each vehicle's reported accuracy (the emulator's white noise alone): recorded,
        # and it widens nothing.
        accuracy = z["accuracy"][active]
        assert np.allclose(accuracy, np.sqrt(2) * mission.simulation.pos_noise, atol=1e-6)
    assert np.median(age[active]) * 1e3 == pytest.approx(fleet["age_ms"]["p50"], abs=1e-3)
    assert np.all(uplink[active] > 0.14)
    # swarm replay gives the tick the same velocities, ages and uplinks: the same commands.
    report = replay(load_record(res.run_dir))
    assert report.latency_recorded and report.max == 0.0, report.table()


def test_a_vehicle_clock_slower_than_the_station_is_measured_and_named(tmp_path):
    """The emulator run at 0.8x real time against a station at 1x: what PX4 SITL does when
    the machine is short of CPU (its lockstep clock and physics fall behind the wall
    clock). The station measures each vehicle's clock rate, keeps the data ages right
    (samples are tens of milliseconds old, not a drifting quarter second), and says so."""
    mission = load_mission(edited_mission(MISSION, tmp_path / "slow_3.yaml",
                                          _quick_link_edits("[4.0, 0.0]]")))
    options = RunOptions(speed=1.0, display="quiet", out_dir=tmp_path, plots=False,
                         emulator={"px4_quirks": False, "speed": 0.8})
    res = asyncio.run(main(mission, options))
    summary = json.loads((res.run_dir / "summary.json").read_text())
    for v in summary["vehicles"]:
        lat = v["latency"]
        assert lat["clock_rate"] == pytest.approx(0.8, abs=0.02), json.dumps(lat)
    # Positions stream every 50 ms of emulator time (62.5 ms of the station's) and the link
    # is local: once the rate is known (four answers over four seconds; the mission here
    # starts a few seconds after connecting, PX4 takes half a minute to be ready) a sample
    # is 0..70 ms old when a tick reads it. With the offset held between answers, the age
    # swung by 0.2 s every second instead.
    with np.load(res.run_dir / "ticks.npz") as z:
        age, t = z["age"], z["t"]
    late = age[t >= t[-1] - 2.0]
    assert np.all(late < 0.1) and np.median(late) < 0.07, np.round(late * 1e3)
    events = [json.loads(line) for line in (res.run_dir / "events.jsonl").read_text().splitlines()]
    slow = [e for e in events if "clock runs at" in e.get("text", "")]
    assert len(slow) == mission.n, [e["text"] for e in slow]
    assert "0.80x" in slow[0]["text"]
