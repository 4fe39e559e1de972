"""The receive path's lean lane for LOCAL_POSITION_NED (``Codec.position_frame``,
``Station.take_position``): it leaves exactly the state that decoding the datagram into a
message and ``Station.receive`` leave, on every case the full path treats specially.

Two transports take the same datagrams at the same commander times, one with the lane
and one without; after every datagram their whole state must be equal: every link's
counters, telemetry, clock, sequence, route and staleness, the fleet view's arrays, the
events, the codec's counters, the routes and what the tap saw.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from commander.dialect.codec import Codec, mavlink
from commander.dialect.constants import GCS_SYSTEM_ID
from commander.link import transport as tp
from commander.link.protocol import Station
from commander.link.transport import Transport, mav_factory
from commander.link.urls import parse

HB = (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 157, 393216,
      mavlink.MAV_STATE_ACTIVE)


class Fleet:
    """Vehicles' encoders: (network, sysid) -> Codec, each with its own sequence."""

    def __init__(self):
        self.codecs: dict[tuple[int, int, int], Codec] = {}

    def frame(self, net: int, sysid: int, build, compid: int = 1, skip: int = 0) -> bytes:
        c = self.codecs.setdefault((net, sysid, compid), Codec(sysid, compid))
        c.mav.seq = (c.mav.seq + skip) & 0xFF  # frames lost on the way
        return c.encode(build(c.mav))

    def position(self, net, sysid, boot, x=1.0, y=2.0, z=-3.0, vx=0.5, vy=0.0, vz=0.0,
                 **kw) -> bytes:
        return self.frame(net, sysid, lambda m: m.local_position_ned_encode(
            boot, x, y, z, vx, vy, vz), **kw)

    def heartbeat(self, net, sysid, **kw) -> bytes:
        return self.frame(net, sysid, lambda m: m.heartbeat_encode(*HB), **kw)


def script() -> list[tuple[float, int, tuple, bytes]]:
    """(commander time, network, source address, datagram): two networks with the same
    system ids, and every case the full path treats on its own."""
    f = Fleet()
    a1, a2, b1 = ("10.0.0.1", 14540), ("10.0.0.2", 14541), ("10.0.1.1", 14540)
    out = []
    t = 10.0

    def add(dt, net, src, data):
        nonlocal t
        t += dt
        out.append((t, net, src, data))

    add(0.0, 0, a1, f.position(0, 1, 5000))  # not heard yet: the full path
    add(0.01, 0, a1, f.heartbeat(0, 1))
    add(0.01, 1, b1, f.position(1, 1, 7000))  # the same system id on network 1
    add(0.01, 0, a2, f.heartbeat(0, 2))
    for k in range(1, 60):  # past the clock's warm-up: MAX_LEAD applies
        add(0.02, 0, a1, f.position(0, 1, 5000 + 20 * k, x=1.0 + 0.01 * k))
        add(0.0, 1, b1, f.position(1, 1, 7000 + 20 * k, y=-0.01 * k, vz=0.1))
        add(0.001, 0, a2, f.position(0, 2, 9000 + 20 * k, z=-1.0 - 0.02 * k))
    boot = 5000 + 20 * 59
    # All zero after time_boot_ms: MAVLink 2 trims the payload to 4 bytes.
    add(0.02, 0, a1, f.position(0, 1, boot + 20, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0,
                                vz=0.0))
    add(0.02, 0, a1, f.position(0, 1, boot + 40, skip=3))  # three frames lost
    add(0.02, 0, a1, f.position(0, 1, boot + 10))  # reordered: late
    add(0.02, 0, a1, f.position(0, 1, boot + 60, x=math.nan))  # not finite
    add(0.02, 0, a1, f.position(0, 1, boot + 80, vz=math.inf))
    add(0.02, 0, a1, f.position(0, 1, boot + 60_000))  # far ahead of its clock
    add(0.02, 0, a2, f.position(0, 1, boot + 100))  # vehicle 1 claimed from elsewhere
    add(0.02, 0, a1, f.position(0, 1, boot + 120, skip=300))  # the sequence wraps
    add(0.02, 0, a1, f.position(0, 1, boot + 140, compid=191))  # another component
    add(0.02, 0, a1, f.position(0, GCS_SYSTEM_ID, boot + 160))  # another ground station
    add(0.02, 0, a1, f.position(0, 7, boot + 160))  # not one of ours
    bad = bytearray(f.position(0, 1, boot + 180))
    bad[-1] ^= 0xFF
    add(0.02, 0, a1, bytes(bad))  # bad CRC
    add(0.02, 0, a1, f.position(0, 1, boot + 200)[:-3])  # truncated
    two = f.position(0, 1, boot + 220) + f.position(0, 1, boot + 240)
    add(0.02, 0, a1, two)  # two frames in one datagram: the full path
    # A restart: much older samples, consistent, with a heartbeat in between.
    add(0.02, 0, a1, f.position(0, 1, 100))
    add(0.02, 0, a1, f.heartbeat(0, 1))
    add(0.02, 0, a1, f.position(0, 1, 160))
    add(0.02, 0, a1, f.position(0, 1, 200))
    # Vehicle 2 falls silent past the stale timeout, then speaks again.
    add(0.02, 0, a1, f.position(0, 1, 240))
    add(2.5, 0, a1, f.position(0, 1, 2740))
    add(0.02, 0, a2, f.position(0, 2, 9000 + 20 * 59 + 2600))
    add(0.02, 0, a2, f.position(0, 2, 9000 + 20 * 59 + 2620))
    return out


def snapshot(tr: Transport, conns: dict) -> dict:
    st = tr.station
    links = {}
    for vid, lk in st.links.items():
        tel = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
               for k, v in vars(lk.telemetry).items() if k != "statustext"}
        links[vid] = dict(counters=dataclasses.asdict(lk.counters), telemetry=tel,
                          clock=(dict(lk.clock.newest), lk.clock.offset, lk.clock.t_first,
                                 lk.clock._rewind),
                          seq=lk._rx_seq, heard=lk.t_heard, stale=lk.stale, source=lk.source,
                          others=dict(lk.other_sources), out=len(lk._out),
                          ts=(lk.timesync.offset, lk.timesync.rtt))
    v = st.view
    view = {k: getattr(v, k).tolist() for k in ("position", "velocity", "t_position",
                                                 "boot_position", "clock_offset", "rtt")}
    return dict(links=links, view=view, unknown=dict(st.unknown_systems),
                stale_check=st._stale_check,
                codecs={n: dataclasses.asdict(c.codec.stats) for n, c in conns.items()},
                conn_stats={n: dataclasses.asdict(c.stats) for n, c in conns.items()},
                routes={vid: (conns_index(conns, r[0]), r[1]) for vid, r in tr.routes.items()})


def conns_index(conns: dict, conn) -> int:
    return next(n for n, c in conns.items() if c is conn)


class Loop:
    def __init__(self):
        self.t = 0.0

    def time(self) -> float:
        return self.t

    def call_at(self, when, callback):
        return _Handle()


class _Handle:
    def cancel(self) -> None:
        pass


def station_pair(lean: bool):
    now = [0.0]
    station = Station(mav_factory(), stale_timeout=1.0, timesync_interval=None)
    station.expect([1, 2, 257])
    taps: list = []
    tr = Transport([], station, clock=lambda: now[0], loop=Loop(),
                   tap=lambda d, frame: taps.append((d, bytes(frame))))
    tr.lean_rx = lean
    tr._open = True
    conns = {n: tp._UdpConn(tr, parse(f"udpin://0.0.0.0:{14550 + n}")[0], n)
             for n in (0, 1)}
    return tr, conns, now, taps


def test_lean_lane_leaves_the_state_receive_leaves():
    lean, plain = station_pair(True), station_pair(False)
    used = 0
    events: list = []
    take = Station.take_position

    def counting(self, *a, **kw):
        nonlocal used
        got = take(self, *a, **kw)
        used += got is not None
        return got

    Station.take_position = counting
    try:
        for t, net, src, data in script():
            for tr, conns, now, _ in (lean, plain):
                if t - now[0] > 1.0:  # the station's staleness check ran in between
                    now[0] = t - 0.5
                    tr.station.handle_timer(now[0])
                now[0] = t
                conns[net].received(data, src)
            # repr: NaN equals NaN, and the order of every mapping counts
            assert repr(snapshot(*lean[:2])) == repr(snapshot(*plain[:2])), (t, data)
            got = lean[0].take_events()
            assert repr(got) == repr(plain[0].take_events()), (t, data)
            events += got
            assert lean[3] == plain[3]
    finally:
        Station.take_position = take
    # The lane took most of it, and every case above happened.
    assert used > 100
    c1 = lean[0].station.links[1].counters
    assert c1.rx_non_finite == 2 and c1.rx_out_of_order >= 1 and c1.rx_ahead == 1
    assert c1.rx_lost >= 3 + 300 % 256 and c1.rx_second_source == 1
    assert lean[1][0].codec.stats.rx_bad >= 1 and lean[1][0].codec.stats.rx_truncated == 1
    assert lean[0].station.unknown_systems == {7: 1}
    assert lean[0].station.links[257].telemetry.velocity.tolist() == [0.5, 0.0,
                                                                       pytest.approx(0.1)]
    kinds = {type(e).__name__ for e in events}
    assert {"VehicleRebooted", "VehicleStale", "VehicleReturned", "SecondSource"} <= kinds


def test_position_frame_reads_only_a_single_unsigned_position():
    c = Codec(3, 1)
    lpn = c.encode(c.mav.local_position_ned_encode(5000, 1.0, 2.0, -2.0, 0.5, 0.0, 0.0))
    rx = Codec(GCS_SYSTEM_ID, 190)
    assert rx.position_frame(lpn) == (3, 1, 0, (5000, 1.0, 2.0, -2.0, 0.5, 0.0, 0.0))
    assert rx.stats.rx_datagrams == 0  # counted only when taken (count_position)
    hb = c.encode(c.mav.heartbeat_encode(*HB))
    assert rx.position_frame(hb) is None
    assert rx.position_frame(lpn + lpn) is None
    assert rx.position_frame(lpn[:-1]) is None
    assert rx.position_frame(lpn[:-1] + bytes([lpn[-1] ^ 1])) is None
    assert Codec(GCS_SYSTEM_ID, 190, stream=True).position_frame(lpn) is None


def test_setpoint_frames_are_the_bytes_the_message_encoder_makes():
    from commander.dialect.codec import SETPOINT_FRAME, setpoint_crcs

    rng = np.random.default_rng(3)
    n = 300
    time_ms = rng.integers(0, 2**32, n, dtype=np.uint64)
    target = rng.integers(1, 255, n)
    compid = rng.integers(0, 256, n)
    yaw = np.where(rng.random(n) < 0.5, rng.normal(0, 3, n), 0.0)
    mask = np.where(yaw != 0.0, 2503, 3527)
    v = rng.normal(0, 3, (n, 3))
    v[:5] = 0.0  # payloads ending in zeros except the frame byte
    v[5] = (-0.0, 1e-40, 3.4e38)
    lean, ref = Codec(GCS_SYSTEM_ID, 190), Codec(GCS_SYSTEM_ID, 190)
    lean.mav.seq = ref.mav.seq = 200  # the sequence wraps in the batch
    buf = lean.encode_setpoints(time_ms, target, compid, mask, v, yaw)
    want = b"".join(ref.encode(ref.mav.set_position_target_local_ned_encode(
        int(time_ms[i]), int(target[i]), int(compid[i]), mavlink.MAV_FRAME_LOCAL_NED,
        int(mask[i]), 0, 0, 0, *map(float, v[i]), 0, 0, 0, float(yaw[i]), 0))
        for i in range(n))
    assert buf == want
    assert lean.mav.seq == ref.mav.seq and lean.stats == ref.stats
    # The vectorised CRC is the C CRC on arbitrary bytes too.
    raw = rng.integers(0, 256, (200, SETPOINT_FRAME.itemsize), dtype=np.uint8)
    crcs = setpoint_crcs(raw.view(SETPOINT_FRAME).ravel())
    extra = bytes((mavlink.MAVLink_set_position_target_local_ned_message.crc_extra,))
    assert crcs.tolist() == [mavlink.mcrf4xx(extra, mavlink.mcrf4xx(bytes(r[1:-2])))
                             for r in raw]


def test_flush_sends_what_the_message_path_sends():
    sent = {}
    for lean in (True, False):
        tr, conns, now, taps = station_pair(lean)
        tr.lean_tx = lean
        out = sent[lean] = []
        for c in conns.values():
            c.send = lambda data, addr, c=c, out=out: out.append((c.network, addr, data))
        f = Fleet()
        addrs = {1: ("10.0.0.1", 1), 2: ("10.0.0.2", 2), 257: ("10.0.1.1", 1)}
        for vid, src in addrs.items():
            conns[vid // 256].received(f.heartbeat(vid // 256, vid % 256), src)
        tr._encoder.mav.seq = 250
        for k in range(4):
            now[0] = 1.0 + 0.05 * k
            for vid in addrs:
                yaw = 0.3 * vid if k % 2 else math.nan
                tr.station.links[vid].set_velocity((0.1 * k, -0.2, 0.05 * vid), now[0], yaw)
            if k == 2:  # a command due in the same flush as the setpoints
                tr.station.links[2].arm(now[0])
            tr.flush()
        now[0] = 1.25  # a setpoint repeated by the timer
        tr.station.handle_timer(now[0])
        tr.flush()
        # The tap saw every frame sent, in order (and the first heartbeat, to no peer).
        assert [d for way, d in taps if way == "tx"][1:] == [d for _, _, d in out]
    decode = Codec(1, 1)

    def frames(rows):
        return [(net, addr, m.get_type(), m.get_seq(), bytes(m.get_msgbuf())[10:-2])
                for net, addr, data in rows for m in decode.decode(data)]

    lean, plain = frames(sent[True]), frames(sent[False])
    # The same messages to the same vehicles; a flush sends its other messages before its
    # setpoints, so where a command is due with them the sequence numbers are dealt in
    # another order, each once and in the order sent, as before.
    assert sorted(f[:3] + f[4:] for f in lean) == sorted(f[:3] + f[4:] for f in plain)
    for got in (lean, plain):  # (the first heartbeat, seq 250, had no peer to go to)
        assert [f[3] for f in got] == [(251 + k) % 256 for k in range(len(got))]
    kinds = [f[2] for f in lean]
    assert kinds.count("SET_POSITION_TARGET_LOCAL_NED") == 15 and "COMMAND_LONG" in kinds
