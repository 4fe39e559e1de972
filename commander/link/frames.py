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

The projection is the dialect's local tangent plane (``commander.dialect.geodesy``), the
one the emulator places its vehicles with.
"""

from __future__ import annotations

import numpy as np

from ..dialect.geodesy import GeoPoint, geo_to_ned


def origin_offset(origin: GeoPoint, home_local_z: float, ref: GeoPoint) -> np.ndarray:
    """Offset that maps a vehicle's local frame into the mission frame, (3,).

    Horizontal: where the vehicle's local origin lies in the mission frame. Vertical: minus
    the vehicle's home height in its own frame, so its takeoff point is at z = 0.
    """
    off = geo_to_ned(origin.lat, origin.lon, origin.alt, ref)
    off[2] = -home_local_z
    return off
