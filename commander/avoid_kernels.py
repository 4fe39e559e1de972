"""Compiled kernels (numba) of the avoider (``commander.avoidance.movf``) and of the safety
filter's fast path (``commander.cbf``).

The numpy code of those modules is the reference: each kernel here performs the same IEEE
operations in the same order, element by element, so its results have the same bits
(numpy sums a length-3 row, and a short axis, left to right; ``tests/test_avoidance.py``
and ``tests/test_cbf.py`` hold the two paths together). A kernel that meets a case its
loop does not cover (a vehicle exactly on a surface, say) says so, and the caller takes
the numpy path for that call.

Kept out of ``commander.kernels`` (the game's) so that numba's disk cache of either is
keyed on its own source only. ``ACCEL`` says whether the kernels are used (False without
numba or with ``IVYSWARM_NO_NUMBA`` set, as for the game); callers read it at call time,
so it can be switched per test.
"""

from __future__ import annotations

import math
import os

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; numpy remains a full path
    numba = None


ACCEL = numba is not None and not os.environ.get("IVYSWARM_NO_NUMBA")
"""True: ``movf``, the cbf filter's fast path and the controller's blend run compiled."""


def _jit(fn=None, *, inline: bool = False):
    """numba.njit with the project's settings (disk cache, strict IEEE semantics); plain
    Python without numba (then never called: callers check ``ACCEL``)."""
    if fn is None:
        return lambda f: _jit(f, inline=inline)
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy",
                      inline="always" if inline else "never")(fn)


_TINY = 1e-12


@_jit(inline=True)
def _max(a, b):
    """``np.maximum`` of two floats: NaN if either is, else the second when they are equal
    (so ``np.maximum(0.0, -0.0)`` is -0.0; Python's ``max`` would give the first)."""
    return a if a > b or a != a else b


@_jit(inline=True)
def _min(a, b):
    """``np.minimum`` of two floats (NaN if either is, else the second when equal)."""
    return a if a < b or a != a else b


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
    a vehicle is on an obstacle surface (the numpy path then computes the gradient) or a
    distance is NaN.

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
            if d != d:  # NaN: np.argmin would pick it
                return False
            sign = -1.0 if d < 0.0 else 1.0
            den = _max(nv, _TINY)
            nx = sign * vx / den
            ny = sign * vy / den
            nz = sign * vz / den
            if d <= d_safe:
                dc = _max(d, 1e-3)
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
        f = _min(1.0, v_m / _max(_nrm(rx, ry, rz), _TINY))
        rx = rx * f
        ry = ry * f
        rz = rz * f
        na = _nrm(ax, ay, az)
        nr = _nrm(rx, ry, rz)
        if na > _TINY and nr > _TINY:
            cos_chi = (ax * rx + ay * ry + az * rz) / _max(na * nr, _TINY)
        else:
            cos_chi = 1.0
        cos_chi = _min(_max(cos_chi, -1.0), 1.0)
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
        da = _max(na, _TINY)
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
        floor = tie_break * gamma * _max(0.0, -r_along)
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
        dl = _max(_nrm(lx, ly, lz), _max(w, _TINY))
        lx /= dl
        ly /= dl
        lz /= dl
        add = _max(0.0, floor - perp)
        ox += add * lx
        oy += add * ly
        oz += add * lz
        into = _min(0.0, ax * mx + ay * my + az * mz)
        hi = hard * into
        ex = ax - hi * mx + ox
        ey = ay - hi * my + oy
        ez = az - hi * mz + oz
        f = _min(1.0, v_m / _max(_nrm(ex, ey, ez), _TINY))
        out[i, 0] = k_v * (ex * f)
        out[i, 1] = k_v * (ey * f)
        out[i, 2] = k_v * (ez * f)
    return True


@_jit(inline=True)
def _pair_normal(dx, dy, dz, d0):
    """The unit vector from j to i of a pair ``d0`` apart; (1, 0, 0) for coincident ones
    (``cbf._pair_rows``'s convention)."""
    if d0 > _TINY:
        return dx / d0, dy / d0, dz / d0
    return 1.0, 0.0, 0.0


@_jit(inline=True)
def _reach(speed, a_s, push, den):
    """``cbf._Reach`` of one speed: max over s of (a(s) speed + push(s)) / den(s), the
    instants' maximum taken left to right."""
    out = (a_s[0] * speed + push[0]) / den[0]
    for s in range(1, a_s.size):
        out = _max(out, (a_s[s] * speed + push[s]) / den[s])
    return out


@_jit(inline=True)
def _row_values(h0, vn, nom, a_s, b_s, decay, acc):
    """Accumulate one base row's values at every instant into acc: [violated, active,
    infeasible, min gap] (``cbf.cbf_filter``'s val = b nom - rhs, rhs = (decay
    - 1) h0 - a vn, and ``cbf._finish``'s gap = val + rhs + h0 + a vn)."""
    for s in range(a_s.size):
        av = a_s[s] * vn
        rhs = (decay[s] - 1.0) * h0 - av
        val = b_s[s] * nom - rhs
        if not val >= -1e-10:  # _HOLD_TOL, NaN included
            acc[0] += 1.0
        if val <= 1e-6:  # _ACTIVE_TOL
            acc[1] += 1.0
        if val < -1e-4:  # _SLACK_TOL
            acc[2] += 1.0
        gap = val + rhs + h0 + av
        if gap < acc[3]:
            acc[3] = gap


@_jit
def cbf_fast_kernel(p, v, u, idx, margin, speed_bound, min_sep, clearance, dist, near,
                    fence, a_s, b_s, decay, acc):
    """The candidate rows of ``cbf.cbf_filter`` for the lag model (pairs, obstacles, fence
    faces; no fixed points) checked at the nominal command u, without building them.

    p, v, u (N, 3); idx (A,) the active vehicles, ascending; margin (N,); speed_bound
    ``cbf._SPEED_BOUND`` v_max; clearance radius + obstacle_margin; dist, near (A, K),
    (A, K, 3) the obstacle distances of the active vehicles ((A, 0), (A, 0, 3) without
    obstacles); fence (2, 3) lo, hi or (0, 3); a_s, b_s, decay (S,) the lag's
    coefficients. acc (5,) receives [violated, active, infeasible, min gap, rows] (the
    rows counted once, the others over every instant).

    The reach (``cbf._Reach``) and the k-d tree radius of ``cbf._pair_rows`` are computed
    here as there. Returns False when a row lies where the numpy path could decide
    otherwise (a pair at the k-d tree's radius, to rounding, or a vehicle on an
    obstacle's surface), or a speed is not finite: the caller then takes that path.
    """
    n_a = idx.size
    # |u| and |v| of the active vehicles; v_reach = max(speed_bound, max |u|) as Python's
    # max gives it, the reach's terms as _Reach builds them.
    umax = 0.0
    top = 0.0
    speed = np.empty(n_a)
    for x in range(n_a):
        i = idx[x]
        su = _nrm(u[i, 0], u[i, 1], u[i, 2])
        speed[x] = _nrm(v[i, 0], v[i, 1], v[i, 2])
        umax = su if x == 0 else _max(umax, su)
        top = speed[x] if x == 0 else _max(top, speed[x])
    if not (umax == umax and top == top):
        return False
    v_reach = umax if umax > speed_bound else speed_bound
    n_s = a_s.size
    push1 = np.empty(n_s)
    push2 = np.empty(n_s)
    den = np.empty(n_s)
    for s in range(n_s):
        push1[s] = 1.0 * b_s[s] * v_reach
        push2[s] = 2.0 * b_s[s] * v_reach
        den[s] = 1.0 - decay[s]
    mtop = 0.0
    for x in range(n_a):
        mtop = margin[idx[x]] if x == 0 else _max(mtop, margin[idx[x]])
    r_pair = min_sep + 2.0 * mtop + _reach(2.0 * top, a_s, push2, den)
    acc[0] = 0.0
    acc[1] = 0.0
    acc[2] = 0.0
    acc[3] = np.inf
    acc[4] = 0.0
    edge = 1e-9 * (1.0 + r_pair)
    for x in range(n_a):
        i = idx[x]
        for y in range(x + 1, n_a):
            j = idx[y]
            dx = p[i, 0] - p[j, 0]
            dy = p[i, 1] - p[j, 1]
            dz = p[i, 2] - p[j, 2]
            d0 = _nrm(dx, dy, dz)
            if abs(d0 - r_pair) <= edge or not d0 == d0:
                return False
            if d0 > r_pair:
                continue
            wx = v[i, 0] - v[j, 0]
            wy = v[i, 1] - v[j, 1]
            wz = v[i, 2] - v[j, 2]
            h0 = d0 - (min_sep + margin[i] + margin[j])
            if not h0 <= _reach(_nrm(wx, wy, wz), a_s, push2, den):
                continue
            nx, ny, nz = _pair_normal(dx, dy, dz, d0)
            vn = nx * wx + ny * wy + nz * wz
            nom = (nx * (u[i, 0] - u[j, 0]) + ny * (u[i, 1] - u[j, 1])
                   + nz * (u[i, 2] - u[j, 2]))
            _row_values(h0, vn, nom, a_s, b_s, decay, acc)
            acc[4] += 1.0
    k_n = dist.shape[1]
    for x in range(n_a):
        i = idx[x]
        limit = _reach(speed[x], a_s, push1, den)
        clr = clearance + margin[i]
        for k in range(k_n):
            d0 = dist[x, k]
            if not d0 - clr <= limit + 1e-6:  # cbf._PRUNE_SLACK
                continue
            ex = p[i, 0] - near[x, k, 0]
            ey = p[i, 1] - near[x, k, 1]
            ez = p[i, 2] - near[x, k, 2]
            length = _nrm(ex, ey, ez)
            if length <= 1e-9:
                return False
            sign = -1.0 if d0 < 0.0 else 1.0
            mx = ex / length * sign
            my = ey / length * sign
            mz = ez / length * sign
            h0 = (ex * mx + ey * my + ez * mz) - clr
            if not h0 <= limit:
                continue
            vn = mx * v[i, 0] + my * v[i, 1] + mz * v[i, 2]
            nom = mx * (u[i, 0] - 0.0) + my * (u[i, 1] - 0.0) + mz * (u[i, 2] - 0.0)
            _row_values(h0, vn, nom, a_s, b_s, decay, acc)
            acc[4] += 1.0
        if fence.shape[0]:
            for f in range(6):
                c = f % 3
                side = f // 3
                sgn = 1.0 if side == 0 else -1.0
                off = 0.0 if side == 0 else -0.0  # cbf._FENCE_NORMALS: -eye(3) for hi
                h0 = 0.0
                vn = 0.0
                nom = 0.0
                for e in range(3):
                    ne = sgn if e == c else off
                    if e == 0:
                        h0 = (p[i, e] - fence[side, e]) * ne
                        vn = ne * v[i, e]
                        nom = ne * (u[i, e] - 0.0)
                    else:
                        h0 += (p[i, e] - fence[side, e]) * ne
                        vn += ne * v[i, e]
                        nom += ne * (u[i, e] - 0.0)
                h0 = h0 - margin[i]
                if not h0 <= limit:
                    continue
                _row_values(h0, vn, nom, a_s, b_s, decay, acc)
                acc[4] += 1.0
    return True


@_jit
def blend_kernel(p, vf, vo, v_prev, on, alpha, beta, smoothing, keep, v_max, fence,
                 horizon, out, clamped):
    """``Controller.step``'s blend, smoothing and geofence clamp into out (N, 3) and
    clamped (N,): u = sat(alpha vf + beta vo, v_max) (beta = 1 - alpha), v = smoothing u
    + keep v_prev (keep = 1 - smoothing), zero where not ``on``, then, with a fence (2, 3)
    lo, hi ((0, 3): none), each component clipped to what reaches at most the fence in
    ``horizon``; clamped: a component changed there, for the vehicles ``on``."""
    n = p.shape[0]
    has_fence = fence.shape[0] > 0
    for i in range(n):
        x0 = alpha * vf[i, 0] + beta * vo[i, 0]
        x1 = alpha * vf[i, 1] + beta * vo[i, 1]
        x2 = alpha * vf[i, 2] + beta * vo[i, 2]
        f = _min(1.0, v_max / _max(_nrm(x0, x1, x2), _TINY))
        for c in range(3):
            x = x0 if c == 0 else x1 if c == 1 else x2
            w = smoothing * (x * f) + keep * v_prev[i, c]
            out[i, c] = w if on[i] else 0.0
        clamped[i] = False
        if has_fence:
            hit = False
            for c in range(3):
                w = out[i, c]
                up = _max(0.0, (fence[1, c] - p[i, c]) / horizon)
                down = _min(0.0, (fence[0, c] - p[i, c]) / horizon)
                cl = _min(_max(w, down), up)
                hit = hit or cl != w
                out[i, c] = cl
            clamped[i] = hit and on[i]


@_jit
def blend_check_kernel(p, vf, vo, v_prev, on, alpha, beta, smoothing, keep, v_max, fence,
                       horizon, out, clamped, v, idx, margin, speed_bound, min_sep,
                       clearance, dist, near, a_s, b_s, decay, acc):
    """``blend_kernel`` into out, clamped, then ``cbf_fast_kernel`` of out as the nominal
    command, in one call (``Controller.step``'s common tick; the fence (2, 3) or (0, 3)
    serves both). acc (6,) receives cbf_fast_kernel's five, then the number of vehicles
    clamped. Returns cbf_fast_kernel's answer (out and clamped are filled either way)."""
    blend_kernel(p, vf, vo, v_prev, on, alpha, beta, smoothing, keep, v_max, fence, horizon,
                 out, clamped)
    count = 0
    for i in range(clamped.shape[0]):
        if clamped[i]:
            count += 1
    acc[5] = count
    return cbf_fast_kernel(p, v, out, idx, margin, speed_bound, min_sep, clearance, dist,
                           near, fence, a_s, b_s, decay, acc)


@_jit
def pair_rows_kernel(p, v, i, j, margin, min_sep, a_s, push2, den, n_out, h0_out, vn_out,
                     keep):
    """``cbf._pair_rows`` after the k-d tree, for the lag: of the pairs (i, j) (E,) in the
    tree's order, those whose clearance h0 is within the reach of their relative speed,
    in that order: keep (E,) their places, n_out (E, 3), h0_out, vn_out (E,) the unit
    direction, the clearance and n.(v_i - v_j) of each in its first places. Returns
    their count."""
    m = 0
    for e in range(i.size):
        a = i[e]
        b = j[e]
        dx = p[a, 0] - p[b, 0]
        dy = p[a, 1] - p[b, 1]
        dz = p[a, 2] - p[b, 2]
        wx = v[a, 0] - v[b, 0]
        wy = v[a, 1] - v[b, 1]
        wz = v[a, 2] - v[b, 2]
        d0 = _nrm(dx, dy, dz)
        h0 = d0 - (min_sep + margin[a] + margin[b])
        if not h0 <= _reach(_nrm(wx, wy, wz), a_s, push2, den):
            continue
        nx, ny, nz = _pair_normal(dx, dy, dz, d0)
        keep[m] = e
        n_out[m, 0] = nx
        n_out[m, 1] = ny
        n_out[m, 2] = nz
        h0_out[m] = h0
        vn_out[m] = nx * wx + ny * wy + nz * wz
        m += 1
    return m


@_jit
def programme_kernel(slot, ri, rj, nrm, q_n, indptr, data, indices):
    """The barrier entries of ``cbf._Programme``'s A in CSC order: each vehicle's three
    columns hold +n of the rows it is i in and -n of those it is j in (rj >= 0), rows
    ascending, then room for its limit entries (4, 4 and 1). indptr (3Q + 1,) int64 is
    filled; data, indices (nnz,) receive the barrier entries (the limit entries are the
    caller's). Returns nnz."""
    c_n = ri.size
    deg = np.zeros(q_n, dtype=np.int64)
    for r in range(c_n):
        deg[slot[ri[r]]] += 1
        if rj[r] >= 0:
            deg[slot[rj[r]]] += 1
    indptr[0] = 0
    for q in range(q_n):
        base = 3 * q
        indptr[base + 1] = indptr[base] + deg[q] + 4
        indptr[base + 2] = indptr[base + 1] + deg[q] + 4
        indptr[base + 3] = indptr[base + 2] + deg[q] + 1
    cursor = np.zeros(q_n, dtype=np.int64)
    for r in range(c_n):
        q = slot[ri[r]]
        e = cursor[q]
        for c in range(3):
            at = indptr[3 * q + c] + e
            data[at] = nrm[r, c]
            indices[at] = r
        cursor[q] = e + 1
        if rj[r] >= 0:
            q = slot[rj[r]]
            e = cursor[q]
            for c in range(3):
                at = indptr[3 * q + c] + e
                data[at] = -nrm[r, c]
                indices[at] = r
            cursor[q] = e + 1
    return indptr[3 * q_n]


@_jit
def working_set_kernel(work, rows_i, rows_j, rows_n, rhs, b_s, along, reach_floor, n_veh):
    """The programme rows of ``cbf._solve`` for the lag: the rows (s, k) of ``work`` (S, K)
    in np.nonzero's order, their vehicles i, j (C,), direction n (C, 3), lower bound
    rhs / b(s) - n.(u_i - u_j) at u_nom (``along`` (K,)) (C,), the vehicles in them
    ascending (Q,) and each vehicle's programme index (N + 1,), -1 where absent. Returns
    (ok, ri, rj, nrm, lower_bar, veh, slot); ok False (the rest unfinished) when some row
    may be hopeless (beyond b(s) reach_floor per free end), which ``cbf._solve`` decides."""
    n_s, n_k = work.shape
    c_n = 0
    for s in range(n_s):
        for k in range(n_k):
            if work[s, k]:
                c_n += 1
    ri = np.empty(c_n, dtype=np.int64)
    rj = np.empty(c_n, dtype=np.int64)
    nrm = np.empty((c_n, 3))
    lower_bar = np.empty(c_n)
    mark = np.zeros(n_veh + 1, dtype=np.bool_)
    c = 0
    ok = True
    for s in range(n_s):
        for k in range(n_k):
            if not work[s, k]:
                continue
            i = rows_i[k]
            j = rows_j[k]
            ri[c] = i
            rj[c] = j
            nrm[c, 0] = rows_n[k, 0]
            nrm[c, 1] = rows_n[k, 1]
            nrm[c, 2] = rows_n[k, 2]
            bound = rhs[s, k]
            bs = b_s[s]
            both = 2.0 if j >= 0 else 1.0
            if not bound <= bs * reach_floor * both + 1e-10:  # cbf._HOLD_TOL
                ok = False
            lower_bar[c] = bound / bs - along[k]
            mark[i] = True
            mark[j] = True  # j = -1: the extra last entry
            c += 1
    q_n = 0
    for v in range(n_veh):
        if mark[v]:
            q_n += 1
    veh = np.empty(q_n, dtype=np.int64)
    slot = np.empty(n_veh + 1, dtype=np.int64)
    slot[:] = -1
    q = 0
    for v in range(n_veh):
        if mark[v]:
            veh[q] = v
            slot[v] = q
            q += 1
    return ok, ri, rj, nrm, lower_bar, veh, slot


@_jit
def along_kernel(n, i, j, u, out):
    """n.(u_i - u_j) of every row (``cbf_filter``'s ``along`` for the lag) into out (K,),
    u_j = 0 where j = -1 (a fixed point, an obstacle, a fence face)."""
    for k in range(i.size):
        a = i[k]
        b = j[k]
        if b >= 0:
            d0 = u[a, 0] - u[b, 0]
            d1 = u[a, 1] - u[b, 1]
            d2 = u[a, 2] - u[b, 2]
        else:
            d0 = u[a, 0] - 0.0
            d1 = u[a, 1] - 0.0
            d2 = u[a, 2] - 0.0
        out[k] = n[k, 0] * d0 + n[k, 1] * d1 + n[k, 2] * d2


@_jit
def fence_rows_kernel(p, v, idx, margin, fence, normals, limit, i_out, f_out, h0_out,
                      vn_out):
    """``cbf._fence_rows`` (pruned): the faces (rows of ``normals`` (6, 3), fence (2, 3)
    lo, hi, a point of faces 0-2 and 3-5) within ``limit`` (A,) of each active vehicle
    ``idx`` (A,), vehicle-major, face-minor: their vehicle, face, clearance h0 and
    n.v_i into the first places of i_out, f_out, h0_out, vn_out (6A,). Returns the
    count."""
    m = 0
    for x in range(idx.size):
        i = idx[x]
        for f in range(6):
            side = f // 3
            h0 = (p[i, 0] - fence[side, 0]) * normals[f, 0]
            h0 += (p[i, 1] - fence[side, 1]) * normals[f, 1]
            h0 += (p[i, 2] - fence[side, 2]) * normals[f, 2]
            h0 = h0 - margin[i]
            if not h0 <= limit[x]:
                continue
            i_out[m] = i
            f_out[m] = f
            h0_out[m] = h0
            vn_out[m] = normals[f, 0] * v[i, 0] + normals[f, 1] * v[i, 1] + normals[f, 2] * v[i, 2]
            m += 1
    return m


@_jit
def cylinder_surface_kernel(p, rows, dist, near):
    """``commander.obstacles.Cylinder.surface`` of points ``p`` (M, 3) to the cylinders
    ``rows`` (C, >= 5: centre north, east, radius, z_min, z_max) into ``dist`` (M, C)
    and ``near`` (M, C, 3), with the numpy path's operations in its order (the norms as
    ``sqrt((x x + y y) + z z)``, ``np.minimum`` and ``np.clip`` as _min/_max). Only the
    usual case: False (outputs undefined) when a point is on or within 1e-12 of an axis
    (or not finite there) or inside a cylinder; the caller then takes the numpy path."""
    m, c = p.shape[0], rows.shape[0]
    for a in range(m):
        px, py, pz = p[a, 0], p[a, 1], p[a, 2]
        for k in range(c):
            cx, cy, cr, zmin, zmax = rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3], rows[k, 4]
            hx = px - cx
            hy = py - cy
            rho = math.sqrt(hx * hx + hy * hy)
            if not rho > _TINY:
                return False
            if rho < cr and pz > zmin and pz < zmax:
                return False
            ux = hx / rho
            uy = hy / rho
            r = _min(rho, cr)
            q0 = cx + ux * r
            q1 = cy + uy * r
            q2 = _min(_max(pz, zmin), zmax)
            dx = px - q0
            dy = py - q1
            dz = pz - q2
            dist[a, k] = math.sqrt((dx * dx + dy * dy) + dz * dz)
            near[a, k, 0] = q0
            near[a, k, 1] = q1
            near[a, k, 2] = q2
    return True
