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
and start each instance with the ``PX4_MAV_SYS_ID`` printed for it. The station tells the
networks apart by port: network ``k`` is the port range of its instances and the station
connects once per network (the ``--connect`` lines printed). Stock PX4 v1.15 sends
instance ``i``'s offboard link to ``14540 + i`` only up to instance 9 and every later one
to 14549 (``etc/init.d-posix/px4-rc.mavlink``), which would merge the networks on one port
and their equal system ids; so that file needs edits too, printed with the placements:
delete the 14549 line; move PX4's own offboard port (``14580 + i``), which from the 41st
instance on lies in the station's range ``14540 .. 14540 + N - 1``, above that range; and,
from the 261st instance, delete the camera link, whose ports ``14280 + i`` reach the
station's range as well.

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
PX4_OFFBOARD_LOCAL = 14580
"""Where PX4 SITL instance i listens for its offboard link (14580 + i)."""
PX4_PAYLOAD_LOCAL = 14280
"""Where PX4 SITL instance i listens for its camera (payload) link (14280 + i)."""
STOCK_CLAMP_LINE = '[ "$px4_instance" -gt 9 ] && udp_offboard_port_remote=14549'
"""The line of PX4 v1.15's ``px4-rc.mavlink`` that sends instances from 10 on to 14549."""


def mavlink_edits(n: int, base_port: int = PX4_OFFBOARD_PORT) -> list[str]:
    """The edits of the build's ``etc/init.d-posix/px4-rc.mavlink`` that give each of ``n``
    instances its own offboard port ``base_port + i`` with no port of an instance inside
    the station's range ``base_port .. base_port + n - 1`` (see the module's notes)."""
    edits = [f"delete the line '{STOCK_CLAMP_LINE}' (it sends every instance from 10 on "
             f"to 14549)"]
    top = base_port + n  # the first port above the station's range
    if PX4_OFFBOARD_LOCAL < top:
        local = -(-top // 10) * 10
        edits.append(f"replace 'udp_offboard_port_local=$(({PX4_OFFBOARD_LOCAL}+px4_instance))' "
                     f"with 'udp_offboard_port_local=$(({local}+px4_instance))' (PX4's own "
                     f"port {PX4_OFFBOARD_LOCAL}+i would lie in the station's {base_port}.."
                     f"{top - 1})")
    if PX4_PAYLOAD_LOCAL + n > base_port:
        edits.append(f"delete the camera link's 'mavlink start -x -u "
                     f"$udp_onboard_payload_port_local ...' line (its port "
                     f"{PX4_PAYLOAD_LOCAL}+i would reach the station's {base_port}..)")
    return edits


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
                 "and must send to 14540+i",
                 f"# each instance needs its MAV_SYS_ID at boot: in the build's "
                 f"etc/init.d-posix/rcS, replace 'param set MAV_SYS_ID $((px4_instance+1))' "
                 f"with '{RCS_LINE}' and start it with the {SYSID_VARIABLE} given below",
                 "# and its own offboard port: in the build's etc/init.d-posix/px4-rc.mavlink,",
                 *(f"#   {e}" for e in mavlink_edits(len(rows))),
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
