"""Where each PX4 SITL instance must stand so that the vehicles start on the mission's layout.

PX4 starts every SITL instance at the same place unless told otherwise, so N instances
of a 20-vehicle mission would stand on one spot. Instance ``i`` (``px4 -i i``) flies
vehicle ``i`` of the mission and must stand at the geographic point of layout position
``i``:

- **SIH** (``PX4_SIMULATOR=sihsim``): the parameters ``SIH_LOC_LAT0`` / ``SIH_LOC_LON0``
  are integers in degrees x 1e7 and ``SIH_LOC_H0`` metres AMSL. PX4 v1.15's start script
  copies ``PX4_HOME_LAT`` / ``PX4_HOME_LON`` into the first two *as they are*, so for SIH
  those variables must hold degrees x 1e7 as well.
- **Gazebo** (``PX4_SIMULATOR=gz``): ``PX4_HOME_LAT`` / ``PX4_HOME_LON`` in degrees and
  ``PX4_HOME_ALT`` in metres.

- **the bundled emulator** (``swarm sitl``): ``--format sitl`` prints the layout as the
  YAML list ``--positions`` reads.

**System ids and networks.** On one MAVLink network (up to 254 vehicles) instance ``i`` is
system id ``i + 1``, PX4's own numbering (its start script ``rcS`` runs ``param set
MAV_SYS_ID $((px4_instance+1))``). A larger fleet flies as several networks
(``commander.link.ids``), split in order as ``sitl`` and ``swarm run`` split it
(``sitl.fleet.network_layout``: sizes differing by at most one, the first networks the
larger), each numbering its vehicles from 1: instance ``i`` is then ``(network, sysid)``
of that split, and every instance whose system id is not ``i + 1`` must boot with it. PX4
reads ``MAV_SYS_ID`` once, when MAVLink starts, right after ``rcS`` has set it, so a
``param set`` in the instance's shell comes too late: change that line of the build's
``etc/init.d-posix/rcS`` to ``param set MAV_SYS_ID ${PX4_MAV_SYS_ID:-$((px4_instance+1))}``
and start each instance with the ``PX4_MAV_SYS_ID`` printed for it. Instance ``i`` still
sends to ``14540 + i``, so network ``k`` is the port range of its instances and the
station connects once per network (the ``--connect`` lines printed).

The reference point is the mission's ``origin`` or, without one, PX4 SITL's default home
(the point the bundled emulator uses); the commander's frame needs only the relative
positions to be right.
"""

from __future__ import annotations

import json

from sitl.fleet import network_layout, network_sizes

from .dialect import DEFAULT_HOME, GeoPoint
from .link.ids import vehicle_id, vehicle_name
from .mission import Mission

PX4_OFFBOARD_PORT = 14540
"""Where PX4 SITL instance 0 sends its offboard link (instance i: 14540 + i)."""
SYSID_VARIABLE = "PX4_MAV_SYS_ID"
"""The environment variable the edited ``rcS`` line reads (see the module's notes)."""
RCS_LINE = f"param set MAV_SYS_ID ${{{SYSID_VARIABLE}:-$((px4_instance+1))}}"


def layout(n: int, networks: int | None = None) -> list[tuple[int, int]]:
    """(network, system id) of each of ``n`` instances, as ``sitl`` and ``swarm run`` number
    them; ``networks`` None: as few as hold the fleet (one up to 254 vehicles). ValueError
    naming ``networks`` when the split cannot be made."""
    if networks is not None and (isinstance(networks, bool) or not isinstance(networks, int)):
        raise ValueError(f"networks: must be a whole number of MAVLink networks, "
                         f"not {networks!r}")
    try:
        return network_layout(n, networks)
    except ValueError as e:
        raise ValueError(f"networks: {e}") from None


def placements(mission: Mission, networks: int | None = None) -> list[dict]:
    """One entry per vehicle: instance, network, sysid (on its network), vehicle (the
    station's id, ``network * 256 + sysid``), name (as the commander's messages name it),
    lat/lon [deg], alt [m AMSL], layout [m]. ``networks``: the MAVLink networks the fleet
    flies on (None: as few as hold it, as ``swarm sitl`` and ``swarm run`` choose)."""
    o = mission.origin
    ref = GeoPoint(o.lat, o.lon, o.alt) if o is not None else DEFAULT_HOME
    ids = layout(mission.n, networks)
    out = []
    for i, (p, (net, sysid)) in enumerate(zip(mission.initial_positions(), ids, strict=True)):
        g = ref.offset(float(p[0]), float(p[1]), float(p[2]))
        vid = vehicle_id(net, sysid)
        out.append({"instance": i, "network": net, "sysid": sysid, "vehicle": vid,
                    "name": vehicle_name(vid), "lat": g.lat, "lon": g.lon, "alt": g.alt,
                    "north_m": float(p[0]), "east_m": float(p[1])})
    return out


def connect_urls(n: int, networks: int | None = None, host: str = "0.0.0.0",
                 base_port: int = PX4_OFFBOARD_PORT) -> list[str]:
    """Where ``swarm run`` listens for the instances of each network (``--connect`` once per
    network): instance i sends to ``base_port + i``, so network k is its instances' ports."""
    layout(n, networks)  # the same check and error as the rows'
    out, start = [], 0
    for size in network_sizes(n, networks):
        out.append(f"udpin://{host}:{base_port + start}+{size}")
        start += size
    return out


FORMATS = ("sih", "gazebo", "json", "sitl")


def render(mission: Mission, fmt: str = "sih", networks: int | None = None) -> str:
    """The placements as text: ``fmt`` one of ``FORMATS``."""
    if fmt not in FORMATS:
        raise ValueError(f"format: {fmt!r} is not one of {', '.join(FORMATS)}")
    rows = placements(mission, networks)
    if fmt == "json":
        return json.dumps(rows, indent=2)
    nets = rows[-1]["network"] + 1
    if fmt == "sitl":
        # For the bundled emulator: `swarm sitl -n N --positions FILE`.
        pos = mission.initial_positions()
        split = (f" --networks {nets}" if nets > 1 and networks is not None else "")
        return "\n".join([f"# {mission.name}: start positions [north, east, down] m for "
                          f"swarm sitl -n {len(rows)}{split} --positions FILE"]
                         + [f"- [{p[0]:g}, {p[1]:g}, {p[2]:g}]" for p in pos])
    if nets == 1:
        lines = [f"# {mission.name}: {len(rows)} PX4 SITL instances ({fmt}); instance i is "
                 "system id i+1, started with px4 -i i"]
    else:
        urls = connect_urls(len(rows), networks)
        lines = [f"# {mission.name}: {len(rows)} PX4 SITL instances ({fmt}) on {nets} MAVLink "
                 "networks, system ids from 1 on each; instance i is started with px4 -i i "
                 "and sends to 14540+i",
                 f"# each instance needs its MAV_SYS_ID at boot: in the build's "
                 f"etc/init.d-posix/rcS, replace 'param set MAV_SYS_ID $((px4_instance+1))' "
                 f"with '{RCS_LINE}' and start it with the {SYSID_VARIABLE} given below",
                 "# connect with: swarm run MISSION " + " ".join(f"--connect {u}"
                                                                for u in urls)]
    for r in rows:
        who = f"sysid {r['sysid']}" if nets == 1 else \
            f"network {r['network']}, sysid {r['sysid']}, vehicle {r['name']}"
        env = f"{SYSID_VARIABLE}={r['sysid']} " if nets > 1 else ""
        if fmt == "sih":
            lat, lon = round(r["lat"] * 1e7), round(r["lon"] * 1e7)
            lines.append(f"# instance {r['instance']} ({who}) at north "
                         f"{r['north_m']:g} m, east {r['east_m']:g} m")
            lines.append(f"{env}PX4_HOME_LAT={lat} PX4_HOME_LON={lon}   # or, in its shell: "
                         f"param set SIH_LOC_LAT0 {lat}; param set SIH_LOC_LON0 {lon}; "
                         f"param set SIH_LOC_H0 {r['alt']:.2f}")
        else:
            lines.append(f"{env}PX4_HOME_LAT={r['lat']:.7f} PX4_HOME_LON={r['lon']:.7f} "
                         f"PX4_HOME_ALT={r['alt']:.2f}   # instance {r['instance']} "
                         f"({who})")
    return "\n".join(lines)
