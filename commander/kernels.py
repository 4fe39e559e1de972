"""Compiled kernels (numba) of the game and of IVYA-C's search, and their argument bundle.

Layout: ``commander.obstacles`` <- this module <- ``commander.game`` <- ``commander.solvers``.
This module sits between the geometry and the game so that neither the game nor the
solvers import each other's internals: the game flattens itself into one
:class:`GameTables` (built once per game) and every entry point takes that bundle.

Everything compiled lives in this one module on purpose: numba's disk cache is keyed on
the source file of each cached function, and a kernel inlines the helpers it calls, so a
helper edited in another file would leave a stale kernel in the cache. The one exception
is each obstacle shape's scalar distance, which belongs to its class in
``commander.obstacles``: the per-kind branch ``sdf_one`` is generated here from
``obstacles.KINDS``, and the cache of every kernel is keyed on that file too
(:func:`_key_cache_on_shapes`).

The numpy code in ``commander.game`` and ``commander.solvers.ivya`` is the reference: each
kernel here computes the same operations in the same order and the tests hold the two to
rounding. ``commander.game.ACCEL`` says whether these kernels are used.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from commander import obstacles as _shapes

try:
    import numba
    from llvmlite import ir as _ir
    from numba.extending import intrinsic as _intrinsic
except ImportError:  # pragma: no cover - numba is a dependency; numpy remains a full path
    numba = None


def jit(fn=None, *, inline: bool = False, parallel: bool = False, cache: bool = True):
    """Compile ``fn`` with numba (cached on disk, strict IEEE semantics) when available.

    ``inline=True`` for the small scalar helpers called in inner loops (inlined at numba's
    IR level they cost no call); ``parallel=True`` for loops over ``prange``;
    ``cache=False`` for functions without a source file of their own (generated ones,
    which are inlined into cached kernels anyway). Without numba the function stays plain
    Python; it is then never called, since every caller checks ``ACCEL``.
    """
    if fn is None:
        return lambda f: jit(f, inline=inline, parallel=parallel, cache=cache)
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=cache, fastmath=False, nogil=True, error_model="numpy",
                      inline="always" if inline else "never", parallel=parallel)(fn)


prange = numba.prange if numba is not None else range


def threads() -> int:
    """Threads the compiled kernels may split work over (numba's setting, e.g. from
    NUMBA_NUM_THREADS); 1 without numba."""
    return numba.get_num_threads() if numba is not None else 1


class GameTables(NamedTuple):
    """One tick's game flattened for the kernels: the one argument bundle every entry point
    takes (numba passes a NamedTuple of arrays as one typed value). Built once per game by
    ``FormationGame.tables``.

    Obstacle entries are (vehicle, obstacle) pairs within reach, each a kind code
    (``Shape.code``) and a packed row (``Shape.packed``)."""

    a: np.ndarray  # (N,) own quadratic weight
    c: np.ndarray  # (N, 3) own quadratic centre (unprojected closed-form response)
    k: np.ndarray  # (N,) own quadratic constant
    ksum: float  # sum of k, the constant of the potential
    pptr: np.ndarray  # (N+1,) CSR over directed pairs, by source vehicle
    pdst: np.ndarray  # (E,) other vehicle of each directed pair
    pdp: np.ndarray  # (E, 3) p_src - p_dst
    pi: np.ndarray  # (P,) undirected pairs i < j (the potential's pair list)
    pj: np.ndarray  # (P,)
    dp: np.ndarray  # (P, 3) p_i - p_j
    optr: np.ndarray  # (N+1,) CSR over near obstacle entries, by vehicle
    okind: np.ndarray  # (Ko,) kind code of each entry, vehicle-major
    oprm: np.ndarray  # (Ko, 6) packed shape of each entry, vehicle-major
    ov: np.ndarray  # (Ko,) vehicle of each entry, grouped by kind (the potential's order)
    okind_g: np.ndarray  # (Ko,) kinds in that grouped order
    oprm_g: np.ndarray  # (Ko, 6)
    pos: np.ndarray  # (N, 3) measured positions
    sc: np.ndarray  # [dt, d_sep, d_obs, eta3, eta4]

    def pair_base(self, v: np.ndarray) -> np.ndarray:
        """p_src - p_dst - dt v_dst of every directed pair, (E, 3), for context v (N, 3):
        the others' part of the pair term, the ``pbase`` of the per-vehicle kernels."""
        return self.pdp - self.sc[0] * v[self.pdst]


def _sdf_dispatch(kinds):
    """``sdf_one(kind, p0..p5, q0, q1, q2)``: the compiled per-kind branch, generated from
    the shape classes (``kinds[code].sdf1``, each compiled inline); the last kind is the
    fall-through."""
    args = "p0, p1, p2, p3, p4, p5, q0, q1, q2"
    lines = [f"def sdf_one(kind, {args}):"]
    for code in range(len(kinds) - 1):
        lines += [f"    if kind == {code}:", f"        return _sdf{code}({args})"]
    lines.append(f"    return _sdf{len(kinds) - 1}({args})")
    scope = {f"_sdf{code}": jit(cls.sdf1, inline=True, cache=False)
             for code, cls in enumerate(kinds)}
    exec(compile("\n".join(lines), f"<sdf_one of {_shapes.__name__}>", "exec"), scope)
    fn = scope["sdf_one"]
    fn.__doc__ = "Signed distance of point q to one obstacle of ``kind``, packed as p0..p5."
    return jit(fn, inline=True, cache=False)


sdf_one = _sdf_dispatch(_shapes.KINDS)


# -- compiled kernels ---------------------------------------------------------------------
# J_i(y, v_-i) as scalar loops. The game is flattened into GameTables: the own quadratic
# a, c, k, and per-vehicle CSR ranges over directed pairs and near obstacles (each a kind
# code and six parameters). Entry points take the bundle and unpack it once; the helpers
# of their inner loops take the arrays themselves. The operation order follows the numpy
# path (own quadratic, then + eta3 * pair sum, then + eta4 * obstacle sum), so both paths
# agree to rounding.
# Hot loops call only scalar-argument helpers (inlined): numba reference-counts every
# array passed to a call (inlined or not), which costs more than the arithmetic. The
# coupling sums, which need the arrays, are added by ``add_coupling`` to a batch of one
# vehicle's candidates at a time, and only for vehicles with a pair or an obstacle in reach.


@jit(inline=True)
def project3(y0: float, y1: float, y2: float, vmax: float):
    """Radial projection of one 3-vector onto |y| <= vmax (as ``project_ball``).

    Inside the ball ``project_ball`` scales by vmax / vmax = 1 exactly, so skipping the
    square root and division there changes no bit.
    """
    n2 = y0 * y0 + y1 * y1 + y2 * y2
    if n2 <= vmax * vmax:
        return y0, y1, y2
    s = vmax / max(math.sqrt(n2), vmax)
    return y0 * s, y1 * s, y2 * s


@jit(inline=True)
def stable_order(f, idx, count):
    """idx[:count] = the stable ascending order of f[:count] (insertion sort: the arrays
    are a population of about 20, mostly sorted already)."""
    idx[0] = 0
    for p in range(1, count):
        fp = f[p]
        q = p - 1
        while q >= 0 and f[idx[q]] > fp:
            idx[q + 1] = idx[q]
            q -= 1
        idx[q + 1] = p


@jit(inline=True)
def own_cost(y0, y1, y2, ai, ci0, ci1, ci2, ki):
    """The own quadratic a_i |y - c_i|^2 + k_i."""
    d0, d1, d2 = y0 - ci0, y1 - ci1, y2 - ci2
    return (d0 * d0 + d1 * d1 + d2 * d2) * ai + ki


@jit
def add_coupling(i, y0s, y1s, y2s, out, rows, count, pptr, pbase, optr, okind, oprm, pos,
                 sc):
    """out[j] += eta3 * (sum phi over vehicle i's pairs) and then += eta4 * (sum phi_o over
    its near obstacles), at candidate (y0s[j], y1s[j], y2s[j]), for j = rows[:count];
    pbase (E, 3) = p_i - p_j - dt v_j, sc = [dt, d_sep, d_obs, eta3, eta4]. With out[j]
    holding the own quadratic this makes J_i = own + eta3 * pair sum + eta4 * obstacle sum.

    One call scores a batch of one vehicle's candidates: the pair and obstacle loops are
    written out here, once, instead of in a helper called per candidate, since numba
    reference-counts every array handed to a call (inlined or not) at each call, which
    costs several times the arithmetic of a candidate."""
    dt = sc[0]
    p_lo, p_hi, o_lo, o_hi = pptr[i], pptr[i + 1], optr[i], optr[i + 1]
    for r in range(count):
        j = rows[r]
        y0, y1, y2 = y0s[j], y1s[j], y2s[j]
        pa = 0.0
        for e in range(p_lo, p_hi):
            q0 = pbase[e, 0] + dt * y0
            q1 = pbase[e, 1] + dt * y1
            q2 = pbase[e, 2] + dt * y2
            h = sc[1] - math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            if h > 0.0:
                pa += h * h
        po = 0.0
        if o_hi > o_lo:
            q0 = pos[i, 0] + dt * y0
            q1 = pos[i, 1] + dt * y1
            q2 = pos[i, 2] + dt * y2
            for o in range(o_lo, o_hi):
                h = sc[2] - sdf_one(okind[o], oprm[o, 0], oprm[o, 1], oprm[o, 2], oprm[o, 3],
                                    oprm[o, 4], oprm[o, 5], q0, q1, q2)
                if h > 0.0:
                    po += h * h
        f = out[j]
        f += sc[3] * pa
        f += sc[4] * po
        out[j] = f


@jit
def response_costs_kernel(y, out, g, pbase):
    """out[b, i] = J_i(y[b, i], v_-i) for every candidate, y (B, N, 3) -> out (B, N);
    g the GameTables, pbase (E, 3) = ``g.pair_base(v)``."""
    a, c, k, pptr, optr, okind, oprm, pos, sc = (g.a, g.c, g.k, g.pptr, g.optr, g.okind,
                                                g.oprm, g.pos, g.sc)
    nb = y.shape[0]
    rows = np.arange(nb)
    for i in range(y.shape[1]):
        ai, ki, ci0, ci1, ci2 = a[i], k[i], c[i, 0], c[i, 1], c[i, 2]
        for b in range(nb):
            out[b, i] = own_cost(y[b, i, 0], y[b, i, 1], y[b, i, 2], ai, ci0, ci1, ci2, ki)
        if pptr[i + 1] > pptr[i] or optr[i + 1] > optr[i]:
            add_coupling(i, y[:, i, 0], y[:, i, 1], y[:, i, 2], out[:, i], rows, nb, pptr,
                         pbase, optr, okind, oprm, pos, sc)


@jit
def potential_row(pop, m, a, c, ksum, pi, pj, dp, ov, okind, oprm, pos, sc):
    """Phi(pop[m]), pop (M, N, 3); pairs (P,) i < j with dp = p_i - p_j; ov (Ko,) the
    vehicle of each near obstacle entry."""
    dt = sc[0]
    s = 0.0
    for i in range(pop.shape[1]):
        s += own_cost(pop[m, i, 0], pop[m, i, 1], pop[m, i, 2], a[i], c[i, 0], c[i, 1],
                      c[i, 2], 0.0)
    s += ksum
    acc = 0.0
    for e in range(pi.shape[0]):
        u, w = pi[e], pj[e]
        q0 = dp[e, 0] + dt * (pop[m, u, 0] - pop[m, w, 0])
        q1 = dp[e, 1] + dt * (pop[m, u, 1] - pop[m, w, 1])
        q2 = dp[e, 2] + dt * (pop[m, u, 2] - pop[m, w, 2])
        h = sc[1] - math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
        if h > 0.0:
            acc += h * h
    s += sc[3] * acc
    acc = 0.0
    for o in range(ov.shape[0]):
        i = ov[o]
        h = sc[2] - sdf_one(okind[o], oprm[o, 0], oprm[o, 1], oprm[o, 2], oprm[o, 3],
                            oprm[o, 4], oprm[o, 5], pos[i, 0] + dt * pop[m, i, 0],
                            pos[i, 1] + dt * pop[m, i, 1], pos[i, 2] + dt * pop[m, i, 2])
        if h > 0.0:
            acc += h * h
    s += sc[4] * acc
    return s


@jit
def potential_kernel(pop, out, g):
    """out[m] = Phi(pop[m]) for every profile of pop (M, N, 3); g the GameTables."""
    for m in range(pop.shape[0]):
        out[m] = potential_row(pop, m, g.a, g.c, g.ksum, g.pi, g.pj, g.dp, g.ov, g.okind_g,
                               g.oprm_g, g.pos, g.sc)


@jit
def potential_arrays(pop, out, a, c, ksum, pi, pj, dp, ov, okind_g, oprm_g, pos, sc):
    """``potential_kernel`` on the GameTables fields it reads, passed one by one
    (``best_response_arrays``)."""
    for m in range(pop.shape[0]):
        out[m] = potential_row(pop, m, a, c, ksum, pi, pj, dp, ov, okind_g, oprm_g, pos, sc)


@jit
def _refine1(i, vi0, vi1, vi2, b0, b1, b2, steps, vmax, a, c, k, pptr, pbase, optr, okind,
             oprm, pos, sc):
    """Best response of one coupled vehicle, as ``FormationGame._refine``: projected descent
    with central differences and adaptive steps from eight starts (closed form, current
    strategy, closed form +- 0.5 vmax along each axis); -> (y0, y1, y2, J_i).

    Each step scores its 48 probes (six per start), then its eight trial points, as one
    batch each (``add_coupling``)."""
    dt = sc[0]
    ys = np.empty((8, 3))
    fs = np.empty(8)
    al = np.empty(8)
    tr0, tr1, tr2 = np.empty(8), np.empty(8), np.empty(8)
    ft = np.empty(8)
    q0, q1, q2 = np.empty(48), np.empty(48), np.empty(48)  # probes: start s, 6 s + 2 d (+1)
    fq = np.empty(48)
    rows = np.arange(48)
    ai, ki, ci0, ci1, ci2 = a[i], k[i], c[i, 0], c[i, 1], c[i, 2]
    coupled = pptr[i + 1] > pptr[i] or optr[i + 1] > optr[i]
    h = 1e-6 * vmax
    ys[0, 0], ys[0, 1], ys[0, 2] = b0, b1, b2
    ys[1, 0], ys[1, 1], ys[1, 2] = vi0, vi1, vi2
    for s in range(2, 8):
        ys[s, 0], ys[s, 1], ys[s, 2] = b0, b1, b2
        ys[s, (s - 2) % 3] += (0.5 if s < 5 else -0.5) * vmax
    lip = 2.0 * a[i] + 2.0 * dt * dt * (sc[3] * (pptr[i + 1] - pptr[i])
                                        + sc[4] * (optr[i + 1] - optr[i]))
    for s in range(8):
        y0, y1, y2 = project3(ys[s, 0], ys[s, 1], ys[s, 2], vmax)
        ys[s, 0], ys[s, 1], ys[s, 2] = y0, y1, y2
        tr0[s], tr1[s], tr2[s] = y0, y1, y2
        fs[s] = own_cost(y0, y1, y2, ai, ci0, ci1, ci2, ki)
        al[s] = 1.0 / lip
    if coupled:
        add_coupling(i, tr0, tr1, tr2, fs, rows, 8, pptr, pbase, optr, okind, oprm, pos, sc)
    quiet = 0
    for _ in range(steps):
        for s in range(8):
            y0, y1, y2 = ys[s, 0], ys[s, 1], ys[s, 2]
            for d in range(3):
                for sign in range(2):
                    e = 6 * s + 2 * d + sign
                    step = h if sign == 0 else -h
                    q0[e] = y0 + step if d == 0 else y0
                    q1[e] = y1 + step if d == 1 else y1
                    q2[e] = y2 + step if d == 2 else y2
                    fq[e] = own_cost(q0[e], q1[e], q2[e], ai, ci0, ci1, ci2, ki)
        if coupled:
            add_coupling(i, q0, q1, q2, fq, rows, 48, pptr, pbase, optr, okind, oprm, pos, sc)
        for s in range(8):
            y0, y1, y2 = ys[s, 0], ys[s, 1], ys[s, 2]
            g0 = (fq[6 * s] - fq[6 * s + 1]) / (2.0 * h)
            g1 = (fq[6 * s + 2] - fq[6 * s + 3]) / (2.0 * h)
            g2 = (fq[6 * s + 4] - fq[6 * s + 5]) / (2.0 * h)
            tr0[s], tr1[s], tr2[s] = project3(y0 - al[s] * g0, y1 - al[s] * g1,
                                              y2 - al[s] * g2, vmax)
            ft[s] = own_cost(tr0[s], tr1[s], tr2[s], ai, ci0, ci1, ci2, ki)
        if coupled:
            add_coupling(i, tr0, tr1, tr2, ft, rows, 8, pptr, pbase, optr, okind, oprm, pos,
                         sc)
        gain = 0.0
        fmax = 0.0
        for s in range(8):
            if ft[s] < fs[s]:
                gain = max(gain, fs[s] - ft[s])
            fmax = max(fmax, abs(fs[s]))
        quiet = quiet + 1 if gain <= 1e-14 * fmax else 0
        if quiet >= 3:
            break
        for s in range(8):
            if ft[s] < fs[s]:
                ys[s, 0], ys[s, 1], ys[s, 2] = tr0[s], tr1[s], tr2[s]
                fs[s] = ft[s]
                al[s] *= 1.5
            else:
                al[s] *= 0.5
    best = 0
    for s in range(1, 8):
        if fs[s] < fs[best]:
            best = s
    return ys[best, 0], ys[best, 1], ys[best, 2], fs[best]


@jit
def best_response_kernel(v, y0, steps, vmax, out, g, pbase) -> float:
    """Best responses to v (N, 3) into out (N, 3); returns the Nash gap of v. g the
    GameTables, pbase (E, 3) = ``g.pair_base(v)``.

    Closed form y0 where the coupling costs nothing there (it is >= 0, so the closed form
    is then exact); else ``_refine1``, vehicle by vehicle, so each vehicle stops on its
    own once it makes no progress.
    """
    return best_response_arrays(v, y0, steps, vmax, out, g.a, g.c, g.k, g.pptr, g.optr,
                                g.okind, g.oprm, g.pos, g.sc, pbase)


@jit
def best_response_arrays(v, y0, steps, vmax, out, a, c, k, pptr, optr, okind, oprm, pos, sc,
                         pbase) -> float:
    """``best_response_kernel`` on the GameTables fields it reads, passed one by one (a
    NamedTuple argument costs numba several microseconds per call to type and unbox,
    separate arrays a fifth of it)."""
    gap = 0.0
    p0, p1, p2, fj = np.empty(2), np.empty(2), np.empty(2), np.empty(2)  # y0 and v of i
    rows = np.arange(2)
    for i in range(v.shape[0]):
        b0, b1, b2 = y0[i, 0], y0[i, 1], y0[i, 2]
        ai, ki, ci0, ci1, ci2 = a[i], k[i], c[i, 0], c[i, 1], c[i, 2]
        own0 = own_cost(b0, b1, b2, ai, ci0, ci1, ci2, ki)
        j0 = own0
        jv = own_cost(v[i, 0], v[i, 1], v[i, 2], ai, ci0, ci1, ci2, ki)
        if pptr[i + 1] > pptr[i] or optr[i + 1] > optr[i]:
            p0[0], p1[0], p2[0], fj[0] = b0, b1, b2, j0
            p0[1], p1[1], p2[1], fj[1] = v[i, 0], v[i, 1], v[i, 2], jv
            add_coupling(i, p0, p1, p2, fj, rows, 2, pptr, pbase, optr, okind, oprm, pos, sc)
            j0, jv = fj[0], fj[1]
        if j0 - own0 > 0.0:
            b0, b1, b2, j0 = _refine1(i, v[i, 0], v[i, 1], v[i, 2], b0, b1, b2, steps, vmax,
                                      a, c, k, pptr, pbase, optr, okind, oprm, pos, sc)
        out[i, 0], out[i, 1], out[i, 2] = b0, b1, b2
        gap = max(gap, jv - j0)
    return gap


# -- raw words of numpy's PCG64 ----------------------------------------------------------
# IVYA-C draws raw 64-bit outputs of the caller's Generator (``random_raw``); with numpy's
# PCG64 (``default_rng``) the same outputs come about twice as fast from this compiled
# copy of its step (128-bit LCG, XSL-RR output), which starts from and writes back the
# generator's state: the stream is the same, bit for bit (tests/test_solvers.py).
_PCG_MULT_HI = 2549297995355413924  # PCG_DEFAULT_MULTIPLIER_128 = hi * 2^64 + lo
_PCG_MULT_LO = 4865540595714422341

if numba is not None:
    @_intrinsic
    def _mulhi64(typingctx, a, b):
        """High 64 bits of the 128-bit product of two uint64 (one native multiply)."""
        sig = numba.types.uint64(numba.types.uint64, numba.types.uint64)

        def codegen(context, builder, signature, args):
            i128 = _ir.IntType(128)
            prod = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
            return builder.trunc(builder.lshr(prod, _ir.Constant(i128, 64)), _ir.IntType(64))

        return sig, codegen
else:  # pragma: no cover
    _mulhi64 = None


@jit
def pcg64_fill(st, out):
    """out[:] = the next ``out.size`` raw outputs of PCG64 from state st = [state_hi,
    state_lo, inc_hi, inc_lo] (uint64), as ``PCG64.random_raw``; st is advanced in place."""
    hi, lo, ih, il = st[0], st[1], st[2], st[3]
    ml = np.uint64(_PCG_MULT_LO)
    mh = np.uint64(_PCG_MULT_HI)
    one = np.uint64(1)
    zero = np.uint64(0)
    for j in range(out.shape[0]):
        nhi = _mulhi64(lo, ml) + lo * mh + hi * ml
        lo = lo * ml + il
        hi = nhi + ih + (one if lo < il else zero)
        x = hi ^ lo
        r = hi >> np.uint64(58)
        out[j] = (x >> r) | (x << ((np.uint64(64) - r) & np.uint64(63)))
    st[0], st[1] = hi, lo


# -- IVYA-C ------------------------------------------------------------------------------
MU = 4.0  # logistic map parameter (fully chaotic)
_DEGENERATE = (0.0, 0.25, 0.5, 0.75, 1.0)  # seeds whose orbit collapses onto a fixed point
_RESEED = 0.3141592653589793  # where a state that fell onto 0 or 1 restarts
_WORD = 2.0**-32  # raw 32-bit word w -> uniform (w + 1/2) 2^-32, never 0 or 1

# Acklam's rational approximation of the inverse normal CDF (relative error < 1.2e-9, finer
# than the 2^-32 grid of the uniforms it inverts).
_A = (-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02,
      1.383577518672690e02, -3.066479806614716e01, 2.506628277459239e00)
_B = (-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02,
      6.680131188771972e01, -1.328068155288572e01)
_C = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00,
      -2.549732539343734e00, 4.374664141464968e00, 2.938163982698783e00)
_D = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00,
      3.754408661907416e00)
_P_LOW = 0.02425
_PARALLEL_WORK = 50_000  # children per block from which vehicles may be split over threads


@jit(inline=True)
def _inverse_normal1(u: float) -> float:
    """Scalar ``inverse_normal``, the same operations in the same order."""
    a, b, c, d = _A, _B, _C, _D
    lo = min(u, 1.0 - u)
    if lo < _P_LOW:
        s = math.sqrt(-2.0 * math.log(lo))
        tail = ((((((c[0] * s + c[1]) * s + c[2]) * s + c[3]) * s + c[4]) * s + c[5])
                / ((((d[0] * s + d[1]) * s + d[2]) * s + d[3]) * s + 1.0))
        return tail if u < 0.5 else -tail
    q = u - 0.5
    r = q * q
    return ((((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q
            / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0))


@jit(inline=True)
def _logistic1(c: float) -> float:
    c = MU * c * (1.0 - c)
    return c if (c > 1e-12 and c < 1.0 - 1e-12) else _RESEED


@jit
def ivya_c_range(i_lo, i_hi, X, F, C, hw, w, p_chaos, span, vmax, hb, g, pbase):
    """Per-vehicle IVYA-C generations for vehicles i_lo..i_hi-1, context fixed (§5.3).

    X (M, N, 3), F (M, N), C (M, N, 3) are updated in place; hw (T, M) chaos-test words,
    w (T, N, M, 5) words [growth rand, neighbour offset, three normals] (vehicle-major, so
    one vehicle's draws are contiguous); hb (T, N) gets each vehicle's best cost.
    Operation for operation ``commander.solvers.ivya.IvyaC._generation`` (the numpy
    path), vehicle by vehicle, each vehicle's population in flat local buffers for the
    whole block. The merge is
    stable: parents (insertion-sorted, they are nearly sorted) before children on ties,
    as a stable sort of the concatenation would order them. g the GameTables, pbase
    (E, 3) = ``g.pair_base(context)``.
    """
    a, c, k, pptr, optr, okind, oprm, pos, sc = (g.a, g.c, g.k, g.pptr, g.optr, g.okind,
                                                g.oprm, g.pos, g.sc)
    t_n, m_n = hw.shape
    m2 = 2 * m_n
    x0, x1, x2 = np.empty(m2), np.empty(m2), np.empty(m2)  # parents 0..M-1, children M..
    f = np.empty(m2)
    c0, c1, c2 = np.empty(m_n), np.empty(m_n), np.empty(m_n)
    idx = np.empty(m2, dtype=np.int64)
    rows = np.empty(m2, dtype=np.int64)
    n0, n1, n2, nf = np.empty(m2), np.empty(m2), np.empty(m2), np.empty(m2)
    kick = 0.1 * span
    cm = (m_n - 1) * _WORD
    for i in range(i_lo, i_hi):
        ai, ki, ci0, ci1, ci2 = a[i], k[i], c[i, 0], c[i, 1], c[i, 2]
        coupled = pptr[i + 1] > pptr[i] or optr[i + 1] > optr[i]
        for m in range(m_n):
            f[m] = F[m, i]
            x0[m], x1[m], x2[m] = X[m, i, 0], X[m, i, 1], X[m, i, 2]
            c0[m], c1[m], c2[m] = C[m, i, 0], C[m, i, 1], C[m, i, 2]
        for t in range(t_n):
            # Step 8: chaotic perturbation of rank slot m (not the best), re-scored.
            nr = 0  # rows to score with the coupling (a batch per vehicle, see add_coupling)
            for m in range(1, m_n):
                if (hw[t, m] + 0.5) * _WORD < p_chaos:
                    c0[m] = _logistic1(c0[m])
                    c1[m] = _logistic1(c1[m])
                    c2[m] = _logistic1(c2[m])
                    y0, y1, y2 = project3(x0[m] + kick * (c0[m] - 0.5),
                                          x1[m] + kick * (c1[m] - 0.5),
                                          x2[m] + kick * (c2[m] - 0.5), vmax)
                    x0[m], x1[m], x2[m] = y0, y1, y2
                    f[m] = own_cost(y0, y1, y2, ai, ci0, ci1, ci2, ki)
                    rows[nr] = m
                    nr += 1
            if coupled and nr:
                add_coupling(i, x0, x1, x2, f, rows, nr, pptr, pbase, optr, okind, oprm, pos,
                             sc)
            # Steps 9-17: growth vector, random neighbour, follow or chaotic jump.
            b0, b1, b2 = x0[0], x1[0], x2[0]
            # The best's child is an exact copy (its growth vector is 0): no draw needed.
            x0[m_n], x1[m_n], x2[m_n], f[m_n] = b0, b1, b2, f[0]
            nr = 0
            for m in range(1, m_n):
                ch = m_n + m
                if x0[m] == b0 and x1[m] == b1 and x2[m] == b2:
                    # A copy of the best (they multiply: the best's child is one, and a tie
                    # keeps both): its growth vector is +-0 whatever the draws, so the
                    # child is the projection of I_m itself, with I_m's cost unless the
                    # projection moved it. Same bits as the full step, much cheaper.
                    y0, y1, y2 = project3(x0[m], x1[m], x2[m], vmax)
                    x0[ch], x1[ch], x2[ch] = y0, y1, y2
                    if y0 == x0[m] and y1 == x1[m] and y2 == x2[m]:
                        f[ch] = f[m]
                        continue
                    f[ch] = own_cost(y0, y1, y2, ai, ci0, ci1, ci2, ki)
                    rows[nr] = ch
                    nr += 1
                    continue
                r = (w[t, i, m, 0] + 0.5) * _WORD
                # (m + 1 + offset) mod M without an integer division (slow in a loop)
                nb = m + 1 + int((w[t, i, m, 1] + 0.5) * cm)
                if nb >= m_n:
                    nb -= m_n
                z0 = _inverse_normal1((w[t, i, m, 2] + 0.5) * _WORD)
                z1 = _inverse_normal1((w[t, i, m, 3] + 0.5) * _WORD)
                z2 = _inverse_normal1((w[t, i, m, 4] + 0.5) * _WORD)
                d0 = (r * z0) * (x0[m] - b0)
                d1 = (r * z1) * (x1[m] - b1)
                d2 = (r * z2) * (x2[m] - b2)
                if f[nb] < f[m]:
                    s0 = ((x0[nb] - x0[m]) * (1.0 + 0.5 * c0[m])) * d0
                    s1 = ((x1[nb] - x1[m]) * (1.0 + 0.5 * c1[m])) * d1
                    s2 = ((x2[nb] - x2[m]) * (1.0 + 0.5 * c2[m])) * d2
                else:
                    s0 = ((c0[m] - 0.5) * span) * d0
                    s1 = ((c1[m] - 0.5) * span) * d1
                    s2 = ((c2[m] - 0.5) * span) * d2
                y0, y1, y2 = project3(s0 + x0[m], s1 + x1[m], s2 + x2[m], vmax)
                x0[ch], x1[ch], x2[ch] = y0, y1, y2
                f[ch] = own_cost(y0, y1, y2, ai, ci0, ci1, ci2, ki)
                rows[nr] = ch
                nr += 1
            if coupled and nr:
                add_coupling(i, x0, x1, x2, f, rows, nr, pptr, pbase, optr, okind, oprm, pos,
                             sc)
            # Steps 22-25: the best M of parents and children, in the order of a stable
            # sort of the concatenation. Parents are insertion-sorted (only the kicked
            # rows moved); a child at least as bad as the worst parent ranks >= M, so only
            # the others are sorted and merged (parents first on ties).
            stable_order(f, idx, m_n)
            fw = f[idx[m_n - 1]]
            nk = m_n
            for p in range(m_n, m2):
                fp = f[p]
                if fp < fw:
                    q = nk - 1
                    while q >= m_n and f[idx[q]] > fp:
                        idx[q + 1] = idx[q]
                        q -= 1
                    idx[q + 1] = p
                    nk += 1
            p, q = 0, m_n
            for m in range(m_n):
                if q >= nk or f[idx[p]] <= f[idx[q]]:
                    j = idx[p]
                    p += 1
                else:
                    j = idx[q]
                    q += 1
                nf[m], n0[m], n1[m], n2[m] = f[j], x0[j], x1[j], x2[j]
            x0, n0 = n0, x0  # the merged population becomes the parents (buffer swap)
            x1, n1 = n1, x1
            x2, n2 = n2, x2
            f, nf = nf, f
            hb[t, i] = f[0]
        for m in range(m_n):
            F[m, i] = f[m]
            X[m, i, 0], X[m, i, 1], X[m, i, 2] = x0[m], x1[m], x2[m]
            C[m, i, 0], C[m, i, 1], C[m, i, 2] = c0[m], c1[m], c2[m]


@jit(inline=True)
def _logistic_seed1(u: float) -> float:
    """Scalar ``ivya.logistic_seed``, the same operations in the same order."""
    x = 0.01 + 0.98 * u
    for s in _DEGENERATE:
        if abs(x - s) < 1e-6:
            return x + 1e-3
    return x


@jit
def ivya_c_box(u, span, vmax):
    """Per-vehicle IVYA-C's chaotic initialisation, as ``IvyaC._init`` computes it from the
    uniforms u (M, N): one logistic orbit over each vehicle's three coordinates, in the box
    [-vmax, vmax]; -> (M, N, 3), not yet projected onto the ball (the caller projects with
    ``project_ball``, whose norm numpy sums in its own order)."""
    m_n, n = u.shape
    lo = -vmax
    out = np.empty((m_n, n, 3))
    for m in range(m_n):
        for i in range(n):
            x = _logistic_seed1(u[m, i])
            for d in range(3):
                x = MU * x * (1.0 - x)
                out[m, i, d] = lo + span * x
    return out


@jit
def ivya_c_start(X, uc, warm, F, C, g, pbase):
    """The rest of ``IvyaC._init`` per vehicle: warm (N, 3) into row 0 of the projected
    population X (M, N, 3) if given (else (0, 3)), the chaotic states C (M, N, 3) from the
    uniforms uc, then X scored into F (M, N) against the context (pbase =
    ``g.pair_base(context)``) and each vehicle's column sorted, in place."""
    m_n, n = F.shape
    if warm.shape[0] > 0:
        X[0] = warm
    for m in range(m_n):
        for i in range(n):
            for d in range(3):
                C[m, i, d] = _logistic_seed1(uc[m, i, d])
    response_costs_kernel(X, F, g, pbase)
    sort_columns(X, F)


@jit
def ivya_c_rounds(X, F, C, words, blocks, bptr, p_chaos, span, vmax, hb, g, ctx):
    """Every round of a per-vehicle IVYA-C solve in one call (single thread), as the
    driver runs them one block at a time (``PopulationSolver._advance``): round r runs its
    blocks with ``ivya_c_range`` against context ctx[r], its best profile becomes
    ctx[r + 1], and the next round first re-scores the population against it
    (``response_costs_kernel``) and re-sorts it (``sort_columns``).

    words: the uint32 view of all the blocks' raw words, drawn at once; block j of
    ``blocks`` (J, 4) is [first generation, generations, offset of its chaos-test words
    (T, M), offset of its growth words (T, N, M, 5)] in that view; round r owns blocks
    bptr[r] .. bptr[r + 1] - 1. hb (T_total, N) gets each vehicle's best cost per
    generation; ctx (R + 1, N, 3) holds the starting context in row 0 and receives the
    others. -> the number of chaotic perturbations (``IvyaC._hits`` over every block).
    """
    m_n, n = F.shape
    pdp, pdst, dt = g.pdp, g.pdst, g.sc[0]
    pbase = np.empty(pdp.shape)
    thr = p_chaos * 2.0**32 - 0.5
    hits = 0
    for r in range(bptr.shape[0] - 1):
        for e in range(pdst.shape[0]):  # g.pair_base(ctx[r])
            d = pdst[e]
            pbase[e, 0] = pdp[e, 0] - dt * ctx[r, d, 0]
            pbase[e, 1] = pdp[e, 1] - dt * ctx[r, d, 1]
            pbase[e, 2] = pdp[e, 2] - dt * ctx[r, d, 2]
        if r > 0:
            response_costs_kernel(X, F, g, pbase)
            sort_columns(X, F)
        for j in range(bptr[r], bptr[r + 1]):
            t, b, ho, wo = blocks[j, 0], blocks[j, 1], blocks[j, 2], blocks[j, 3]
            hw = words[ho:ho + b * m_n].reshape((b, m_n))
            w = words[wo:wo + b * n * m_n * 5].reshape((b, n, m_n, 5))
            for tt in range(b):
                for m in range(1, m_n):
                    if hw[tt, m] < thr:
                        hits += 1
            ivya_c_range(0, n, X, F, C, hw, w, p_chaos, span, vmax, hb[t:t + b], g, pbase)
        for i in range(n):
            for d in range(3):
                ctx[r + 1, i, d] = X[0, i, d]
    return hits


@jit
def ivya_c_solve(raw, words, warm, X, F, C, blocks, bptr, p_chaos, span, vmax, hb, g, ctx,
                 pot):
    """A whole per-vehicle IVYA-C solve in one call, as ``IvyaC._init`` (compiled path),
    the driver's start and ``ivya_c_rounds`` compute it: raw (4 M N,) the generator's
    first 64-bit outputs, the uniforms ``Generator.random`` makes of them ((w >> 11)
    2^-53: M N for the chaotic box, then 3 M N for the chaotic states); words the uint32
    view of the rounds' words that follow them (``ivya_c_rounds``). X, F, C (M, N, 3),
    (M, N), (M, N, 3) receive the population; ctx (R + 1, N, 3) holds the starting context
    in row 0 and receives the others; pot (R + 1,) gets Phi of each context (the
    potential, as ``potential_kernel``). -> ``ivya_c_rounds``' count of perturbations."""
    m_n, n = F.shape
    unit = 1.0 / 9007199254740992.0
    u = np.empty((m_n, n))
    for m in range(m_n):
        for i in range(n):
            u[m, i] = (raw[m * n + i] >> np.uint64(11)) * unit
    x = ivya_c_box(u, span, vmax)
    for m in range(m_n):  # project_ball of the box (project_rows)
        for i in range(n):
            X[m, i, 0], X[m, i, 1], X[m, i, 2] = _ball(x[m, i, 0], x[m, i, 1], x[m, i, 2],
                                                       vmax)
    uc = np.empty((m_n, n, 3))
    base = m_n * n
    for m in range(m_n):
        for i in range(n):
            for d in range(3):
                uc[m, i, d] = (raw[base + (m * n + i) * 3 + d] >> np.uint64(11)) * unit
    pdp, pdst, dt = g.pdp, g.pdst, g.sc[0]
    pbase = np.empty(pdp.shape)
    for e in range(pdst.shape[0]):  # g.pair_base(ctx[0])
        j = pdst[e]
        pbase[e, 0] = pdp[e, 0] - dt * ctx[0, j, 0]
        pbase[e, 1] = pdp[e, 1] - dt * ctx[0, j, 1]
        pbase[e, 2] = pdp[e, 2] - dt * ctx[0, j, 2]
    ivya_c_start(X, uc, warm, F, C, g, pbase)
    hits = ivya_c_rounds(X, F, C, words, blocks, bptr, p_chaos, span, vmax, hb, g, ctx)
    for r in range(ctx.shape[0]):
        pot[r] = potential_row(ctx, r, g.a, g.c, g.ksum, g.pi, g.pj, g.dp, g.ov, g.okind_g,
                               g.oprm_g, g.pos, g.sc)
    return hits


@jit
def sort_columns(X, F):
    """Sort every vehicle's column of X (M, N, 3), F (M, N) by F, stably, in place."""
    m_n, n = F.shape
    idx = np.empty(m_n, dtype=np.int64)
    f = np.empty(m_n)
    x = np.empty((m_n, 3))
    for i in range(n):
        for m in range(m_n):
            f[m] = F[m, i]
            x[m, 0], x[m, 1], x[m, 2] = X[m, i, 0], X[m, i, 1], X[m, i, 2]
        stable_order(f, idx, m_n)
        for m in range(m_n):
            j = idx[m]
            F[m, i] = f[j]
            X[m, i, 0], X[m, i, 1], X[m, i, 2] = x[j, 0], x[j, 1], x[j, 2]


@jit(parallel=True)
def ivya_c_parallel(chunks, X, F, C, hw, w, p_chaos, span, vmax, hb, g, pbase):
    """``ivya_c_range`` over all vehicles, split into chunks run on numba's threads.
    The vehicles are independent within a round, so the result does not depend on the
    split."""
    n = X.shape[1]
    for j in prange(chunks):
        ivya_c_range(j * n // chunks, (j + 1) * n // chunks, X, F, C, hw, w, p_chaos, span,
                     vmax, hb, g, pbase)


@jit
def ivya_c_joint(X, F, C, hw, wu, wz, p_chaos, span, vmax, hist, g):
    """Joint-mode IVYA-C generations: one individual is a whole profile (N, 3), its
    fitness Phi. X (M, N, 3), F (M,), C (M, N, 3) updated in place; hw (T, M), wu (T, M, 2),
    wz (T, M, N, 3) words; hist (T,) the best Phi after each generation. Operation for
    operation ``IvyaC._generation`` with G = 1; g the GameTables."""
    a, c, ksum, pi, pj, dp, ov, okind, oprm, pos, sc = (g.a, g.c, g.ksum, g.pi, g.pj, g.dp,
                                                        g.ov, g.okind_g, g.oprm_g, g.pos,
                                                        g.sc)
    t_n, m_n = hw.shape
    n = X.shape[1]
    m2 = 2 * m_n
    pool = np.empty((m2, n, 3))  # parents, then children
    nxt = np.empty((m2, n, 3))
    f = np.empty(m2)
    nf = np.empty(m2)
    idx = np.empty(m2, dtype=np.int64)
    kick = 0.1 * span
    cm = (m_n - 1) * _WORD
    pool[:m_n] = X
    f[:m_n] = F
    for t in range(t_n):
        # Step 8: chaotic perturbation of rank slot m (not the best), every coordinate.
        for m in range(1, m_n):
            if (hw[t, m] + 0.5) * _WORD < p_chaos:
                for i in range(n):
                    c0 = _logistic1(C[m, i, 0])
                    c1 = _logistic1(C[m, i, 1])
                    c2 = _logistic1(C[m, i, 2])
                    C[m, i, 0], C[m, i, 1], C[m, i, 2] = c0, c1, c2
                    pool[m, i, 0], pool[m, i, 1], pool[m, i, 2] = project3(
                        pool[m, i, 0] + kick * (c0 - 0.5), pool[m, i, 1] + kick * (c1 - 0.5),
                        pool[m, i, 2] + kick * (c2 - 0.5), vmax)
                f[m] = potential_row(pool, m, a, c, ksum, pi, pj, dp, ov, okind, oprm, pos, sc)
        # Steps 9-17 for every individual.
        for m in range(m_n):
            ch = m_n + m
            copy = True
            for i in range(n):
                if not (pool[m, i, 0] == pool[0, i, 0] and pool[m, i, 1] == pool[0, i, 1]
                        and pool[m, i, 2] == pool[0, i, 2]):
                    copy = False
                    break
            same = True
            if copy:  # growth vector +-0: the child is the projection of I_m itself
                for i in range(n):
                    y0, y1, y2 = project3(pool[m, i, 0], pool[m, i, 1], pool[m, i, 2], vmax)
                    if not (y0 == pool[m, i, 0] and y1 == pool[m, i, 1]
                            and y2 == pool[m, i, 2]):
                        same = False
                    pool[ch, i, 0], pool[ch, i, 1], pool[ch, i, 2] = y0, y1, y2
            else:
                r = (wu[t, m, 0] + 0.5) * _WORD
                nb = m + 1 + int((wu[t, m, 1] + 0.5) * cm)
                if nb >= m_n:
                    nb -= m_n
                better = f[nb] < f[m]
                for i in range(n):
                    ys0 = 0.0
                    ys1 = 0.0
                    ys2 = 0.0
                    for d in range(3):
                        z = _inverse_normal1((wz[t, m, i, d] + 0.5) * _WORD)
                        dgv = (r * z) * (pool[m, i, d] - pool[0, i, d])
                        cd = C[m, i, d]
                        if better:
                            s = ((pool[nb, i, d] - pool[m, i, d]) * (1.0 + 0.5 * cd)) * dgv
                        else:
                            s = ((cd - 0.5) * span) * dgv
                        if d == 0:
                            ys0 = s + pool[m, i, 0]
                        elif d == 1:
                            ys1 = s + pool[m, i, 1]
                        else:
                            ys2 = s + pool[m, i, 2]
                    pool[ch, i, 0], pool[ch, i, 1], pool[ch, i, 2] = project3(ys0, ys1, ys2,
                                                                              vmax)
                same = False
            if copy and same:
                f[ch] = f[m]
            else:
                f[ch] = potential_row(pool, ch, a, c, ksum, pi, pj, dp, ov, okind, oprm, pos,
                                      sc)
        # Steps 22-25: stable selection of the best M of the 2M (parents first on ties).
        stable_order(f, idx, m2)
        for m in range(m_n):
            j = idx[m]
            nf[m] = f[j]
            nxt[m] = pool[j]
        pool, nxt = nxt, pool
        f, nf = nf, f
        hist[t] = f[0]
    X[:] = pool[:m_n]
    F[:] = f[:m_n]


# -- the game's set-up -------------------------------------------------------------------
# Compiled copies of the numpy set-up in ``commander.game`` (``FormationGame._build_own``,
# ``tables``, ``project_ball``), which a small game's tick spends most of its fixed cost
# on. numpy's ``einsum`` sums the three squares of a C-contiguous row as (x0^2 + x2^2) +
# x1^2 (its contiguous reduction pairs lanes); these kernels add in that order and are
# called only on C-contiguous rows (a strided row einsum sums in index order).


@jit(inline=True)
def _sq3(x0: float, x1: float, x2: float) -> float:
    """x0^2 + x1^2 + x2^2 in the order numpy's einsum sums a C-contiguous row."""
    return (x0 * x0 + x2 * x2) + x1 * x1


@jit(inline=True)
def _ball(y0: float, y1: float, y2: float, vmax: float):
    """``project_ball`` of one row: y * (vmax / max(|y|, vmax)), the norm summed as einsum
    sums it and NaN propagated as ``np.maximum`` propagates it."""
    norm = math.sqrt(_sq3(y0, y1, y2))
    s = vmax / (norm if (norm > vmax or norm != norm) else vmax)
    return y0 * s, y1 * s, y2 * s


@jit
def project_rows(v, vmax, out):
    """``project_ball`` of the rows of v (K, 3), C-contiguous, into out (K, 3)."""
    for r in range(v.shape[0]):
        out[r, 0], out[r, 1], out[r, 2] = _ball(v[r, 0], v[r, 1], v[r, 2], vmax)


@jit
def nash_gap_kernel(v, steps, vmax, a, c, k, pptr, pdst, pdp, optr, okind, oprm, pos, sc):
    """``FormationGame.nash_gap`` on the compiled path in one call: the profile v (N, 3),
    C-contiguous, projected (``project_rows``), the closed-form responses (``project_rows``
    of c, ``free_response``), the pair base of the projected profile
    (``GameTables.pair_base``), then ``best_response_kernel``; -> its gap. The GameTables
    fields it reads are passed one by one (``best_response_arrays``)."""
    n = v.shape[0]
    vp, y0, out = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    dt = sc[0]
    for i in range(n):
        vp[i, 0], vp[i, 1], vp[i, 2] = _ball(v[i, 0], v[i, 1], v[i, 2], vmax)
        y0[i, 0], y0[i, 1], y0[i, 2] = _ball(c[i, 0], c[i, 1], c[i, 2], vmax)
    pbase = np.empty(pdp.shape)
    for e in range(pdst.shape[0]):
        j = pdst[e]
        pbase[e, 0] = pdp[e, 0] - dt * vp[j, 0]
        pbase[e, 1] = pdp[e, 1] - dt * vp[j, 1]
        pbase[e, 2] = pdp[e, 2] - dt * vp[j, 2]
    return best_response_arrays(vp, y0, steps, vmax, out, a, c, k, pptr, optr, okind, oprm,
                                pos, sc, pbase)


@jit
def _pairwise_block(a, lo, n):
    """numpy's pairwise_sum of a[lo:lo + n] for n <= 128: a plain loop below 8, else eight
    accumulators combined as a tree, then the rest in order."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@jit
def _pairwise_sum(a, lo, n):
    """a[lo:lo + n].sum() as numpy sums a contiguous float64 run (``_pairwise_block`` up
    to 128; above, the halves split at a multiple of 8, summed and added), without the
    0.0 the reduction starts from. The halving is walked with an explicit stack: numba's
    disk cache does not survive a recursive function (a cached caller crashed on load)."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    los, ns = np.empty(64, dtype=np.int64), np.empty(64, dtype=np.int64)
    state = np.empty(64, dtype=np.int64)
    vals = np.empty(64)
    top, nv = 0, 0
    los[0], ns[0], state[0] = lo, n, 0
    while top >= 0:
        m = ns[top]
        if m <= 128:
            vals[nv] = _pairwise_block(a, los[top], m)
            nv += 1
            top -= 1
            continue
        half = m // 2
        half -= half % 8
        if state[top] == 0:  # the first half
            state[top] = 1
            los[top + 1], ns[top + 1], state[top + 1] = los[top], half, 0
            top += 1
        elif state[top] == 1:  # the second half
            state[top] = 2
            los[top + 1], ns[top + 1], state[top + 1] = los[top] + half, m - half, 0
            top += 1
        else:  # both summed: first + second
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@jit
def row_sums(x, out):
    """out[t] = x[t].sum() for every row of x (T, K), C-contiguous: ``x.sum(axis=1)`` in
    numpy's order (0.0 + the pairwise sum of the row; tests/test_game_one_call_setup.py
    holds the two equal), without numpy's reduction machinery, which costs tens of
    microseconds on a (100, K) array right after a search has filled the caches."""
    k = x.shape[1]
    flat = x.reshape(-1)
    for t in range(x.shape[0]):
        out[t] = 0.0 + _pairwise_sum(flat, t * k, k)


@jit
def own_terms(pos, vel, slots, w, n, e1, e2, dt, a, c, k):
    """``FormationGame._build_own``: the own quadratic a_i |v - c_i|^2 + k_i of every
    vehicle into a (N,), c (N, 3), k (N,), from positions, previous commands and slots
    (N, 3, vel C-contiguous), weights w (N,), n = max(N, 1) as a float; the numpy path's
    operations in its order."""
    g = e1 + e2 * dt * dt
    e2dt = e2 * dt
    for i in range(pos.shape[0]):
        scale = w[i] / n
        ai = scale * g
        v0, v1, v2 = vel[i, 0], vel[i, 1], vel[i, 2]
        r0, r1, r2 = slots[i, 0] - pos[i, 0], slots[i, 1] - pos[i, 1], slots[i, 2] - pos[i, 2]
        c0 = (e1 * v0 + e2dt * r0) / g
        c1 = (e1 * v1 + e2dt * r1) / g
        c2 = (e1 * v2 + e2dt * r2) / g
        a[i] = ai
        c[i, 0], c[i, 1], c[i, 2] = c0, c1, c2
        k[i] = scale * (e1 * _sq3(v0, v1, v2) + e2 * _sq3(r0, r1, r2)) - ai * _sq3(c0, c1, c2)


@jit(inline=True)
def _sift_down(key, order, root, end):
    """Heap sort's step: move order[root] down the max-heap order[:end] (keyed by key)."""
    while 2 * root + 1 < end:
        child = 2 * root + 1
        if child + 1 < end and key[order[child + 1]] > key[order[child]]:
            child += 1
        if key[order[child]] <= key[order[root]]:
            break
        order[root], order[child] = order[child], order[root]
        root = child


@jit(inline=True)
def _heap_order(key):
    """Indices ordering key (N,) ascending (heap sort: plain loops, quick to compile,
    unlike numba's np.argsort; ties in any order)."""
    n = key.shape[0]
    order = np.arange(n)
    for start in range(n // 2 - 1, -1, -1):
        _sift_down(key, order, start, n)
    for end in range(n - 1, 0, -1):
        order[0], order[end] = order[end], order[0]
        _sift_down(key, order, 0, end)
    return order


PAIRS_BRUTE_MAX = 64
"""Most vehicles whose pairs ``pairs_within`` lists by checking every pair (the game asks
the k-d tree beyond)."""


@jit
def _bounds(pos, lo, hi):
    """The bounding box of the rows of pos (N, 3) into lo, hi (3,) (from +inf / -inf);
    False at the first coordinate that is not finite."""
    for i in range(pos.shape[0]):
        for d in range(3):
            x = pos[i, d]
            if not math.isfinite(x):
                return False
            lo[d] = min(lo[d], x)
            hi[d] = max(hi[d], x)
    return True


@jit
def pairs_within(pos, r, out):
    """The pairs (i < j, in lexicographic order) of rows of pos (N, 3) within ``r`` of
    each other into out (>= N (N - 1) / 2, 2); returns how many, or -1 where the caller
    must ask the tree instead: a pair's distance within the rounding band of
    ``no_pair_within`` around r (1 mm, plus 1e-9 of the box's diagonal squared), a
    coordinate that is not finite (the tree raises on it) or a box wider than 10 km.
    Outside that band ``cKDTree.query_pairs(r)`` finds exactly these pairs."""
    n = pos.shape[0]
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    if not _bounds(pos, lo, hi):
        return -1
    if n < 2:
        return 0
    diag2 = (hi[0] - lo[0]) ** 2 + (hi[1] - lo[1]) ** 2 + (hi[2] - lo[2]) ** 2
    if diag2 > 1e8:
        return -1
    far2 = (r + 1e-3) ** 2 + 1e-9 * diag2
    rn = r - 1e-3
    near2 = rn * rn - 1e-9 * diag2 if rn > 0.0 else -1.0
    count = 0
    for i in range(n):
        for j in range(i + 1, n):
            d0, d1, d2 = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1], pos[j, 2] - pos[i, 2]
            dd = d0 * d0 + d1 * d1 + d2 * d2
            if dd > far2:
                continue
            if not dd < near2:
                return -1
            out[count, 0] = i
            out[count, 1] = j
            count += 1
    return count


@jit
def no_pair_within(pos, r):
    """True if no two rows of pos (N, 3) are within ``r`` of each other, with room to
    spare: every pair is farther apart than sqrt((r + 1e-3)^2 + 1e-9 D^2), D the diagonal
    of their bounding box. Then ``cKDTree.query_pairs(r)`` finds no pair either (its
    distances are off by rounding, relative 1e-15 of r^2 and D^2), so the caller may skip
    building the tree. False (ask the tree) otherwise, and for a coordinate that is not
    finite (the tree raises on it) or a box wider than 10 km."""
    n = pos.shape[0]
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    if not _bounds(pos, lo, hi):
        return False
    if n < 2:
        return True
    diag2 = (hi[0] - lo[0]) ** 2 + (hi[1] - lo[1]) ** 2 + (hi[2] - lo[2]) ** 2
    if diag2 > 1e8:
        return False
    r2 = (r + 1e-3) ** 2 + 1e-9 * diag2
    ax = 0  # sweep along the widest axis
    for d in range(1, 3):
        if hi[d] - lo[d] > hi[ax] - lo[ax]:
            ax = d
    key = np.empty(n)
    for i in range(n):
        key[i] = pos[i, ax]
    order = _heap_order(key)
    gap = math.sqrt(r2) * (1.0 + 1e-9)
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            if key[j] - key[i] > gap:
                break
            d0, d1, d2 = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1], pos[j, 2] - pos[i, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 <= r2:
                return False
    return True


@jit
def game_csr(n, pi, pj, pos, veh, code, prm, kinds):
    """The pair and obstacle tables of ``GameTables`` (``FormationGame.tables``) from the
    pairs pi < pj (P,), the positions (N, 3) and the near (vehicle, obstacle) entries,
    vehicle-major: veh (Ko,), each obstacle's kind code (Ko,) and packed row (Ko, 6);
    ``kinds`` kind codes exist. The orders are the stable sorts of the numpy path
    (counting sorts here): directed pairs by source (the i-end of every pair, then the
    j-end), obstacle entries grouped by kind, and those again by vehicle.
    -> (pptr, pdst, pdp, dp, optr, okind, oprm, ov, okind_g, oprm_g)."""
    p, ko = pi.shape[0], veh.shape[0]
    pptr, optr = np.empty(n + 1, dtype=np.int64), np.empty(n + 1, dtype=np.int64)
    pdst, pdp, dp = np.empty(2 * p, dtype=np.int64), np.empty((2 * p, 3)), np.empty((p, 3))
    okind, oprm = np.empty(ko, dtype=np.int64), np.empty((ko, prm.shape[1]))
    ov, okind_g = np.empty(ko, dtype=np.int64), np.empty(ko, dtype=np.int64)
    oprm_g = np.empty((ko, prm.shape[1]))
    _csr_fill(n, pi, pj, pos, veh, code, prm, kinds, pptr, pdst, pdp, dp, optr, okind, oprm,
              ov, okind_g, oprm_g)
    return pptr, pdst, pdp, dp, optr, okind, oprm, ov, okind_g, oprm_g


@jit
def _csr_fill(n, pi, pj, pos, veh, code, prm, kinds, pptr, pdst, pdp, dp, optr, okind, oprm,
              ov, okind_g, oprm_g):
    """``game_csr`` into the given arrays (of its results' shapes)."""
    p = pi.shape[0]
    for e in range(p):
        u, w = pi[e], pj[e]
        dp[e, 0] = pos[u, 0] - pos[w, 0]
        dp[e, 1] = pos[u, 1] - pos[w, 1]
        dp[e, 2] = pos[u, 2] - pos[w, 2]
    pptr[:] = 0
    for e in range(p):
        pptr[pi[e] + 1] += 1
        pptr[pj[e] + 1] += 1
    for i in range(n):
        pptr[i + 1] += pptr[i]
    fill = np.empty(n, dtype=np.int64)
    for i in range(n):
        fill[i] = pptr[i]
    for e in range(p):
        s = fill[pi[e]]
        fill[pi[e]] = s + 1
        pdst[s] = pj[e]
        pdp[s, 0], pdp[s, 1], pdp[s, 2] = dp[e, 0], dp[e, 1], dp[e, 2]
    for e in range(p):
        s = fill[pj[e]]
        fill[pj[e]] = s + 1
        pdst[s] = pi[e]
        pdp[s, 0], pdp[s, 1], pdp[s, 2] = -dp[e, 0], -dp[e, 1], -dp[e, 2]
    ko = veh.shape[0]
    kptr = np.zeros(kinds + 1, dtype=np.int64)
    for o in range(ko):
        kptr[code[o] + 1] += 1
    for q in range(kinds):
        kptr[q + 1] += kptr[q]
    for o in range(ko):
        s = kptr[code[o]]
        kptr[code[o]] = s + 1
        ov[s] = veh[o]
        okind_g[s] = code[o]
        for q in range(prm.shape[1]):
            oprm_g[s, q] = prm[o, q]
    optr[:] = 0
    for o in range(ko):
        optr[ov[o] + 1] += 1
    for i in range(n):
        optr[i + 1] += optr[i]
    for i in range(n):
        fill[i] = optr[i]
    for o in range(ko):
        s = fill[ov[o]]
        fill[ov[o]] = s + 1
        okind[s] = okind_g[o]
        for q in range(prm.shape[1]):
            oprm[s, q] = oprm_g[o, q]


# The set-up of a game in one call (``FormationGame.__init__`` and ``subgame`` on the
# compiled path): every array it makes lives in one float64 and one int64 buffer, which
# the game slices into its arrays (``commander.game._carve``): numba boxes each array it
# returns at about a microsecond apiece, a slice costs a fifth of that. Layout, in order:
# float64 a (N), c (N, 3), k (N), free (N, 3), dp (P, 3), pdp (2P, 3), oprm (Ko, W),
# oprm_g (Ko, W), then [ksum, dt, d_sep, d_obs, eta3, eta4] (ksum = k.sum() in numpy's
# order, ``_pairwise_sum``) [a subgame: then its pos, vel, slots (N, 3) and weights (N)];
# int64
# pairs (P, 2), pi (P), pj (P), pptr (N+1), pdst (2P), veh (Ko), col (Ko), optr (N+1),
# okind (Ko), ov (Ko), okind_g (Ko), coupled (N) (1 where a pair or an obstacle is in
# reach).


@jit
def _setup_views(fb, ib, n, p, ko, wd):
    """The arrays of the layout above as views of fb, ib."""
    o = 0
    a = fb[o:o + n]
    o += n
    c = fb[o:o + 3 * n].reshape((n, 3))
    o += 3 * n
    k = fb[o:o + n]
    o += n
    free = fb[o:o + 3 * n].reshape((n, 3))
    o += 3 * n
    dp = fb[o:o + 3 * p].reshape((p, 3))
    o += 3 * p
    pdp = fb[o:o + 6 * p].reshape((2 * p, 3))
    o += 6 * p
    oprm = fb[o:o + wd * ko].reshape((ko, wd))
    o += wd * ko
    oprm_g = fb[o:o + wd * ko].reshape((ko, wd))
    j = 0
    pairs = ib[j:j + 2 * p].reshape((p, 2))
    j += 2 * p
    pi = ib[j:j + p]
    j += p
    pj = ib[j:j + p]
    j += p
    pptr = ib[j:j + n + 1]
    j += n + 1
    pdst = ib[j:j + 2 * p]
    j += 2 * p
    veh = ib[j:j + ko]
    j += ko
    col = ib[j:j + ko]
    j += ko
    optr = ib[j:j + n + 1]
    j += n + 1
    okind = ib[j:j + ko]
    j += ko
    ov = ib[j:j + ko]
    j += ko
    okind_g = ib[j:j + ko]
    j += ko
    cpl = ib[j:j + n]
    return (a, c, k, free, dp, pdp, oprm, oprm_g, pairs, pi, pj, pptr, pdst, veh, col, optr,
            okind, ov, okind_g, cpl)


@jit
def _setup_fill(fb, ib, pos, vel, slots, w, nf, e1, e2, dt, vmax, d_sep, d_obs, e3, e4, pbuf,
                p, nveh, ncol, ko, codes, packed, kinds):
    """Fill the layout above for a game of positions pos (N, 3): the own quadratic
    (``own_terms``) and its projected centre (``project_rows``), the pairs pbuf[:p], the
    near entries (nveh[:ko], ncol[:ko]) with each column's kind code and packed row, and
    the tables (``game_csr``)."""
    n = pos.shape[0]
    wd = packed.shape[1]
    (a, c, k, free, dp, pdp, oprm, oprm_g, pairs, pi, pj, pptr, pdst, veh, col, optr, okind,
     ov, okind_g, cpl) = _setup_views(fb, ib, n, p, ko, wd)
    own_terms(pos, vel, slots, w, nf, e1, e2, dt, a, c, k)
    o = 8 * n + 9 * p + 2 * wd * ko
    fb[o] = 0.0 + _pairwise_sum(k, 0, n)  # k.sum(), as numpy sums it
    fb[o + 1], fb[o + 2], fb[o + 3], fb[o + 4], fb[o + 5] = dt, d_sep, d_obs, e3, e4
    for i in range(n):
        free[i, 0], free[i, 1], free[i, 2] = _ball(c[i, 0], c[i, 1], c[i, 2], vmax)
        cpl[i] = 0
    for e in range(p):
        u, v = pbuf[e, 0], pbuf[e, 1]
        pairs[e, 0], pairs[e, 1] = u, v
        pi[e], pj[e] = u, v
        cpl[u] = 1
        cpl[v] = 1
    code = np.empty(ko, dtype=np.int64)
    prm = np.empty((ko, wd))
    for o in range(ko):
        i, j = nveh[o], ncol[o]
        veh[o], col[o] = i, j
        code[o] = codes[j]
        for q in range(wd):
            prm[o, q] = packed[j, q]
        cpl[i] = 1
    _csr_fill(n, pi, pj, pos, veh, code, prm, kinds, pptr, pdst, pdp, dp, optr, okind, oprm,
              ov, okind_g, oprm_g)


@jit
def game_setup(pos, vel, slots, w, nf, e1, e2, dt, vmax, d_sep, d_obs, e3, e4, pairs_on, r,
               brute_max, dist, reach, codes, packed, kinds):
    """``FormationGame.__init__``'s set-up and its ``GameTables`` in one pass (the layout
    above): the pairs as ``_build_pairs`` finds them on the compiled path (``pairs_on``:
    the separation term is on and N > 1; ``no_pair_within``, else ``pairs_within`` up to
    ``brute_max`` vehicles), the near (vehicle, column) entries, ``dist <= reach`` of the
    signed distances dist (N, K), in ``np.nonzero``'s order. -> (fb, ib, P, Ko); P = -1 (and empty
    buffers) where the pairs need the k-d tree."""
    n = pos.shape[0]
    p = 0
    pbuf = np.empty((0, 2), dtype=np.int64)
    if pairs_on and not no_pair_within(pos, r):
        if n > brute_max:
            return np.empty(0), np.empty(0, dtype=np.int64), -1, 0
        pbuf = np.empty((n * (n - 1) // 2, 2), dtype=np.int64)
        p = pairs_within(pos, r, pbuf)
        if p < 0:
            return np.empty(0), np.empty(0, dtype=np.int64), -1, 0
    ko = 0
    for i in range(dist.shape[0]):
        for j in range(dist.shape[1]):
            if dist[i, j] <= reach:
                ko += 1
    nveh, ncol = np.empty(ko, dtype=np.int64), np.empty(ko, dtype=np.int64)
    ko = 0
    for i in range(dist.shape[0]):
        for j in range(dist.shape[1]):
            if dist[i, j] <= reach:
                nveh[ko], ncol[ko] = i, j
                ko += 1
    wd = packed.shape[1]
    fb = np.empty(8 * n + 9 * p + 2 * wd * ko + 6)
    ib = np.empty(6 * p + 5 * ko + 3 * n + 2, dtype=np.int64)
    _setup_fill(fb, ib, pos, vel, slots, w, nf, e1, e2, dt, vmax, d_sep, d_obs, e3, e4, pbuf,
                p, nveh, ncol, ko, codes, packed, kinds)
    return fb, ib, p, ko


@jit
def subgame_setup(idx, pos, vel, slots, w, wscale, pairs, veh, col, codes, packed, e1, e2,
                  dt, vmax, d_sep, d_obs, e3, e4, kinds):
    """``FormationGame.subgame`` of the vehicles idx (strictly increasing) and its
    ``GameTables`` in one pass (the layout above, the subgame's positions, previous
    commands, slots and weights w[idx] * wscale after the float64 part): the pairs (P, 2)
    and near (vehicle, column) entries veh, col of the game renumbered and kept where both
    ends are in idx. -> (fb, ib, P, Ko); P = -1 (and empty buffers) if idx is not strictly
    increasing."""
    m = idx.shape[0]
    n = pos.shape[0]
    for r in range(1, m):
        if not idx[r] > idx[r - 1]:
            return np.empty(0), np.empty(0, dtype=np.int64), -1, 0
    local = np.full(n, -1, dtype=np.int64)
    for r in range(m):
        local[idx[r]] = r
    count = 0
    for e in range(pairs.shape[0]):
        if local[pairs[e, 0]] >= 0 and local[pairs[e, 1]] >= 0:
            count += 1
    sub = np.empty((count, 2), dtype=np.int64)
    count = 0
    for e in range(pairs.shape[0]):
        u, v = local[pairs[e, 0]], local[pairs[e, 1]]
        if u >= 0 and v >= 0:
            sub[count, 0], sub[count, 1] = u, v
            count += 1
    ko = 0
    for o in range(veh.shape[0]):
        if local[veh[o]] >= 0:
            ko += 1
    sveh, scol = np.empty(ko, dtype=np.int64), np.empty(ko, dtype=np.int64)
    ko = 0
    for o in range(veh.shape[0]):
        if local[veh[o]] >= 0:
            sveh[ko], scol[ko] = local[veh[o]], col[o]
            ko += 1
    wd = packed.shape[1]
    nf, ni = 8 * m + 9 * count + 2 * wd * ko + 6, 6 * count + 5 * ko + 3 * m + 2
    fb = np.empty(nf + 10 * m)
    ib = np.empty(ni, dtype=np.int64)
    sp = fb[nf:nf + 3 * m].reshape((m, 3))
    sv = fb[nf + 3 * m:nf + 6 * m].reshape((m, 3))
    ss = fb[nf + 6 * m:nf + 9 * m].reshape((m, 3))
    sw = fb[nf + 9 * m:nf + 10 * m]
    for r in range(m):
        i = idx[r]
        for d in range(3):
            sp[r, d], sv[r, d], ss[r, d] = pos[i, d], vel[i, d], slots[i, d]
        sw[r] = w[i] * wscale
    _setup_fill(fb, ib, sp, sv, ss, sw, float(max(m, 1)), e1, e2, dt, vmax, d_sep, d_obs, e3,
                e4, sub, count, sveh, scol, ko, codes, packed, kinds)
    return fb, ib, count, ko


def _key_cache_on_shapes() -> None:
    """Make numba's disk cache of every kernel here stale when ``commander.obstacles``
    changes, not only this file.

    numba stamps each cached function with a digest of its own source file; the kernels
    inline ``sdf_one``, whose branches are the shapes' ``sdf1`` in ``commander.obstacles``,
    so an edited shape would otherwise be served from a stale cache. The stamp is widened
    to a digest of both files (a numba internal: if it moves, the cache falls back to
    numba's own stamp).
    """
    extra = hashlib.sha256(Path(_shapes.__file__).read_bytes()).digest()
    for fn in list(globals().values()):
        index = getattr(getattr(fn, "_cache", None), "_cache_file", None)
        stamp = getattr(index, "_source_stamp", None)
        if stamp is not None:
            index._source_stamp = (stamp, extra)


_key_cache_on_shapes()
