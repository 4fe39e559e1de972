"""Improved-APF baseline (DESIGN §5.6): the MOVF field alone, other vehicles as obstacles.

It does not search the game: the velocity is ``commander.avoidance.movf`` towards the slots
with every other vehicle a sphere of ``vehicle_radius``; only its fitness and Nash gap are
read from the game so that it is reported on the same scale as the other solvers. Its
registry entry says so (``uses_game=False``, ``needs_avoidance=True``, ``searches=False``),
and the control tick reads those flags, not the name.
"""

from __future__ import annotations

import numpy as np

from commander.solvers.base import BUDGET, Solver, SolverResult, register


@register("apf", uses_game=False, modes=("field",), default_mode="field",
          needs_avoidance=True, searches=False,
          description="improved APF: MOVF towards the slots, vehicles as obstacles")
class Apf(Solver):
    """Options: ``avoidance`` (AvoidanceParams; default AvoidanceParams()),
    ``vehicle_radius`` (0.15 m), ``slot_velocity`` ((N, 3) feed-forward of the slots'
    motion, as the game methods' avoider gets it; None = none). Population, iterations,
    rng, warm start and mode are accepted for a uniform call and ignored: the field has no
    generations, so it is ``done`` from the start and ``result()`` evaluates it."""

    def __init__(self, game, rng=None, *, population=BUDGET.population,
                 iterations=BUDGET.iterations, warm_start=None, mode=None, callback=None,
                 compute_gap=True, rounds=None,
                 avoidance=None, vehicle_radius: float = 0.15, slot_velocity=None):
        super().__init__(game, rng, population=population, iterations=iterations,
                         warm_start=None, mode=None, callback=callback,
                         compute_gap=compute_gap)
        self.avoidance = avoidance
        self.vehicle_radius = float(vehicle_radius)
        self.slot_velocity = slot_velocity

    def _start(self) -> None:
        pass

    @property
    def done(self) -> bool:
        return True

    def result(self, message: str = "") -> SolverResult:
        from commander.avoidance import AvoidanceParams, movf

        params = self.avoidance if self.avoidance is not None else AvoidanceParams()
        g = self.game
        x = g.project(movf(g.positions, g.slots, g.obstacles, params, neighbours=True,
                           vehicle_radius=self.vehicle_radius,
                           slot_velocity=self.slot_velocity))
        self.nfev = 1
        fun = float(g.fitness(x[None])[0])
        return self._result(x, fun, np.zeros(0), message=message)
