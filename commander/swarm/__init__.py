"""Fleet orchestration: one mission from connect to disarm, over MAVLink, with failsafes.

Where each concern lives (imports go downwards only: ``run`` uses the others, none of
them uses ``run``):

``run``        :class:`SwarmRun` - set-up, the clock, the control loop, applying the
               failsafe actions, the abort path; :func:`main` with the signal handlers.
``phases``     connect, preflight, arm, home refresh, takeoff, offboard, land: each with
               a timeout and a report naming the vehicle and PX4's reason.
``summary``    outcome, exit codes, metrics, summary.json and the figures.
``display``    what the operator sees (a live fleet table, event lines, JSON lines, or
               nothing).
``emulator``   the bundled emulator fleet and its free ports.

The failsafe rules themselves are pure functions in :mod:`commander.failsafe`; the
control law is :mod:`commander.tick`, shared with the in-process simulator. With no
connection given the bundled emulator (``sitl.fleet``) flies in this process; its true
state is recorded next to what the vehicles report, and the metrics use it.
"""

from __future__ import annotations

import os

from .display import Display
from .emulator import free_port_base
from .phases import PhaseFailed
from .run import MissionAborted, RunOptions, RunResult, SwarmRun, main
from .summary import EXIT_CODES


def speed_from_env(flag: float | None) -> float:
    if flag is not None:
        return flag
    return float(os.environ.get("PX4_SIM_SPEED_FACTOR", "1"))


__all__ = ["EXIT_CODES", "Display", "MissionAborted", "PhaseFailed", "RunOptions",
           "RunResult", "SwarmRun", "free_port_base", "main", "speed_from_env"]
