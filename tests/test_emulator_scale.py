"""benchmarks/emulator_scale.py counts each vehicle by (network, system id): on a fleet of
several MAVLink networks the header's system id repeats from one network to the next."""

from __future__ import annotations

import asyncio
import importlib.util
import socket
from collections import Counter
from pathlib import Path

import pytest
from conftest import free_udp_ports

from commander.dialect.codec import Codec

_spec = importlib.util.spec_from_file_location(
    "emulator_scale", Path(__file__).parents[1] / "benchmarks" / "emulator_scale.py")
emulator_scale = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(emulator_scale)


async def test_the_same_system_id_on_two_networks_is_two_vehicles():
    base = free_udp_ports(2)
    loop = asyncio.get_running_loop()
    counts: Counter = Counter()
    heard: set = set()
    window = [True]
    listeners = []
    for k in range(2):
        t, _ = await loop.create_datagram_endpoint(
            lambda k=k: emulator_scale.Counting(counts, window, k, heard),
            local_addr=("127.0.0.1", base + k))
        listeners.append(t)
    tx = Codec(1, 1)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k, frames in ((0, 2), (1, 3)):
            for _ in range(frames):
                out.sendto(tx.encode(tx.mav.local_position_ned_encode(0, 1.0, 2.0, 3.0, 0.0,
                                                                      0.0, 0.0)),
                           ("127.0.0.1", base + k))
            # Not counted: another message from the same vehicle.
            out.sendto(tx.encode(tx.mav.heartbeat_encode(2, 12, 0, 0, 3)),
                       ("127.0.0.1", base + k))
        for _ in range(500):
            if sum(counts.values()) >= 5:
                break
            await asyncio.sleep(0.01)
    finally:
        out.close()
        for t in listeners:
            t.close()
    assert counts == {(0, 1): 2, (1, 1): 3}
    assert heard == {(0, 1), (1, 1)}
    layout = emulator_scale.fleet_layout(2, 2)
    assert layout == [(0, 1), (1, 1)]
    assert emulator_scale.rates(counts, layout, 2.0) == [1.0, 1.5]


def test_the_layout_is_the_emulators_split_and_a_bad_one_is_refused_naming_the_flag():
    layout = emulator_scale.fleet_layout(300)
    assert layout[149] == (0, 150) and layout[150] == (1, 1) and len(set(layout)) == 300
    assert emulator_scale.fleet_layout(5, 2) == [(0, 1), (0, 2), (0, 3), (1, 1), (1, 2)]
    with pytest.raises(ValueError, match=r"--networks 1: .*at most 254"):
        emulator_scale.fleet_layout(300, 1)
    with pytest.raises(ValueError, match=r"--sizes 0: "):
        emulator_scale.fleet_layout(0)


async def test_every_vehicle_of_a_two_network_emulator_is_measured():
    # python -m sitl -n 4 --networks 2: system ids 1, 2 on each network. Counted by the
    # header's system id alone, the vehicles of network 1 would add to those of network 0
    # and the fleet would look like two vehicles at twice the rate.
    row = await emulator_scale.measure(4, seconds=1.0, warmup=0.2, networks=2)
    assert row["vehicles"] == 4 and row["networks"] == 2
    assert row["lpn_hz_min"] > 0.0
    assert row["lpn_hz_min"] > 0.3 * row["lpn_hz_median"], row
