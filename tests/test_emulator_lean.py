"""The emulator's cheap paths send the bytes of its per-message paths.

The fleet encodes the LOCAL_POSITION_NED frames of all its vehicles due in a tick in one
vectorised pass (``encode_positions``, ``Autopilot.defer_position``); signed vehicles keep
the per-message encoder. Compared here byte for byte with a fleet that encodes one
message at a time, in lockstep (no sockets, no clock).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import sitl.fleet as fleet_module
from commander.dialect.codec import POSITION_FRAME, Codec, encode_positions, mavlink
from sitl.fleet import Fleet, FleetConfig
from sitl.physics import PhysicsParams

LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED


def _per_message(sysid: int, seq: int, t: int, p, v) -> bytes:
    c = Codec(sysid, 1)
    c.mav.seq = seq
    return c.encode(c.mav.local_position_ned_encode(t, *map(float, p), *map(float, v)))


def test_encode_positions_is_the_per_message_encoder_byte_for_byte():
    rng = np.random.default_rng(3)
    n = 600
    seq = np.arange(n) % 256  # every sequence number, wrapping
    sysid = 1 + np.arange(n) % 254
    compid = np.ones(n, dtype=int)
    t = rng.integers(0, 2**32, n)
    pos = rng.normal(0, 50, (n, 3))
    vel = rng.normal(0, 2, (n, 3))
    vel[::7, 2] = -0.0  # packs to nonzero bytes: not trimmed
    pos[5] = (np.nan, np.inf, -np.inf)
    frames, ok = encode_positions(seq, sysid, compid, t, pos, vel)
    assert ok.all()
    raw = frames.tobytes()
    size = POSITION_FRAME.itemsize
    for k in range(n):
        assert raw[k * size:(k + 1) * size] == _per_message(
            int(sysid[k]), int(seq[k]), int(t[k]), pos[k], vel[k]), k


def test_encode_positions_leaves_trimmed_and_unpackable_rows_to_the_caller():
    n = 4
    pos = np.zeros((n, 3))
    vel = np.ones((n, 3))
    vel[1, 2] = 0.0  # MAVLink 2 trims the payload's trailing zeros: a shorter frame
    vel[2, :] = 0.0
    pos[3, 0] = 1e39  # finite, but struct will not pack it as float32
    _, ok = encode_positions(np.zeros(n, int), np.ones(n, int), np.ones(n, int),
                             np.zeros(n, int), pos, vel)
    assert ok.tolist() == [True, False, False, False]
    assert len(_per_message(1, 0, 0, pos[1], vel[1])) < POSITION_FRAME.itemsize


def _outbox(cfg: FleetConfig, ticks: int, batch: bool, key_for: set[int] = frozenset(),
            ) -> list[tuple[int, bytes]]:
    fleet = Fleet(cfg)
    for i, ap in enumerate(fleet.autopilots):
        ap.defer_position = batch
        if i in key_for:
            ap.signing.set_key(bytes(range(32)))
    out = []
    for _ in range(ticks):
        fleet.tick(1.0 / cfg.rate)
        out.extend((i, data) for i, data, _ in fleet.outbox)
        fleet.outbox.clear()
    return out


def _counting_clock(monkeypatch) -> None:
    """Signing timestamps from a counter instead of the Unix clock, so that two fleets
    sign alike."""
    ticks = itertools.count()

    class FakeTime:
        @staticmethod
        def time() -> float:
            return 1.8e9 + next(ticks) * 1e-3

        process_time = staticmethod(lambda: 0.0)
        perf_counter = staticmethod(lambda: 0.0)

    monkeypatch.setattr(fleet_module, "time", FakeTime)


@pytest.mark.parametrize("vel_noise", [0.05, 0.0])
def test_the_fleet_sends_the_same_bytes_with_the_position_batch(monkeypatch, vel_noise):
    """Two networks (system ids repeat), 50 Hz positions for long enough that every
    vehicle's sequence number wraps, one vehicle signed (its positions go the
    per-message way); without velocity noise the vehicles at rest report vz == 0 and
    those frames are trimmed, encoded one by one."""
    cfg = FleetConfig(count=6, networks=2, rate=50.0, seed=4,
                      physics=PhysicsParams(vel_noise=vel_noise))
    _counting_clock(monkeypatch)
    plain = _outbox(cfg, 400, batch=False, key_for={4})
    _counting_clock(monkeypatch)
    batched = _outbox(cfg, 400, batch=True, key_for={4})
    assert len(plain) == len(batched)
    assert plain == batched
    positions = [d for i, d in batched if d[0] == 253 and d[7] == LPN]
    assert len(positions) >= 5 * 400  # every unsigned vehicle, every tick
    seqs = {d[4] for i, d in batched if i == 0}
    assert seqs == set(range(256))
    signed = [d for i, d in batched if i == 4]
    assert signed and all(d[2] & mavlink.MAVLINK_IFLAG_SIGNED for d in signed)


def test_a_fleet_flies_the_batch_by_default():
    fleet = Fleet(FleetConfig(count=3, rate=50.0))
    assert all(ap.defer_position for ap in fleet.autopilots)
    fleet.tick(0.02)
    assert sum(1 for _, d, _ in fleet.outbox if d[7] == LPN) == 3
    st = fleet.autopilots[0].codec.stats
    assert st.tx_messages == sum(1 for i, _, _ in fleet.outbox if i == 0)


def test_an_update_without_the_fleet_still_sends_its_position():
    """An autopilot driven alone (its owner never fills in the deferred frame) encodes
    the position itself when its datagrams are taken."""
    fleet = Fleet(FleetConfig(count=1, rate=50.0))
    ap = fleet.autopilots[0]
    ap.update(0.02, ap._sense)
    out = ap.datagrams_to_send()
    assert any(d[7] == LPN and len(d) > 12 for d, _ in out)
    assert all(len(d) > 0 for d, _ in out)


async def test_a_late_fleet_does_not_schedule_streams_in_its_future():
    """The fleet's loop stalled for 2 s (no tick ran) when a SET_MESSAGE_INTERVAL for
    LOCAL_POSITION_NED arrives: the stream is due at the next update, not 2 s of
    simulated time later (the vehicles live at the simulation's time, not the clock's)."""
    wall = [100.0]
    fleet = Fleet(FleetConfig(count=2, rate=10.0, bind_base_port=0, base_port=9),
                  clock=lambda: wall[0])
    await fleet.start()
    try:
        wall[0] += 2.0  # no await since start: the fleet's task has not ticked
        assert fleet.sim_time == 0.0 and fleet.now() == pytest.approx(2.0)
        gcs = Codec(255, 190)
        cmd = gcs.encode(gcs.mav.command_long_encode(
            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, LPN, 1e5, 0, 0, 0, 0, 0))
        fleet._deliver(0, None, cmd, ("127.0.0.1", 9))
        ap = fleet.autopilots[0]
        assert ap.counters["commands"] == 1
        assert ap._next_due[LPN] <= fleet.sim_time + 0.1 + 1e-9
        fleet.tick(0.1)  # the update at 0.1 s sends it, and schedules the next
        assert ap._next_due[LPN] == pytest.approx(0.2)
    finally:
        await fleet.stop()
