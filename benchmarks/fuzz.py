"""Fuzz the two receive paths with many datagrams and print what happened to them.

Targets: the commander's (datagram -> codec -> Station, as the transport does it, with a
route per datagram) and the emulator's (datagram -> one vehicle of an in-memory Fleet).
Inputs are drawn from a corpus of valid MAVLink 2 frames (telemetry with absurd values,
commands and setpoints with NaN and extreme parameters, unknown system and message ids)
and mutated: truncated, bit-flipped, CRC broken, spliced, or replaced by random bytes.

    python benchmarks/fuzz.py [--count 1000000] [--seed 1]

Prints throughput and counts by outcome per target; exits 1 if any exception escaped.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import traceback

import numpy as np

from commander.dialect import Codec, mavlink
from commander.dialect.constants import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from commander.link.protocol import Station
from commander.link.transport import mav_factory
from sitl.fleet import Fleet, FleetConfig

EXTREMES = [0.0, -1.0, 1e38, -1e38, math.nan, math.inf, -math.inf, 5e-324]
BOOT = [0, 1, 2**31, 2**32 - 1]


def corpus(rng: np.random.Generator) -> list[bytes]:
    """Valid frames, from vehicles 1..3 and an unknown one, and from a ground station."""
    frames: list[bytes] = []
    for sysid in (1, 2, 3, 77):
        c = Codec(sysid, 1)
        m = c.mav
        for v in EXTREMES:
            for boot in BOOT:
                frames.append(c.encode(m.local_position_ned_encode(boot, v, 1.0, v, v, 0, 0)))
                frames.append(c.encode(m.attitude_encode(boot, v, v, v, 0, 0, 0)))
            frames.append(c.encode(m.home_position_encode(
                2**31 - 1, -2**31, 0, v, v, v, [1, 0, 0, 0], 0, 0, 0)))
            frames.append(c.encode(m.command_ack_encode(
                mavlink.MAV_CMD_COMPONENT_ARM_DISARM, int(rng.integers(0, 256)), 0, 0, 255,
                190)))
        for boot in BOOT:
            frames.append(c.encode(m.global_position_int_encode(
                boot, 2**31 - 1, -2**31, 2**31 - 1, -2**31, 32767, -32768, 0, 65535)))
        frames.append(c.encode(m.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 255, 2**32 - 1, 255)))
        frames.append(c.encode(m.sys_status_encode(
            2**32 - 1, 0, 2**32 - 1, 1000, 0xFFFF, -1, -128, 0, 0, 0, 0, 0, 0)))
        frames.append(c.encode(m.extended_sys_state_encode(255, 255)))
        frames.append(c.encode(m.gps_global_origin_encode(2**31 - 1, -2**31, -2**31)))
        for cid in (0, 1, 7, 255):
            frames.append(c.encode(m.statustext_encode(6, b"x" * 50, cid, 255)))
    gcs = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
    g = gcs.mav
    cmds = [mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_TAKEOFF,
            mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_DO_SET_MODE,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 65535]
    for target in (0, 1, 2):
        for cmd in cmds:
            for v in EXTREMES:
                frames.append(gcs.encode(g.command_long_encode(
                    target, 1, cmd, int(rng.integers(0, 256)), v, v, v, v, v, v, v)))
        for v in EXTREMES:
            frames.append(gcs.encode(g.set_position_target_local_ned_encode(
                0, target, 1, int(rng.integers(0, 256)), int(rng.integers(0, 65536)),
                v, v, v, v, v, v, v, v, v, v, v)))
            frames.append(gcs.encode(g.param_set_encode(
                target, 1, b"MIS_TAKEOFF_ALT", v, int(rng.integers(0, 256)))))
        frames.append(gcs.encode(g.param_request_read_encode(target, 1, b"\xff" * 16, -1)))
        frames.append(gcs.encode(g.param_request_list_encode(target, 1)))
        frames.append(gcs.encode(g.ping_encode(2**64 - 1, 2**32 - 1, target, 1)))
    # A message id outside the common dialect, with a well-formed v2 header.
    for msgid in (4242, 2**24 - 1):
        payload = bytes(rng.integers(0, 256, 20, dtype=np.uint8))
        hdr = bytes([0xFD, len(payload), 0, 0, 0, 1, 1]) + msgid.to_bytes(3, "little")
        crc = mavlink.x25crc(hdr[1:] + payload)
        frames.append(hdr + payload + crc.crc.to_bytes(2, "little"))
    return frames


def mutate(frames: list[bytes], rng: np.random.Generator) -> tuple[str, bytes]:
    """One fuzzed datagram and the kind of mutation."""
    kind = int(rng.integers(0, 7))
    f = frames[int(rng.integers(0, len(frames)))]
    if kind == 0:
        return "valid", f
    if kind == 1:
        return "truncated", f[:int(rng.integers(0, len(f)))]
    if kind == 2:
        b = bytearray(f)
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
        return "bit-flipped", bytes(b)
    if kind == 3:
        return "bad-crc", f[:-2] + bytes([f[-2] ^ 0xA5, f[-1]])
    if kind == 4:
        g = frames[int(rng.integers(0, len(frames)))]
        return "spliced", f[:int(rng.integers(0, len(f)))] + g[int(rng.integers(0, len(g))):]
    if kind == 5:
        return "several", b"".join(frames[int(i)] for i in rng.integers(0, len(frames), 3))
    return "random", rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()


class CommanderTarget:
    """The ground side as the transport drives it, routes included."""

    name = "commander"

    def __init__(self) -> None:
        self.codec = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
        self.station = Station(mav_factory(), stale_timeout=1.0)
        self.view = self.station.expect([1, 2, 3])
        self.now = 0.0

    def feed(self, data: bytes, k: int) -> None:
        self.now += 0.001
        addr = ("127.0.0.1", 14540 + (k % 5 == 0))  # now and then a second source
        for msg in self.codec.decode(data):
            self.station.receive(msg, self.now, addr)
        if k % 64 == 0:
            self.station.handle_timer(self.now)
            self.station.messages_to_send(self.now)
            while self.station.next_event() is not None:
                pass

    def check(self) -> None:
        v = self.view
        for a in (v.position, v.velocity):
            if np.isinf(a).any():
                raise AssertionError("infinite telemetry in the fleet view")

    def counts(self) -> dict:
        st = self.codec.stats
        lks = self.station.links.values()
        return {"messages": st.rx_messages, "bad": st.rx_bad, "truncated": st.rx_truncated,
                "unknown_msg": st.rx_unknown,
                "unknown_sys": sum(self.station.unknown_systems.values()),
                **{k: sum(getattr(lk.counters, f"rx_{k}") for lk in lks)
                   for k in ("second_source", "out_of_order", "ahead", "non_finite")}}


class EmulatorTarget:
    """One vehicle of an in-memory fleet, ticked now and then."""

    name = "emulator"

    def __init__(self) -> None:
        self.fleet = Fleet(FleetConfig(count=2))

    def feed(self, data: bytes, k: int) -> None:
        self.fleet.receive(k % 2, data, ("127.0.0.1", 14550))
        if k % 256 == 0:
            self.fleet.tick(0.02)
            self.fleet.outbox.clear()

    def check(self) -> None:
        s = self.fleet.state
        if not (np.isfinite(s.pos).all() and np.isfinite(s.vel).all()):
            raise AssertionError("non-finite vehicle state")

    def counts(self) -> dict:
        out: dict[str, int] = {}
        for ap in self.fleet.autopilots:
            st = ap.codec.stats
            for k, v in (("messages", st.rx_messages), ("bad", st.rx_bad),
                         ("truncated", st.rx_truncated), ("unknown_msg", st.rx_unknown)):
                out[k] = out.get(k, 0) + v
        return out


def run(target, count: int, seed: int) -> int:
    rng = np.random.default_rng(seed)
    frames = corpus(rng)
    kinds: dict[str, int] = {}
    escapes: list[str] = []
    t0 = time.perf_counter()
    for k in range(count):
        kind, data = mutate(frames, rng)
        kinds[kind] = kinds.get(kind, 0) + 1
        try:
            target.feed(data, k)
            if k % 4096 == 0:
                target.check()
        except Exception:
            if len(escapes) < 5:
                escapes.append(f"{kind} {data.hex()}\n{traceback.format_exc()}")
            else:
                escapes.append(kind)
    target.check()
    dt = time.perf_counter() - t0
    print(f"{target.name}: {count} datagrams in {dt:.1f} s ({count / dt:,.0f}/s)")
    print(f"  inputs:   {dict(sorted(kinds.items()))}")
    print(f"  outcomes: {target.counts()}")
    print(f"  escapes:  {len(escapes)}")
    for e in escapes[:5]:
        print("   ", e)
    return len(escapes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1_000_000, help="datagrams per target")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--target", choices=["commander", "emulator", "both"], default="both")
    args = ap.parse_args(argv)
    targets = {"commander": [CommanderTarget], "emulator": [EmulatorTarget],
               "both": [CommanderTarget, EmulatorTarget]}[args.target]
    escaped = sum(run(t(), args.count, args.seed) for t in targets)
    return 1 if escaped else 0


if __name__ == "__main__":
    sys.exit(main())
