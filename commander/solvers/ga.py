"""Real-coded GA baseline (DESIGN §5.6).

Binary tournament selection, BLX-alpha crossover (alpha = 0.5) with probability
``pc = 0.8`` per pair, Gaussian mutation with probability ``pm = 0.1`` per gene
(sigma = 0.1 of the box width), and elitism: the ``elite`` best parents replace the worst
children. Children are projected onto the ball. In per-vehicle mode every operator acts on
each vehicle's column separately (tournaments compare J_i).
"""

from __future__ import annotations

import numpy as np

from commander.solvers.base import PopulationSolver, register


@register("ga", description="real-coded GA: tournament, BLX-alpha (pc 0.8), Gaussian (pm 0.1)")
class Ga(PopulationSolver):
    """Options: ``pc`` (0.8), ``pm`` (0.1), ``alpha`` (0.5), ``sigma`` (0.1 of the box
    width), ``elite`` (2)."""

    def _options(self, pc: float = 0.8, pm: float = 0.1, alpha: float = 0.5,
                 sigma: float = 0.1, elite: int = 2) -> None:
        if not (0.0 <= pc <= 1.0 and 0.0 <= pm <= 1.0):
            raise ValueError(f"pc and pm must be in [0, 1] (got {pc}, {pm})")
        if not 0 <= elite < self.m:
            raise ValueError(f"elite must be in [0, population) (got {elite})")
        self.pc, self.pm, self.alpha, self.elite = pc, pm, alpha, int(elite)
        self.sigma = sigma * self.span
        self.half = (self.m + 1) // 2  # pairs of parents

    def _draw_spec(self):
        m, g, n, h = self.m, self.g, self.n, self.half
        return {"t": ("u", (2, 2 * h, g)),  # tournament contestants
                "x": ("u", (h, g)),  # crossover test per pair
                "b": ("u", (2, h, n, 3)),  # BLX-alpha positions
                "mu": ("u", (m, n, 3)),  # mutation test per gene
                "z": ("n", (m, n, 3))}

    def _step(self, t: int) -> None:
        r = self.draws(t)
        m, h = self.m, self.half
        x, f = self.X, self.F
        # Binary tournaments, (2h, G) winners.
        a, b = (r["t"] * m).astype(np.intp)
        win = np.where(self.take_f(f, a) <= self.take_f(f, b), a, b)
        p1, p2 = self.take(x, win[:h]), self.take(x, win[h:])  # (h, N, 3) each
        # BLX-alpha: each child gene uniform on the parents' interval widened by alpha.
        lo, width = np.minimum(p1, p2), np.abs(p1 - p2)
        kids = lo - self.alpha * width + r["b"] * ((1.0 + 2.0 * self.alpha) * width)
        cross = (r["x"] < self.pc)[..., None]  # (h, G, 1)
        kids = np.where(cross, kids, np.stack([p1, p2]))
        kids = kids.reshape(2 * h, self.n, 3)[:m]
        kids = kids + np.where(r["mu"] < self.pm, self.sigma * r["z"], 0.0)
        kids = self.project(kids)
        fk = self.evaluate(kids)
        kids, fk = self.select(kids, fk, m)
        if self.elite:
            e = self.elite
            kids = np.concatenate([x[:e], kids[: m - e]])
            fk = np.concatenate([f[:e], fk[: m - e]])
        self.X, self.F = self.select(kids, fk, m)
