"""IVYA-C ("ivya-nash", the seed's Algorithm 1) and the original Ivy algorithm ("ivya").

Both follow DESIGN §5.3; every operator is vectorised over the population (and, per
vehicle, over vehicles), one generation per ``step``. Readings of the seed's text:

* ``N(1, D)`` is a 1 x D standard-normal vector; the population is sorted ascending
  (we minimise); ``p_chaos`` defaults to 0.3 (Table 1), configurable.
* The chaotic state ``C_i`` is a D-vector: one logistic map per coordinate, started from
  independent seeds, like the per-coordinate chaotic initialisation. The map acts on the
  individual's coordinates, and a scalar ``C_i`` (the literal reading) makes IVYA-C
  collapse: every move is proportional to ``I_i - I_best``, the best's child is an exact
  copy, so within ~5 generations the population sits on the best and the only
  exploration left, the kick ``0.1 (I_max - I_min)(C_i - 0.5)``, moves along the
  diagonal (1, ..., 1). Measured on uncoupled games (closed-form optimum known,
  population 20 x 100 iterations, 10 seeds, median of max_i |x_i - y*_i| [m/s]):
  N = 1: 0.070 scalar -> 0.0036 per coordinate; N = 3 per-vehicle: 0.045 -> 0.014;
  N = 20 per-vehicle: 0.22 -> 0.016; N = 20 joint: 0.98 -> 0.62 (a 60-D search with
  this budget stays coarse either way). Seeding the coordinates from one logistic orbit
  (lagged copies of one sequence) was worse, 0.010 at N = 1: the kicks then lie on the
  curve (x, f(x), f(f(x))), still a one-dimensional set.
* ``C_i`` belongs to rank slot i (the pseudo-code stores it per index and never moves it
  in the merge); each coordinate advances only when slot i is perturbed.
* The best individual (rank 0) is not perturbed by the chaotic step: the seed's
  convergence argument (Theorem A3) needs ``f(I_best^{t+1}) <= f(I_best^t)``, which a
  perturbation of the best before the merge would break.
* The random neighbour is drawn from the other individuals (never i itself).
* Line 19 of Algorithm 1 (a growth vector for the child) is dead: line 9 recomputes it
  before use, so it is not computed.
* The merge keeps the best M of parents and children in the order of a stable sort
  (parents first on ties).

Speed. IVYA-C draws its random numbers as raw 32-bit words of the caller's Generator
(``bit_generator.random_raw``, two words per 64-bit draw, 1.3 ns a word here against
12 ns for ``standard_normal``): a uniform is the cell midpoint ``(w + 1/2) 2^-32`` and a
normal its quantile by Acklam's approximation (|error| < 4e-9, finer than the 2^-32
grid). Per-vehicle mode runs each round's generations as one compiled loop
(``kernels.ivya_c_range``, vehicle by vehicle, each population in cache); the numpy
``_generation`` computes the same operations from the same words and is the reference the
tests compare it with (equal to rounding). Joint mode compiles the same way
(``kernels.ivya_c_joint``) unless the spread term is on. The compiled loop runs any
number of generations from where the last call stopped, so ``step()`` (one generation)
and ``solve()`` (a block at a time) give the same bits.
"""

from __future__ import annotations

import functools
import threading

import numpy as np

from commander import game as _game
from commander import kernels as kern
from commander.kernels import (  # constants shared with the kernels
    _A,
    _B,
    _C,
    _D,
    _DEGENERATE,
    _P_LOW,
    _PARALLEL_WORK,
    _RESEED,
    _WORD,
    MU,
)
from commander.solvers import base as _base
from commander.solvers.base import PopulationSolver, raw_words, register

ROUNDS_WORDS = 1 << 20
"""Raw 64-bit words (8 MB) up to which a per-vehicle solve draws every round's words at once
(``IvyaC._run_rounds``); a larger one runs block by block, reusing one buffer."""


def word_uniform(w: np.ndarray) -> np.ndarray:
    """Raw 32-bit words (...,) -> uniforms in (0, 1), the midpoints (w + 1/2) 2^-32."""
    return (w.astype(float) + 0.5) * _WORD


def inverse_normal(u: np.ndarray) -> np.ndarray:
    """Standard-normal quantile of u in (0, 1) by Acklam's approximation, vectorised; the
    same operations as the compiled ``kernels._inverse_normal1``."""
    a, b, c, d = _A, _B, _C, _D
    q = u - 0.5
    r = q * q
    mid = ((((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q
           / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0))
    lo = np.minimum(u, 1.0 - u)
    s = np.sqrt(-2.0 * np.log(lo))
    tail = ((((((c[0] * s + c[1]) * s + c[2]) * s + c[3]) * s + c[4]) * s + c[5])
            / ((((d[0] * s + d[1]) * s + d[2]) * s + d[3]) * s + 1.0))
    return np.where(lo < _P_LOW, np.where(u < 0.5, tail, -tail), mid)


def logistic_seed(u: np.ndarray) -> np.ndarray:
    """Map uniform draws in [0, 1) to logistic-map seeds away from the degenerate points."""
    x = 0.01 + 0.98 * u
    near = np.zeros(x.shape, dtype=bool)
    for s in _DEGENERATE:
        near |= np.abs(x - s) < 1e-6
    return np.where(near, x + 1e-3, x)


def chaotic_population(seeds: np.ndarray, d: int, lo: float, span: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Chaotic initialisation: one logistic orbit per individual along its dimensions.

    seeds (...,) -> positions (..., d) with ``I_d = lo + x_d span`` where
    ``x_d = MU x_{d-1} (1 - x_{d-1})``, and the chaotic values x (..., d) themselves.
    """
    x = np.array(seeds, dtype=float)
    out = np.empty((*x.shape, d))
    for k in range(d):
        x = MU * x * (1.0 - x)
        out[..., k] = x
    return lo + span * out, out


def logistic_step(c: np.ndarray) -> np.ndarray:
    """One logistic step; a state that fell onto 0 or 1 in floating point is re-seeded."""
    c = MU * c * (1.0 - c)
    return np.where((c > 1e-12) & (c < 1.0 - 1e-12), c, _RESEED)


_NO_WARM = np.zeros((0, 3))
_LOCAL = threading.local()


def _words_buffer(count: int) -> np.ndarray:
    """This thread's buffer of raw words for ``IvyaC.solve`` (uint64, >= count): one
    solve's words are used up when it returns, and a fresh array of hundreds of
    kilobytes costs its page faults at every tick."""
    buf = getattr(_LOCAL, "words", None)
    if buf is None or buf.shape[0] < count:
        buf = np.empty(max(count, 1 << 15), dtype=np.uint64)
        _LOCAL.words = buf
    return buf


@functools.lru_cache(maxsize=64)
def round_blocks(m: int, n: int, gens: tuple[int, ...], block_words: int
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """The draw blocks of every round of a per-vehicle solve (population m, n vehicles,
    ``gens`` generations per round) as ``kernels.ivya_c_rounds`` takes them:
    ``draw_block``'s layout (blocks never cross a round; ``block_words`` is
    ``base.BLOCK_WORDS``, a key so that a changed value is not served an old plan), each
    block [first generation, generations, offset of its chaos-test words, offset of its
    growth words] (J, 4), the blocks of each round bptr (R + 1,), and the raw 64-bit words
    they take. Kept per budget: the kernels only read them."""
    per = m + n * m * 5  # words per generation (_draw_spec)
    blocks, bptr, raw_at = [], [0], 0
    t = 0
    for g in gens:
        end = t + g
        while t < end:
            b = _base.block_length(end - t, per)
            rh, rw = (b * m + 1) // 2, (b * n * m * 5 + 1) // 2
            blocks.append((t, b, 2 * raw_at, 2 * (raw_at + rh)))
            raw_at += rh + rw
            t += b
        bptr.append(len(blocks))
    return (np.array(blocks, dtype=np.int64).reshape(-1, 4), np.array(bptr, dtype=np.int64),
            raw_at)


@register("ivya-nash", default_mode="per-vehicle",
          description="IVYA-C: chaotic Ivy algorithm of the seed (Algorithm 1)")
class IvyaC(PopulationSolver):
    """IVYA-C. Options: ``p_chaos`` (0.3), probability of the chaotic perturbation;
    ``threads`` (1): per-vehicle mode splits the vehicles over this many of numba's
    threads (0: all of them) when a block holds enough work (>= 50 000 children, e.g.
    N >= 100 at the default budget). Off by default: it pays only on idle cores; on a
    machine whose cores are busy a parallel region waits for descheduled threads and was
    measured 1.5-10x slower than the serial loop. The result does not depend on it."""

    def _options(self, p_chaos: float = 0.3, threads: int = 1) -> None:
        if not 0.0 <= p_chaos <= 1.0:
            raise ValueError(f"p_chaos must be in [0, 1] (got {p_chaos})")
        if int(threads) < 0:
            raise ValueError(f"threads must be >= 0 (got {threads})")
        self.p_chaos = float(p_chaos)
        self.threads = int(threads)

    def _draw_spec(self):
        m, g, n = self.m, self.g, self.n
        # h: chaos test per row; w[..., 0]: growth scale rand, w[..., 1]: neighbour offset,
        # w[..., 2:5] (per vehicle) the N(1, D) vector of the growth step. Joint mode:
        # u (M, 1, 2) and z (M, N, 3) words instead.
        if self.per_vehicle:
            return {"h": ("w", (m,)), "w": ("w", (n, m, 5))}  # vehicle-major
        return {"h": ("w", (m,)), "u": ("w", (m, g, 2)), "z": ("w", (m, n, 3))}

    def _init(self) -> None:
        m, n, g = self.m, self.n, self.g
        self._slot = np.arange(m)[:, None]  # (M, 1)
        if self.per_vehicle and _game.ACCEL:  # the same from the same uniforms, compiled
            x = self.project(kern.ivya_c_box(self.rng.random((m, n)), self.span, self.vmax))
            uc = self.rng.random((m, n, 3))
            self.F, self.C = np.empty((m, n)), np.empty((m, n, 3))
            warm = np.zeros((0, 3)) if self.warm is None else self.warm
            kern.ivya_c_start(x, uc, warm, self.F, self.C, self.game.tables,
                              self.context_pair_base())
            self.X = x
            self.nfev += m
            return
        seeds = logistic_seed(self.rng.random((m, g)))
        d = 3 if self.per_vehicle else 3 * n
        x, _ = chaotic_population(seeds, d, -self.vmax, self.span)  # (M, G, d)
        x = self.project(x.reshape(m, n, 3))
        if self.warm is not None:
            x[0] = self.warm
        # Chaotic state of each rank slot: one independent logistic map per coordinate.
        self.C = logistic_seed(self.rng.random((m, n, 3)))  # (M, N, 3)
        self.X, self.F = self.select(x, self.evaluate(x), m)

    def rank(self, f: np.ndarray, k: int) -> np.ndarray:
        # Stable per vehicle too, so the numpy path and the compiled merge agree on ties.
        if self.g == 1:
            return np.argsort(f[:, 0], kind="stable")[:k, None]
        return np.ascontiguousarray(np.argsort(f.T, axis=1, kind="stable")[:, :k].T)

    def select(self, x: np.ndarray, f: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self.per_vehicle and _game.ACCEL and k == x.shape[0]:
            # (re)ranking a whole population: one compiled stable sort per vehicle
            x, f = np.array(x, dtype=float, order="C"), np.array(f, dtype=float, order="C")
            kern.sort_columns(x, f)
            return x, f
        return super().select(x, f, k)

    def _values(self, r: dict[str, np.ndarray]):
        """One generation's words -> chaos test h (M,), u (M, G, 2), z (M, N, 3)."""
        if self.per_vehicle:
            w = r["w"].transpose(1, 0, 2)  # (N, M, 5) -> (M, N, 5)
            return (word_uniform(r["h"]), word_uniform(w[..., :2]),
                    inverse_normal(word_uniform(w[..., 2:])))
        return word_uniform(r["h"]), word_uniform(r["u"]), inverse_normal(word_uniform(r["z"]))

    def _block(self, t: int, stop: int, history: np.ndarray) -> int | None:
        if not _game.ACCEL:
            return None
        if not self.per_vehicle:
            return self._block_joint(t, stop, history)
        block, end = self.draw_block(t)
        end = min(end, stop)
        hw, w = block["h"][: end - t], block["w"][: end - t]
        tables = self.game.tables
        pbase = self.context_pair_base()
        hb = np.empty((end - t, self.n))  # best J_i per generation and vehicle
        # (numba's thread count is asked only when threads may be used: the call is slow)
        chunks = 1 if self.threads == 1 else min(self.threads or kern.threads(), kern.threads())
        if chunks > 1 and self.n >= 2 * chunks and hb.size * self.m >= _PARALLEL_WORK:
            kern.ivya_c_parallel(chunks, self.X, self.F, self.C, hw, w, self.p_chaos,
                                 self.span, self.vmax, hb, tables, pbase)
        else:
            kern.ivya_c_range(0, self.n, self.X, self.F, self.C, hw, w, self.p_chaos,
                              self.span, self.vmax, hb, tables, pbase)
        history[t:end] = hb.sum(axis=1)
        self.nfev += self._hits(hw) + (end - t) * self.m
        return end

    def _advance(self, stop: int) -> None:
        if not self._run_rounds(stop):
            super()._advance(stop)

    def _round_plan(self) -> tuple[np.ndarray, np.ndarray, int] | None:
        """``round_blocks`` of this solve; None where the rounds cannot run in one
        compiled call (threads that may split a block, or more words than fit one
        buffer)."""
        m, n = self.m, self.n
        if self.threads != 1 and max(self._gens) * n * m >= _PARALLEL_WORK:
            return None
        plan = round_blocks(m, n, tuple(self._gens), _base.BLOCK_WORDS)
        return None if plan[2] > ROUNDS_WORDS else plan

    def _run_rounds(self, stop: int) -> bool:
        """Per-vehicle mode, the whole budget at once (``solve()`` with no callback, from
        the start): every round in one compiled call (``kernels.ivya_c_rounds``) on the
        words of all its blocks, drawn in one go. The blocks, their words and every
        operation are the driver's, so the bits are those of running the rounds one block
        at a time; only the Python around each block and round is gone, which is most of a
        small game's tick. -> False (nothing done) where that path does not apply: numpy
        path, stepping, threads that may split a block, or more words than fit one
        buffer."""
        if not (self.per_vehicle and _game.ACCEL and stop >= self.iterations
                and self.nit == 0 and self._round == 0 and self._draw_end == 0
                and not self._rescore_due and self.iterations > 0):
            return False
        plan = self._round_plan()
        if plan is None:
            return False
        blocks, bptr, raw_at = plan
        n = self.n
        words = raw_words(self.rng.bit_generator, raw_at).view(np.uint32)
        hb = np.empty((self.iterations, n))
        ctx = np.empty((self.rounds + 1, n, 3))
        ctx[0] = self.context
        hits = kern.ivya_c_rounds(self.X, self.F, self.C, words, blocks, bptr, self.p_chaos,
                                  self.span, self.vmax, hb, self.game.tables, ctx)
        if self.game.params.spread > 0.0:
            potentials = [float(self.game.fitness(x[None])[0]) for x in ctx[1:]]
        else:  # Phi row by row, as one fitness call per context computes it
            potentials = [float(f) for f in self.game.potential_batch(ctx[1:])]
        self._finish_rounds(hb, ctx, potentials, int(hits))
        return True

    def _finish_rounds(self, hb: np.ndarray, ctx: np.ndarray, potentials: list[float],
                       hits: int) -> None:
        """The driver's state after every round has run: history, evaluations, the
        contexts ctx[1:] and their Phi."""
        m = self.m
        kern.row_sums(hb, self.history)  # hb.sum(axis=1), compiled
        self.nfev += hits + self.iterations * m + (self.rounds - 1) * m + self.rounds
        contexts = [x.copy() for x in ctx[1:]]
        self._profiles += contexts
        self._potentials += potentials
        self.context = contexts[-1]
        self.nit = self.iterations
        self._round = self.rounds

    def solve(self) -> _base.SolverResult:
        """As ``PopulationSolver.solve``; per-vehicle mode on the compiled path, with no
        callback and numpy's PCG64 generator, the whole solve (first population, the
        start's Phi, every round, the rounds' Phi) is one compiled call
        (``kernels.ivya_c_solve``) on the generator's words drawn at once: the same draws
        in the same order (``_init``'s two ``random`` calls, then the rounds' words) and
        the same operations as the step-by-step driver, so the same bits."""
        if not (self.per_vehicle and _game.ACCEL and self.callback is None
                and not self._started and self.iterations > 0
                and self.game.params.spread == 0.0
                and type(self.rng.bit_generator) is np.random.PCG64):
            return super().solve()
        self._gens = self._schedule()
        plan = self._round_plan()
        if plan is None:
            return super().solve()
        blocks, bptr, raw_at = plan
        m, n, rounds = self.m, self.n, self.rounds
        self._started = True
        self._round_end = self._gens[0]
        lead = 4 * m * n  # _init: random((m, n)), then random((m, n, 3))
        raw = raw_words(self.rng.bit_generator, lead + raw_at, _words_buffer(lead + raw_at))
        self.X, self.F, self.C = np.empty((m, n, 3)), np.empty((m, n)), np.empty((m, n, 3))
        hb = np.empty((self.iterations, n))
        ctx = np.empty((rounds + 1, n, 3))
        ctx[0] = self.context
        pot = np.empty(rounds + 1)
        warm = _NO_WARM if self.warm is None else self.warm
        hits = kern.ivya_c_solve(raw, raw[lead:].view(np.uint32), warm, self.X, self.F,
                                 self.C, blocks, bptr, self.p_chaos, self.span, self.vmax, hb,
                                 self.game.tables, ctx, pot)
        # What _finish_rounds and result() make of it, in fewer steps: the contexts are
        # rows of ctx (this solve's own array), their Phi the list of pot.
        kern.row_sums(hb, self.history)  # hb.sum(axis=1), compiled
        self.nfev += (m + 1 + int(hits) + self.iterations * m + (rounds - 1) * m
                      + rounds)  # the first population and the start's Phi, the rounds
        profiles = [self.context, *ctx[1:]]
        potentials = pot.tolist()
        self._profiles += profiles
        self._potentials += potentials
        self.context = profiles[-1]
        self.nit = self.iterations
        self._round = rounds
        k = int(pot.argmin())  # np.argmin(potentials)
        return self._result(profiles[k], potentials[k], self.history[: self.nit], rounds=rounds,
                            round_potential=pot)

    def _hits(self, hw: np.ndarray) -> int:
        """Chaotic perturbations in the chaos-test words hw (T, M): rows 1.. whose uniform
        (w + 1/2) 2^-32 is below p_chaos, i.e. w < p_chaos 2^32 - 1/2 (exact in floating
        point), counted without converting the words."""
        return int(np.count_nonzero(hw[:, 1:] < self.p_chaos * 2.0**32 - 0.5))

    def _block_joint(self, t: int, stop: int, history: np.ndarray) -> int | None:
        game = self.game
        if game.params.spread > 0.0:  # the spread term needs every J_i: numpy path
            return None
        block, end = self.draw_block(t)
        end = min(end, stop)
        b = end - t
        hw, wu, wz = block["h"][:b], block["u"][:b].reshape(b, self.m, 2), block["z"][:b]
        kern.ivya_c_joint(self.X, self.F.reshape(self.m), self.C, hw, wu, wz, self.p_chaos,
                          self.span, self.vmax, history[t:end], game.tables)
        self.nfev += self._hits(hw) + b * self.m
        return end

    def _step(self, t: int) -> None:
        self._generation(*self._values(self.draws(t)))

    def _generation(self, h: np.ndarray, u: np.ndarray, z: np.ndarray) -> None:
        """One generation from its random numbers: h (M,) uniform, u (M, G, 2) uniform,
        z (M, N, 3) standard normal."""
        m = self.m
        x, f, c = self.X, self.F, self.C  # (M, N, 3), (M, G), (M, N, 3); all owned
        # Step 8: chaotic perturbation with probability p_chaos (rank 0 exempt), re-scored.
        hit = h < self.p_chaos
        hit[0] = False
        rows = np.flatnonzero(hit)
        if rows.size:
            cr = logistic_step(c[rows])
            c[rows] = cr
            xr = self.project(x[rows] + (0.1 * self.span) * (cr - 0.5))
            x[rows] = xr
            f[rows] = self.evaluate(xr)
        # Steps 9-10: growth vector, dgv = rand * N(1, D) * (I_i - I_best).
        dgv = u[..., :1] * z
        dgv *= x - x[0]
        # Steps 11-17: random neighbour; follow it if it is better (beta = (2 + C)/2),
        # else a chaotic jump dgv (C - 0.5)(I_max - I_min), C per coordinate.
        nb = (self._slot + 1 + (u[..., 1] * (m - 1)).astype(np.intp)) % m  # (M, G)
        better = (self.take_f(f, nb) < f)[..., None]  # (M, G, 1)
        follow = (self.take(x, nb) - x) * (1.0 + 0.5 * c)
        jump = (c - 0.5) * self.span
        step = np.where(better, follow, jump)
        step *= dgv
        step += x
        xnew = self.project(step)
        fnew = self.evaluate(xnew)
        # Steps 22-25: merge parents and children, keep the best M.
        x2, f2 = self.select(np.concatenate([x, xnew]), np.concatenate([f, fnew]), m)
        self.X, self.F = np.ascontiguousarray(x2), np.ascontiguousarray(f2)


@register("ivya", default_mode="joint",
          description="original Ivy algorithm (Ghasemi et al. 2024)")
class Ivya(PopulationSolver):
    """The original IVYA as its authors' code runs it (DESIGN §5.3). No options.

    Each individual carries its growth vector GV through the sort. The test
    ``f(X_i) < beta1 f(X_1)`` assumes non-negative fitness, which holds here (every cost is
    a sum of squares).
    """

    def _draw_spec(self):
        m, g, n = self.m, self.g, self.n
        # u[..., 0]: beta1, u[..., 1]: rand of the else-branch, u[..., 2]: GV update rand;
        # z[0]: |randn| of the neighbour step, z[1]: randn times GV, z[2]: GV update randn.
        return {"u": ("u", (m, g, 3)), "z": ("n", (3, m, n, 3))}

    def _init(self) -> None:
        x = self.uniform_population(self.m)
        self._sort(x, x / self.span, self.evaluate(x))
        self._next = (np.arange(self.m) + 1) % self.m  # neighbour ii = i + 1 in rank order

    def _sort(self, x: np.ndarray, gv: np.ndarray, f: np.ndarray) -> None:
        order = self.rank(f, self.m)
        self.X, self.GV, self.F = self.take(x, order), self.take(gv, order), self.take_f(f, order)

    def _rescore(self) -> None:
        self._sort(self.X, self.GV, self.evaluate(self.X))

    def _step(self, t: int) -> None:
        r = self.draws(t)
        u, z = r["u"], r["z"]
        x, f, gv = self.X, self.F, self.GV
        beta1 = 1.0 + 0.5 * u[..., 0]  # (M, G)
        near = (f < beta1 * f[0])[..., None]  # (M, G, 1)
        xa = x + np.abs(z[0]) * (x[self._next] - x) + z[1] * gv
        xb = x[0] * (u[..., 1:2] + z[1] * gv)
        xnew = self.project(np.where(near, xa, xb))
        gv = gv * (u[..., 2:3] ** 2 * z[2])
        gvnew = xnew / self.span
        fnew = self.evaluate(xnew)
        self._sort(np.concatenate([x, xnew]), np.concatenate([gv, gvnew]),
                   np.concatenate([f, fnew]))
