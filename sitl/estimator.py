"""What each vehicle believes about its own height: the estimator's altitude bias.

PX4's EKF2 holds height from the barometer, and on PX4 v1.15 SIH SITL the local z of a
vehicle standing on the ground starts at 0 at boot and then drifts away (0 to 1.7 m was
seen; at arming, home moved by 0.27 to 0.6 m), and keeps wandering slowly in flight.
Everything PX4 reports and everything it controls on is that estimate, so a vehicle told
to hover at 2.5 m hovers 2.5 m above where it *believes* the ground is.

The model, per vehicle ``i``: ``bias_i(t) = b_i (1 - exp(-t / tau)) + w_i(t)``, where
``b_i`` is drawn once (random sign, magnitude uniform in ``[0.45, 1] * max``, fitted to the
0.27..0.6 m seen at arming) and ``w_i`` is a random walk that moves only while the vehicle
flies (a few cm per minute). The estimate is ``truth + bias`` on the down axis (positive
bias: the vehicle believes it is lower than it is), so a vehicle that holds its estimate at
a setpoint sits ``-bias`` from it in truth.

Pure and vectorised over vehicles, like ``sitl.physics``: ``(N,)`` arrays [m, NED down];
randomness from the caller's ``numpy.random.Generator``; time is passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class DriftParams:
    """How the height estimate drifts (``max = 0`` switches the whole model off)."""

    max: float = 0.6
    """Largest settled bias magnitude [m]."""
    tau: float = 1.5
    """Time constant of the settling from boot [s]."""
    walk: float = 0.005
    """Random walk in flight [m / sqrt(s)]: about 4 cm RMS after a minute."""

    @property
    def enabled(self) -> bool:
        return self.max > 0.0 or self.walk > 0.0


@dataclass(frozen=True)
class Drift:
    """The drift state of N vehicles."""

    settled: np.ndarray
    """Bias each vehicle settles to [m, down], (N,)."""
    walk: np.ndarray
    """Accumulated in-flight random walk [m, down], (N,)."""


def initial_drift(n: int, params: DriftParams, rng: np.random.Generator) -> Drift:
    """Draw each vehicle's settled bias (random sign, ``[0.45, 1] * max`` in magnitude)."""
    if params.max <= 0.0:
        return Drift(settled=np.zeros(n), walk=np.zeros(n))
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    return Drift(settled=sign * params.max * rng.uniform(0.45, 1.0, n), walk=np.zeros(n))


def advance(drift: Drift, dt: float, flying: np.ndarray, params: DriftParams,
            rng: np.random.Generator) -> Drift:
    """The drift ``dt`` seconds later; ``flying`` (N,) bool: where the walk moves."""
    if params.walk <= 0.0 or dt <= 0.0 or not flying.any():
        return drift
    step = params.walk * np.sqrt(dt) * rng.standard_normal(drift.walk.shape[0])
    return replace(drift, walk=drift.walk + np.where(flying, step, 0.0))


def bias(drift: Drift, t: float, params: DriftParams) -> np.ndarray:
    """Height bias at time ``t`` since boot [m, down], (N,): estimate = truth + bias."""
    settle = 1.0 - np.exp(-max(t, 0.0) / params.tau) if params.tau > 0 else 1.0
    return drift.settled * settle + drift.walk


def bias_rate(drift: Drift, t: float, params: DriftParams) -> np.ndarray:
    """d(bias)/dt of the settling part [m/s, down], (N,): the estimate's vertical speed
    carries it too (the walk's rate is noise and left out)."""
    if params.tau <= 0:
        return np.zeros_like(drift.settled)
    return drift.settled / params.tau * np.exp(-max(t, 0.0) / params.tau)
