"""The station's events and the transport's one timer, in memory: no sockets, no sleeps."""

from __future__ import annotations

import asyncio
import math

import pytest
from test_link import Pair, hovering

from commander.dialect import Codec, mavlink
from commander.dialect.constants import ACCEPTED, GCS_COMPONENT_ID, GCS_SYSTEM_ID
from commander.link.events import (
    ArmedChanged,
    CommandFinished,
    LandedStateChanged,
    ModeChanged,
    StatusText,
    VehicleHeard,
    VehicleReturned,
    VehicleStale,
)
from commander.link.protocol import CommandTemporarilyRejected, CommandTimeout, Station
from commander.link.transport import Transport, mav_factory
from sitl.autopilot import NOT_READY, RESOLVE_FIRST

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR


def drain(station: Station) -> list:
    out = []
    while (ev := station.next_event()) is not None:
        out.append(ev)
    return out


def vehicle_messages(*build, sysid: int = 1) -> list:
    """Messages as the station receives them from vehicle ``sysid`` (encoded, decoded)."""
    tx, rx = Codec(sysid, 1), Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    return [m for b in build for m in rx.decode(tx.encode(b(tx.mav)))]


def heartbeat(armed: bool = False, custom_mode: int = 0):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
        mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return lambda mav: mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                            mavlink.MAV_AUTOPILOT_PX4, base, custom_mode,
                                            mavlink.MAV_STATE_STANDBY)


# --- the station against the emulator -----------------------------------------------------

def test_events_arrive_in_order_with_their_content():
    p = Pair(n=1)
    p.run(1.1)
    first = drain(p.station)
    assert first[0] == VehicleHeard(1, first[0].t)
    kinds = {type(e): e for e in first}
    assert kinds[ArmedChanged].armed is False  # the first heartbeat tells the state
    assert (kinds[ModeChanged].old, kinds[ModeChanged].new) == ("UNKNOWN", "HOLD")
    assert (kinds[LandedStateChanged].old, kinds[LandedStateChanged].new) == (0, ON_GROUND)

    lk = p.station.links[1]
    early = lk.arm(p.now)
    p.exchange()
    refused = drain(p.station)
    # PX4's reasons come before the ACK that refuses, the reassembled chunks included.
    assert [e.text for e in refused if isinstance(e, StatusText)] == [NOT_READY, RESOLVE_FIRST]
    (done,) = [e for e in refused if isinstance(e, CommandFinished)]
    assert refused[-1] is done
    assert (done.sysid, done.command) == (1, ARM)
    assert done.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert isinstance(done.error, CommandTemporarilyRejected) and done.error is early.error

    p.wait_ready()
    drain(p.station)
    t_arm = p.now
    lk.arm(p.now)
    p.exchange()
    assert p.run(2.0, until=lambda: lk.telemetry.armed)
    lk.takeoff(p.now)
    p.exchange()
    assert p.run(15.0, until=lambda: hovering(lk.telemetry))
    evs = [e for e in drain(p.station) if not isinstance(e, StatusText)]
    assert [type(e) for e in evs] == [
        CommandFinished, ArmedChanged, CommandFinished, LandedStateChanged, ModeChanged,
        LandedStateChanged, ModeChanged]
    arm_done, armed, tk_done, up, to_takeoff, in_air, to_hold = evs
    assert (arm_done.command, arm_done.result, arm_done.error) == (ARM, ACCEPTED, None)
    assert arm_done.t == pytest.approx(t_arm)
    # The armed flag lags the ACK: it shows with the next 1 Hz heartbeat.
    assert armed == ArmedChanged(1, True, armed.t) and armed.t > arm_done.t
    assert (tk_done.command, tk_done.error) == (TAKEOFF, None)
    assert (up.old, up.new) == (ON_GROUND, mavlink.MAV_LANDED_STATE_TAKEOFF)
    assert (to_takeoff.old, to_takeoff.new) == ("HOLD", "TAKEOFF")
    assert (in_air.old, in_air.new) == (mavlink.MAV_LANDED_STATE_TAKEOFF, IN_AIR)
    assert (to_hold.old, to_hold.new) == ("TAKEOFF", "HOLD")
    times = [e.t for e in evs]
    assert times == sorted(times)


def test_a_command_that_is_never_answered_finishes_as_a_timeout_event():
    p = Pair(n=1, drop_to_vehicles=True)
    p.run(0.5)
    drain(p.station)
    pc = p.station.links[1].arm(p.now)
    assert p.run(10.0, until=lambda: pc.done)
    (done,) = [e for e in drain(p.station) if isinstance(e, CommandFinished)]
    assert done.result is None and done.error is pc.error
    assert isinstance(done.error, CommandTimeout)


def test_a_superseded_command_finishes_before_its_successor_is_sent():
    st = Station(mav_factory())
    lk = st.link(1)
    old = lk.arm(now=0.0)
    new = lk.arm(now=0.1)
    (ev,) = drain(st)
    assert ev.error is old.error and "superseded" in str(ev.error) and ev.t == 0.1
    assert not new.done



def test_requests_about_several_messages_take_turns_and_each_keeps_its_retries():
    # A COMMAND_ACK names only the command: one SET_MESSAGE_INTERVAL in flight per vehicle.
    # The next (another message's stream) waits for it instead of cancelling its retries,
    # so on a lossy link every stream request is still retried.
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    lpn, est = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS)
    st = Station(mav_factory())
    lk = st.link(1)
    lk.command_timeout, lk.command_retries = 0.2, 2
    first = lk.set_message_interval(lpn, 20.0, now=0.0)
    second = lk.set_message_interval(est, 1.0, now=0.0)
    sent = [m for m in lk.messages_to_send() if m.get_type() == "COMMAND_LONG"]
    assert [(m.command, m.param1) for m in sent] == [(interval, lpn)]
    assert not first.done and not second.done
    # The first goes unanswered: retried (after 0.2 s, then 0.4 s), then it times out
    # (0.8 s later); only then the second goes.
    for k, t in enumerate((0.25, 0.7)):
        lk.handle_timer(t)
        (m,) = lk.messages_to_send()
        assert (m.param1, m.confirmation) == (lpn, k + 1)
    lk.handle_timer(1.45)
    assert not first.done and lk.messages_to_send() == []
    lk.handle_timer(1.5)
    assert isinstance(first.error, CommandTimeout)
    (m,) = lk.messages_to_send()
    assert (m.command, m.param1, m.confirmation) == (interval, est, 0)
    # Its ACK finishes it; a third request then goes out at once.
    third = lk.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 0.0, now=1.6)
    assert lk.messages_to_send() == []
    for msg in vehicle_messages(lambda mav: mav.command_ack_encode(
            interval, ACCEPTED, 0, 0, GCS_SYSTEM_ID, GCS_COMPONENT_ID)):
        lk.receive(msg, 1.6)
    assert second.done and second.error is None and not third.done
    (m,) = [m for m in lk.messages_to_send() if m.get_type() == "COMMAND_LONG"]
    assert (m.param1, m.param2) == (mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)


def test_a_new_request_about_the_same_message_still_supersedes_the_old():
    st = Station(mav_factory())
    lk = st.link(1)
    lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    old = lk.set_message_interval(lpn, 20.0, now=0.0)
    lk.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 5.0, now=0.0)  # waits
    waiting = lk.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 0.0, now=0.0)
    new = lk.set_message_interval(lpn, 50.0, now=0.1)
    events = [e for e in drain(st) if isinstance(e, CommandFinished)]
    assert len(events) == 2 and all("superseded" in str(e.error) for e in events)
    assert old.done and not new.done and not waiting.done
    # fail_pending ends what waits as well as what is in flight.
    lk.fail_pending("link closed", 0.2)
    assert new.done and waiting.done and "link closed" in str(waiting.error)


# --- staleness: exact deadlines ------------------------------------------------------------

def test_a_silent_vehicle_turns_stale_at_its_deadline_and_returns_when_heard():
    st = Station(mav_factory(), heartbeat_rate=0.25, stale_timeout=0.5)
    st.messages_to_send(0.0)  # the station's own heartbeat: the next one is due at 4.0
    assert st.get_timer() == 4.0
    st.receive(vehicle_messages(heartbeat())[0], 1.0)
    assert st.get_timer() == 1.5  # silent from 1.0 on, it would be stale at 1.5
    drain(st)
    st.receive(vehicle_messages(heartbeat())[0], 1.2)
    # Not re-planned on every message: the check at 1.5 finds it heard since, and moves on.
    assert st.get_timer() == 1.5
    st.handle_timer(1.5)
    due = st.get_timer()
    assert drain(st) == [] and due == 1.2 + 0.5
    st.handle_timer(math.nextafter(due, 0.0))
    assert drain(st) == []
    st.handle_timer(due)
    assert drain(st) == [VehicleStale(1, 1.2, due)]
    assert st.links[1].stale and st.get_timer() == 4.0  # only the heartbeat is left
    st.receive(vehicle_messages(heartbeat())[0], 2.2)
    assert drain(st) == [VehicleReturned(1, pytest.approx(1.0), 2.2)]
    assert not st.links[1].stale and st.get_timer() == 2.2 + 0.5


def test_stale_events_against_the_emulator_when_its_telemetry_stops():
    p = Pair(n=2)
    p.station.stale_timeout = 0.3
    p.run(1.0)
    drain(p.station)
    t_cut = p.now
    for _ in range(25):  # 0.5 s of lost downlink from every vehicle
        p.fleet.tick(0.02)
        p.fleet.outbox.clear()
        p.station.handle_timer(p.now)
    stale = drain(p.station)
    assert sorted(e.sysid for e in stale) == [1, 2]
    for e in stale:
        assert isinstance(e, VehicleStale) and e.last_heard <= t_cut
        assert e.last_heard + 0.3 <= e.t < e.last_heard + 0.3 + 0.02 + 1e-9
    p.run(0.1)
    back = [e for e in drain(p.station) if isinstance(e, VehicleReturned)]
    assert sorted(e.sysid for e in back) == [1, 2]
    assert all(e.silent_for > 0.3 for e in back)


# --- the transport's one timer, on a fake loop -----------------------------------------------

class FakeHandle:
    def __init__(self, when: float, callback):
        self.when, self.callback, self.cancelled = when, callback, False

    def cancel(self) -> None:
        self.cancelled = True


class FakeLoop:
    """A loop clock the test moves by hand, and the timers armed on it."""

    def __init__(self, t: float = 100.0):
        self.t = t
        self.handles: list[FakeHandle] = []

    def time(self) -> float:
        return self.t

    def call_at(self, when: float, callback) -> FakeHandle:
        h = FakeHandle(when, callback)
        self.handles.append(h)
        return h

    def armed(self) -> list[FakeHandle]:
        return [h for h in self.handles if not h.cancelled and h.callback is not None]

    def fire(self) -> float:
        """Move the clock to the one armed timer and run it; its time."""
        (h,) = self.armed()
        self.t = max(self.t, h.when)
        cb, h.callback = h.callback, None
        cb()
        return h.when


class FakeConn:
    endpoint = "fake"


async def test_transport_arms_one_timer_at_the_stations_deadline():
    speed = 2.0
    loop = FakeLoop()
    t0 = loop.t
    station = Station(mav_factory(), command_timeout=0.4, command_retries=2)
    sent: list = []
    decoder = Codec(1, 1)
    tr = Transport([], station, clock=lambda: (loop.t - t0) * speed, speed=speed,
                   tap=lambda d, frame: sent.extend(decoder.decode(frame)), loop=loop)
    await tr.open()
    # The heartbeat is due at once.
    assert [h.when for h in loop.armed()] == [t0]
    assert loop.fire() == t0
    assert [m.get_type() for m in sent] == ["HEARTBEAT"]
    # Next heartbeat in 1 s of commander time: 0.5 s of loop time at speed 2.
    assert [h.when for h in loop.armed()] == [pytest.approx(t0 + 0.5)]

    loop.t = t0 + 0.05  # commander time 0.1
    pc = station.link(1).arm(tr.clock())
    waiter = asyncio.ensure_future(tr.run(pc))
    await asyncio.sleep(0)  # the waiter sends the command and awaits its event
    assert sent[-1].get_type() == "COMMAND_LONG" and sent[-1].confirmation == 0
    # One timer, moved to the retry deadline: 0.1 + 0.4 commander s = loop + 0.25.
    armed = loop.armed()
    assert len(armed) == 1 and armed[0].when == pytest.approx(t0 + 0.25)
    assert station.get_timer() == pytest.approx(0.5)

    assert loop.fire() == pytest.approx(t0 + 0.25)
    assert sent[-1].get_type() == "COMMAND_LONG" and sent[-1].confirmation == 1
    # The retry waits twice as long (0.8 commander s, to loop + 0.65): the heartbeat is
    # due first.
    assert [h.when for h in loop.armed()] == [pytest.approx(t0 + 0.5)]

    loop.t = t0 + 0.3
    ack = vehicle_messages(lambda mav: mav.command_ack_encode(
        ARM, ACCEPTED, 0, 0, GCS_SYSTEM_ID, GCS_COMPONENT_ID))
    tr._received(FakeConn(), ack, ("vehicle", 1))
    await waiter  # completed by the CommandFinished event, no error
    assert pc.error is None and waiter.done()
    # The retry is gone; the one timer stays on the heartbeat.
    await asyncio.sleep(0)
    assert [h.when for h in loop.armed()] == [pytest.approx(t0 + 0.5)]
    events = tr.take_events()
    assert [type(e) for e in events] == [VehicleHeard, CommandFinished]
    assert events[1] == CommandFinished(1, ARM, ACCEPTED, None, pytest.approx(0.6))
    assert tr.take_events() == []
    # Telemetry moves no deadline: it leaves the armed timer alone.
    armed_before = len(loop.handles)
    tr._received(FakeConn(), vehicle_messages(
        lambda mav: mav.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)),
        ("vehicle", 1))
    assert len(loop.handles) == armed_before and tr.take_events() == []
    assert station.links[1].telemetry.position[2] == -3.0
    tr.close()
    assert loop.armed() == []


async def test_transport_timer_runs_retries_to_a_timeout_at_exact_deadlines():
    loop = FakeLoop()
    t0 = loop.t
    station = Station(mav_factory(), command_timeout=0.2, command_retries=2)
    tr = Transport([], station, clock=lambda: loop.t - t0, loop=loop)
    await tr.open()
    loop.fire()  # heartbeat
    pc = station.link(1).arm(tr.clock())
    waiter = asyncio.ensure_future(tr.run(pc))
    await asyncio.sleep(0)
    fired = [loop.fire() - t0 for _ in range(4)]
    # Each retry waits twice as long as the one before: 0.2, then 0.4, then 0.8 s (the
    # station's heartbeat at 1 s between).
    assert fired == pytest.approx([0.2, 0.6, 1.0, 1.4])
    with pytest.raises(CommandTimeout, match="not acknowledged after 3 tries"):
        await waiter
    (ev,) = [e for e in tr.take_events() if isinstance(e, CommandFinished)]
    assert ev.t == pytest.approx(1.4) and isinstance(ev.error, CommandTimeout)
    tr.close()
