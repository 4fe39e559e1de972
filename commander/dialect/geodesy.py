"""Geographic points and the local tangent plane, as both PX4 and the ground use them.

PX4's map projection reduces to an equirectangular projection about a reference point
over a flying field (error well below a millimetre per 100 m), with the WGS-84 equatorial
radius. The emulator places its vehicles with it and the commander builds its mission
frame with it, so both sides must use these very functions: a second copy of the radius
or of the cosine term would put the two frames apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EARTH_RADIUS = 6378137.0
"""[m] WGS-84 equatorial radius, for the local tangent plane."""


@dataclass(frozen=True)
class GeoPoint:
    """A geographic point (WGS-84 degrees, AMSL metres)."""

    lat: float
    """Latitude [deg]."""
    lon: float
    """Longitude [deg]."""
    alt: float
    """Altitude AMSL [m]."""

    def offset(self, north: float, east: float, down: float) -> GeoPoint:
        """The point ``(north, east, down)`` metres away (local tangent plane)."""
        lat = self.lat + math.degrees(north / EARTH_RADIUS)
        lon = self.lon + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(self.lat))))
        return GeoPoint(lat, lon, self.alt - down)


def geo_to_ned(lat, lon, alt, ref: GeoPoint) -> np.ndarray:
    """Geographic coordinates (arrays or scalars) -> NED [m] relative to ``ref``, (..., 3)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    alt = np.asarray(alt, dtype=float)
    north = np.radians(lat - ref.lat) * EARTH_RADIUS
    east = np.radians(lon - ref.lon) * EARTH_RADIUS * math.cos(math.radians(ref.lat))
    return np.stack(np.broadcast_arrays(north, east, ref.alt - alt), axis=-1)


def ned_to_geo(ned, ref: GeoPoint) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NED [m] relative to ``ref`` (..., 3) -> (lat, lon, alt) arrays."""
    ned = np.asarray(ned, dtype=float)
    lat = ref.lat + np.degrees(ned[..., 0] / EARTH_RADIUS)
    lon = ref.lon + np.degrees(ned[..., 1] / (EARTH_RADIUS * math.cos(math.radians(ref.lat))))
    return lat, lon, ref.alt - ned[..., 2]
