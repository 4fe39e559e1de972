"""When a formation has arrived: one rule for the in-process simulator and ``swarm run``.

The ground station sees positions with the positioning noise on them (5 cm per axis
indoors, 10 cm class outdoors); requiring every vehicle under the tolerance at every tick
of a hold window is a test that a real flight of many vehicles almost never passes, since
one of them is always momentarily off by a noise spike. The rule therefore judges each
vehicle's **low-passed** slot error (time constant ``tau``), and over the hold window asks
each vehicle to be within the tolerance in at least ``share`` of the ticks:

    arrived at t  <=>  t - hold >= arrival time of the leader, and for every vehicle in
                       the formation: share of ticks in (t - hold, t] with
                       lowpass(|p_i - P_i|) <= tolerance  >=  share

The end of the mission (``end_time``) is the start of that window. Vehicles that left the
formation do not count; a vehicle that joins (re-enters) starts with a full window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from commander.params import check, param


@dataclass(frozen=True)
class ArrivalRule:
    """The arrival test's settings; the mission's ``simulation.arrival_*`` fields."""

    tolerance: float = param(0.2, unit="m", gt=0, doc=(
        "Low-passed slot error that counts as on the slot."))
    hold: float = param(1.0, unit="s", ge=0, doc="Length of the window.")
    share: float = param(0.9, gt=0, le=1, doc=(
        "Share of the window's ticks each vehicle must be within the tolerance."))
    tau: float = param(0.5, unit="s", gt=0, doc="Time constant of the error low-pass.")

    def __post_init__(self) -> None:
        check(self)


class ArrivalJudge:
    """Stateful arrival test over N vehicles, fed once per control tick of period ``dt``."""

    def __init__(self, n: int, dt: float, rule: ArrivalRule, arrival_time: float):
        self.rule = rule
        self.dt = float(dt)
        self.arrival_time = float(arrival_time)
        self.window = max(1, int(math.ceil(rule.hold / dt - 1e-9)))
        self._ok = np.zeros((self.window, n), dtype=bool)  # ring buffer of ticks
        self._seen = np.zeros(n, dtype=int)  # ticks in the buffer since the vehicle joined
        self._k = 0
        self.err_f = np.full(n, np.nan)  # (N,) low-passed slot error [m]
        self._gain = 1.0 - math.exp(-dt / rule.tau)
        self.end_time: float | None = None

    def update(self, t: float, err: np.ndarray, active: np.ndarray) -> bool:
        """Feed the slot errors (N,) [m] of tick time ``t``; True once arrived."""
        err = np.asarray(err, dtype=float)
        active = np.asarray(active, dtype=bool)
        fresh = active & ~np.isfinite(self.err_f)
        f = np.where(fresh, err, self.err_f + self._gain * (err - self.err_f))
        self.err_f = np.where(active & np.isfinite(err), f, np.where(active, self.err_f, np.nan))
        self._ok[self._k % self.window] = self.err_f <= self.rule.tolerance
        self._seen = np.where(active, np.minimum(self._seen + 1, self.window), 0)
        self._k += 1
        if not active.any() or t - (self.window - 1) * self.dt < self.arrival_time - 1e-9:
            return False
        full = self._seen[active] >= self.window
        share = self._ok[:, active].mean(axis=0)
        if np.all(full) and np.all(share >= self.rule.share - 1e-12):
            if self.end_time is None:
                self.end_time = t - (self.window - 1) * self.dt
            return True
        return False
