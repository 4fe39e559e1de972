"""IVYA-C ("ivya-nash", the seed's Algorithm 1) and the original Ivy algorithm ("ivya").

Both follow DESIGN §5.3; every operator is vectorised over the population (and, per
vehicle, over vehicles), one generation per ``step``. Readings of the seed's text:

* ``N(1, D)`` is a 1 x D standard-normal vector; the population is sorted ascending
  (we minimise); ``p_chaos`` defaults to 0.3 (Table 1), configurable.
* The chaotic state ``C_i`` belongs to rank slot i (the pseudo-code stores it per index
  and never moves it in the merge); it advances only when slot i is perturbed.
* The best individual (rank 0) is not perturbed by the chaotic step: the seed's
  convergence argument (Theorem A3) needs ``f(I_best^{t+1}) <= f(I_best^t)``, which a
  perturbation of the best before the merge would break.
* The random neighbour is drawn from the other individuals (never i itself).
* Line 19 of Algorithm 1 (a growth vector for the child) is dead: line 9 recomputes it
  before use, so it is not computed.
"""

from __future__ import annotations

import numpy as np

from commander.solvers.base import PopulationSolver, register

MU = 4.0  # logistic map parameter (fully chaotic)
_DEGENERATE = (0.0, 0.25, 0.5, 0.75, 1.0)  # seeds whose orbit collapses onto a fixed point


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
    ``x_d = MU x_{d-1} (1 - x_{d-1})``, and the final state C (...,).
    """
    x = np.array(seeds, dtype=float)
    out = np.empty((*x.shape, d))
    for k in range(d):
        x = MU * x * (1.0 - x)
        out[..., k] = x
    return lo + span * out, x


def logistic_step(c: np.ndarray) -> np.ndarray:
    """One logistic step; a state that fell onto 0 or 1 in floating point is re-seeded."""
    c = MU * c * (1.0 - c)
    return np.where((c > 1e-12) & (c < 1.0 - 1e-12), c, 0.3141592653589793)


@register("ivya-nash", default_mode="per-vehicle",
          description="IVYA-C: chaotic Ivy algorithm of the seed (Algorithm 1)")
class IvyaC(PopulationSolver):
    """IVYA-C. Options: ``p_chaos`` (0.3), probability of the chaotic perturbation."""

    def _options(self, p_chaos: float = 0.3) -> None:
        if not 0.0 <= p_chaos <= 1.0:
            raise ValueError(f"p_chaos must be in [0, 1] (got {p_chaos})")
        self.p_chaos = float(p_chaos)

    def _draw_spec(self):
        m, g, n = self.m, self.g, self.n
        # h: chaos test per row; u[..., 0]: growth scale rand, u[..., 1]: neighbour offset;
        # z: the N(1, D) vector of the growth step.
        return {"h": ("u", (m,)), "u": ("u", (m, g, 2)), "z": ("n", (m, n, 3))}

    def _init(self) -> None:
        m, n, g = self.m, self.n, self.g
        seeds = logistic_seed(self.rng.random((m, g)))
        d = 3 if self.per_vehicle else 3 * n
        x, c = chaotic_population(seeds, d, -self.vmax, self.span)  # (M, G, d), (M, G)
        x = self.project(x.reshape(m, n, 3))
        if self.warm is not None:
            x[0] = self.warm
        self.C = c[..., None]  # (M, G, 1) chaotic state of each rank slot
        self.X, self.F = self.select(x, self.evaluate(x), m)
        self._slot = np.arange(m)[:, None]  # (M, 1)

    def _rescore(self) -> None:
        self.X, self.F = self.select(self.X, self.evaluate(self.X), self.m)

    def _best(self):
        return self.X[0], self.F[0]

    def _step(self, t: int) -> None:
        r = self.draws(t)
        u, z = r["u"], r["z"]
        m = self.m
        x, f, c = self.X, self.F, self.C  # (M, N, 3), (M, G), (M, G, 1); x, f owned
        # Step 8: chaotic perturbation with probability p_chaos (rank 0 exempt), re-scored.
        hit = r["h"] < self.p_chaos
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
        # else a chaotic jump dgv (C - 0.5)(I_max - I_min). Written as one affine step,
        # dgv * (b1 (I_ii - I_i) + b0), with per-individual b1, b0, to avoid a full where.
        nb = (self._slot + 1 + (u[..., 1] * (m - 1)).astype(np.intp)) % m  # (M, G)
        better = self.take_f(f, nb) < f  # (M, G)
        cc = c[..., 0]
        b1 = np.where(better, 1.0 + 0.5 * cc, 0.0)[..., None]
        b0 = np.where(better, 0.0, (cc - 0.5) * self.span)[..., None]
        step = self.take(x, nb)
        step -= x
        step *= b1
        step += b0
        step *= dgv
        step += x
        xnew = self.project(step)
        fnew = self.evaluate(xnew)
        # Steps 22-25: merge parents and children, keep the best M.
        self.X, self.F = self.select(np.concatenate([x, xnew]), np.concatenate([f, fnew]), m)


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

    def _best(self):
        return self.X[0], self.F[0]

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
