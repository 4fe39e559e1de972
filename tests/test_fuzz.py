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
