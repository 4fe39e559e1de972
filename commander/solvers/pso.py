"""IPSO baseline (DESIGN §5.6): particle swarm with linearly decreasing inertia.

Inertia ``w`` falls linearly from 0.9 to 0.4 over the budget, ``c1 = c2 = 1.5``, and each
velocity coordinate is clamped to ``vclamp * (I_max - I_min)`` (0.2 of the box width by
default). Positions are projected onto the ball after every move. Per-vehicle mode keeps
a global best per vehicle (each vehicle's swarm searches its 3-D best response).
"""

from __future__ import annotations

import numpy as np

from commander.solvers.base import PopulationSolver, register


@register("ipso", description="PSO with inertia 0.9 -> 0.4, c1 = c2 = 1.5, velocity clamp")
class Ipso(PopulationSolver):
    """Options: ``w_start`` (0.9), ``w_end`` (0.4), ``c1`` (1.5), ``c2`` (1.5),
    ``vclamp`` (0.2, fraction of the box width)."""

    def _options(self, w_start: float = 0.9, w_end: float = 0.4, c1: float = 1.5,
                 c2: float = 1.5, vclamp: float = 0.2) -> None:
        if not vclamp > 0.0:
            raise ValueError(f"vclamp must be > 0 (got {vclamp})")
        self.w_start, self.w_end, self.c1, self.c2 = w_start, w_end, c1, c2
        self.vlim = vclamp * self.span

    def _draw_spec(self):
        return {"r": ("u", (2, self.m, self.n, 3))}

    def _init(self) -> None:
        self.X = self.uniform_population(self.m)
        self.V = self.rng.uniform(-self.vlim, self.vlim, self.X.shape)
        self.PX, self.PF = self.X.copy(), self.evaluate(self.X)  # personal bests
        self._global()

    def _global(self) -> None:
        k = np.argmin(self.PF, axis=0)[None]  # (1, G)
        self.GX = self.take(self.PX, k)[0]  # (N, 3)
        self.GF = self.take_f(self.PF, k)[0]  # (G,)

    def _rescore(self) -> None:
        # The context moved: both the particles' and the remembered bests' costs changed.
        self.PF = self.evaluate(self.PX)
        self._global()

    def _best(self):
        return self.GX, self.GF

    def _step(self, t: int) -> None:
        r = self.draws(t)["r"]
        span = max(self.iterations - 1, 1)
        w = self.w_start + (self.w_end - self.w_start) * (t / span)
        v = (w * self.V + self.c1 * r[0] * (self.PX - self.X)
             + self.c2 * r[1] * (self.GX - self.X))
        self.V = np.clip(v, -self.vlim, self.vlim)
        self.X = self.project(self.X + self.V)
        f = self.evaluate(self.X)
        imp = f < self.PF  # (M, G)
        self.PX = np.where(imp[..., None], self.X, self.PX)
        self.PF = np.where(imp, f, self.PF)
        self._global()
