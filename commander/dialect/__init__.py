"""The language both ends of the link speak: MAVLink framing, PX4's modes, numbers, geodesy.

The commander's link (``commander.link``) and the bundled emulator (``sitl``) are two
ends of one protocol, so what they must agree on lives here, once, and both import it:

``codec``      MAVLink 2 framing for one endpoint (pymavlink's codec, datagram-oriented,
               never raising), and ``mavlink``: the common dialect's messages and enums.
``constants``  the numbers both sides spell: system/component ids of the ground and the
               autopilot, command results, type-mask and SYS_STATUS bits, force disarm,
               the landed state the ground's failsafe rules test.
``px4``        PX4's ``custom_mode`` encoding and its mode names; PX4 SITL's default home.
``geodesy``    ``GeoPoint``, the Earth radius and the local tangent-plane conversions.

Imports go one way: ``commander.link``, the rest of ``commander`` and ``sitl`` import
from here; this package imports nothing of ``commander`` outside itself (nor of
``sitl``), so the emulator reaches the ground's dialect without the ground's numerics.
Inside, ``constants`` uses ``codec`` and ``px4`` uses ``geodesy``.

The rule between the two ends: the emulator (``sitl``) imports of ``commander`` only this
package and ``commander.params`` (a standard-library helper that declares its physics
parameters); ``commander.link`` never imports ``sitl``. ``tests/test_layering.py`` holds
both in a fresh interpreter.
"""

from __future__ import annotations

from .codec import Codec, CodecStats, mavlink
from .geodesy import EARTH_RADIUS, GeoPoint, geo_to_ned, ned_to_geo
from .px4 import DEFAULT_HOME, MODE_IDS, PX4_MODES, decode_custom_mode, mode_name

__all__ = ["DEFAULT_HOME", "EARTH_RADIUS", "MODE_IDS", "PX4_MODES", "Codec", "CodecStats",
           "GeoPoint", "decode_custom_mode", "geo_to_ned", "mavlink", "mode_name",
           "ned_to_geo"]
