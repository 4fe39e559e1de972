"""Latency-aware state prediction: where each vehicle will be when its next setpoint acts.

A ground station never sees the present. A position sample is ``age`` seconds old when
the tick reads it (the vehicle measured it, then it crossed the downlink), and a setpoint
sent now takes effect ``uplink`` seconds later. Over those ``age + uplink`` seconds the
vehicle keeps flying the setpoints already sent. The tick therefore plans from the state
the vehicle will have at the instant the new setpoint acts, not from the newest sample.

Two steps, vectorised over vehicles (sans-IO: the caller passes times, nothing here reads
a clock):

1. **Filter.** Each new sample ``(z_p, z_v)`` updates a position estimate. The estimate is
   propagated from the previous sample with the measured velocities (trapezoid) and then
   pulled towards ``z_p`` by the steady-state Kalman gain of that model::

       q = (sigma_v dt)^2,  r = sigma_p^2,  P- = (q + sqrt(q^2 + 4 q r)) / 2,  K = P- / (P- + r)

   so white position noise of ``sigma_p`` leaves an estimate error of ``sqrt(P- (1 - K))``
   (1.6 cm for sigma_p = 10 cm, sigma_v = 5 cm/s at 20 Hz). An innovation beyond
   ``RESET_GATE`` (a restart, a jump of the positioning system) resets the estimate to
   the sample. The velocity estimate is the newest measured velocity.
2. **Predict.** From the sample instant ``t - age`` to the effect instant ``t + uplink``
   the vehicle follows the setpoints sent so far (each acting ``uplink`` after it was
   sent) through PX4's velocity loop, as the vehicle model says
   (:class:`commander.response.ResponseModel`): a first-order lag of time constant
   ``tau`` (the default), whose exact solution over a piece of constant setpoint ``u``
   lasting ``h`` is::

       v(h) = u + (v - u) e^(-h/tau),   p(h) = p + u h + (v - u) tau (1 - e^(-h/tau))

   or PX4's velocity PID with the drag it does not compensate, whose state adds the
   integrator I (:meth:`ResponseModel.step`, also exact). Applied piece by piece (a loop
   over the few setpoints of the history, not over vehicles).
3. **Integrator (PX4 model only).** PX4's integrator is not reported, so it is
   estimated per vehicle and axis at the sample instant. Between two samples it is
   integrated as the vehicle does, ``I' = Ki (u - v)``, with the setpoints as the
   vehicle applied them (each from ``uplink`` after it was sent) and the trapezoid of
   the two measured velocities; this needs no drag, and holds whatever force (wind) acts.
   What it cannot know (the value at the start, a setpoint lost on the link, the noise
   it sums) is corrected towards the integrator the measured acceleration implies,
   ``I_a = (1 + D) a - P (u - v) + d v`` (``a`` the velocity difference of the two
   samples over their interval, ``u`` the mean applied setpoint, ``v`` the mean
   velocity; it is the mean integrator over the interval, compared with the estimate's
   at mid-interval), by a first-order filter of time constant ``INTEGRATOR_TIME``:
   ``I += (1 - exp(-h / T)) (I_a - I_mid)``. A steady wind w makes I_a = I + d w, which
   is the integrator that predicts the motion right.

   The gain: I_a differentiates the velocity noise, ``(1 + D) sigma_v / h`` per sample
   (24 m/s^2 x sigma_v at 20 Hz), but successive differences telescope, so the filtered
   estimate's error is ~``(1 + D) sigma_v / T`` whatever the rate: 0.03 m/s^2 for
   sigma_v = 0.05 m/s, D = 0.2 and T = 2 s, plus ~0.01 m/s^2 from the P (u - v) term.
   That moves a 0.3 s prediction by ~1 mm (gamma(0.3 s) ~ 0.04 s^2), while the
   integrated part carries the integrator's real changes at once; the correction only
   has to remove the start-up error (PX4 starts at 0 on the ground, the station at 0 at
   the first sample), which it does with time constant T. A vehicle not active (on the
   ground, out of the game) has I = 0.

What it cannot know: a setpoint lost on the link (the vehicle still flies the previous
one), wind, and a delay that changed since it was measured. :func:`uncertainty` turns the
remaining error into a per-vehicle margin that the safety filter adds to its distances.
"""

from __future__ import annotations

import math
import os

import numpy as np

from commander.kernels import jit, numba
from commander.response import ResponseModel, lag, lag_step

__all__ = ["INTEGRATOR_TIME", "Predictor", "accuracy_margin", "estimate_offset_sigma",
           "kalman_gain", "lag_step"]

RESET_GATE = 1.0
"""[m] an innovation this large is not noise: the estimate restarts from the sample."""

SIGMA_K = 2.0
"""Standard deviations of prediction error covered by :func:`uncertainty`."""


INTEGRATOR_TIME = 2.0
"""[s] Time constant of the correction of the integrator estimate towards the one the
measured acceleration implies (module doc, 3)."""

ACCURACY_RTOL = 1e-6
"""Relative excess of a reported variance over the mission's noise taken as rounding."""


ACCEL = numba is not None and not os.environ.get("IVYSWARM_NO_NUMBA")
"""Fold the samples into the filter (:meth:`Predictor.update`) by the compiled
:func:`_filter_kernel`, which gives the numpy path's bits (``ACCEL = False`` or
``IVYSWARM_NO_NUMBA=1`` runs the numpy one)."""


def _filter(t, age, z_p, z_v, active, p, v, t_prev, gain, gate):
    """The filter step of :meth:`Predictor.update` for each vehicle, with the numpy path's
    operations in its order (``np.linalg.norm`` of a row is ``sqrt((x x + y y) + z z)``).
    ``active`` (N,) bool, or (0,) for all. -> (p, v, t) after it, the vehicles stepped
    (fresh and not new) with their ``h`` [s], and the number of resets."""
    n = p.shape[0]
    out_p = p.copy()
    out_v = v.copy()
    out_t = t_prev.copy()
    step = np.zeros(n, dtype=np.bool_)
    h = np.zeros(n)
    resets = 0
    for i in range(n):
        t_s = t - age[i]
        fresh = t_s > t_prev[i] + 1e-9
        if active.shape[0] > 0:
            fresh = fresh and active[i]
        new = fresh and not math.isfinite(p[i, 0])
        hi = t_s - t_prev[i] if (fresh and not new) else 0.0
        half = 0.5 * hi
        p0 = p[i, 0] + half * (v[i, 0] + z_v[i, 0])
        p1 = p[i, 1] + half * (v[i, 1] + z_v[i, 1])
        p2 = p[i, 2] + half * (v[i, 2] + z_v[i, 2])
        e0 = z_p[i, 0] - p0
        e1 = z_p[i, 1] - p1
        e2 = z_p[i, 2] - p2
        jump = fresh and not new and math.sqrt((e0 * e0 + e1 * e1) + e2 * e2) > gate
        if jump:
            resets += 1
        step[i] = fresh and not new
        h[i] = hi
        if fresh:
            if new or jump:
                out_p[i, 0], out_p[i, 1], out_p[i, 2] = z_p[i, 0], z_p[i, 1], z_p[i, 2]
            else:
                out_p[i, 0] = p0 + gain * e0
                out_p[i, 1] = p1 + gain * e1
                out_p[i, 2] = p2 + gain * e2
            out_v[i, 0], out_v[i, 1], out_v[i, 2] = z_v[i, 0], z_v[i, 1], z_v[i, 2]
            out_t[i] = t_s
    return out_p, out_v, out_t, step, h, resets


_F64_MAX = float(np.finfo(np.float64).max)


def _bridge(t, uplink, p_est, v_est, t_est, times, ends):
    """The first part of :meth:`Predictor.predict_state` for the lag, with the numpy
    path's operations (``np.minimum``/``np.maximum`` as ``a if a < b or a != a else b``):
    the estimate with NaN -> 0 and +-inf -> +-max (``nan_to_num``), carried over the gap
    before the first remembered setpoint when that one still acts; and the flight time
    ``hs`` (K', N) under each setpoint from the first still acting on. Needs a finite ``t``
    and ``uplink`` (N,) and at least one setpoint. -> (p (N, 3), v (N, 3), hs, first)."""
    n = uplink.shape[0]
    t_eff = np.empty(n)
    start = np.empty(n)
    umax = -math.inf
    smin = math.inf
    for i in range(n):
        te = t + uplink[i]
        t_eff[i] = te
        st = t_est[i] if math.isfinite(t_est[i]) else te
        start[i] = st
        umax = uplink[i] if uplink[i] > umax else umax
        smin = st if st < smin else smin
    k_all = times.shape[0]
    first = 0  # np.searchsorted(ends + umax, smin, "right") of the ascending ends
    while first < k_all and not smin < ends[first] + umax:
        first += 1
    p = np.empty((n, 3))
    v = v_est.copy()
    for i in range(n):
        for d in range(3):
            x = p_est[i, d]
            p[i, d] = (0.0 if x != x else _F64_MAX if x == math.inf
                       else -_F64_MAX if x == -math.inf else x)
    if first == 0:  # before the first remembered setpoint the measured velocity holds
        for i in range(n):
            a, b = times[0] + uplink[i], t_eff[i]
            g = (a if a < b or a != a else b) - start[i]
            g = g if g > 0.0 or g != g else 0.0
            for d in range(3):
                p[i, d] = p[i, d] + v[i, d] * g
    hs = np.empty((k_all - first, n))
    for r in range(k_all - first):
        k = first + r
        for i in range(n):
            a, b = start[i], times[k] + uplink[i]
            lo = a if a > b or a != a else b
            a, b = t_eff[i], ends[k] + uplink[i]
            hi = a if a < b or a != a else b
            g = hi - lo
            hs[r, i] = g if g > 0.0 or g != g else 0.0
    return p, v, hs, first


def _lag_apply(p, v, u, h, decay, tau):
    """``response.lag_step`` in place, p, v, u (N, 3), h and decay = np.exp(-h / tau)
    (N,), with its operations in its order."""
    for i in range(p.shape[0]):
        e, hi = decay[i], h[i]
        for d in range(3):
            dv = v[i, d] - u[i, d]
            p[i, d] = (p[i, d] + u[i, d] * hi) + dv * (tau * (1.0 - e))
            v[i, d] = u[i, d] + dv * e


def _margins(t, uplink, t_est, fs, sv, k, radius, half, active, extra, out):
    """``Predictor.safety_margin`` into out (N,), with the numpy path's operations in its
    order (``np.maximum(x, y)`` as ``x if x > y or x != x else y``); ``active`` (N,) bool,
    or (0,) for all; ``extra`` (N,) added to the uncertainty, or (0,) for none."""
    every = active.shape[0] == 0
    plus = extra.shape[0] != 0
    for i in range(out.shape[0]):
        x = (t + uplink[i]) - (t_est[i] if math.isfinite(t_est[i]) else t)
        lead = x if x > 0.0 or x != x else 0.0
        u = k * (fs + sv * lead)
        if plus:
            u = u + extra[i]
        y = (radius + u) - half
        y = 0.0 if 0.0 > y else y
        out[i] = y if every or active[i] else 0.0


_margins_kernel = jit(_margins)
_bridge_kernel = jit(_bridge)
_lag_apply_kernel = jit(_lag_apply)
_filter_kernel = jit(_filter)


def _plan(t, age, z_p, z_v, active, p, v, t_est, gain, gate, uplink, times, fs, sv, k,
          radius, half, extra, tau, p_out, v_out, hs, ex, margin, info):
    """:meth:`Predictor.plan`'s first part for the lag, by the kernels above in the order
    of ``update``, ``predict_state`` and ``safety_margin``: the filter step into the state
    p, v, t_est in place, the bridge into p_out, v_out (N, 3) and the flight times under
    the setpoints still acting into hs (K', N) with ex = (-hs) / tau beside them (numpy's
    exp is taken outside), the margins into margin (N,). ``active`` (N,) bool, or (0,) for
    all; ``times`` (K,) the send times of the remembered setpoints, K >= 1. info receives
    [resets, first, K']. False (nothing done): an uplink is not finite."""
    n = p.shape[0]
    for i in range(n):
        if not math.isfinite(uplink[i]):
            return False
    f_p, f_v, f_t, _, _, resets = _filter_kernel(t, age, z_p, z_v, active, p, v, t_est,
                                                 gain, gate)
    p[:] = f_p
    v[:] = f_v
    t_est[:] = f_t
    k_all = times.shape[0]
    ends = np.empty(k_all)
    for r in range(k_all - 1):
        ends[r] = times[r + 1]
    ends[k_all - 1] = np.inf
    b_p, b_v, b_hs, first = _bridge_kernel(t, uplink, p, v, t_est, times, ends)
    p_out[:] = b_p
    v_out[:] = b_v
    rows = b_hs.shape[0]
    for r in range(rows):
        for i in range(n):
            h = b_hs[r, i]
            hs[r, i] = h
            ex[r, i] = -h / tau
    _margins_kernel(t, uplink, t_est, fs, sv, k, radius, half, active, extra, margin)
    info[0] = resets
    info[1] = first
    info[2] = rows
    return True


def _lag_rows(p, v, us, hs, decay, rows, tau):
    """``_lag_apply`` of the setpoints us[r] for r < rows in turn, in place."""
    for r in range(rows):
        _lag_apply_kernel(p, v, us[r], hs[r], decay[r], tau)


_plan_kernel = jit(_plan)
_lag_rows_kernel = jit(_lag_rows)
_NO_ACTIVE = np.zeros(0, dtype=bool)
_NO_EXTRA = np.zeros(0)


def _f64(a: object, shape: tuple[int, ...]) -> bool:
    return type(a) is np.ndarray and a.dtype == np.float64 and a.shape == shape


_F8 = np.dtype(np.float64)
_B1 = np.dtype(np.bool_)


def _c64(a: object, shape: tuple[int, ...], dtype: np.dtype = _F8) -> bool:
    """A C-contiguous array of ``shape`` and the native ``dtype`` (what the compiled plan
    reads; the dtype by identity first, the cheap test, then by value: an unpickled
    array's is another instance)."""
    return (type(a) is np.ndarray and (a.dtype is dtype or a.dtype == dtype)
            and a.shape == shape and a.flags.c_contiguous)


def _per_vehicle(x: object, n: int) -> np.ndarray:
    """``np.broadcast_to(np.asarray(x, dtype=float), (n,))``; an (n,) float array as it is."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,):
        return x
    return np.broadcast_to(np.asarray(x, dtype=float), (n,))


def nan_to_num(x: np.ndarray) -> np.ndarray:
    """``np.nan_to_num(x)`` (a copy, NaN -> 0, +-inf -> +-max), in one pass over ``x``
    when it is all finite (the common case)."""
    if np.isfinite(x).all():
        return np.array(x, copy=True)
    return np.nan_to_num(x)


def estimate_offset_sigma(accuracy: np.ndarray, sigma_p: float) -> np.ndarray:
    """Per-axis standard deviation [m], (N,), of the part of each vehicle's reported
    position error that the white noise ``sigma_p`` (per axis) does not explain.

    ``accuracy`` (N,) [m]: the autopilot's 1-STD horizontal accuracy (ESTIMATOR_STATUS
    ``pos_horiz_accuracy``: the root of the north and east variances, so sqrt(2) sigma_p
    for white noise alone); NaN where unknown, which gives 0. An estimator's error is
    mostly a slowly varying offset (PX4 EKF2 on SIH: 0.2 m median, 0.8 m p95, changing
    over tens of seconds), which averaging samples does not shrink: it is added to the
    margin whole, not through the filter's gain.
    """
    a = np.nan_to_num(np.asarray(accuracy, dtype=float), nan=0.0, posinf=0.0)
    # A report of the white noise itself, rounded (MAVLink sends float32), adds nothing.
    explained = sigma_p * sigma_p * (1.0 + ACCURACY_RTOL) + 1e-12
    return np.sqrt(np.maximum(0.5 * a * a - explained, 0.0))


def accuracy_margin(accuracy: np.ndarray, sigma_p: float) -> np.ndarray:
    """What each vehicle's reported accuracy adds to its safety distances [m], (N,):
    ``SIGMA_K`` standard deviations of :func:`estimate_offset_sigma`, as
    :func:`Predictor.uncertainty` counts the filtered noise."""
    return SIGMA_K * estimate_offset_sigma(accuracy, sigma_p)


def kalman_gain(sigma_p: float, sigma_v: float, dt: float) -> tuple[float, float]:
    """Steady-state gain and posterior error std [m] of the position filter.

    Model: position integrates the measured velocity (error ``sigma_v`` per sample, over
    ``dt``), measured with white noise ``sigma_p``. No position noise: gain 1, error 0.
    """
    r = sigma_p * sigma_p
    if r <= 0.0:
        return 1.0, 0.0
    q = (sigma_v * dt) ** 2
    if q <= 0.0:
        q = 1e-12  # a perfect velocity still lets the estimate follow slowly
    prior = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
    gain = prior / (prior + r)
    return gain, math.sqrt(prior * (1.0 - gain))


class Predictor:
    """Filtered, delay-compensated state of N vehicles, with the setpoints sent so far.

    ``tau``: PX4's velocity response time [s]; ``dt``: control period [s]; ``sigma_p``,
    ``sigma_v``: the positioning noise [m, m/s] the filter is tuned for; ``max_lead``: the
    longest age + uplink it must bridge [s] (setpoints older than that are forgotten);
    ``model``: the vehicle model (None: the lag of ``tau``); ``integrator_time``: T of the
    integrator estimate's correction [s] (module doc, 3).
    """

    def __init__(self, n: int, dt: float, tau: float, sigma_p: float, sigma_v: float,
                 max_lead: float = 2.0, model: ResponseModel | None = None,
                 integrator_time: float = INTEGRATOR_TIME):
        self.n, self.dt, self.tau = n, dt, tau
        self.model = lag(tau) if model is None else model
        self.integrator_time = float(integrator_time)
        self.sigma_p, self.sigma_v = sigma_p, sigma_v
        self.gain, self.filtered_sigma = kalman_gain(sigma_p, sigma_v, dt)
        self._keep = max(2, math.ceil(max_lead / dt) + 2)
        # The setpoints sent, oldest first: rows r0..r1 of a ring of twice the _keep
        # remembered (moved to the front when it is full).
        self._ring_t = np.empty(2 * self._keep)  # send times
        self._ring_u = np.empty((2 * self._keep, n, 3))  # setpoints
        self._r0 = self._r1 = 0
        self._hs = np.empty((self._keep, n))  # plan's flight times under each setpoint
        self._ex = np.empty((self._keep, n))  # and their decays
        self._info = np.zeros(3, dtype=np.int64)
        self._sched: tuple[np.ndarray, np.ndarray] | None = None  # _schedule() until sent()
        self._p = np.full((n, 3), np.nan)  # (N, 3) estimate at the sample instant
        self._v = np.zeros((n, 3))  # (N, 3) last measured velocity
        self._t = np.full(n, -np.inf)  # (N,) sample instant of the estimate
        self._i = np.zeros((n, 3))  # (N, 3) integrator estimate at the sample instant
        self._uplink = np.zeros(n)  # (N,) the last uplink delay given [s]
        self.resets = 0
        """Estimates restarted from a sample (first sample excluded)."""

    def sent(self, t: float, v_cmd: np.ndarray) -> None:
        """The setpoints ``v_cmd`` (N, 3) went out at tick time ``t``."""
        r0, r1 = self._r0, self._r1
        if r1 == self._ring_t.shape[0]:
            m = r1 - r0
            self._ring_t[:m] = self._ring_t[r0:r1]
            self._ring_u[:m] = self._ring_u[r0:r1]
            r0, r1 = 0, m
        self._ring_t[r1] = float(t)
        self._ring_u[r1] = v_cmd
        r1 += 1
        self._r0, self._r1 = max(r0, r1 - self._keep), r1
        self._sched = None

    def _setpoint(self, k: int) -> np.ndarray:
        """The k-th remembered setpoint (N, 3), oldest first (read it, do not write)."""
        return self._ring_u[self._r0 + k]

    def update(self, t: float, positions: np.ndarray, velocities: np.ndarray,
               age: np.ndarray, active: np.ndarray | None = None,
               uplink: np.ndarray | None = None) -> np.ndarray:
        """Fold in the newest samples (N, 3) measured at ``t - age`` (N,) of the ``active``
        (N,) vehicles (None: all); a sample no newer than the estimate leaves it alone.
        ``uplink`` (N,) [s]: when the setpoints took effect after they were sent, for the
        integrator estimate (None: the last given to :meth:`predict`, else 0). Returns the
        filtered positions at the sample instants, (N, 3)."""
        t_s = t - age  # (N,)
        z_p = np.asarray(positions, dtype=float)
        z_v = np.asarray(velocities, dtype=float)
        if ACCEL and isinstance(t, float | int) and _f64(z_p, (self.n, 3)) \
                and _f64(z_v, (self.n, 3)) and _f64(t_s, (self.n,)) and (
                    active is None or (type(active) is np.ndarray
                                       and active.dtype == np.bool_
                                       and active.shape == (self.n,))):
            c = np.ascontiguousarray
            p, v, t_new, step, h, resets = _filter_kernel(
                float(t), c(np.asarray(age, dtype=float)), c(z_p), c(z_v),
                _NO_ACTIVE if active is None else c(active), self._p, self._v, self._t,
                float(self.gain), float(RESET_GATE))
            self.resets += int(resets)
            if not self.model.is_lag:
                if uplink is not None:
                    self._uplink = _per_vehicle(uplink, self.n).copy()
                self._integrate(step, h, t_s, z_v, active)
            self._p, self._v, self._t = p, v, t_new
            return self._p.copy()
        fresh = t_s > self._t + 1e-9
        if active is not None:
            fresh &= active
        new = fresh & ~np.isfinite(self._p[:, 0])
        h = np.where(fresh & ~new, t_s - self._t, 0.0)[:, None]
        prior = self._p + 0.5 * h * (self._v + z_v)
        innov = z_p - prior
        jump = fresh & ~new & (np.linalg.norm(innov, axis=1) > RESET_GATE)
        self.resets += int(jump.sum())
        upd = np.where((new | jump)[:, None], z_p, prior + self.gain * innov)
        if not self.model.is_lag:
            if uplink is not None:
                self._uplink = _per_vehicle(uplink, self.n).copy()
            self._integrate(fresh & ~new, h[:, 0], t_s, z_v, active)
        self._p = np.where(fresh[:, None], upd, self._p)
        self._v = np.where(fresh[:, None], z_v, self._v)
        self._t = np.where(fresh, t_s, self._t)
        return self._p.copy()

    def _integrate(self, step: np.ndarray, h: np.ndarray, t_s: np.ndarray, z_v: np.ndarray,
                   active: np.ndarray | None) -> None:
        """Carry the integrator estimate of the vehicles ``step`` (N,) from their previous
        sample instant to ``t_s`` (N,), ``h`` (N,) later, where the velocity measured is
        ``z_v`` (N, 3) (module doc, 3); zero it for vehicles not ``active``."""
        model, up = self.model, self._uplink
        t0 = t_s - h
        applied = np.zeros((self.n, 3))  # (N, 3) integral of the applied setpoint
        covered = np.zeros(self.n)  # (N,) part of the interval with a known setpoint [s]
        if self._r1 > self._r0 and np.count_nonzero(step):
            times, ends = self._schedule()
            # Only the setpoints acting somewhere in some vehicle's interval.
            first = int(np.searchsorted(ends, float((t0 - up)[step].min()), "right"))
            last = int(np.searchsorted(times, float((t_s - up)[step].max()), "left"))
            for k in range(first, last):
                lo = np.maximum(t0, times[k] + up)
                hi = np.minimum(t_s, ends[k] + up)
                w = np.where(step, np.maximum(hi - lo, 0.0), 0.0)
                applied += self._setpoint(k) * w[:, None]
                covered += w
        v_mean = 0.5 * (self._v + z_v)  # (N, 3)
        # Where no setpoint is known the vehicle is taken to hold the integrator.
        incr = model.integrator_rate(applied, covered[:, None] * v_mean)  # Ki int (u - v)
        full = step & (covered >= h - 1e-9) & (h > 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            hh = np.where(full, h, 1.0)[:, None]
            accel = (z_v - self._v) / hh
            implied = model.implied_integrator(accel, applied / hh, v_mean)
        mid = self._i + 0.5 * incr
        gain = -np.expm1(-h / self.integrator_time)[:, None]  # (N, 1)
        corr = np.where(full[:, None], gain * (implied - mid), 0.0)
        new_i = np.where(step[:, None], self._i + incr + corr, self._i)
        if active is not None:
            new_i = np.where(np.asarray(active, bool)[:, None], new_i, 0.0)
        self._i = nan_to_num(new_i)

    def _schedule(self) -> tuple[np.ndarray, np.ndarray]:
        """When each remembered setpoint was sent and when the next one was, (K,) each,
        ascending (the last: inf): setpoint k acts on [times[k] + uplink, ends[k] +
        uplink)."""
        if self._sched is None:  # built once per setpoint sent (read-only)
            times = self._ring_t[self._r0:self._r1].copy()
            ends = np.empty_like(times)  # np.append(times[1:], np.inf)
            ends[:-1] = times[1:]
            ends[-1:] = np.inf
            times.flags.writeable = False
            ends.flags.writeable = False
            self._sched = (times, ends)
        return self._sched

    @property
    def integrator(self) -> np.ndarray:
        """The integrator estimate at each vehicle's sample instant, (N, 3) [m/s^2] (zeros
        for the lag)."""
        return self._i.copy()

    def predict(self, t: float, uplink: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """State (p, v), each (N, 3), at ``t + uplink`` (N,): the instant a setpoint sent at
        ``t`` takes effect. Setpoint ``k`` acts from ``t_k + uplink`` on; before the first
        one remembered, the vehicle keeps its measured velocity."""
        p, v, _ = self.predict_state(t, uplink)
        return p, v

    def predict_state(self, t: float, uplink: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, I), each (N, 3), at ``t + uplink`` (N,), as :meth:`predict`; I is the
        velocity loop's integrator (zeros for the lag, which has none)."""
        uplink = _per_vehicle(uplink, self.n)
        self._uplink = uplink.copy()
        if (ACCEL and self._r1 > self._r0 and self.n and self.model.is_lag
                and isinstance(t, float | int) and math.isfinite(t) and uplink.flags.c_contiguous
                and bool(np.isfinite(uplink).all())):
            return self._predict_lag_compiled(float(t), uplink)
        t_eff = t + uplink  # (N,)
        p = nan_to_num(self._p)
        v = self._v.copy()
        i = self._i.copy()
        start = np.where(np.isfinite(self._t), self._t, t_eff)  # never sampled: no bridge
        if self._r1 == self._r0:
            return p + v * np.maximum(t_eff - start, 0.0)[:, None], v, i
        times, ends = self._schedule()
        # Only the setpoints still acting after the oldest sample instant matter (the rest
        # were flown before it).
        first = int(np.searchsorted(ends + float(uplink.max()), float(start.min()), "right"))
        if first == 0:  # before the first remembered setpoint the measured velocity holds
            p = p + v * np.maximum(np.minimum(times[0] + uplink, t_eff) - start, 0.0)[:, None]
        for k in range(first, len(times)):
            lo = np.maximum(start, times[k] + uplink)
            hi = np.minimum(t_eff, ends[k] + uplink)
            h = np.maximum(hi - lo, 0.0)
            p, v, i = self.model.step(p, v, i, self._setpoint(k), h)
        return p, v, i

    def _predict_lag_compiled(self, t: float, uplink: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`predict_state` of the lag by :func:`_bridge_kernel` and
        :func:`_lag_apply_kernel`, with numpy's exp in between: the same bits."""
        times, ends = self._schedule()
        p, v, hs, first = _bridge_kernel(t, uplink, self._p, self._v, self._t, times, ends)
        tau = float(self.model.tau)
        decay = np.exp(-hs / tau)  # (K', N), elementwise as lag_step's
        for r in range(hs.shape[0]):
            _lag_apply_kernel(p, v, self._setpoint(first + r), hs[r], decay[r], tau)
        return p, v, self._i.copy()

    def plan(self, t: float, positions: np.ndarray, velocities: np.ndarray, age: np.ndarray,
             active: np.ndarray | None, uplink: np.ndarray, radius: float, half: float,
             extra: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A control tick's use of the predictor in one call: ``update(t, positions,
        velocities, age, active, uplink)``, then ``predict_state(t, uplink)`` and
        ``safety_margin(t, uplink, radius, half, active, extra)`` -> (p, v, I, margin),
        the same bits. For the lag with setpoints remembered and C-contiguous float64
        arrays it runs compiled (:func:`_plan_kernel`, numpy's exp, :func:`_lag_rows_kernel`);
        otherwise it makes those three calls."""
        n = self.n
        if (ACCEL and self._r1 > self._r0 and n and self.model.is_lag
                and isinstance(t, float | int) and math.isfinite(t)
                and _c64(positions, (n, 3)) and _c64(velocities, (n, 3))
                and _c64(age, (n,)) and _c64(uplink, (n,))
                and (active is None or _c64(active, (n,), _B1))
                and (extra is None or _c64(extra, (n,)))):
            p = np.empty((n, 3))
            v = np.empty((n, 3))
            margin = np.empty(n)
            tau = float(self.model.tau)
            info = self._info
            if _plan_kernel(float(t), age, positions, velocities,
                            _NO_ACTIVE if active is None else active, self._p, self._v,
                            self._t, float(self.gain), float(RESET_GATE), uplink,
                            self._ring_t[self._r0:self._r1], float(self.filtered_sigma),
                            float(self.sigma_v), SIGMA_K, float(radius), float(half),
                            _NO_EXTRA if extra is None else extra, tau, p, v, self._hs,
                            self._ex, margin, info):
                resets, first, rows = info.tolist()
                self.resets += resets
                self._uplink = uplink.copy()
                decay = self._ex[:rows]
                np.exp(decay, out=decay)  # elementwise as lag_step's
                _lag_rows_kernel(p, v, self._ring_u[self._r0 + first:self._r1], self._hs,
                                 self._ex, rows, tau)
                return p, v, self._i.copy(), margin
        self.update(t, positions, velocities, age, active, uplink)
        p, v, i = self.predict_state(t, uplink)
        return p, v, i, self.safety_margin(t, uplink, radius, half, active, extra)

    def lead(self, t: float, uplink: np.ndarray) -> np.ndarray:
        """How far ahead of the newest sample the prediction reaches [s], (N,)."""
        return np.maximum(t + uplink - np.where(np.isfinite(self._t), self._t, t), 0.0)

    def safety_margin(self, t: float, uplink: np.ndarray, radius: float, half: float,
                      active: np.ndarray | None = None,
                      extra: np.ndarray | None = None) -> np.ndarray:
        """``np.maximum(0, radius + (uncertainty(lead(t, uplink)) + extra) - half)``, (N,)
        [m], 0 where not ``active`` (None: all; ``extra`` None: nothing added, e.g. the
        reported accuracy's ``accuracy_margin``): what the safety filter adds to each
        vehicle's distances (``commander.tick``). Compiled (:func:`_margins_kernel`, the
        same bits) for float64 arrays; the numpy expression is the reference."""
        if (ACCEL and isinstance(t, float | int) and _f64(uplink, (self.n,))
                and uplink.flags.c_contiguous and (active is None or (
                    type(active) is np.ndarray and active.dtype == np.bool_
                    and active.shape == (self.n,)))
                and (extra is None or _f64(extra, (self.n,)))):
            out = np.empty(self.n)
            _margins_kernel(float(t), uplink, self._t, float(self.filtered_sigma),
                            float(self.sigma_v), SIGMA_K, float(radius), float(half),
                            _NO_ACTIVE if active is None else np.ascontiguousarray(active),
                            _NO_EXTRA if extra is None else np.ascontiguousarray(extra), out)
            return out
        u = self.uncertainty(self.lead(t, uplink))
        if extra is not None:
            u = u + extra
        margin = np.maximum(0.0, radius + u - half)
        return margin if active is None else np.where(active, margin, 0.0)

    def uncertainty(self, lead: np.ndarray) -> np.ndarray:
        """Per-vehicle error margin [m], (N,): ``SIGMA_K`` standard deviations of the
        filtered position plus the velocity noise carried over the prediction ``lead``."""
        return SIGMA_K * (self.filtered_sigma + self.sigma_v * lead)
