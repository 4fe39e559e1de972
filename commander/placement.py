"""Where each PX4 SITL instance must stand so that the vehicles start on the mission's layout.

PX4 starts every SITL instance at the same place unless told otherwise, so N instances
of a 20-vehicle mission would stand on one spot. Instance ``i`` (``px4 -i i``) is MAVLink
system id ``i + 1`` and must stand at the geographic point of layout position ``i``:

- **SIH** (``PX4_SIMULATOR=sihsim``): the parameters ``SIH_LOC_LAT0`` / ``SIH_LOC_LON0``
  are integers in degrees x 1e7 and ``SIH_LOC_H0`` metres AMSL. PX4 v1.15's start script
  copies ``PX4_HOME_LAT`` / ``PX4_HOME_LON`` into the first two *as they are*, so for SIH
  those variables must hold degrees x 1e7 as well.
- **Gazebo** (``PX4_SIMULATOR=gz``): ``PX4_HOME_LAT`` / ``PX4_HOME_LON`` in degrees and
  ``PX4_HOME_ALT`` in metres.

- **the bundled emulator** (``swarm sitl``): ``--format sitl`` prints the layout as the
  YAML list ``--positions`` reads.

The reference point is the mission's ``origin`` or, without one, PX4 SITL's default home
(the point the bundled emulator uses); the commander's frame needs only the relative
positions to be right.
"""

from __future__ import annotations

import json

from .dialect import DEFAULT_HOME, GeoPoint
from .mission import Mission


def placements(mission: Mission) -> list[dict]:
    """One entry per vehicle: instance, sysid, lat/lon [deg], alt [m AMSL], layout [m]."""
    o = mission.origin
    ref = GeoPoint(o.lat, o.lon, o.alt) if o is not None else DEFAULT_HOME
    out = []
    for i, p in enumerate(mission.initial_positions()):
        g = ref.offset(float(p[0]), float(p[1]), float(p[2]))
        out.append({"instance": i, "sysid": i + 1, "lat": g.lat, "lon": g.lon, "alt": g.alt,
                    "north_m": float(p[0]), "east_m": float(p[1])})
    return out


def render(mission: Mission, fmt: str = "sih") -> str:
    rows = placements(mission)
    if fmt == "json":
        return json.dumps(rows, indent=2)
    if fmt == "sitl":
        # For the bundled emulator: `swarm sitl -n N --positions FILE`.
        pos = mission.initial_positions()
        return "\n".join([f"# {mission.name}: start positions [north, east, down] m for "
                          f"swarm sitl -n {len(rows)} --positions FILE"]
                         + [f"- [{p[0]:g}, {p[1]:g}, {p[2]:g}]" for p in pos])
    lines = [f"# {mission.name}: {len(rows)} PX4 SITL instances ({fmt}); instance i is "
             "system id i+1, started with px4 -i i"]
    for r in rows:
        if fmt == "sih":
            lat, lon = round(r["lat"] * 1e7), round(r["lon"] * 1e7)
            lines.append(f"# instance {r['instance']} (sysid {r['sysid']}) at north "
                         f"{r['north_m']:g} m, east {r['east_m']:g} m")
            lines.append(f"PX4_HOME_LAT={lat} PX4_HOME_LON={lon}   # or, in its shell: "
                         f"param set SIH_LOC_LAT0 {lat}; param set SIH_LOC_LON0 {lon}; "
                         f"param set SIH_LOC_H0 {r['alt']:.2f}")
        else:
            lines.append(f"PX4_HOME_LAT={r['lat']:.7f} PX4_HOME_LON={r['lon']:.7f} "
                         f"PX4_HOME_ALT={r['alt']:.2f}   # instance {r['instance']} "
                         f"(sysid {r['sysid']})")
    return "\n".join(lines)
