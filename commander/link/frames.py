"""The common swarm frame: every vehicle's local NED frame mapped into one mission frame.

PX4 puts each vehicle's local origin where its estimator started, so two vehicles' local
positions are not comparable. Each vehicle reports where its origin is
(GPS_GLOBAL_ORIGIN, or HOME_POSITION's geographic and local coordinates together); the
mission frame is a NED frame anchored at one geographic reference, and

    p_mission = p_local + offset_i

with ``offset_i`` the horizontal position of vehicle i's origin in the mission frame and a
vertical part that makes each vehicle's own home (its takeoff point) height 0. Heights are
therefore relative to each vehicle's takeoff point, so an estimator whose ground altitude
is not exactly 0 does not tilt the formation. Velocities need no conversion.

Projection: local tangent plane (equirectangular about the reference), which is what
PX4's map projection reduces to over a flying field (error well below a millimetre per
100 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EARTH_RADIUS = 6378137.0


@dataclass(frozen=True)
class Geo:
    lat: float
    """[deg]"""
    lon: float
    """[deg]"""
    alt: float
    """AMSL [m]"""


def geo_to_ned(lat, lon, alt, ref: Geo) -> np.ndarray:
    """Geographic coordinates (arrays or scalars) -> NED [m] relative to ``ref``, (..., 3)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    alt = np.asarray(alt, dtype=float)
    north = np.radians(lat - ref.lat) * EARTH_RADIUS
    east = np.radians(lon - ref.lon) * EARTH_RADIUS * math.cos(math.radians(ref.lat))
    return np.stack(np.broadcast_arrays(north, east, ref.alt - alt), axis=-1)


def ned_to_geo(ned, ref: Geo) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NED [m] relative to ``ref`` (..., 3) -> (lat, lon, alt) arrays."""
    ned = np.asarray(ned, dtype=float)
    lat = ref.lat + np.degrees(ned[..., 0] / EARTH_RADIUS)
    lon = ref.lon + np.degrees(ned[..., 1] / (EARTH_RADIUS * math.cos(math.radians(ref.lat))))
    return lat, lon, ref.alt - ned[..., 2]


def origin_offset(origin: Geo, home_local_z: float, ref: Geo) -> np.ndarray:
    """Offset that maps a vehicle's local frame into the mission frame, (3,).

    Horizontal: where the vehicle's local origin lies in the mission frame. Vertical: minus
    the vehicle's home height in its own frame, so its takeoff point is at z = 0.
    """
    off = geo_to_ned(origin.lat, origin.lon, origin.alt, ref)
    off[2] = -home_local_z
    return off
