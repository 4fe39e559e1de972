"""How the station names a vehicle: one id across several MAVLink networks."""

from __future__ import annotations

from collections.abc import Iterable

NETWORK_STRIDE = 256
"""A MAVLink system id is 8 bits, so one MAVLink network (one radio, one set of ports)
holds at most 254 vehicles (255 is the ground station). A larger fleet flies as several
networks, each with its own system ids from 1; the station tells their vehicles apart by
the vehicle id ``network * NETWORK_STRIDE + sysid`` (on network 0: the system id itself,
so a fleet on one network is named exactly as before)."""


def vehicle_id(network: int, sysid: int) -> int:
    """The station's key of system ``sysid`` on network ``network`` (0-based)."""
    return network * NETWORK_STRIDE + sysid


def split_vehicle_id(vid: int) -> tuple[int, int]:
    """(network, system id) of a vehicle id."""
    return divmod(vid, NETWORK_STRIDE)


def vehicle_name(vid: int) -> str:
    """How messages name a vehicle: its system id on network 0, ``NET:SYSID`` on others."""
    net, sysid = divmod(vid, NETWORK_STRIDE)
    return str(sysid) if net == 0 else f"{net}:{sysid}"


def vehicle_list(vids: Iterable[int]) -> str:
    """Vehicles as messages list them: ``[1, 2, 3]`` on network 0, ``[1:1, 1:2]`` on others."""
    return "[" + ", ".join(vehicle_name(v) for v in vids) + "]"


def vehicle_ranges(vids: Iterable[int]) -> str:
    """Vehicles as a long list is best read: runs of consecutive system ids on one network
    joined, ``[1..250, 1:1..1:250, 2:7]`` (a run of two stays two names)."""
    parts: list[str] = []
    run: list[int] = []

    def close() -> None:
        if len(run) > 2:
            parts.append(f"{vehicle_name(run[0])}..{vehicle_name(run[-1])}")
        else:
            parts.extend(vehicle_name(v) for v in run)

    for v in sorted(set(vids)):
        if run and v != run[-1] + 1:
            close()
            run = []
        run.append(v)
    if run:
        close()
    return "[" + ", ".join(parts) + "]"
