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
import os
from dataclasses import dataclass

import numpy as np

from commander.kernels import jit, numba
from commander.params import check, param

ACCEL = numba is not None and not os.environ.get("IVYSWARM_NO_NUMBA")
"""Run :meth:`ArrivalJudge.update` by the compiled :func:`_update_kernel`, which gives the
numpy path's bits (``ACCEL = False`` or ``IVYSWARM_NO_NUMBA=1`` runs the numpy one)."""


def _update(err, active, err_f, ok, row, seen, window, gain, tolerance, out_f, out_seen):
    """The per-vehicle part of :meth:`ArrivalJudge.update` with the numpy path's operations:
    the new low-passed errors into ``out_f`` (N,), the ring buffer's row ``row`` of ``ok``
    (W, N), the new window counts into ``out_seen`` (N,). Returns (any vehicle active,
    every active vehicle's window full, the fewest ticks within the tolerance over the
    window of an active vehicle)."""
    n = err.shape[0]
    any_active = False
    full = True
    fewest = window + 1
    for i in range(n):
        e, ef = err[i], err_f[i]
        if active[i]:
            f = e if not math.isfinite(ef) else ef + gain * (e - ef)
            nf = f if math.isfinite(e) else ef
            sn = seen[i] + 1
            sn = sn if sn < window else window
        else:
            nf = math.nan
            sn = 0
        out_f[i] = nf
        ok[row, i] = nf <= tolerance
        out_seen[i] = sn
    for i in range(n):
        if active[i]:
            any_active = True
            if out_seen[i] < window:
                full = False
            c = 0
            for w in range(ok.shape[0]):
                if ok[w, i]:
                    c += 1
            if c < fewest:
                fewest = c
    return any_active, full, fewest


_update_kernel = jit(_update)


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
        n = self.err_f.shape[0]
        if ACCEL and err.shape == (n,) and active.shape == (n,):
            return self._update_compiled(t, err, active)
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

    def _update_compiled(self, t: float, err: np.ndarray, active: np.ndarray) -> bool:
        """:meth:`update` by :func:`_update_kernel`: the same state and the same answer
        (a share of the window is a count of ticks over the window's length, exactly)."""
        out_f, out_seen = np.empty_like(self.err_f), np.empty_like(self._seen)
        any_active, full, fewest = _update_kernel(
            np.ascontiguousarray(err), np.ascontiguousarray(active), self.err_f, self._ok,
            self._k % self.window, self._seen, self.window, self._gain,
            float(self.rule.tolerance), out_f, out_seen)
        self.err_f, self._seen = out_f, out_seen
        self._k += 1
        if not any_active or t - (self.window - 1) * self.dt < self.arrival_time - 1e-9:
            return False
        if full and fewest / self.window >= self.rule.share - 1e-12:
            if self.end_time is None:
                self.end_time = t - (self.window - 1) * self.dt
            return True
        return False
