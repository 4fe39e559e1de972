"""Compiled (numba) kernels of :mod:`sitl.physics`: the same floating-point operations,
in the same order, as the numpy reference code there, so the results are bit-identical.

:func:`advance` does ``k`` substeps of position, velocity, acceleration and gusts for all
vehicles in one call; :func:`yaw_error_arg` and :func:`yaw_next_arg` do the yaw loop up
to its two angle wraps. Each wrap, ``np.angle(np.exp(1j * x))``, is
``arctan2(sin(x + 0), cos(x + 0))``: numpy's complex exp is libm's ``cexp``, whose parts
are libm's ``sin`` and ``cos`` (which numba calls too), but numpy's ``arctan2`` may be a
vectorised (SVML) one that differs from libm's in the last bit, so the caller applies
``np.arctan2`` itself to the ``(sin, cos)`` rows these kernels return.

The numpy semantics copied here (checked by ``tests/test_physics.py``):

* ``np.nan_to_num``: NaN -> 0, +-inf -> +-DBL_MAX.
* ``np.minimum(a, b)`` / ``np.maximum``: NaN if either is NaN, else ``a < b ? a : b``
  (``a > b ? a : b``), so a tie, e.g. -0 against +0, gives ``b``.
* ``np.clip(x, lo, hi)``: ``min(max(x, lo), hi)`` with NaN from ``x`` or from a bound.
* ``np.linalg.norm`` of two columns: ``sqrt(x * x + y * y)``.
* ``sum(axis=0)`` of the downwash pushes: a sequential sum over the upper vehicle ``i``;
  only the nonzero (hence positive) terms change it, so the neighbour search below adds
  those in increasing ``i``.
* ``x + 0.0`` is kept wherever numpy adds a zero (``np.where(..., 0.0) + drag``, the
  downwash and gravity terms, the imaginary part of ``1j * x``): it turns -0 into +0.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; numpy remains a full path
    numba = None

AVAILABLE = numba is not None

DBL_MAX = np.finfo(np.float64).max
GRAVITY = 9.80665  # [m/s^2], as sitl.physics.GRAVITY
BRUTE_MAX = 48  # below this many vehicles every downwash pair is tried


def _jit(fn):
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy")(fn)


def _jit_inline(fn):
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy",
                      inline="always")(fn)


@_jit_inline
def _nan_to_num(x: float) -> float:
    if math.isnan(x):
        return 0.0
    if math.isinf(x):
        return DBL_MAX if x > 0.0 else -DBL_MAX
    return x


@_jit_inline
def _minimum(a: float, b: float) -> float:
    if math.isnan(a):
        return a
    if math.isnan(b):
        return b
    return a if a < b else b


@_jit_inline
def _maximum(a: float, b: float) -> float:
    if math.isnan(a):
        return a
    if math.isnan(b):
        return b
    return a if a > b else b


@_jit_inline
def _clip(x: float, lo: float, hi: float) -> float:
    t = x if (math.isnan(x) or x > lo) else lo
    return t if (math.isnan(t) or t < hi) else hi


@_jit_inline
def _insert(buf_i, buf_p, c, i, p):
    """Insert push ``p`` of vehicle ``i`` into the ``c`` pushes in ``buf_*``, kept sorted
    by vehicle; returns the new count."""
    b = c
    while b > 0 and buf_i[b - 1] > i:
        buf_i[b] = buf_i[b - 1]
        buf_p[b] = buf_p[b - 1]
        b -= 1
    buf_i[b] = i
    buf_p[b] = p
    return c + 1


@_jit_inline
def _near(dx, dy, radius):
    """``hypot(dx, dy) < radius``, the reference's ``np.hypot``, tried only when each
    offset is below ``radius``: ``hypot`` is at least each of them (a faithfully rounded
    value above ``|dx|``, which is a float, is not below it), so the test is the same."""
    return abs(dx) < radius and abs(dy) < radius and math.hypot(dx, dy) < radius


@_jit_inline
def _finite3(pos, i):
    return math.isfinite(pos[i, 0]) and math.isfinite(pos[i, 1]) and math.isfinite(pos[i, 2])


@_jit
def _downwash(pos, active, radius, depth, accel, order, buf_i, buf_p, out):
    """``physics.downwash_accel`` into ``out`` (N,): for each vehicle j the sum over the
    active vehicles i above it, in increasing i.

    Small fleets try every pair; larger ones only the active vehicles in the 3 x 3 grid
    cells around j (:func:`_downwash_grid`). A vehicle with a NaN or infinite coordinate
    neither pushes nor is pushed, as in the reference, where every comparison fails."""
    n = pos.shape[0]
    for j in range(n):
        out[j] = 0.0
    if radius <= 0.0 or n < 2:
        return
    if n < BRUTE_MAX:
        for j in range(n):
            s = 0.0
            for i in range(n):
                if active[i]:
                    dz = pos[j, 2] - pos[i, 2]
                    if dz > 0.0 and dz < depth and _near(pos[j, 0] - pos[i, 0],
                                                         pos[j, 1] - pos[i, 1], radius):
                        s += accel * (1.0 - dz / depth)
            out[j] = s
        return
    m = 0
    for i in range(n):
        if active[i] and _finite3(pos, i):
            order[m] = i
            m += 1
    if m == 0:
        return
    cand = order[:m]
    if _downwash_grid(pos, cand, radius, depth, accel, buf_i, buf_p, out):
        return
    for j in range(n):  # coordinates too large for the grid: every pair, as above
        s = 0.0
        for a in range(m):
            i = cand[a]
            dz = pos[j, 2] - pos[i, 2]
            if dz > 0.0 and dz < depth and _near(pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1],
                                                 radius):
                s += accel * (1.0 - dz / depth)
        out[j] = s


@_jit_inline
def _cell_side(extent, radius, cells):
    """Side of a grid cell over ``extent`` metres: ``2 * radius``, or longer so that the
    extent spans at most about ``cells`` cells."""
    return max(2.0 * radius, extent / cells)


@_jit
def _downwash_grid(pos, cand, radius, depth, accel, buf_i, buf_p, out):
    """The grid search of :func:`_downwash`; False (nothing done) for coordinates too
    large for it.

    Cells are at least 2 * radius on a side, so every vehicle within ``radius`` of j
    horizontally is in j's cell or a neighbour: its offsets are below ``radius`` (an
    offset rounds below ``radius`` only if it is below it, and ``hypot`` is at least
    each offset), so it is less than half a cell away, and its cell index, the floor of
    coordinate / side, is rounded by less than 1/8 of a cell while |coordinate / side|
    < 2**50. Cells are longer when the fleet spans many more of them than it has
    active vehicles."""
    n, m = pos.shape[0], cand.shape[0]
    big = 2.0**50
    x0 = y0 = np.inf
    x1 = y1 = -np.inf
    for a in range(m):
        x, y = pos[cand[a], 0], pos[cand[a], 1]
        x0, x1 = min(x0, x), max(x1, x)
        y0, y1 = min(y0, y), max(y1, y)
    ex, ey = x1 - x0, y1 - y0
    if not (math.isfinite(ex) and math.isfinite(ey)):
        return False
    budget = 4.0 * m + 16.0  # cells
    natural_x, natural_y = ex / (2.0 * radius) + 1.0, ey / (2.0 * radius) + 1.0
    if natural_x * natural_y <= budget:
        sx = sy = 2.0 * radius
    elif natural_y * natural_y < budget:
        sy = 2.0 * radius
        sx = _cell_side(ex, radius, budget / natural_y)
    elif natural_x * natural_x < budget:
        sx = 2.0 * radius
        sy = _cell_side(ey, radius, budget / natural_x)
    else:
        sx = _cell_side(ex, radius, math.sqrt(budget))
        sy = _cell_side(ey, radius, math.sqrt(budget))
    fx0, fx1, fy0, fy1 = x0 / sx, x1 / sx, y0 / sy, y1 / sy
    if not (abs(fx0) < big and abs(fx1) < big and abs(fy0) < big and abs(fy1) < big):
        return False
    cx0, cy0 = math.floor(fx0), math.floor(fy0)
    nx = int(math.floor(fx1) - cx0) + 1
    ny = int(math.floor(fy1) - cy0) + 1
    # Linked lists of the candidates per cell, each in increasing i.
    head = np.full(nx * ny, -1, dtype=np.int64)
    nxt = np.empty(n, dtype=np.int64)
    for a in range(m - 1, -1, -1):
        i = cand[a]
        cell = (int(math.floor(pos[i, 0] / sx) - cx0) * ny
                + int(math.floor(pos[i, 1] / sy) - cy0))
        nxt[i] = head[cell]
        head[cell] = i
    for j in range(n):
        if not _finite3(pos, j):
            continue
        xj, yj, zj = pos[j, 0], pos[j, 1], pos[j, 2]
        fx, fy = xj / sx, yj / sy
        if not (abs(fx) < big and abs(fy) < big):
            continue  # more than a cell away from every candidate
        kx = int(math.floor(fx) - cx0)
        ky = int(math.floor(fy) - cy0)
        c = 0
        for gx in range(max(kx - 1, 0), min(kx + 2, nx)):
            for gy in range(max(ky - 1, 0), min(ky + 2, ny)):
                i = head[gx * ny + gy]
                while i >= 0:
                    dz = zj - pos[i, 2]
                    if dz > 0.0 and dz < depth and _near(xj - pos[i, 0], yj - pos[i, 1],
                                                         radius):
                        c = _insert(buf_i, buf_p, c, i, accel * (1.0 - dz / depth))
                    i = nxt[i]
        s = 0.0
        for b in range(c):
            s += buf_p[b]
        out[j] = s
    return True


@_jit
def downwash(pos, active, radius, depth, accel):
    """``physics.downwash_accel`` (N,) [m/s^2] for a C-contiguous (N, 3) ``pos``."""
    n = pos.shape[0]
    out = np.empty(n)
    _downwash(pos, active, radius, depth, accel, np.empty(n, dtype=np.int64),
              np.empty(n, dtype=np.int64), np.empty(n), out)
    return out


# Layout of the coefficient vector ``coef`` (``physics._packed``).
WIND, GAINS, VEL_LIM, ACC_LIM, VEL_TAU, DRAG, DOWNWASH, YAW_P, YAW_RATE_MAX = (
    0, 3, 6, 9, 12, 13, 14, 17, 18)
# The 'px4' velocity loop: PX4 (1 = on), P, I, D per axis, the horizontal anti-windup gain
# 2 / P, and the horizontal, upward and downward acceleration limits.
PX4, PX4_P, PX4_I, PX4_D, PX4_ARW, PX4_ACC = 19, 20, 23, 26, 29, 30
NO_NOISE = np.empty((0, 0, 3))
_NO_LIMITS_K = np.empty((0, 3))
_NO_GAINS_K = np.empty((0, 6))


@_jit
def advance(pos0, vel0, gust0, acc0, int0, ground_z, vel_sp, pos_sp, on, limits,
            loop_gains, yaw_sp, noise, k, h, decay, gust_c, coef):
    """``k`` substeps of ``h`` seconds of ``physics._substep`` without the yaw.

    ``limits`` (N, 3) are per-vehicle speed limits, or (0, 3) for those of ``coef``;
    ``noise`` (k, N, 3) the gusts' standard normal draws, or (0, 0, 3) without gusts
    (then ``decay`` and ``gust_c`` are unused); ``acc0`` the acceleration of the substep
    before and ``int0`` the integrator of the 'px4' velocity loop, both (N, 3) (unused by
    the lag), and ``loop_gains`` its per-vehicle gains (N, 6), or (0, 6) for those of
    ``coef``. Returns new (pos, vel, acc, gust, integrator) and whether any ``yaw_sp``
    is finite (``gust0`` itself without gusts, ``int0`` itself with the lag)."""
    n = pos0.shape[0]
    gusts = noise.shape[0] > 0
    pos = pos0.copy()
    vel = vel0.copy()
    px4 = coef[PX4] > 0.0
    acc = acc0.copy() if px4 else np.zeros((n, 3))
    vint = int0.copy() if px4 else int0
    gust = gust0.copy() if gusts else gust0
    _substeps(pos, vel, acc, gust, vint, ground_z, vel_sp, pos_sp, on, limits, loop_gains,
              noise, 0, k, h, decay, gust_c, coef, _scratch(n))
    any_yaw_sp = False
    for i in range(yaw_sp.shape[0]):
        if math.isfinite(yaw_sp[i]):
            any_yaw_sp = True
            break
    return pos, vel, acc, gust, vint, any_yaw_sp


@_jit
def _scratch(n):
    """Work arrays of :func:`_substeps` for ``n`` vehicles."""
    return (np.empty(n, dtype=np.bool_), np.empty(n), np.empty(n, dtype=np.int64),
            np.empty(n, dtype=np.int64), np.empty(n))


@_jit
def advance_pieces(pos0, vel0, gust0, acc0, int0, ground_z, sp0, sp1, sp2, sp3, pos_sp, on,
                   pieces, noise, snap, coef):
    """Consecutive calls of :func:`advance` in one: piece ``p`` is ``k = pieces[p, 0]``
    substeps of ``h = pieces[p, 1]`` seconds under the velocity setpoint ``sp<j>`` (N, 3),
    ``j = pieces[p, 4]`` (0 to 3), with ``decay = pieces[p, 2]`` and ``gust_c =
    pieces[p, 3]`` of its gusts;
    ``pos_sp`` and ``on`` are those of every piece, and the speed limits and loop gains
    those of ``coef``. ``noise`` (sum of k, N, 3): every piece's gust draws one after the
    other, or (0, 0, 3) without gusts; ``acc0`` and ``int0`` as in :func:`advance`, (N, 3)
    each (zeros for the lag).

    Returns ``out`` (10, N, 3): pos, vel, acc, gust and integrator after the last piece,
    then the same before piece ``snap`` (after the last one for ``snap`` = P; not set for
    ``snap`` < 0). The same bits as the pieces one by one: each call of ``advance`` starts
    from the state the one before returned, and reads ``acc0`` only in the 'px4' loop."""
    n = pos0.shape[0]
    gusts = noise.shape[0] > 0
    px4 = coef[PX4] > 0.0
    out = np.empty((10, n, 3))
    pos, vel, acc, gust, vint = out[0], out[1], out[2], out[3], out[4]
    pos[:] = pos0
    vel[:] = vel0
    if px4:
        acc[:] = acc0
        vint[:] = int0
    else:
        acc[:] = 0.0
        vint[:] = 0.0
    gust[:] = gust0
    scratch = _scratch(n)
    s0 = 0
    n_pieces = pieces.shape[0]
    for p in range(n_pieces):
        if p == snap:
            out[5:10] = out[0:5]
        k = int(pieces[p, 0])
        j = pieces[p, 4]
        vel_sp = sp0 if j == 0.0 else sp1 if j == 1.0 else sp2 if j == 2.0 else sp3
        _substeps(pos, vel, acc, gust, vint, ground_z, vel_sp, pos_sp, on, _NO_LIMITS_K,
                  _NO_GAINS_K, noise, s0 if gusts else 0, k, pieces[p, 1], pieces[p, 2],
                  pieces[p, 3], coef, scratch)
        if gusts:
            s0 += k
    if snap == n_pieces:
        out[5:10] = out[0:5]
    return out


@_jit
def _substeps(pos, vel, acc, gust, vint, ground_z, vel_sp, pos_sp, on, limits, loop_gains,
              noise, s0, k, h, decay, gust_c, coef, scratch):
    """``k`` substeps of :func:`advance` in place on ``pos``, ``vel``, ``acc``, ``gust``
    (only with gusts: then ``noise[s0:s0 + k]`` are their draws) and ``vint`` (only in
    the 'px4' loop)."""
    n = pos.shape[0]
    gusts = noise.shape[0] > 0
    px4 = coef[PX4] > 0.0
    kp = coef[PX4_P:PX4_P + 3].copy()
    ki = coef[PX4_I:PX4_I + 3].copy()
    kd = coef[PX4_D:PX4_D + 3].copy()
    arw = coef[PX4_ARW]
    per_vehicle = loop_gains.shape[0] > 0
    a_hor4, a_up4, a_dn4 = coef[PX4_ACC], coef[PX4_ACC + 1], coef[PX4_ACC + 2]
    active, push, order, buf_i, buf_p = scratch
    has_limits = limits.shape[0] > 0
    wind = coef[WIND:WIND + 3]
    gains = coef[GAINS:GAINS + 3]
    lim = coef[VEL_LIM:VEL_LIM + 3]
    acc_hor, acc_up, acc_dn = coef[ACC_LIM], coef[ACC_LIM + 1], coef[ACC_LIM + 2]
    vel_tau, drag = coef[VEL_TAU], coef[DRAG]
    radius, depth, accel = coef[DOWNWASH], coef[DOWNWASH + 1], coef[DOWNWASH + 2]
    for s in range(k):
        # The downwash sees every vehicle where the substep starts.
        for i in range(n):
            on_ground = (pos[i, 2] >= ground_z[i] - 1e-3) and (abs(vel[i, 2]) < 0.05)
            active[i] = on[i] and not on_ground
        _downwash(pos, active, radius, depth, accel, order, buf_i, buf_p, push)
        for i in range(n):
            vx, vy, vz = vel[i, 0], vel[i, 1], vel[i, 2]
            # Gusts and drag.
            if gusts:
                gx = gust[i, 0] * decay + gust_c * noise[s0 + s, i, 0]
                gy = gust[i, 1] * decay + gust_c * noise[s0 + s, i, 1]
                gz = gust[i, 2] * decay + gust_c * noise[s0 + s, i, 2]
                gust[i, 0] = gx
                gust[i, 1] = gy
                gust[i, 2] = gz
            else:
                gx, gy, gz = gust[i, 0], gust[i, 1], gust[i, 2]
            dx = drag * ((wind[0] + gx) - vx)
            dy = drag * ((wind[1] + gy) - vy)
            dz = drag * ((wind[2] + gz) - vz)

            # velocity_target.
            e = pos_sp[i, 0] - pos[i, 0]
            tx = _nan_to_num(vel_sp[i, 0]) + (gains[0] * e if math.isfinite(e) else 0.0)
            e = pos_sp[i, 1] - pos[i, 1]
            ty = _nan_to_num(vel_sp[i, 1]) + (gains[1] * e if math.isfinite(e) else 0.0)
            e = pos_sp[i, 2] - pos[i, 2]
            tz = _nan_to_num(vel_sp[i, 2]) + (gains[2] * e if math.isfinite(e) else 0.0)
            if has_limits:
                xy_max, up, dn = limits[i, 0], limits[i, 1], limits[i, 2]
            else:
                xy_max, up, dn = lim[0], lim[1], lim[2]
            horiz = math.sqrt(tx * tx + ty * ty)
            scale = _minimum(1.0, xy_max / _maximum(horiz, 1e-12))
            tx = tx * scale
            ty = ty * scale
            tz = _clip(tz, -up, dn)

            if px4:
                # physics._px4_velocity_loop.
                if per_vehicle:
                    kp[0] = loop_gains[i, 0]
                    kp[1] = loop_gains[i, 0]
                    kp[2] = loop_gains[i, 3]
                    ki[0] = loop_gains[i, 1]
                    ki[1] = loop_gains[i, 1]
                    ki[2] = loop_gains[i, 4]
                    kd[0] = loop_gains[i, 2]
                    kd[1] = loop_gains[i, 2]
                    kd[2] = loop_gains[i, 5]
                    arw = 2.0 / loop_gains[i, 0]
                ix, iy = vint[i, 0], vint[i, 1]
                iz = _clip(vint[i, 2], -GRAVITY, GRAVITY)
                ex = tx - vx
                ey = ty - vy
                ez = tz - vz
                sx = kp[0] * ex + ix - kd[0] * acc[i, 0]
                sy = kp[1] * ey + iy - kd[1] * acc[i, 1]
                sz = kp[2] * ez + iz - kd[2] * acc[i, 2]
                horiz = math.sqrt(sx * sx + sy * sy)
                scale = _minimum(1.0, a_hor4 / _maximum(horiz, 1e-12))
                cx = sx * scale
                cy = sy * scale
                cz = _clip(sz, -a_up4, a_dn4)
                if (sz >= a_dn4 and ez >= 0.0) or (sz <= -a_up4 and ez <= 0.0):
                    ez = 0.0
                ex = ex - arw * (sx - cx)
                ey = ey - arw * (sy - cy)
                vint[i, 0] = ix + (ki[0] * ex) * h
                vint[i, 1] = iy + (ki[1] * ey) * h
                vint[i, 2] = iz + (ki[2] * ez) * h
            else:
                # control = _clip_acc((target - vel) / tau), then + drag * vel, clipped
                # again.
                cx = (tx - vx) / vel_tau
                cy = (ty - vy) / vel_tau
                cz = (tz - vz) / vel_tau
                horiz = math.sqrt(cx * cx + cy * cy)
                scale = _minimum(1.0, acc_hor / _maximum(horiz, 1e-12))
                cx = cx * scale
                cy = cy * scale
                cz = _clip(cz, -acc_up, acc_dn)
                cx = cx + drag * vx
                cy = cy + drag * vy
                cz = cz + drag * vz
                horiz = math.sqrt(cx * cx + cy * cy)
                scale = _minimum(1.0, acc_hor / _maximum(horiz, 1e-12))
                cx = cx * scale
                cy = cy * scale
                cz = _clip(cz, -acc_up, acc_dn)

            powered = on[i]
            ax = (cx if powered else 0.0) + dx
            ay = (cy if powered else 0.0) + dy
            az = (cz if powered else 0.0) + dz
            az = az + push[i]
            az = az + (0.0 if powered else GRAVITY)

            vx = vx + ax * h
            vy = vy + ay * h
            vz = vz + az * h
            px = pos[i, 0] + vx * h
            py = pos[i, 1] + vy * h
            pz = pos[i, 2] + vz * h

            # Ground contact.
            g = ground_z[i]
            below = pz >= g
            pz = _minimum(pz, g)
            if below:
                vz = _minimum(vz, 0.0)
            resting = below and (not powered or tz >= 0.0)
            if resting:
                vx = vy = vz = 0.0
                ax = ay = az = 0.0
            if px4 and (resting or not powered):
                vint[i, 0] = vint[i, 1] = vint[i, 2] = 0.0
            pos[i, 0], pos[i, 1], pos[i, 2] = px, py, pz
            vel[i, 0], vel[i, 1], vel[i, 2] = vx, vy, vz
            acc[i, 0], acc[i, 1], acc[i, 2] = ax, ay, az


@_jit
def yaw_error_arg(yaw_sp, yaw):
    """(sin, cos) rows, (2, N), of the imaginary part of ``1j * (nan_to_num(yaw_sp) -
    yaw)``: ``np.arctan2`` of them is the reference's wrapped yaw error."""
    n = yaw.shape[0]
    out = np.empty((2, n))
    for i in range(n):
        x = (_nan_to_num(yaw_sp[i]) - yaw[i]) + 0.0
        out[0, i] = math.sin(x)
        out[1, i] = math.cos(x)
    return out


@_jit
def yaw_next_arg(yaw_err, yaw_sp, yaw_rate_sp, on, yaw, h, coef):
    """(sin, cos) rows, (2, N), of ``yaw + rate * h`` (rate from the wrapped error
    ``yaw_err`` where ``yaw_sp`` is finite, else ``yaw_rate_sp``; clipped; 0 with motors
    off): ``np.arctan2`` of them is the reference's next yaw."""
    n = yaw.shape[0]
    yaw_p, rate_max = coef[YAW_P], coef[YAW_RATE_MAX]
    out = np.empty((2, n))
    for i in range(n):
        rate = yaw_p * yaw_err[i] if math.isfinite(yaw_sp[i]) else yaw_rate_sp[i]
        rate = _clip(rate, -rate_max, rate_max)
        x = (yaw[i] + (rate if on[i] else 0.0) * h) + 0.0
        out[0, i] = math.sin(x)
        out[1, i] = math.cos(x)
    return out
