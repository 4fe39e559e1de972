"""Solvers of the per-tick formation game, one registry, selected by name.

>>> from commander.solvers import solve
>>> result = solve(game, "ivya-nash", np.random.default_rng(7))  # doctest: +SKIP

Every entry takes the same call (see :func:`solve`) and returns a :class:`SolverResult`;
:func:`make_solver` gives the solver object itself, which runs one generation per
``step()`` (scipy's ``DifferentialEvolutionSolver`` shape; stepping by hand gives the same
bits as ``solve()``).

Layout (imports point one way: obstacles <- kernels <- game <- solvers):

* ``commander.obstacles``: the shapes, each with its distance, packing and drawing;
* ``commander.kernels``: every compiled loop (game costs, best responses, IVYA-C) and the
  one argument bundle they take (``GameTables``);
* ``commander.game``: the tick's game; builds its ``GameTables`` once;
* here: ``base`` (result, registry with each entry's capability flags, the population
  driver and its step protocol), one module per method (``ivya``: IVYA-C and IVYA,
  ``pso``, ``ga``, ``aco``, ``apf``), registered on import. Callers choose what to do
  around a solver from its :class:`SolverSpec` flags, never from its name.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from commander.game import FormationGame
from commander.solvers import aco, apf, ga, ivya, pso  # noqa: F401 - they register themselves
from commander.solvers.base import (
    BUDGET,
    MODES,
    REGISTRY,
    Budget,
    PopulationSolver,
    Solver,
    SolverResult,
    SolverSpec,
)

__all__ = ["BUDGET", "MODES", "REGISTRY", "Budget", "PopulationSolver", "Solver",
           "SolverResult", "SolverSpec", "available", "make_solver", "solve"]


_ORDER = ("ivya-nash", "ivya", "ipso", "ga", "aco", "apf")


def available() -> list[str]:
    """Registered solver names: the method, its ancestor, then the baselines."""
    rank = {name: i for i, name in enumerate(_ORDER)}
    return sorted(REGISTRY, key=lambda name: (rank.get(name, len(rank)), name))


def make_solver(game: FormationGame, method: str = "ivya-nash",
                rng: np.random.Generator | None = None, **kwargs) -> Solver:
    """The solver object without running it: ``step()`` / ``next()`` runs one generation
    and returns the current best, ``result()`` the outcome so far, ``solve()`` the rest.
    rng as in :func:`solve`."""
    try:
        spec = REGISTRY[method]
    except KeyError:
        raise ValueError(f"unknown solver {method!r}; available: {available()}") from None
    return spec.factory(game, rng, **kwargs)


def solve(game: FormationGame, method: str = "ivya-nash",
          rng: np.random.Generator | None = None, *, population: int = BUDGET.population,
          iterations: int = BUDGET.iterations, warm_start: np.ndarray | None = None,
          mode: str | None = None, callback: Callable[[SolverResult], bool | None] | None = None,
          **options) -> SolverResult:
    """Solve one tick's game with the named solver.

    rng: numpy Generator (None: fresh entropy, ``np.random.default_rng()``; pass a seeded
    one for a repeatable tick); warm_start (N, 3) seeds one individual;
    mode: "joint" | "per-vehicle" | None (the solver's default); callback(interim) is called
    after every generation and stops the run by returning True. Options are solver-specific
    (``p_chaos`` for ivya-nash, ``rounds`` for per-vehicle mode, ``compute_gap``, ...).
    """
    solver = make_solver(game, method, rng, population=population, iterations=iterations,
                         warm_start=warm_start, mode=mode, callback=callback, **options)
    return solver.solve()
