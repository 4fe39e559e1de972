"""Solvers of the per-tick formation game, one registry, selected by name.

>>> from commander.solvers import solve
>>> result = solve(game, "ivya-nash", np.random.default_rng(7))  # doctest: +SKIP

Every entry takes the same call (see :func:`solve`) and returns a :class:`SolverResult`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from commander.game import FormationGame
from commander.solvers import aco, apf, ga, ivya, pso  # noqa: F401 - they register themselves
from commander.solvers.base import (
    MODES,
    REGISTRY,
    PopulationSolver,
    Solver,
    SolverResult,
    SolverSpec,
)

__all__ = ["MODES", "REGISTRY", "PopulationSolver", "Solver", "SolverResult", "SolverSpec",
           "available", "make_solver", "solve"]


_ORDER = ("ivya-nash", "ivya", "ipso", "ga", "aco", "apf")


def available() -> list[str]:
    """Registered solver names: the method, its ancestor, then the baselines."""
    rank = {name: i for i, name in enumerate(_ORDER)}
    return sorted(REGISTRY, key=lambda name: (rank.get(name, len(rank)), name))


def make_solver(game: FormationGame, method: str = "ivya-nash",
                rng: np.random.Generator | None = None, **kwargs) -> Solver:
    """The solver object (one ``step()`` per generation) without running it."""
    try:
        spec = REGISTRY[method]
    except KeyError:
        raise ValueError(f"unknown solver {method!r}; available: {available()}") from None
    return spec.factory(game, rng, **kwargs)


def solve(game: FormationGame, method: str = "ivya-nash",
          rng: np.random.Generator | None = None, *, population: int = 20,
          iterations: int = 100, warm_start: np.ndarray | None = None,
          mode: str | None = None, callback: Callable[[SolverResult], bool | None] | None = None,
          **options) -> SolverResult:
    """Solve one tick's game with the named solver.

    rng: numpy Generator (None -> default_rng(0)); warm_start (N, 3) seeds one individual;
    mode: "joint" | "per-vehicle" | None (the solver's default); callback(interim) is called
    after every generation and stops the run by returning True. Options are solver-specific
    (``p_chaos`` for ivya-nash, ``rounds`` for per-vehicle mode, ``compute_gap``, ...).
    """
    solver = make_solver(game, method, rng, population=population, iterations=iterations,
                         warm_start=warm_start, mode=mode, callback=callback, **options)
    return solver.solve()
