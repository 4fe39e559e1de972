"""ACO_R baseline (Socha & Dorigo 2008, "Ant colony optimization for continuous domains").

A solution archive of ``archive`` (20) profiles, sorted by fitness, replaces the pheromone
table. Archive rank l (0-based) has weight
``w_l = exp(-l^2 / (2 q^2 k^2)) / (q k sqrt(2 pi))``; every ant picks a guiding solution
with probability proportional to w_l and samples each coordinate from a Gaussian centred on
it with ``sigma = xi * mean_e |s_e - s_l|`` (the mean distance to the rest of the archive).
Ants and archive are merged and the best ``archive`` kept.

How the seed's Ant System parameters (alpha = 1, beta = 2, rho = 0.5, Q = 100) map:

* ``rho`` (evaporation) -> ``xi``: both set how fast the colony forgets, and Socha and
  Dorigo introduce xi as the analogue of evaporation, so ``xi = rho = 0.5`` by default.
* ``alpha`` (pheromone exponent): no continuous analogue; the rank weights (``q``, default
  0.1) set how strongly good solutions attract, which is its role.
* ``beta`` (heuristic exponent): no heuristic information exists for a velocity profile;
  ACO_R has none, so beta has no counterpart.
* ``Q`` (deposit constant): nothing is deposited; ranks replace deposits, so Q drops out.

The number of ants per generation is the population size, so the budget (evaluations per
generation) matches the other solvers; the archive is scored once at the start.
"""

from __future__ import annotations

import numpy as np

from commander.solvers.base import PopulationSolver, register


@register("aco", description="ACO_R: solution archive with Gaussian kernel sampling")
class AcoR(PopulationSolver):
    """Options: ``archive`` (20), ``q`` (0.1), ``xi`` (0.5)."""

    def _options(self, archive: int = 20, q: float = 0.1, xi: float = 0.5) -> None:
        if int(archive) < 2:
            raise ValueError(f"archive must be >= 2 (got {archive})")
        if not (q > 0.0 and xi > 0.0):
            raise ValueError(f"q and xi must be > 0 (got {q}, {xi})")
        self.k, self.q, self.xi = int(archive), float(q), float(xi)
        self.keep = self.k  # the archive is the sorted population the driver keeps
        rank = np.arange(self.k)
        w = np.exp(-(rank**2) / (2.0 * (q * self.k) ** 2)) / (q * self.k * np.sqrt(2.0 * np.pi))
        self.cdf = np.cumsum(w / w.sum())
        self.cdf[-1] = 1.0

    def _draw_spec(self):
        return {"l": ("u", (self.m, self.g)), "z": ("n", (self.m, self.n, 3))}

    def _step(self, t: int) -> None:
        r = self.draws(t)
        s, f = self.X, self.F  # the archive
        guide = np.searchsorted(self.cdf, r["l"], side="right")  # (M, G) archive rank
        guide = np.minimum(guide, self.k - 1)
        # Mean distance of every archive member to the others, per coordinate, (k, N, 3).
        spread = np.abs(s[:, None] - s[None]).sum(axis=1) / (self.k - 1)
        sigma = self.xi * self.take(spread, guide)  # (M, N, 3)
        ants = self.project(self.take(s, guide) + sigma * r["z"])
        fa = self.evaluate(ants)
        self.X, self.F = self.select(np.concatenate([s, ants]), np.concatenate([f, fa]), self.k)
