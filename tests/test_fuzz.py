"""Property tests over everything that takes outside input: no exception escapes.

The commander's receive path (datagram -> codec -> station) and the emulator's take
random bytes and mutated valid frames; the mission loader takes random YAML trees and
mutated valid missions; the faults loader random specs. Each must answer with a result
or its own error (with a field path), and count what it dropped. ``benchmarks/fuzz.py``
runs the receive paths over a million datagrams each.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from commander.dialect import Codec
from commander.dialect.codec import mavlink as mav
from commander.dialect.constants import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from commander.link.protocol import Station
from commander.link.transport import mav_factory
from commander.mission import Mission, MissionError, parse_mission
from sitl.faults import FaultSpecError, VehicleFaults, parse_faults
from sitl.fleet import Fleet, FleetConfig

MISSION = Path(__file__).parent / "missions" / "quick_3.yaml"

FAST = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])

floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
u32 = st.integers(0, 2**32 - 1)


@st.composite
def telemetry_frame(draw) -> bytes:
    """A valid-CRC frame from a vehicle (system id 1..3 or unknown) with any values."""
    c = Codec(draw(st.sampled_from([1, 2, 3, 77])), 1)
    m = c.mav
    build = draw(st.sampled_from([
        lambda: m.local_position_ned_encode(draw(u32), *(draw(floats) for _ in range(6))),
        lambda: m.attitude_encode(draw(u32), *(draw(floats) for _ in range(6))),
        lambda: m.global_position_int_encode(
            draw(u32), *(draw(st.integers(-2**31, 2**31 - 1)) for _ in range(4)), 0, 0, 0,
            draw(st.integers(0, 65535))),
        lambda: m.heartbeat_encode(draw(st.integers(0, 255)), draw(st.integers(0, 255)),
                                   draw(st.integers(0, 255)), draw(u32),
                                   draw(st.integers(0, 255))),
        lambda: m.home_position_encode(0, 0, 0, draw(floats), draw(floats), draw(floats),
                                       [1, 0, 0, 0], 0, 0, 0),
        lambda: m.statustext_encode(draw(st.integers(0, 255)), draw(st.binary(max_size=50)),
                                    draw(st.integers(0, 65535)), draw(st.integers(0, 255))),
        lambda: m.command_ack_encode(draw(st.integers(0, 65535)), draw(st.integers(0, 255)),
                                     0, 0, draw(st.integers(0, 255)), 190),
        lambda: m.sys_status_encode(draw(u32), draw(u32), draw(u32), 0,
                                    draw(st.integers(0, 65535)), -1,
                                    draw(st.integers(-128, 127)), 0, 0, 0, 0, 0, 0),
    ]))
    return c.encode(build())


@st.composite
def command_frame(draw) -> bytes:
    """A valid-CRC frame from a ground station to the vehicles, any parameters."""
    g = Codec(draw(st.sampled_from([GCS_SYSTEM_ID, 1, 200])), GCS_COMPONENT_ID)
    m = g.mav
    target = draw(st.integers(0, 3))
    build = draw(st.sampled_from([
        lambda: m.command_long_encode(target, 1, draw(st.integers(0, 65535)),
                                      draw(st.integers(0, 255)),
                                      *(draw(floats) for _ in range(7))),
        lambda: m.set_position_target_local_ned_encode(
            draw(u32), target, 1, draw(st.integers(0, 255)), draw(st.integers(0, 65535)),
            *(draw(floats) for _ in range(11))),
        lambda: m.param_set_encode(target, 1, draw(st.binary(max_size=16)), draw(floats),
                                   draw(st.integers(0, 255))),
        lambda: m.param_request_read_encode(target, 1, draw(st.binary(max_size=16)),
                                            draw(st.integers(-32768, 32767))),
        lambda: m.ping_encode(draw(st.integers(0, 2**64 - 1)), draw(u32), target, 0),
    ]))
    return g.encode(build())


def mutated(frames) -> st.SearchStrategy[bytes]:
    """Valid frames, truncated, bit-flipped, CRC broken, concatenated, or random bytes."""

    @st.composite
    def one(draw) -> bytes:
        f = draw(frames)
        how = draw(st.sampled_from(["valid", "cut", "flip", "crc", "two", "random"]))
        if how == "cut":
            return f[:draw(st.integers(1, len(f) - 1))]
        if how == "flip":
            i = draw(st.integers(0, len(f) - 1))
            return f[:i] + bytes([f[i] ^ (1 << draw(st.integers(0, 7)))]) + f[i + 1:]
        if how == "crc":
            return f[:-1] + bytes([f[-1] ^ 0xFF])
        if how == "two":
            return f + draw(frames)
        if how == "random":
            return draw(st.binary(min_size=1, max_size=300))
        return f

    return one()


# --- (a) the commander's receive path ------------------------------------------------------

@FAST
@given(st.lists(mutated(telemetry_frame()), min_size=1, max_size=30))
def test_commander_receive_path_counts_every_datagram_and_stays_finite(datagrams):
    codec = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    station = Station(mav_factory(), stale_timeout=1.0)
    view = station.expect([1, 2, 3])
    for k, data in enumerate(datagrams):
        now = 0.05 * k
        st0 = (codec.stats.rx_messages + codec.stats.rx_bad + codec.stats.rx_truncated
               + codec.stats.rx_unknown)
        for msg in codec.decode(data):
            station.receive(msg, now, ("127.0.0.1", 14540 + k % 2))
        station.handle_timer(now)
        station.messages_to_send(now)
        # Every datagram is decoded into something or counted as what was wrong with it.
        s = codec.stats
        assert s.rx_messages + s.rx_bad + s.rx_truncated + s.rx_unknown > st0
    while station.next_event() is not None:
        pass
    # What the fleet view holds is finite, or NaN for what was never heard.
    for a in (view.position, view.velocity):
        assert not np.isinf(a).any()
        heard = np.isfinite(view.t_position)
        assert np.isfinite(a[heard]).all()
    assert set(station.unknown_systems) <= {77}


@FAST
@given(boot=u32, x=floats)
def test_a_valid_crc_sample_with_absurd_values_moves_nothing_it_should_not(boot, x):
    codec, station = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID), Station(mav_factory())
    v = Codec(1, 1)
    good = v.encode(v.mav.local_position_ned_encode(10_000, 1.0, 2.0, -3.0, 0, 0, 0))
    for t, data in ((0.0, good), (3.0, v.encode(v.mav.local_position_ned_encode(
            12_000, 1.5, 2.0, -3.0, 0, 0, 0))), (3.05, v.encode(
            v.mav.local_position_ned_encode(boot, x, 0.0, 0.0, 0, 0, 0)))):
        for msg in codec.decode(data):
            station.receive(msg, t, ("127.0.0.1", 14540))
    p = station.links[1].telemetry.position
    assert np.isfinite(p).all()
    c = station.links[1].counters
    if not math.isfinite(x):
        assert c.rx_non_finite == 1 and p[0] == 1.5
    elif boot > 12_050 + 1000:
        assert c.rx_ahead == 1 and p[0] == 1.5  # too far ahead of the receive clock


# --- (b) the emulator's receive path -------------------------------------------------------

@FAST
@given(st.lists(mutated(command_frame()), min_size=1, max_size=30))
def test_emulator_receive_path_survives_and_counts(datagrams):
    fleet = Fleet(FleetConfig(count=2))
    for k, data in enumerate(datagrams):
        ap = fleet.autopilots[k % 2]
        s = ap.codec.stats
        before = s.rx_messages + s.rx_bad + s.rx_truncated + s.rx_unknown
        fleet.receive(k % 2, data, ("127.0.0.1", 14550))
        assert s.rx_messages + s.rx_bad + s.rx_truncated + s.rx_unknown > before
        fleet.tick(0.02)
    for _ in range(25):
        fleet.tick(0.02)
    assert np.isfinite(fleet.state.pos).all() and np.isfinite(fleet.state.vel).all()


# --- (c) the mission loader ----------------------------------------------------------------

VALID = yaml.safe_load(MISSION.read_text())

leaves = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                   st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
trees = st.recursive(leaves, lambda kids: st.one_of(
    st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=8), kids, max_size=4)),
    max_leaves=12)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


def _check_mission(data) -> None:
    try:
        m = parse_mission(data)
    except MissionError as e:
        assert e.problems and all(isinstance(p, str) and p for p in e.problems)
    else:
        assert isinstance(m, Mission)


@FAST
@given(trees)
def test_random_trees_give_a_mission_or_a_mission_error(tree):
    _check_mission(tree)


@FAST
@given(st.data())
def test_mutated_missions_give_a_mission_or_errors_naming_the_field(data):
    doc = copy.deepcopy(VALID)
    paths = [p for p in _paths(doc) if p]
    path = data.draw(st.sampled_from(paths))
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if data.draw(st.booleans()) and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = data.draw(trees)
    try:
        parse_mission(doc)
    except MissionError as e:
        assert e.problems
        # The problem names a field: the mutated section, or one that depends on it.
        assert any(":" in p or "." in p for p in e.problems), e.problems


# --- (d) the faults file -------------------------------------------------------------------

fault_items = st.dictionaries(
    st.sampled_from(["vehicles", "cut", "loss", "latency", "fail_at", "pilot", "lose_link",
                     "rc_present", "jitter", "typo"]),
    trees, max_size=4)


@FAST
@given(st.one_of(trees, st.lists(fault_items, max_size=4)), st.integers(1, 5))
def test_fault_specs_give_faults_or_a_fault_spec_error(spec, n):
    try:
        out = parse_faults(spec, n)
    except FaultSpecError as e:
        assert e.problems and all(isinstance(p, str) and p for p in e.problems)
    else:
        assert len(out) == n and all(isinstance(f, VehicleFaults) for f in out)


# --- (e) the codec's fast path: exactly pymavlink's frames and messages ----------------

def _random_fields(cls, rng: np.random.Generator) -> list:
    """Random values for every field of an array- and string-free message class."""
    ranges = {"int8_t": (-2**7, 2**7), "uint8_t": (0, 2**8), "int16_t": (-2**15, 2**15),
              "uint16_t": (0, 2**16), "int32_t": (-2**31, 2**31), "uint32_t": (0, 2**32),
              "int64_t": (-2**63, 2**63), "uint64_t": (0, 2**64)}
    out = []
    for t in cls.fieldtypes:
        if t in ("float", "double"):
            special = [math.nan, math.inf, -math.inf, 0.0, -0.0]
            v = float(np.float32(rng.normal(0, 1e3))) if rng.random() < 0.8 \
                else special[rng.integers(len(special))]
            out.append(v)
        else:
            lo, hi = ranges[t]
            # Zeros now and then: MAVLink 2 trims a payload's trailing zero bytes.
            out.append(0 if rng.random() < 0.3 else int(rng.integers(lo, hi, dtype=np.uint64
                                                                       if lo == 0 else
                                                                       np.int64)))
    return out


def _same_message(a, b) -> None:
    """Field for field, and header, buffer, payload, CRC, signed flag."""
    assert type(a) is type(b)
    da, db = dict(a.__dict__), dict(b.__dict__)
    ha, hb = da.pop("_header"), db.pop("_header")
    assert ha.__dict__ == hb.__dict__
    for k in set(da) | set(db):
        va, vb = da[k], db[k]
        if isinstance(va, float) and math.isnan(va):
            assert isinstance(vb, float) and math.isnan(vb), k
        else:
            assert va == vb and type(va) is type(vb), k


def test_fast_encode_and_decode_are_pymavlinks_for_every_fast_message_type(monkeypatch):
    from commander.dialect import codec as codec_module

    fast = dict(codec_module.FAST_TYPES)
    assert {mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
            mav.MAVLINK_MSG_ID_TIMESYNC, mav.MAVLINK_MSG_ID_COMMAND_LONG} <= set(fast)
    rng = np.random.default_rng(12)
    for _, spec in sorted(fast.items()):
        for _ in range(8):
            fields = _random_fields(spec.cls, rng)
            sysid = int(rng.integers(1, 256))
            seq = int(rng.integers(0, 256))
            # Encoded by the fast path and by pymavlink: the same bytes, the same message.
            enc_fast, enc_slow = Codec(sysid, 1), Codec(sysid, 1)
            enc_fast.mav.seq = enc_slow.mav.seq = seq
            m_fast, m_slow = spec.cls(*fields), spec.cls(*fields)
            frame = enc_fast.encode(m_fast)
            monkeypatch.setattr(codec_module, "FAST_TYPES", {})
            assert enc_slow.encode(m_slow) == frame, spec.cls.msgname
            assert enc_slow.mav.seq == enc_fast.mav.seq
            assert enc_slow.stats == enc_fast.stats
            _same_message(m_fast, m_slow)
            # Decoded by pymavlink and by the fast path: the same message objects.
            dec_slow = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
            (slow,) = dec_slow.decode(frame)
            monkeypatch.setattr(codec_module, "FAST_TYPES", fast)
            dec_fast = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
            assert dec_fast._decode_fast(frame) is not None  # it did take the fast path
            (quick,) = dec_fast.decode(frame)
            _same_message(quick, slow)
            assert quick.get_msgbuf() == frame
            assert dec_fast.stats == dec_slow.stats


def test_fast_decode_of_signed_and_several_frame_datagrams_is_pymavlinks(monkeypatch):
    import time as _time

    from commander.dialect import codec as codec_module
    from commander.dialect.signing import Signing

    fast = dict(codec_module.FAST_TYPES)
    key = bytes(range(1, 33))
    tx = Codec(3, 1, signing=Signing(key, _time.time))
    m = tx.mav
    frames = [tx.encode(m.local_position_ned_encode(10 * k, 1.0, 2.0, -3.0, 0, 0, 0.5))
              for k in range(3)] + [tx.encode(m.heartbeat_encode(2, 12, 1, 2, 3))]
    datagram = b"".join(frames)

    def run(types, signing):
        monkeypatch.setattr(codec_module, "FAST_TYPES", types)
        c = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID, signing=signing)
        return c, c.decode(datagram)

    for signing in (None, lambda: Signing(key, _time.time), lambda: Signing(bytes(32 * [7]),
                                                                             _time.time)):
        c_slow, slow = run({}, signing and signing())
        c_fast, quick = run(fast, signing and signing())
        assert len(quick) == len(slow) == (4 if signing is None or signing().key == key else 0)
        for a, b in zip(quick, slow, strict=True):
            _same_message(a, b)
        assert c_fast.stats == c_slow.stats
        assert [why for _, why in c_fast.rejected] == [why for _, why in c_slow.rejected]


@FAST
@given(st.lists(mutated(telemetry_frame()), min_size=1, max_size=20))
def test_fast_path_counts_and_drops_malformed_datagrams_as_pymavlink_does(datagrams):
    from commander.dialect import codec as codec_module

    fast = codec_module.FAST_TYPES
    quick, slow = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID), Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    try:
        for data in datagrams:
            a = quick.decode(data)
            codec_module.FAST_TYPES = {}
            b = slow.decode(data)
            codec_module.FAST_TYPES = fast
            assert len(a) == len(b)
            for x, y in zip(a, b, strict=True):
                _same_message(x, y)
            assert quick.stats == slow.stats
    finally:
        codec_module.FAST_TYPES = fast
