"""Why a command was not carried out, one exception type per outcome of the protocol."""

from __future__ import annotations

from ..dialect.codec import mavlink
from .ids import vehicle_name


class CommandError(Exception):
    """A command the vehicle did not carry out."""

    def __init__(self, sysid: int, command: int, text: str):
        self.sysid = sysid
        self.command = command
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] \
            else str(command)
        self.detail = f"{name.removeprefix('MAV_CMD_')} {text}"
        """What happened, without the vehicle: e.g. 'COMPONENT_ARM_DISARM refused: DENIED'."""
        super().__init__(f"vehicle {vehicle_name(sysid)}: {self.detail}")


class CommandDenied(CommandError):
    pass


class CommandTemporarilyRejected(CommandError):
    pass


class CommandUnsupported(CommandError):
    pass


class CommandFailed(CommandError):
    pass


class CommandTimeout(CommandError):
    pass


RESULT_ERRORS: dict[int, type[CommandError]] = {
    mavlink.MAV_RESULT_DENIED: CommandDenied,
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: CommandTemporarilyRejected,
    mavlink.MAV_RESULT_UNSUPPORTED: CommandUnsupported,
    mavlink.MAV_RESULT_FAILED: CommandFailed,
}
"""MAV_RESULT of a refusal -> the error raised for it (anything else: CommandFailed)."""
