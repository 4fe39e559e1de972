"""The station's window of requests in flight (commander.link.pacing), in memory: commands
and parameter reads wait for room, go out in the order asked as answers come, the window
follows the answers and the losses, and the waits follow the measured round trips."""

from __future__ import annotations

import math

import pytest

from commander.dialect import Codec, mavlink
from commander.dialect.constants import ACCEPTED, GCS_COMPONENT_ID, GCS_SYSTEM_ID
from commander.link.events import CommandFinished
from commander.link.pacing import INITIAL_WINDOW, MIN_WINDOW, RTO_MAX, Pacer
from commander.link.protocol import CommandFailed, CommandTimeout, Station, VehicleLink
from commander.link.transport import mav_factory

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
N = 100


def station(n: int = N, **kw) -> Station:
    st = Station(mav_factory(), **kw)
    for s in range(1, n + 1):
        st.link(s)
    return st


def sent(st: Station, now: float = 0.0) -> list[tuple[str, int]]:
    """What the station sends now, as (message type, vehicle id), heartbeats left out."""
    return [(m.get_type(), vid) for m, vid in st.messages_to_send(now)
            if m.get_type() != "HEARTBEAT"]


def next_deadline(st: Station) -> float:
    """When the next command is retried or given up, or a read given up [s]."""
    return min([pc.deadline for lk in st.links.values() for pc in lk._pending.values()]
               + [r.deadline for lk in st.links.values() for r in lk._param_reads.values()],
               default=math.inf)


def from_vehicle(sysid: int, build) -> mavlink.MAVLink_message:
    tx, rx = Codec(sysid, 1), Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    (msg,) = rx.decode(tx.encode(build(tx.mav)))
    return msg


def hear(st: Station, t: float) -> None:
    """A heartbeat from every vehicle at ``t``: alive, whatever it answers."""
    for s in st.links:
        st.receive(from_vehicle(s, lambda mav: mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
            mavlink.MAV_STATE_STANDBY)), t)


def ack(sysid: int, command: int = ARM, result: int = ACCEPTED):
    return from_vehicle(sysid, lambda mav: mav.command_ack_encode(
        command, result, 0, 0, GCS_SYSTEM_ID, GCS_COMPONENT_ID))


def param_value(sysid: int, name: str, value: float = 1.0):
    return from_vehicle(sysid, lambda mav: mav.param_value_encode(
        name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32, 1, 0))


def test_a_fleets_commands_go_out_a_window_at_a_time_in_the_order_asked():
    st = station()
    pcs = [st.links[s].arm(0.0) for s in range(1, N + 1)]
    first = sent(st)
    assert first == [("COMMAND_LONG", s) for s in range(1, INITIAL_WINDOW + 1)]
    assert st.pacer.in_flight == INITIAL_WINDOW
    assert len(st.pacer.waiting) == N - INITIAL_WINDOW
    # Nothing waiting has a deadline: the timer does not fire for it.
    assert all(math.isinf(pc.deadline) for pc in pcs[INITIAL_WINDOW:])
    # One answer frees one place and grows the window by one (slow start): two go out,
    # on the links the pacer names for the driver to send at once.
    st.receive(ack(1), 0.01)
    assert pcs[0].done and pcs[0].error is None
    assert sorted(lk.sysid for lk in st.pacer.take_released()) == [33, 34]
    assert sent(st, 0.01) == [("COMMAND_LONG", 33), ("COMMAND_LONG", 34)]
    assert st.pacer.window == INITIAL_WINDOW + 1
    # Every vehicle answered in turn: all armed, the window doubled per round trip.
    t = 0.02
    answered = {1}
    while len(answered) < N:
        for s in [s for s in range(1, N + 1) if pcs[s - 1].attempts and s not in answered]:
            st.receive(ack(s), t)
            answered.add(s)
        sent(st, t)
        t += 0.01
    assert all(pc.done and pc.error is None for pc in pcs)
    assert st.pacer.in_flight == 0 and not st.pacer.waiting
    assert st.pacer.window > N / 2
    assert sum(lk.counters.command_retries for lk in st.links.values()) == 0


def test_an_answer_to_a_command_not_sent_yet_is_not_taken_for_it():
    st = station(n=INITIAL_WINDOW + 1)
    pcs = [lk.arm(0.0) for lk in st.links.values()]
    sent(st)
    late = pcs[-1]
    assert late.attempts == 0
    # An ACK of an older arm command of that vehicle (another station's, a stale one).
    st.receive(ack(INITIAL_WINDOW + 1), 0.01)
    assert not late.done


def test_round_trips_set_the_wait_and_a_slow_fleet_is_not_retried_early():
    st = station(n=1, command_timeout=0.5)
    lk = st.links[1]
    rtt = 3.0

    def one(t: float, msg_id: int):
        """A command answered ``rtt`` after its first send; its retries run as due."""
        pc = lk.set_message_interval(msg_id, 10.0, t)
        sent(st, t)
        while pc.deadline < t + rtt:
            st.handle_timer(pc.deadline)
            sent(st, pc.deadline)
        st.receive(ack(1, INTERVAL), t + rtt)
        assert pc.done and pc.error is None
        return pc

    t, tries = 0.0, []
    for k in range(6):
        tries.append(one(t, 30 + k).attempts)
        t += rtt + 0.1
    # The first commands are retried (their answers are no measure: Karn's rule), and
    # the backed-off wait grows until one is answered on its first try; from then on
    # the wait is the round trip with its spread, and nothing is retried.
    assert tries[0] > 1
    assert tries[-3:] == [1, 1, 1], tries
    assert st.pacer.srtt == pytest.approx(rtt)
    pc = lk.arm(t)
    sent(st, t)
    assert rtt < pc.deadline - t <= RTO_MAX
    st.handle_timer(t + rtt)
    assert pc.attempts == 1  # not retried while its answer is merely late


def test_losses_cut_the_window_once_per_round_and_never_below_the_minimum():
    st = station()
    for lk in st.links.values():
        lk.arm(0.0)
    sent(st)
    # The vehicles are heard (alive) but do not answer: the whole window times out
    # together, one cut, to half of what was in flight, and each vehicle's next first
    # wait is twice as long.
    hear(st, 0.1)
    st.handle_timer(0.5)
    sent(st, 0.5)
    assert st.pacer.cuts == 1
    assert st.pacer.window == INITIAL_WINDOW / 2
    assert st.links[1].backoff == 2.0
    assert st.pacer.rto(0.5) == pytest.approx(1.0)  # no round trip measured: backed off
    # A command's own retries keep their schedule (0.5, 1, 2, 2, 2 s: 7.5 s in all).
    assert st.links[1]._pending[ARM].deadline == pytest.approx(1.5)
    # Their retries, sent at the cut, time out too: a second cut, one for them all.
    hear(st, 0.6)
    t = next_deadline(st)
    st.handle_timer(t)
    sent(st, t)
    assert st.pacer.cuts == 2
    assert st.pacer.window == MIN_WINDOW * 2
    # Nobody ever answers: every command runs out of tries in turn, the window ends at
    # its minimum.
    while (t := next_deadline(st)) < math.inf:
        hear(st, t - 0.01)
        st.handle_timer(t)
        sent(st, t)
    assert st.pacer.max_in_flight == INITIAL_WINDOW
    assert st.pacer.window == MIN_WINDOW
    assert st.pacer.in_flight == 0 and not st.pacer.waiting
    assert sum(lk.counters.command_timeouts for lk in st.links.values()) == N
    assert st.links[1].counters.command_retries == 4


def test_a_vehicle_that_went_silent_does_not_slow_the_others():
    st = station(n=2)
    dead, alive = st.links[1], st.links[2]
    pc = dead.arm(0.0)
    sent(st)
    # Not heard after its command went out: its timeouts are no congestion; only its own
    # waits grow, and it is given up on at the usual 7.5 s.
    end = 0.0
    while (t := next_deadline(st)) < math.inf:
        st.handle_timer(t)
        sent(st, t)
        end = t
    assert isinstance(pc.error, CommandTimeout) and end == pytest.approx(7.5)
    assert st.pacer.cuts == 0 and st.pacer.window == INITIAL_WINDOW
    assert dead.backoff > 1.0 and alive.backoff == 1.0
    pc = alive.arm(8.0)
    sent(st, 8.0)
    assert pc.deadline == pytest.approx(8.5)


def test_landing_and_disarming_never_wait_for_the_window():
    st = station()
    for lk in st.links.values():
        lk.set_message_interval(32, 10.0, 0.0)
    sent(st)
    assert len(st.pacer.waiting) == N - INITIAL_WINDOW
    st.links[N].land(0.1)
    st.links[N - 1].disarm(0.1)
    st.links[N - 2].set_mode("HOLD", 0.1)
    st.links[N - 3].arm(0.1)  # arming is not urgent: it waits
    out = sent(st, 0.1)
    assert sorted(vid for _, vid in out) == [N - 2, N - 1, N]


def test_a_superseded_command_that_waited_is_never_sent():
    st = station(n=INITIAL_WINDOW + 1)
    last = st.links[INITIAL_WINDOW + 1]
    for lk in st.links.values():
        lk.set_message_interval(32, 10.0, 0.0)
    sent(st)
    old = last._pending[INTERVAL]
    new = last.set_message_interval(32, 5.0, 0.05)  # the same message: supersedes
    assert old.done and isinstance(old.error, CommandFailed)
    events = []
    while (ev := st.next_event()) is not None:
        events.append(ev)
    assert any(isinstance(e, CommandFinished) and e.sysid == last.sysid for e in events)
    st.receive(ack(1, INTERVAL), 0.1)
    out = sent(st, 0.1)
    assert out == [("COMMAND_LONG", last.sysid)]
    assert new.attempts == 1 and old.attempts == 0


def test_parameter_reads_hold_places_until_their_values_come_or_their_wait_ends():
    st = station(n=10, command_timeout=0.5)
    names = [f"P_{k}" for k in range(6)]
    for lk in st.links.values():
        lk.request_params(names, 0.0)
    out = sent(st)
    assert len(out) == INITIAL_WINDOW and {k for k, _ in out} == {"PARAM_REQUEST_READ"}
    # Asked again while being read: not sent twice.
    st.links[1].request_params(names, 0.01)
    assert sent(st, 0.01) == []
    assert st.links[1].params_reading(names)
    # A value frees its place and grows the window: the next two reads go out.
    st.receive(param_value(1, "P_0"), 0.02)
    assert st.links[1].telemetry.params["P_0"] == 1.0
    assert not st.links[1].params_reading(["P_0"])
    assert sent(st, 0.02) == [("PARAM_REQUEST_READ", 6)] * 2
    # Unanswered reads give up at their wait: their places go to the rest, one cut.
    st.handle_timer(0.5)
    assert st.pacer.cuts == 1
    assert len(sent(st, 0.5)) > 0
    while (t := next_deadline(st)) < math.inf:
        st.handle_timer(t)
        sent(st, t)
    assert not any(lk.params_reading() for lk in st.links.values())
    assert st.pacer.in_flight == 0
    # What was never answered is missing, to be asked again by the caller.
    assert st.links[2].missing_params(names) == names


def test_a_link_without_a_station_sends_at_once():
    lk = VehicleLink(1, mav_factory())
    for k in range(50):
        lk.set_message_interval(k, 1.0, 0.0)  # queued per kind by the link itself
        lk.request_message(k, 0.0)
    assert lk.pacer is None
    assert len(lk.messages_to_send()) == 2


def test_an_unpaced_station_sends_everything_at_once():
    st = station(command_window=None)
    assert st.pacer is None
    for lk in st.links.values():
        lk.arm(0.0)
    assert len(sent(st)) == N


def test_timeouts_are_reported_as_before():
    st = station(n=1, command_timeout=0.2, command_retries=1)
    pc = st.links[1].arm(0.0)
    sent(st)
    st.handle_timer(0.2)
    st.handle_timer(0.2 + 0.4)
    assert pc.done and isinstance(pc.error, CommandTimeout)
    assert st.pacer.in_flight == 0


def test_the_pacer_alone_grows_only_a_window_that_is_used():
    class Req:
        def __init__(self):
            self.done = self.slot = False
            self.attempts = 1
            self.t_last = 0.0

    p = Pacer(window=8)
    for _ in range(100):
        r = Req()
        assert p.take(None, r)
        p.finish(r, 0.001, answered=True)
    assert p.window == 8  # one in flight at a time: never more needed


def test_commands_go_before_the_parameter_reads_that_wait():
    st = station(n=20)
    for lk in st.links.values():
        lk.request_params([f"P_{k}" for k in range(6)], 0.0)  # 120 reads, 32 sent
    sent(st)
    for lk in st.links.values():
        lk.request_message(242, 0.01)  # HOME_POSITION, asked after the reads
    assert sent(st, 0.01) == []
    assert st.pacer.holding(low=False) and st.pacer.holding()
    # As places free, the commands take them first, whatever was asked before them.
    st.receive(param_value(1, "P_0"), 0.02)
    st.receive(param_value(1, "P_1"), 0.02)
    out = sent(st, 0.02)
    assert out and {kind for kind, _ in out} == {"COMMAND_LONG"}
