"""Compiled kernels (numba) of the avoider (``commander.avoidance.movf``) and of the safety
filter's fast path (``commander.cbf``).

The numpy code of those modules is the reference: each kernel here performs the same IEEE
operations in the same order, element by element, so its results have the same bits
(numpy sums a length-3 row, and a short axis, left to right; ``tests/test_avoidance.py``
and ``tests/test_cbf.py`` hold the two paths together). A kernel that meets a case its
loop does not cover (a vehicle exactly on a surface, say) says so, and the caller takes
the numpy path for that call.

Kept out of ``commander.kernels`` (the game's) so that numba's disk cache of either is
keyed on its own source only. ``ACCEL`` is read at call time: ``IVYSWARM_NO_NUMBA=1``
switches the numpy path on, as for the game.
"""

from __future__ import annotations

import math
import os

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; numpy remains a full path
    numba = None


def accel() -> bool:
    """True when the compiled kernels are to be used (numba installed and
    IVYSWARM_NO_NUMBA unset)."""
    return numba is not None and not os.environ.get("IVYSWARM_NO_NUMBA")


def _jit(fn=None, *, inline: bool = False):
    """numba.njit with the project's settings (disk cache, strict IEEE semantics); plain
    Python without numba (then never called: callers check ``accel``)."""
    if fn is None:
        return lambda f: _jit(f, inline=inline)
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy",
                      inline="always" if inline else "never")(fn)


_TINY = 1e-12


@_jit(inline=True)
def _step(x, d1, d2, ca, cb, cc, cd):
    """``avoidance.sigma`` of one x with its cubic coefficients (ca, cb, cc, cd)."""
    if x <= d1:
        return 1.0
    if x >= d2:
        return 0.0
    return ((ca * x + cb) * x + cc) * x + cd


@_jit(inline=True)
def _nrm(x, y, z):
    """``obstacles.norm`` of one 3-vector (squares summed left to right)."""
    s = x * x
    s += y * y
    s += z * z
    return math.sqrt(s)


@_jit
def movf_kernel(q, slot, sv, dist, nearest, prm, cub, out):
    """``avoidance.movf`` without neighbours, into out (N, 3); False (out unfinished) when
    a vehicle is on an obstacle surface (the numpy path then computes the gradient).

    q, slot (N, 3); sv (N, 3) slot velocity or (0, 3) for none; dist (N, K), nearest
    (N, K, 3) from ``ObstacleSet.distance``; prm: k_a, k_r, k_v, d_safe, v_m, hard_radius,
    hard_ramp, tie_break, pull_ramp, mu, d2, hard_radius + hard_ramp, 2 pull_ramp;
    cub: the cubic coefficients of the angle, hard-zone and pull steps (3, 4).
    """
    n, k_n = dist.shape
    k_a, k_r, k_v, d_safe, v_m = prm[0], prm[1], prm[2], prm[3], prm[4]
    hard_radius, hard_ramp, tie_break, pull_ramp = prm[5], prm[6], prm[7], prm[8]
    mu, d2, hard_hi, pull_hi, tie_lean = prm[9], prm[10], prm[11], prm[12], prm[13]
    inv_safe = 1.0 / d_safe
    neg_ka = -k_a
    feed = sv.shape[0] > 0
    for i in range(n):
        ax = neg_ka * (q[i, 0] - slot[i, 0])
        ay = neg_ka * (q[i, 1] - slot[i, 1])
        az = neg_ka * (q[i, 2] - slot[i, 2])
        if feed:
            ax = ax + sv[i, 0] / k_v
            ay = ay + sv[i, 1] / k_v
            az = az + sv[i, 2] / k_v
        # Repulsion summed over the obstacles (left to right), nearest surface.
        sx = 0.0
        sy = 0.0
        sz = 0.0
        dmin = np.inf
        mx = 0.0
        my = 0.0
        mz = 0.0
        for k in range(k_n):
            vx = q[i, 0] - nearest[i, k, 0]
            vy = q[i, 1] - nearest[i, k, 1]
            vz = q[i, 2] - nearest[i, k, 2]
            nv = _nrm(vx, vy, vz)
            if nv < 1e-9:
                return False
            d = dist[i, k]
            sign = -1.0 if d < 0.0 else 1.0
            den = max(nv, _TINY)
            nx = sign * vx / den
            ny = sign * vy / den
            nz = sign * vz / den
            if d <= d_safe:
                dc = max(d, 1e-3)
                mag = k_r * (1.0 / dc - inv_safe) / (dc * dc)
            else:
                mag = 0.0
            if k == 0:
                sx = mag * nx
                sy = mag * ny
                sz = mag * nz
            else:
                sx += mag * nx
                sy += mag * ny
                sz += mag * nz
            if k == 0 or d < dmin:  # argmin: the first of equal distances
                dmin = d
                mx = nx
                my = ny
                mz = nz
        if k_n > 0:  # r = zeros, r += the sum
            rx = 0.0 + sx
            ry = 0.0 + sy
            rz = 0.0 + sz
        else:
            rx = 0.0
            ry = 0.0
            rz = 0.0
        # rs = sat(r, v_m)
        f = min(1.0, v_m / max(_nrm(rx, ry, rz), _TINY))
        rx = rx * f
        ry = ry * f
        rz = rz * f
        na = _nrm(ax, ay, az)
        nr = _nrm(rx, ry, rz)
        if na > _TINY and nr > _TINY:
            cos_chi = (ax * rx + ay * ry + az * rz) / max(na * nr, _TINY)
        else:
            cos_chi = 1.0
        cos_chi = min(max(cos_chi, -1.0), 1.0)
        gamma = _step(cos_chi, mu, d2, cub[0, 0], cub[0, 1], cub[0, 2], cub[0, 3])
        if hard_ramp > 0.0:
            hard = _step(dmin, hard_radius, hard_hi, cub[1, 0], cub[1, 1], cub[1, 2],
                         cub[1, 3])
        else:
            hard = 1.0 if dmin <= hard_radius else 0.0
        gamma = gamma * (1.0 - hard)
        if pull_ramp > 0.0:
            gamma = gamma * (1.0 - _step(na, pull_ramp, pull_hi, cub[2, 0], cub[2, 1],
                                         cub[2, 2], cub[2, 3]))
        da = max(na, _TINY)
        hx = ax / da
        hy = ay / da
        hz = az / da
        r_along = rx * hx + ry * hy + rz * hz
        px = rx - r_along * hx
        py = ry - r_along * hy
        pz = rz - r_along * hz
        g_along = gamma * r_along
        ox = rx - g_along * hx
        oy = ry - g_along * hy
        oz = rz - g_along * hz
        perp = _nrm(px, py, pz)
        floor = tie_break * gamma * max(0.0, -r_along)
        # Tangent z_down x a, east for a vertical or zero pull.
        tx = -ay
        ty = ax
        tn = _nrm(tx, ty, 0.0)
        if tn > 1e-9:
            tx = tx / tn
            ty = ty / tn
            tz = 0.0 / tn
        else:
            tx = 0.0
            ty = 1.0
            tz = 0.0
        w = tie_lean * nr
        lx = px + w * tx
        ly = py + w * ty
        lz = pz + w * tz
        dl = max(_nrm(lx, ly, lz), max(w, _TINY))
        lx /= dl
        ly /= dl
        lz /= dl
        add = max(0.0, floor - perp)
        ox += add * lx
        oy += add * ly
        oz += add * lz
        into = min(0.0, ax * mx + ay * my + az * mz)
        hi = hard * into
        ex = ax - hi * mx + ox
        ey = ay - hi * my + oy
        ez = az - hi * mz + oz
        f = min(1.0, v_m / max(_nrm(ex, ey, ez), _TINY))
        out[i, 0] = k_v * (ex * f)
        out[i, 1] = k_v * (ey * f)
        out[i, 2] = k_v * (ez * f)
    return True
