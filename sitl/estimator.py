"""What each vehicle believes about its own position: the estimator's height bias, and a
slowly varying horizontal bias (the ``estimate_error`` fault).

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

Horizontally, real PX4 SIH's EKF2 position was seen 0.2 m (median) to 0.8 m (p95) off
the truth, varying over tens of seconds, while it reported ``pos_horiz_accuracy`` of about
0.29 m in ESTIMATOR_STATUS. The model (:func:`initial_position_error`,
:func:`advance_position_error`): per vehicle and horizontal axis (north, east), a
first-order Gauss-Markov process with time constant ``tau`` and stationary standard
deviation ``sigma / sqrt(2)``, so that its horizontal RMS is ``sigma``; it starts from its
stationary distribution and is stepped exactly (``b' = a b + sqrt(1 - a^2) s w``,
``a = exp(-dt / tau)``), so its statistics do not depend on the step. There is no vertical
part (the height has its own bias above) and the velocity estimate does not carry it (its
rate is about ``sigma / tau``, a centimetre per second for the default ``tau``).

Pure and vectorised over vehicles, like ``sitl.physics``: ``(N,)`` arrays [m, NED down],
``(N, 2)`` arrays [m, north, east]; randomness from the caller's
``numpy.random.Generator``; time is passed in.
"""

from __future__ import annotations

import math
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


POSITION_ERROR_TAU = 20.0
"""Default time constant of the horizontal estimate bias [s] (tens of seconds on PX4 SIH)."""


def reported_accuracy(pos_noise: float, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What a vehicle reports of its estimate's 1-sigma error [m] (ESTIMATOR_STATUS), for
    white noise ``pos_noise`` per axis and a horizontal bias of RMS ``sigma`` (N,):
    (``pos_horiz_accuracy`` = sqrt(2 pos_noise^2 + sigma^2), the RMS over north and east as
    PX4's EKF2 computes it; ``pos_vert_accuracy`` = pos_noise, which leaves the baro drift
    out, as PX4 does), (N,) each."""
    sigma = np.asarray(sigma, dtype=float)
    return (np.sqrt(2.0 * pos_noise ** 2 + sigma ** 2),
            np.full(sigma.shape, float(pos_noise)))


def initial_position_error(sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Horizontal estimate bias drawn from its stationary distribution [m, north/east],
    (N, 2); ``sigma`` (N,) its horizontal RMS [m] (0: no bias, nothing drawn for it)."""
    sigma = np.asarray(sigma, dtype=float)
    if not sigma.any():
        return np.zeros((sigma.shape[0], 2))
    return (sigma / math.sqrt(2.0))[:, None] * rng.standard_normal((sigma.shape[0], 2))


def advance_position_error(bias: np.ndarray, dt: float, sigma: np.ndarray, tau: np.ndarray,
                           rng: np.random.Generator) -> np.ndarray:
    """The horizontal bias ``dt`` seconds later, (N, 2): exact Gauss-Markov step per axis;
    ``sigma`` (N,) horizontal RMS [m], ``tau`` (N,) time constant [s] (> 0)."""
    sigma = np.asarray(sigma, dtype=float)
    if dt <= 0.0 or not sigma.any():
        return bias
    a = np.exp(-dt / np.asarray(tau, dtype=float))  # (N,)
    kick = sigma / math.sqrt(2.0) * np.sqrt(1.0 - a * a)  # (N,)
    return a[:, None] * bias + kick[:, None] * rng.standard_normal(bias.shape)
