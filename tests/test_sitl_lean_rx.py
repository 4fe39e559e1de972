"""The emulator's lean lanes for setpoints and TIMESYNC (``Autopilot.take_lean``,
``setpoint_frame``, ``timesync_frame``; the TIMESYNC stream's frames by ``encode_fields``)
and its late-made setpoint (``Autopilot._sp_due``) leave exactly the state the
per-message path leaves.

Two fleets in lockstep (no sockets, no clock) take the same datagrams at the same times,
one with the lane and one without; after every datagram and every tick the whole state of
every autopilot (every attribute, the codec's counters and sequence, the random streams),
the physics and every byte sent must be equal. The script holds every case the full path
treats specially: the commander's vectorised setpoints, setpoints with a yaw, position
setpoints in every frame PX4 follows, setpoints for another vehicle or component, in a
frame PX4 ignores, trimmed by MAVLink 2, two in one datagram, with a bad CRC or cut short,
signed ones for a vehicle with a key, and the commands that arm a vehicle and make it fly
offboard in between; the ground station's TIMESYNC requests, its answers to the vehicles'
own requests (and answers to requests never made, twice, trimmed), as they came.
"""

from __future__ import annotations

import enum
import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest

import sitl.fleet as fleet_module
from commander.dialect.codec import Codec, encode_fields, mavlink, setpoint_frame, timesync_frame
from commander.dialect.constants import TM_ACCEL, TM_POS, TM_VEL, TM_YAW, TM_YAW_RATE
from commander.dialect.signing import PX4_UNSIGNED_ALLOWED, Signing
from sitl.autopilot import Autopilot, OffboardTarget
from sitl.fleet import Fleet, FleetConfig

KEY = bytes(range(32))
VEL = TM_POS | TM_ACCEL | TM_YAW | TM_YAW_RATE
VEL_YAW = TM_POS | TM_ACCEL | TM_YAW_RATE
POS = TM_VEL | TM_ACCEL | TM_YAW_RATE
LOCAL, OFFSET = mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED
BODY, BODY_OFFSET = mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED


def same(a, b, path: str = "") -> None:
    """``a == b`` all the way down, NaN equal to NaN; names the first difference."""
    if isinstance(a, enum.Enum):
        assert a is b, f"{path}: {a!r} != {b!r}"
    elif isinstance(a, np.random.Generator):
        assert a.bit_generator.state == b.bit_generator.state, path
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, float):
        assert type(a) is type(b) and (a == b or (math.isnan(a) and math.isnan(b))), \
            f"{path}: {a!r} != {b!r}"
    elif isinstance(a, tuple | list):
        assert type(a) is type(b) and len(a) == len(b), f"{path}: {a!r} != {b!r}"
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            same(x, y, f"{path}[{k}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            same(a[k], b[k], f"{path}[{k!r}]")
    elif callable(a) and hasattr(a, "__self__"):
        assert a.__func__ is b.__func__, path  # a bound method: of its own object
    elif hasattr(a, "__dict__") and not isinstance(a, type):
        assert type(a) is type(b), path
        same(vars(a), vars(b), f"{path}.")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def autopilot_state(ap: Autopilot) -> dict:
    d = {k: v for k, v in vars(ap).items()
         if k not in ("codec", "_mav", "signing", "config", "_builders", "_handlers",
                      "lean_tx")}
    st = ap.codec.stats
    d["codec"] = (vars(st), ap._mav.seq, [(m.get_type(), r) for m, r in ap.codec.rejected])
    d["signing"] = (ap.signing.key, ap.signing.rejected_total())
    return d


def same_fleets(a: Fleet, b: Fleet, where: str) -> None:
    for i, (x, y) in enumerate(zip(a.autopilots, b.autopilots, strict=True)):
        same(autopilot_state(x), autopilot_state(y), f"{where}: vehicle {i}")
    same(vars(a.state), vars(b.state), f"{where}: physics")
    assert a.outbox == b.outbox, where
    assert a.dropped == b.dropped, where


class Ground:
    """The commander's encoders (255/190): one unsigned, one signing with KEY."""

    def __init__(self):
        self.plain = Codec(255, 190)
        ticks = itertools.count()
        self.signed = Codec(255, 190, signing=Signing(
            KEY, lambda: 1.8e9 + next(ticks) * 1e-3, allow_unsigned=PX4_UNSIGNED_ALLOWED))

    def sp(self, target: int, mask: int = VEL, frame: int = LOCAL, pos=(0.0, 0.0, 0.0),
           vel=(0.0, 0.0, 0.0), yaw: float = 0.0, yaw_rate: float = 0.0, component: int = 1,
           signed: bool = False) -> bytes:
        c = self.signed if signed else self.plain
        return c.encode(c.mav.set_position_target_local_ned_encode(
            1234, target, component, frame, mask, *pos, *vel, 0.0, 0.0, 0.0, yaw, yaw_rate))

    def commander_sps(self, targets: list[int], v: np.ndarray) -> list[bytes]:
        """The bytes the commander's flush sends (``Codec.encode_setpoints``)."""
        n = len(targets)
        buf = self.plain.encode_setpoints(
            np.full(n, 99, np.uint32), np.array(targets, np.uint8), np.ones(n, np.uint8),
            np.full(n, VEL, np.uint16), v, np.zeros(n))
        size = len(buf) // n
        return [buf[k * size:(k + 1) * size] for k in range(n)]

    def msg(self, build: Callable, signed: bool = False) -> bytes:
        c = self.signed if signed else self.plain
        return c.encode(build(c.mav))


def script(g: Ground, sysids: list[int], rng: np.random.Generator, k: int,
           keyed: set[int]) -> list[tuple[int, bytes]]:
    """(vehicle index, datagram) of round ``k``: the setpoint traffic of a flight and its
    special cases."""
    n = len(sysids)
    out: list[tuple[int, bytes]] = []
    v = rng.normal(0.0, 1.0, (n, 3))
    v[:, 2] = -0.6 if k < 30 else v[:, 2] * 0.2
    for i, data in enumerate(g.commander_sps(sysids, v)):
        out.append((i, data))
    for i, s in enumerate(sysids):
        signed = i in keyed
        if k % 10 == 0:
            out.append((i, g.msg(lambda m, s=s: m.heartbeat_encode(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4), signed)))
        if k % 10 == 3:
            out.append((i, g.msg(lambda m, s=s: m.timesync_encode(0, 10**9 + k), signed)))
        if k >= 45 and k % 10 == 5:  # arm (refused before the vehicle is ready), OFFBOARD
            out.append((i, g.msg(lambda m, s=s: m.command_long_encode(
                s, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), signed)))
            out.append((i, g.sp(s, vel=(0.0, 0.0, -0.6), signed=signed)))
            out.append((i, g.msg(lambda m, s=s: m.command_long_encode(
                s, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0), signed)))
        if signed:
            out.append((i, g.sp(s, vel=tuple(v[i]), signed=True)))
        r = float(rng.normal())
        cases = [
            g.sp(s, VEL_YAW, vel=(0.3, -0.2, -0.5), yaw=r),
            g.sp(s, POS, LOCAL, pos=(r, 2.0, -3.0)),
            g.sp(s, POS, OFFSET, pos=(1.0, r, -0.5)),
            g.sp(s, VEL, BODY, vel=(0.5, r, -0.4)),
            g.sp(s, POS, BODY_OFFSET, pos=(r, 0.5, -0.2)),
            g.sp(s, TM_POS | TM_ACCEL | TM_YAW, vel=(0.1, 0.1, -0.7), yaw_rate=r),
            g.sp(s, POS | VEL, pos=(math.nan, 1.0, math.inf), vel=(math.nan, 0.0, 0.0)),
            g.sp(0, vel=(r, 0.0, -0.5)),  # broadcast
            g.sp(s % 250 + 1, vel=(9.0, 9.0, 9.0)),  # another vehicle's
            g.sp(s, vel=(9.0, 9.0, 9.0), component=42),  # another component's
            g.sp(s, vel=(r, r, -0.5), component=0),
            g.sp(s, frame=mavlink.MAV_FRAME_GLOBAL_INT, vel=(1.0, 1.0, 1.0)),  # foreign
            g.sp(0, frame=0, component=0, vel=(1.0, 1.0, 1.0)),  # trimmed to 50 bytes
            g.sp(s, vel=(0.0, 0.0, 0.0)),
        ]
        data = cases[(k + i) % len(cases)]
        if k % 7 == 2:
            bad = bytearray(data)
            bad[-1] ^= 0x5A  # bad CRC
            data = bytes(bad)
        elif k % 7 == 4:
            data = data + g.sp(s, vel=(r, 0.0, -0.5))  # two frames in one datagram
        elif k % 7 == 6:
            data = data[:-3]  # cut short
        elif k % 11 == 8:
            data = data + b"\x00"  # a stray byte after the frame
        out.append((i, data))
    return out


def timesync_answers(g: Ground, outbox: list, k: int) -> list[tuple[int, bytes]]:
    """The ground station's answers to the vehicles' TIMESYNC requests of the last tick
    (signed for a vehicle that signs), some twice, some to a request never made, some
    left out."""
    out = []
    for i, data, _ in outbox:
        if data[7] != mavlink.MAVLINK_MSG_ID_TIMESYNC:
            continue
        signed = bool(data[2] & mavlink.MAVLINK_IFLAG_SIGNED)
        payload = data[10:10 + data[1]].ljust(16, b"\0")
        if any(payload[:8]):
            continue  # an answer of the vehicle's
        ts1 = int.from_bytes(payload[8:16], "little", signed=True)
        if (k + i) % 9 == 0:
            continue
        tc1 = 5_000_000 + k if (k + i) % 4 else 1  # 1: a payload trimmed to 9 bytes
        answer = g.msg(lambda m, tc1=tc1, ts1=ts1: m.timesync_encode(tc1, ts1), signed)
        out.append((i, answer))
        if (k + i) % 5 == 0:
            out.append((i, answer))
        if (k + i) % 7 == 0:
            out.append((i, g.msg(lambda m, ts1=ts1: m.timesync_encode(3, ts1 + 1), signed)))
    return out


def _fleet(count: int, lean: bool, keyed: set[int]) -> Fleet:
    fleet = Fleet(FleetConfig(count=count, networks=2, rate=10.0, seed=7,
                              ready_after=4.0))
    fleet.lean_rx = lean
    for ap in fleet.autopilots:
        ap.lean_tx = lean
    for i in keyed:
        fleet.autopilots[i].signing.set_key(KEY)
    return fleet


def _counting_clock(monkeypatch) -> None:
    ticks = itertools.count()

    class FakeTime:
        time = staticmethod(lambda: 1.8e9 + next(ticks) * 1e-3)
        process_time = staticmethod(lambda: 0.0)
        perf_counter = staticmethod(lambda: 0.0)

    monkeypatch.setattr(fleet_module, "time", FakeTime)


@pytest.mark.parametrize("keyed", [set(), {1}])
def test_two_fleets_with_and_without_the_lane_hold_the_same_state(monkeypatch, keyed):
    count = 6  # two networks of three: system ids 1..3 twice
    _counting_clock(monkeypatch)  # each fleet signs on a clock of its own, alike
    normal = _fleet(count, False, keyed)
    _counting_clock(monkeypatch)
    lean = _fleet(count, True, keyed)
    sysids = [ap.sysid for ap in normal.autopilots]
    g_normal, g_lean = Ground(), Ground()
    rng_normal, rng_lean = np.random.default_rng(1), np.random.default_rng(1)
    taken = 0
    answers: list[tuple[int, bytes]] = []
    for k in range(110):  # 11 s: ready, armed, offboard, flying
        a = answers + script(g_normal, sysids, rng_normal, k, keyed)
        b = answers + script(g_lean, sysids, rng_lean, k, keyed)
        assert a == b
        for (i, data), _ in zip(a, b, strict=True):
            taken += (setpoint_frame(data) is not None or timesync_frame(data) is not None) \
                and i not in keyed
            normal.receive(i, data)
            lean.receive(i, data)
            same_fleets(normal, lean, f"round {k}, vehicle {i}, {data[:12].hex()}")
        normal.tick(0.1)
        lean.tick(0.1)
        same_fleets(normal, lean, f"tick {k}")
        answers = timesync_answers(g_normal, normal.outbox, k)
        assert answers == timesync_answers(g_lean, lean.outbox, k)
        normal.outbox.clear()
        lean.outbox.clear()
    flying = [ap for ap in lean.autopilots if ap.mode.name == "OFFBOARD" and not ap.landed]
    assert len(flying) == count  # the keyed vehicle flies by its signed traffic
    assert taken > 110 * count  # the lane took most of the setpoints
    st = lean.autopilots[0].codec.stats
    assert st.rx_bad > 0 and st.rx_truncated > 0 and lean.autopilots[0].counters["foreign"] > 0
    assert all(isinstance(ap._offboard_sp, OffboardTarget) for ap in lean.autopilots)
    assert all(ap.counters["timesync_answers"] > 50 for ap in lean.autopilots), \
        [(ap.counters, ap.signing.rejected_total()) for ap in lean.autopilots]


def test_the_lane_takes_only_one_whole_unsigned_setpoint():
    g = Ground()
    one = g.sp(3, vel=(1.0, 2.0, 3.0))
    assert setpoint_frame(one)[:3] == (255, 190, 0)
    assert setpoint_frame(one)[3][4:7] == (1.0, 2.0, 3.0)
    trimmed = g.sp(0, frame=0, component=0)
    assert len(trimmed) < len(one) and setpoint_frame(trimmed)[3][-3:] == (0, 0, 0)
    bad = bytearray(one)
    bad[20] ^= 1
    for data in (one + one, one[:-1], bytes(bad), g.sp(3, signed=True),
                 g.msg(lambda m: m.heartbeat_encode(6, 8, 0, 0, 4))):
        assert setpoint_frame(data) is None
    ts = g.msg(lambda m: m.timesync_encode(0, 123))
    assert timesync_frame(ts)[3] == (0, 123) and len(ts) < 12 + 16  # trimmed
    for data in (ts + ts, ts[:-1], one, g.msg(lambda m: m.timesync_encode(0, 5), True)):
        assert timesync_frame(data) is None


def test_encode_fields_is_encode_byte_for_byte():
    a, b = Codec(7, 1), Codec(7, 1)
    for ts1 in (0, 1, 123456789, 2**40 + 5, -7, 2**63 - 1):
        for tc1 in (0, 1, -1, 2**62):
            assert encode_fields(b, mavlink.MAVLINK_MSG_ID_TIMESYNC, (tc1, ts1)) == \
                a.encode(a.mav.timesync_encode(tc1, ts1))
    assert vars(a.stats) == vars(b.stats) and a.mav.seq == b.mav.seq
    assert encode_fields(b, mavlink.MAVLINK_MSG_ID_TIMESYNC, (0, 2**64)) is None
    assert encode_fields(b, mavlink.MAVLINK_MSG_ID_STATUSTEXT, (1, b"x")) is None
    signed = Codec(7, 1, signing=Signing(KEY, lambda: 1.8e9))
    assert encode_fields(signed, mavlink.MAVLINK_MSG_ID_TIMESYNC, (0, 1)) is None
    assert signed.mav.seq == 0 and signed.stats.tx_messages == 0


def test_a_setpoint_made_late_is_the_one_made_on_arrival():
    """``setpoint()`` asked for only before each update (as the fleet's tick does) gives
    what making it at every setpoint's arrival gave, and the same flight follows."""
    fleets = [_fleet(2, True, set()) for _ in range(2)]
    eager, late = (f.autopilots[0] for f in fleets)
    g = [Ground(), Ground()]
    rng = [np.random.default_rng(5), np.random.default_rng(5)]
    for k in range(100):
        for j, (fleet, ap) in enumerate(zip(fleets, (eager, late), strict=True)):
            for i, data in script(g[j], [1, 1], rng[j], k, set()):
                if i == 0:
                    fleet.receive(0, data)
                    if ap is eager:
                        ap.setpoint()  # made at once, on the datagram's time
                        assert ap._sp_due is None
        for ap in (eager, late):
            ap.now += 0.03  # the setpoint is asked for later than the datagrams came
        same(vars(eager.setpoint()), vars(late.setpoint()), f"round {k}")
        for fleet in fleets:
            fleet.tick(0.1)
        same(autopilot_state(eager), autopilot_state(late), f"tick {k}")
    assert eager.mode.name == "OFFBOARD" and not eager.landed
