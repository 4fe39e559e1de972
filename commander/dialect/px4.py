"""PX4's flavour of MAVLink: its ``custom_mode`` encoding, its mode names, its SITL home,
and the defaults of the PX4 parameters both ends model.

PX4 packs its flight mode into HEARTBEAT's ``custom_mode``: the main mode in bits 16..23,
the sub mode (only meaningful under AUTO) in bits 24..31. The emulator encodes its modes
with these numbers and the commander decodes them with the same table, so a mode can
never mean one thing on the vehicle and another on the ground.
"""

from __future__ import annotations

from typing import TypeVar

from .geodesy import GeoPoint

_Mode = TypeVar("_Mode")
"""An int, or an integer numpy array (the fleet's modes at once)."""

PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6
PX4_AUTO_RTGS = 7
PX4_AUTO_FOLLOW_TARGET = 8
PX4_AUTO_PRECLAND = 9

PX4_MODES: dict[tuple[int, int], str] = {
    (PX4_MAIN_MANUAL, 0): "MANUAL",
    (PX4_MAIN_ALTCTL, 0): "ALTCTL",
    (PX4_MAIN_POSCTL, 0): "POSCTL",
    (PX4_MAIN_AUTO, PX4_AUTO_READY): "READY",
    (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF): "TAKEOFF",
    (PX4_MAIN_AUTO, PX4_AUTO_LOITER): "HOLD",
    (PX4_MAIN_AUTO, PX4_AUTO_MISSION): "MISSION",
    (PX4_MAIN_AUTO, PX4_AUTO_RTL): "RTL",
    (PX4_MAIN_AUTO, PX4_AUTO_LAND): "LAND",
    (PX4_MAIN_AUTO, PX4_AUTO_RTGS): "RTGS",
    (PX4_MAIN_AUTO, PX4_AUTO_FOLLOW_TARGET): "FOLLOW",
    (PX4_MAIN_AUTO, PX4_AUTO_PRECLAND): "PRECLAND",
    (PX4_MAIN_ACRO, 0): "ACRO",
    (PX4_MAIN_OFFBOARD, 0): "OFFBOARD",
    (PX4_MAIN_STABILIZED, 0): "STABILIZED",
}
"""(main mode, sub mode) -> the name QGroundControl and MAVSDK show (LOITER is HOLD)."""
MODE_IDS: dict[str, tuple[int, int]] = {v: k for k, v in PX4_MODES.items()}


def decode_custom_mode(custom_mode: _Mode) -> tuple[_Mode, _Mode]:
    """PX4 ``custom_mode`` -> (main mode, sub mode); an int or an integer array (N,)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def encode_custom_mode(main: int, sub: int = 0) -> int:
    """(main mode, sub mode) -> PX4 ``custom_mode``."""
    return (main << 16) | (sub << 24)


def mode_name(custom_mode: int) -> str:
    """PX4 ``custom_mode`` -> mode name (``HOLD``, ``OFFBOARD``, ...)."""
    main, sub = decode_custom_mode(custom_mode)
    return PX4_MODES.get((main, sub if main == PX4_MAIN_AUTO else 0), f"UNKNOWN({main},{sub})")


DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (Zurich)."""


VELOCITY_PID: dict[str, float] = {
    "MPC_XY_VEL_P_ACC": 1.8,
    "MPC_XY_VEL_I_ACC": 0.4,
    "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_Z_VEL_P_ACC": 4.0,
    "MPC_Z_VEL_I_ACC": 2.0,
    "MPC_Z_VEL_D_ACC": 0.0,
}
"""PX4 v1.15's defaults of its multicopter velocity PID (mc_pos_control): P [1/s], I
[1/s^2] and D [-] gains from velocity error to acceleration, horizontal and vertical. The
emulator's ``velocity_loop: px4`` flies them (``sitl.physics``) and the station's
``vehicle_model: px4`` models them (``commander.response``). Their order is the order of
``sitl.physics.Command.loop_gains``."""


def param_field(name: str) -> str:
    """The field that holds PX4 parameter ``name`` in the parameter dataclasses
    (``sitl.physics.PhysicsParams``, ``commander.controller.ControllerParams``):
    MPC_XY_VEL_P_ACC -> ``xy_vel_p_acc``."""
    return name.removeprefix("MPC_").lower()

TILTMAX_AIR_DEG = 45.0
"""MPC_TILTMAX_AIR [deg]: the largest tilt, which bounds the velocity loop's horizontal
acceleration to g tan(tilt)."""
THR_HOVER = 0.5
"""MPC_THR_HOVER: collective thrust that holds the vehicle (PX4 SITL's quadrotors)."""
THR_MIN = 0.12
"""MPC_THR_MIN: the least collective thrust in flight."""
