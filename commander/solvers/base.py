"""What every solver shares: the result, the registry, and the population machinery.

A solver is an object where one ``step()`` is one generation (the shape of scipy's
``DifferentialEvolutionSolver``): ``step()`` (or ``next(solver)``, or iterating over it)
runs one generation and returns the current best as an interim :class:`SolverResult`;
``result()`` is the outcome so far; ``solve()`` runs the rest of the budget, calling a
callback after every generation that can stop the run. Stepping by hand and ``solve()``
give the same bits: a compiled solver runs a whole block of generations per call only
where nobody watches in between, and a block ends wherever the caller stops.

Every solver takes a ``numpy.random.Generator``; ``rng=None`` means fresh entropy
(``numpy.random.default_rng()``), as in numpy and scipy, so a caller who needs a
repeatable tick passes its own generator (the simulator and the bench pass seeded ones).

Two search modes over the same game:

* ``joint`` (the paper): one search over all 3N coordinates; an individual is a whole
  profile (N, 3) and its fitness is ``game.fitness`` (the potential Phi).
* ``per-vehicle``: every vehicle best-responds in 3-D to the others' current strategies
  (the *context*), all vehicles at once. Row m of vehicle i is a candidate for vehicle i
  alone, scored by ``game.response_costs`` (J_i with the others held at the context).
  The budget is split into ``rounds``; after each round the context becomes every
  vehicle's best candidate (simultaneous iterated best response in the potential game),
  the stored population is re-scored against it, and the search goes on. The result is
  the round profile with the lowest Phi, so a round that overshoots cannot make it worse.

Both modes store the population as (M, N, 3). Selection works on fitness of shape (M, G):
G = 1 in joint mode (one fitness per profile), G = N per vehicle; the same indexing
``X[order, arange(N)]`` sorts whole profiles (G = 1 broadcasts) or each vehicle's column.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from commander import game as _game
from commander import kernels
from commander.game import FormationGame
from commander.params import check, param

MODES = ("joint", "per-vehicle")
_MASK64 = (1 << 64) - 1


def raw_words(bit_generator: np.random.BitGenerator, count: int,
              buffer: np.ndarray | None = None) -> np.ndarray:
    """``bit_generator.random_raw(count)``: the next count raw 64-bit outputs, (count,)
    uint64. numpy's PCG64 runs through the compiled copy of its step
    (``kernels.pcg64_fill``, about twice as fast), which leaves the generator in the same
    state as ``random_raw`` would, and writes into ``buffer[:count]`` when given one
    (uint64, large enough: a fresh array of megabytes costs its page faults every time);
    any other bit generator calls ``random_raw``."""
    if type(bit_generator) is not np.random.PCG64 or not _game.ACCEL:
        return bit_generator.random_raw(count)
    state = bit_generator.state
    s, inc = state["state"]["state"], state["state"]["inc"]
    st = np.array([s >> 64, s & _MASK64, inc >> 64, inc & _MASK64], dtype=np.uint64)
    if buffer is None or buffer.shape[0] < count:
        out = np.empty(count, dtype=np.uint64)
    else:
        out = buffer[:count]
    kernels.pcg64_fill(st, out)
    state["state"]["state"] = (int(st[0]) << 64) | int(st[1])
    bit_generator.state = state
    return out


@functools.lru_cache(maxsize=256)
def _iota(n: int) -> np.ndarray:
    """``np.arange(n)``, made once per length and read-only (the solvers' column indices,
    which a solver built every tick only reads)."""
    out = np.arange(n)
    out.flags.writeable = False
    return out


BLOCK_WORDS = 1 << 20
"""Random numbers per draw block (about): a block holds as many generations as fit."""


def block_length(remaining: int, per: int) -> int:
    """Generations in the next draw block: ``remaining`` left in the round, ``per``
    random numbers per generation (:meth:`PopulationSolver.draw_block`)."""
    return max(1, min(remaining, BLOCK_WORDS // max(per, 1)))


@dataclass(frozen=True)
class Budget:
    """The search budget of one tick, the same for every method so that they compare on
    equal terms; the mission's ``solver`` section takes its defaults from here."""

    population: int = param(20, ge=2, doc=(
        "Individuals per generation: the paper's 20 for every method (DESIGN 5.6)."))
    iterations: int = param(100, ge=0, doc=(
        "Generations per tick: the paper's 100 for every method (DESIGN 5.6)."))

    def __post_init__(self) -> None:
        check(self)


BUDGET = Budget()
"""The default budget; the solvers' ``population`` and ``iterations`` default to it."""


@functools.lru_cache(maxsize=64)
def _budget(population: int, iterations: int) -> Budget:
    """``Budget(population, iterations)``, validated once per distinct value (a solver is
    built every control tick; the check costs more than a short solve's bookkeeping)."""
    return Budget(population, iterations)


@dataclass
class SolverResult:
    """Outcome of one tick's solve."""

    x: np.ndarray
    """(N, 3) velocity profile [m/s], |x_i| <= v_max."""
    fun: float
    """game.fitness of x (Phi, plus the spread term if enabled)."""
    nit: int
    """Generations run."""
    nfev: int
    """Profile evaluations: one per individual scored (a per-vehicle row of N candidates
    counts as one, since it costs about one evaluation of Phi)."""
    history: np.ndarray
    """(nit,) best fitness after each generation. Joint mode: Phi of the best individual;
    per-vehicle mode: sum over vehicles of the best J_i against the current context."""
    nash_gap: float
    """Nikaido-Isoda epsilon of x (NaN if not computed)."""
    method: str
    mode: str
    warm_started: bool = False
    """True if one individual was seeded with the caller's warm start (DESIGN §5.3)."""
    rounds: int = 1
    """Best-response rounds (per-vehicle mode); 1 in joint mode."""
    round_potential: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per-vehicle mode: Phi of the starting context and after each round."""
    message: str = ""


@dataclass(frozen=True)
class SolverSpec:
    """A registry entry: how to build the solver and what the control tick must do
    around it (its capabilities, so that no caller tests a method's name)."""

    name: str
    factory: Callable[..., Solver]
    uses_game: bool = True
    """False for solvers that do not minimise the game's fitness (apf): the velocity they
    return is already the avoidance field, so the tick does not add its own avoider."""
    modes: tuple[str, ...] = MODES
    default_mode: str = "joint"
    description: str = ""
    needs_avoidance: bool = False
    """The solver takes the mission's avoidance parameters (``avoidance=``) and the
    vehicle radius (``vehicle_radius=``), and the slots' motion (``slot_velocity=``)."""
    searches: bool = True
    """It takes a search budget and mode (population, iterations, mode); False for a
    field evaluated once, which takes none of them."""


REGISTRY: dict[str, SolverSpec] = {}
"""Solvers by the name a mission or the CLI uses."""


def register(name: str, *, uses_game: bool = True, modes: tuple[str, ...] = MODES,
             default_mode: str = "joint", description: str = "",
             needs_avoidance: bool = False, searches: bool = True):
    """Class decorator: add a solver to :data:`REGISTRY` under ``name``."""

    def deco(cls):
        cls.name = name
        cls.modes = modes
        cls.default_mode = default_mode
        REGISTRY[name] = SolverSpec(name, cls, uses_game, modes, default_mode, description,
                                    needs_avoidance, searches)
        return cls

    return deco


class Solver:
    """Base of every solver: validation, rng, warm start, result, the step protocol.

    Subclasses implement ``_start()`` (prepare; idempotent), ``done``, ``_advance(stop)``
    (run generations up to ``stop``) and ``result()``.
    """

    name = ""
    modes: tuple[str, ...] = MODES
    default_mode = "joint"

    def __init__(self, game: FormationGame, rng: np.random.Generator | None = None, *,
                 population: int = BUDGET.population, iterations: int = BUDGET.iterations,
                 warm_start: np.ndarray | None = None, mode: str | None = None,
                 callback: Callable[[SolverResult], bool | None] | None = None,
                 compute_gap: bool = True):
        if rng is None:
            rng = np.random.default_rng()
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator (got {type(rng).__name__})")
        budget = _budget(int(population), int(iterations))  # raises for one out of range
        mode = self.default_mode if mode is None else mode
        if mode not in self.modes:
            raise ValueError(f"{self.name}: mode must be one of {self.modes} (got {mode!r})")
        self.game = game
        self.rng = rng
        self.m = budget.population
        self.iterations = budget.iterations
        self.mode = mode
        self.callback = callback
        self.compute_gap = compute_gap
        self.n = game.n
        self.vmax = game.v_max
        self.span = 2.0 * self.vmax  # I_max - I_min of the search box [-v_max, v_max]
        self.warm = None
        if warm_start is not None:
            self.warm = game.project(np.asarray(warm_start, dtype=float).reshape(self.n, 3))
        self.nfev = 0
        self.nit = 0

    def _result(self, x: np.ndarray, fun: float, history: np.ndarray, **extra) -> SolverResult:
        gap = self.game.nash_gap(x) if self.compute_gap else float("nan")
        return SolverResult(x=x, fun=float(fun), nit=self.nit, nfev=self.nfev,
                            history=history, nash_gap=gap, method=self.name, mode=self.mode,
                            warm_started=self.warm is not None, **extra)

    # -- the step protocol ------------------------------------------------------------
    def _start(self) -> None:  # pragma: no cover - every solver overrides
        raise NotImplementedError

    @property
    def done(self) -> bool:  # pragma: no cover
        """True once the budget is spent."""
        raise NotImplementedError

    def _advance(self, stop: int) -> None:  # pragma: no cover
        raise NotImplementedError

    def _interim(self) -> SolverResult:  # pragma: no cover
        raise NotImplementedError

    def result(self, message: str = "") -> SolverResult:  # pragma: no cover
        """The outcome of the generations run so far."""
        raise NotImplementedError

    def step(self) -> SolverResult:
        """Run one generation; -> the current best (``nash_gap`` NaN, ``fun`` its fitness).

        Raises ``StopIteration`` once the budget is spent (so a solver is an iterator)."""
        self._start()
        if self.done:
            raise StopIteration(f"{self.name}: the budget of {self.iterations} generations "
                                "is spent")
        self._advance(self.nit + 1)
        return self._interim()

    def __iter__(self):
        return self

    def __next__(self) -> SolverResult:
        return self.step()

    def solve(self) -> SolverResult:
        """Run the rest of the budget (or until the callback returns True); the result."""
        self._start()
        stop = False
        while not self.done:
            if self.callback is None:
                self._advance(self.iterations)
            elif self.callback(self.step()):
                stop = True
                break
        return self.result(message="stopped by callback" if stop else "")


class PopulationSolver(Solver):
    """A population search over the ball, in either mode (see the module docstring).

    Subclasses implement ``_step(t)`` (one generation, t = 0-based generation index) and
    may replace ``_init()`` (build and score the first population), ``_best()`` (the
    current best profile (N, 3) and its fitness (G,)) and ``_rescore()`` (score the stored
    population again after the context changed). Those three default to the memory most
    methods keep: ``keep`` profiles sorted by fitness per group, best first, in ``X``
    (keep, N, 3) and ``F`` (keep, G) (GA's population, ACO_R's archive, IVYA-C's ivies);
    a method that remembers something else (IPSO's personal bests, IVYA's growth vectors)
    overrides them.
    """

    def __init__(self, game: FormationGame, rng: np.random.Generator | None = None, *,
                 population: int = BUDGET.population, iterations: int = BUDGET.iterations,
                 warm_start: np.ndarray | None = None, mode: str | None = None,
                 callback: Callable[[SolverResult], bool | None] | None = None,
                 compute_gap: bool = True, rounds: int | None = None, **options):
        super().__init__(game, rng, population=population, iterations=iterations,
                         warm_start=warm_start, mode=mode, callback=callback,
                         compute_gap=compute_gap)
        self.per_vehicle = self.mode == "per-vehicle"
        self.g = self.n if self.per_vehicle else 1
        self.cols = _iota(self.n)  # (N,) vehicle column of X[order, cols]
        self.gcols = _iota(self.g)  # (G,) column of F[order, gcols]
        if self.per_vehicle:
            r = 4 if rounds is None else int(rounds)
            self.rounds = max(1, min(r, max(self.iterations, 1)))
            # (N, 3) what the others play (project gives a new array)
            self.context = (self.warm.copy() if self.warm is not None
                            else game.project(game.velocities))
        else:
            if rounds not in (None, 1):
                raise ValueError("rounds applies to per-vehicle mode only")
            self.rounds = 1
            self.context = None
        self._draw_end = 0
        self._draw_start = 0
        self._draw_cache: dict[str, np.ndarray] = {}
        self._word_buffer: np.ndarray | None = None
        self._pbase_of: np.ndarray | None = None  # the context whose pair base is _pbase
        self._pbase: np.ndarray | None = None
        self._started = False
        self._round = 0  # the round being run (== rounds once the budget is spent)
        self._round_end = 0  # generation at which it ends
        self._rescore_due = False  # the context moved since the population was scored
        self._profiles: list[np.ndarray] = []  # per vehicle: the context of every round
        self._potentials: list[float] = []  # and its Phi
        self.history = np.empty(self.iterations)  # best fitness after each generation
        self.keep = self.m  # rows of the sorted X, F (an option may change it)
        self._options(**options)

    def _options(self, **options) -> None:
        if options:
            raise TypeError(f"{self.name}: unknown option(s) {sorted(options)}")

    # -- evaluation ------------------------------------------------------------------------
    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """Fitness of candidates x (K, N, 3) in this mode, (K, G)."""
        self.nfev += x.shape[0]
        if self.per_vehicle:
            return self.game.response_costs(x, self.context, pbase=self.context_pair_base())
        return self.game.fitness(x)[:, None]

    def context_pair_base(self) -> np.ndarray | None:
        """``game.tables.pair_base(context)``, computed once per context (the context is
        replaced, never written in place); None on the numpy path."""
        if not _game.ACCEL:
            return None
        if self._pbase_of is not self.context:
            self._pbase = self.game.tables.pair_base(self.context)
            self._pbase_of = self.context
        return self._pbase

    def project(self, x: np.ndarray) -> np.ndarray:
        return self.game.project(x)

    def uniform_population(self, k: int) -> np.ndarray:
        """k profiles uniform in the box [-v_max, v_max]^3N, projected; warm start in row 0."""
        x = self.project(self.rng.uniform(-self.vmax, self.vmax, (k, self.n, 3)))
        if self.warm is not None:
            x[0] = self.warm
        return x

    def rank(self, f: np.ndarray, k: int) -> np.ndarray:
        """Row order (k, G) of the k best by f (K, G), ascending per group."""
        if self.g == 1:
            return np.argsort(f[:, 0], kind="stable")[:k, None]
        # One short contiguous sort per vehicle is much cheaper than sorting along axis 0,
        # and introsort beats the stable sort on rows this short (ties are still resolved
        # deterministically).
        return np.ascontiguousarray(np.argsort(f.T, axis=1)[:, :k].T)

    def take(self, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """x[rows, cols]: row rows[m, g] of every group, x (K, N, 3), rows (k, G) -> (k, N, 3)."""
        if self.g == 1:
            return x[rows[:, 0]]
        return np.take(x.reshape(-1, 3), rows * self.n + self.cols, axis=0)

    def take_f(self, f: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """f[rows, gcols], f (K, G), rows (k, G) -> (k, G)."""
        if self.g == 1:
            return f[rows[:, 0]]
        return np.take(f.ravel(), rows * self.n + self.cols)

    def select(self, x: np.ndarray, f: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k best of x (K, N, 3) by f (K, G), sorted ascending per group."""
        order = self.rank(f, k)
        return self.take(x, order), self.take_f(f, order)

    def draws(self, t: int) -> dict[str, np.ndarray]:
        """This generation's random numbers (see :meth:`draw_block`)."""
        block, _ = self.draw_block(t)
        return {key: arr[0] for key, arr in block.items()}

    def draw_block(self, t: int) -> tuple[dict[str, np.ndarray], int]:
        """Random numbers of generations t .. end-1, drawn in blocks of generations; -> end.

        One generator call per block and key instead of several per generation keeps the
        per-generation overhead down. A block never crosses a round boundary, and its
        layout depends only on the budget and the sizes, so the stream, and the result, is
        the same for the same seed whether a solver steps one generation at a time or runs
        a whole block in a compiled loop. Kinds: "u" uniform [0, 1), "n" standard normal,
        "w" raw 32-bit words of the generator's bit stream (converted by the solver).
        """
        if t >= self._draw_end:
            spec = self._draw_spec()
            per = sum(math.prod(shape) for _, shape in spec.values())
            stop = min(self.iterations, self._round_end)
            b = block_length(stop - t, per)
            if all(kind == "w" for kind, _ in spec.values()):
                self._draw_cache = self._draw_words({key: (b, *shape)
                                                     for key, (_, shape) in spec.items()})
            else:
                self._draw_cache = {key: self._draw(kind, (b, *shape))
                                    for key, (kind, shape) in spec.items()}
            self._draw_start, self._draw_end = t, t + b
        i = t - self._draw_start
        return {key: arr[i:] for key, arr in self._draw_cache.items()}, self._draw_end

    def _draw(self, kind: str, shape: tuple[int, ...]) -> np.ndarray:
        if kind == "u":
            return self.rng.random(shape)
        if kind == "n":
            return self.rng.standard_normal(shape)
        count = math.prod(shape)
        raw = self.rng.bit_generator.random_raw((count + 1) // 2)  # two words per draw
        return raw.view(np.uint32)[:count].reshape(shape)

    def _draw_words(self, shapes: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
        """A block whose draws are all raw words: {key: shape} -> {key: uint32 words}, the
        same words as one ``_draw`` per key in order (each key takes ceil(count / 2) raw
        outputs), from one generator call into this solver's buffer, reused from block to
        block (the previous block is used up once a new one is drawn)."""
        counts = [math.prod(shape) for shape in shapes.values()]
        raws = [(count + 1) // 2 for count in counts]
        raw = raw_words(self.rng.bit_generator, sum(raws), self._word_buffer)
        if raw.base is None:
            self._word_buffer = raw
        out, start = {}, 0
        for (key, shape), count, r in zip(shapes.items(), counts, raws, strict=True):
            out[key] = raw[start:start + r].view(np.uint32)[:count].reshape(shape)
            start += r
        return out

    def _draw_spec(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        """Per-generation draws: name -> (kind "u" | "n" | "w", shape)."""
        return {}

    def _block(self, t: int, stop: int, history: np.ndarray) -> int | None:
        """Run generations t .. min(stop, end of the current draw block) - 1 in one go,
        writing their best fitness into ``history``; -> the new t.

        It must give the same bits whatever ``stop`` (one generation or the whole block).
        The default (None) means "not supported": the driver then calls ``_step`` per
        generation.
        """
        return None

    # -- subclass hooks --------------------------------------------------------------------
    def _init(self) -> None:
        x = self.uniform_population(self.keep)
        self.X, self.F = self.select(x, self.evaluate(x), self.keep)

    def _step(self, t: int) -> None:  # pragma: no cover
        raise NotImplementedError

    def _best(self) -> tuple[np.ndarray, np.ndarray]:
        return self.X[0], self.F[0]

    def _rescore(self) -> None:
        self.X, self.F = self.select(self.X, self.evaluate(self.X), self.keep)

    # -- driver ----------------------------------------------------------------------------
    def _schedule(self) -> list[int]:
        """Generations in each round (as equal as possible)."""
        base, extra = divmod(self.iterations, self.rounds)
        return [base + (1 if r < extra else 0) for r in range(self.rounds)]

    def _start(self) -> None:
        """Build and score the first population (once)."""
        if self._started:
            return
        self._started = True
        self._init()
        self._gens = self._schedule()
        self._round_end = self._gens[0]
        if self.per_vehicle:
            self._profiles.append(self.context)
            self._potentials.append(float(self.game.fitness(self.context[None])[0]))
            self.nfev += 1
        self._close_rounds()

    @property
    def done(self) -> bool:
        return self._started and self._round >= self.rounds

    def _close_rounds(self) -> None:
        """End the round if its generations are run: per vehicle, the best becomes the
        context of the next round (whose first generation re-scores the population)."""
        while self._round < self.rounds and self.nit == self._round_end:
            if self.per_vehicle:
                x, _ = self._best()
                self.context = x.copy()
                self._profiles.append(self.context)
                self._potentials.append(float(self.game.fitness(self.context[None])[0]))
                self.nfev += 1
            self._round += 1
            if self._round < self.rounds:
                self._round_end += self._gens[self._round]
                self._rescore_due = True

    def _advance(self, stop: int) -> None:
        """Run generations up to ``stop`` or the end of the round, whichever comes first."""
        stop = min(stop, self._round_end)
        if self._rescore_due and self.nit < stop:
            self._rescore()
            self._rescore_due = False
        t = self.nit
        while t < stop:
            nt = self._block(t, stop, self.history)
            if nt is None:  # no compiled block: one generation at a time
                self._step(t)
                _, fbest = self._best()
                self.history[t] = fbest.sum()
                nt = t + 1
            t = nt
            self.nit = t
        self._close_rounds()

    def _interim(self) -> SolverResult:
        x, _ = self._best()
        t = self.nit
        return SolverResult(x=x.copy(), fun=float(self.history[t - 1]), nit=t,
                            nfev=self.nfev, history=self.history[:t].copy(),
                            nash_gap=float("nan"), method=self.name, mode=self.mode,
                            warm_started=self.warm is not None)

    def result(self, message: str = "") -> SolverResult:
        """The outcome so far: joint mode, the best individual; per vehicle, the round
        profile with the lowest Phi (a round cut short counts with its current best)."""
        self._start()
        history = self.history[: self.nit]
        if not self.per_vehicle:
            x, f = self._best()
            return self._result(x.copy(), f[0], history, message=message)
        profiles, potentials = list(self._profiles), list(self._potentials)
        nfev = self.nfev
        if not self.done and self.nit > self._round_end - self._gens[self._round]:
            # stopped within a round: its current best counts as the round's profile
            x, _ = self._best()
            profiles.append(x.copy())
            potentials.append(float(self.game.fitness(x[None])[0]))
            nfev += 1
        k = int(np.argmin(potentials))
        res = self._result(profiles[k], potentials[k], history, rounds=self.rounds,
                           round_potential=np.array(potentials), message=message)
        res.nfev = nfev
        return res
