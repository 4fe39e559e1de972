"""The bundled emulator fleet, started in the commander's process when no vehicles are given."""

from __future__ import annotations

import socket

import numpy as np

from sitl.autopilot import DEFAULT_RATES
from sitl.faults import VehicleFaults
from sitl.fleet import Fleet, FleetConfig

from ..dialect import GeoPoint
from ..mission import Mission


def free_port_base(n: int, low: int = 20000, high: int = 32000) -> int:
    """A base of ``n`` consecutive free UDP ports on localhost, for the bundled emulator."""
    rng = np.random.default_rng()
    for _ in range(200):
        base = int(rng.integers(low, high - n))
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError("no free UDP port range for the emulator")


def emulator_config(mission: Mission, base_port: int, home: GeoPoint, *, speed: float,
                    position_rate: float, takeoff_alt: float,
                    faults: list[VehicleFaults] | None, seed: int) -> FleetConfig:
    """The fleet a mission flies on: its layout, physics and faults, PX4's defaults else.

    ``faults`` (the command line's) are added to the mission's ``simulation.faults``. The
    vehicles listen on free ports (``bind_base_port=0``) and send to
    ``127.0.0.1:base_port + i``, where the commander listens.
    """
    own = mission.emulator_faults()
    if own is not None:
        faults = own if faults is None else [a.merge(b) for a, b in zip(own, faults,
                                                                        strict=True)]
    return FleetConfig(
        count=mission.n, base_port=base_port, bind_base_port=0, host="127.0.0.1",
        positions=mission.initial_positions().tolist(), home=home, speed=speed,
        rates={**DEFAULT_RATES, "LOCAL_POSITION_NED": position_rate},
        params={"MIS_TAKEOFF_ALT": float(takeoff_alt)},
        physics=mission.physics_params(), faults=faults, seed=seed,
    )


__all__ = ["Fleet", "emulator_config", "free_port_base"]
