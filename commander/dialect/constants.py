"""MAVLink numbers both ends of the link spell: who is who, command results, bit fields.

Everything else comes straight from pymavlink's common dialect (``codec.mavlink``); a name
lives here only when both the ground and the emulator need it under a shorter or a
composed name.
"""

from __future__ import annotations

from .codec import mavlink

GCS_SYSTEM_ID = 255
"""The commander's MAVLink system id (as QGroundControl's)."""
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER
"""The commander's component id (190)."""
AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
"""The autopilot's component id (1); vehicle i is system ``1 + i``."""

# MAVLink command results, by short name.
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED
IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS

LANDED_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
"""EXTENDED_SYS_STATE ``landed_state`` of a vehicle PX4's land detector puts on the ground."""

FORCE_DISARM_MAGIC = 21196
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that disarms even in the air."""

# SET_POSITION_TARGET_LOCAL_NED type_mask: a set bit means "ignore this field".
TM_POS = 0b111
"""x, y, z."""
TM_VEL = 0b111 << 3
"""vx, vy, vz."""
TM_ACCEL = 0b111 << 6
"""afx, afy, afz."""
TM_YAW = 1 << 10
TM_YAW_RATE = 1 << 11

# SYS_STATUS sensor bits the two sides talk about.
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
"""PX4 sets it in ``health`` only, when arming is possible in the current mode."""
RC_RECEIVER = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
POSITION_ESTIMATE = mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
"""PX4 reports its local position estimate under this bit."""
GPS = mavlink.MAV_SYS_STATUS_SENSOR_GPS
