"""telemetry.csv, byte for byte: the recorder's column-wise rows against the plain
per-cell writer they replace (kept here as the reference), over random and adversarial
ticks."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np
import pytest

from commander.dialect.px4 import encode_custom_mode, mode_name
from commander.record import TELEMETRY_COLUMNS, Recorder, TickRecord

# np.round of 1e305 overflows to inf (and writes "inf"), as it always did.
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

ODD = [math.nan, -math.nan, 0.0, -0.0, math.inf, -math.inf, 1e-5, -1e-5, 4e-5, 5e-5,
       -5e-5, 6e-5, 1e-4, -1e-4, 0.00015, 0.00025, 1e17, -1e17, 1e305, 5e-324, 99.99995,
       99.9999, -99.99995, 100.0, 123.4565, 123.45649999, 999.9995, 9999.99995, 99999.5,
       999999.5, 1e6, 123456.7, 1e21, 2.5, 0.125, 1 / 3, 2 ** 52, 2 ** 53 + 1, 0.3]
"""Values at the edges of the formatting and the rounding (NaN, signed zeros, infinities,
ties at the fourth decimal and at the sixth digit, the switch to exponents, overflow)."""

ODD_SECONDS = [math.nan, 0.0, -0.0, 5e-6, 1.5e-5, 2.5e-5, 1e-6, -5e-6, -1e-6, 0.1234567,
               0.0765432, 2.675e-3, 1.005e-3, 9.9999995, 10.0, 12.34565, 1e4, 1e7, 1e12,
               1e300, math.inf, -math.inf, 0.001, 0.2, 3.0]
"""Data ages and uplink delays [s] at the edges of ``round(x * 1e3, 2)``."""


def _cell(v: float) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:g}"


def reference_rows(sysids: list[int], r: TickRecord) -> str:
    """The rows one tick gave telemetry.csv, a row and a cell at a time."""
    buf = io.StringIO()
    w = csv.writer(buf)
    n = len(sysids)
    true = r.true_pos if r.true_pos is not None else np.full((n, 3), np.nan)
    num = np.concatenate([r.pos, r.vel, r.cmd, r.slots, true], axis=1)
    num = np.round(num, 4).tolist()
    armed = r.armed if r.armed is not None else np.zeros(n, bool)
    modes = ([mode_name(int(c)) for c in r.custom_mode] if r.custom_mode is not None
             else [""] * n)
    for i, sysid in enumerate(sysids):
        w.writerow([
            f"{r.t:.3f}", r.phase, sysid, int(r.active[i]), modes[i], int(armed[i]),
            *(_cell(v) for v in num[i]),
            _cell(r.solver_ms), _cell(r.nash_gap), _cell(r.fitness), r.interventions,
            _cell(None if r.age is None else round(float(r.age[i]) * 1e3, 2)),
            _cell(None if r.uplink is None else round(float(r.uplink[i]) * 1e3, 2)),
        ])
    return buf.getvalue()


def reference_file(sysids: list[int], ticks: list[TickRecord]) -> bytes:
    head = io.StringIO()
    csv.writer(head).writerow(TELEMETRY_COLUMNS)
    text = head.getvalue() + "".join(reference_rows(sysids, r) for r in ticks)
    return text.encode("utf-8")


def written(tmp_path: Path, sysids: list[int], ticks: list[TickRecord],
            flush_every: int = 1) -> bytes:
    rec = Recorder(tmp_path / "run", sysids, "name: rows\n")
    for k, r in enumerate(ticks):
        rec.tick(r)
        if k % flush_every == 0:
            rec.flush()
    rec.close()
    return (tmp_path / "run" / "telemetry.csv").read_bytes()


MODES = [encode_custom_mode(m, s) for m, s in
         [(6, 0), (4, 3), (4, 2), (4, 6), (1, 0), (2, 0), (3, 0), (4, 4), (4, 5), (7, 0),
          (9, 0), (4, 9), (0, 0), (13, 7)]]
"""PX4 modes, with some it does not name (written UNKNOWN(main,sub): quoted)."""


def random_tick(rng: np.random.Generator, n: int, t: float, phase: str,
                odd: float = 0.0) -> TickRecord:
    """A tick of ``n`` vehicles; a share ``odd`` of the values from ODD / ODD_SECONDS."""
    scale = rng.choice([1e-3, 1.0, 30.0, 300.0, 3e4, 3e7])

    def values(shape: tuple[int, ...], seconds: bool = False) -> np.ndarray:
        x = rng.normal(0.0, 0.2 if seconds else scale, size=shape)
        if rng.random() < 0.3:  # on the grid of the rounding already
            x = np.round(x, 3 if seconds else 4)
        pick = rng.random(shape) < odd
        pool = ODD_SECONDS if seconds else ODD
        x[pick] = rng.choice(pool, size=int(pick.sum()))
        return x

    def maybe(x: np.ndarray) -> np.ndarray | None:
        return None if rng.random() < 0.2 else x

    return TickRecord(
        t=t, phase=phase, active=rng.random(n) < 0.8, pos=values((n, 3)),
        vel=values((n, 3)), cmd=values((n, 3)), slots=values((n, 3)),
        true_pos=maybe(values((n, 3))),
        solver_ms=float(rng.choice([1.25, math.nan, 0.0, 12345678.9])),
        nash_gap=float(rng.choice([math.nan, 1e-7, -0.0, 0.5])),
        fitness=float(rng.choice([3.25, math.inf, 1e17])),
        interventions=int(rng.integers(0, 5)),
        custom_mode=maybe(rng.choice(MODES, size=n)),
        armed=maybe(rng.random(n) < 0.9),
        age=maybe(values((n,), seconds=True)), uplink=maybe(values((n,), seconds=True)))


@pytest.mark.parametrize("n", [1, 2, 7, 60, 400])
def test_random_ticks_byte_equal(tmp_path: Path, n: int):
    rng = np.random.default_rng(n)
    sysids = [int(s) for s in rng.choice(np.arange(1, 1000), size=n, replace=False)]
    phases = ["takeoff", "mission", "mission", "land", "hold"]
    ticks = [random_tick(rng, n, 0.05 * k + rng.random() * 1e-3, phases[k % len(phases)],
                         odd=float(rng.choice([0.0, 0.05, 0.5])))
             for k in range(12)]
    assert written(tmp_path, sysids, ticks, flush_every=3) == reference_file(sysids, ticks)


def test_adversarial_values_byte_equal(tmp_path: Path):
    """Every odd value in every numeric column, with and without the optional fields."""
    odd = np.array(ODD)
    secs = np.array(ODD_SECONDS)
    n = len(ODD)
    sysids = list(range(1, n + 1))
    cols = [np.roll(odd, k) for k in range(15)]
    pos, vel, cmd, slots, true = (np.stack(cols[3 * j:3 * j + 3], axis=1) for j in range(5))
    age = np.resize(secs, n)
    ticks = []
    for k, phase in enumerate(["mission", "takeoff", "land"]):
        full = k != 1
        ticks.append(TickRecord(
            t=0.1 * k, phase=phase, active=np.arange(n) % 3 != k, pos=pos, vel=vel,
            cmd=cmd, slots=slots, true_pos=true if full else None, solver_ms=math.nan,
            nash_gap=-0.0, fitness=1e-5, interventions=k,
            custom_mode=np.resize(MODES, n) if full else None,
            armed=np.arange(n) % 2 == 0 if full else None,
            age=np.roll(age, k) if full else None,
            uplink=np.roll(age, -k) if k != 2 else None))
    assert written(tmp_path, sysids, ticks) == reference_file(sysids, ticks)


def test_other_types_byte_equal(tmp_path: Path):
    """Whole numbers, single precision and numpy scalars are written as before; a phase
    that needs quoting, or one that reads like a number, too."""
    rng = np.random.default_rng(3)
    n = 5
    sysids = [3, 1, 2, 250, 9]
    ints = rng.integers(-200, 200, size=(n, 3))
    f32 = rng.normal(0.0, 40.0, size=(n, 3)).astype(np.float32)
    ticks = [
        TickRecord(t=1.0, phase="a,b", active=np.array([1, 0, 1, 1, 0]), pos=ints,
                   vel=ints, cmd=ints, slots=ints, true_pos=ints, solver_ms=2,
                   nash_gap=np.float32(np.nan), fitness=np.float64(0.5),
                   interventions=np.int64(7), custom_mode=np.resize(MODES, n),
                   armed=np.array([2, 1, 0, 1, 1]), age=f32[:, 0], uplink=ints[:, 1]),
        TickRecord(t=-0.0004, phase='say "nan"', active=np.ones(n, bool), pos=f32,
                   vel=f32, cmd=f32, slots=f32, true_pos=None, solver_ms=1.5,
                   nash_gap=0.0, fitness=math.nan, interventions=0,
                   age=np.array([0.1, math.nan, 0.0, 1.0, 2.0], dtype=np.float32)),
        TickRecord(t=math.nan, phase="nan", active=np.zeros(n, bool), pos=f32, vel=f32,
                   cmd=f32, slots=f32, true_pos=f32.astype(float), solver_ms=math.nan,
                   nash_gap=math.nan, fitness=math.nan, interventions=0,
                   custom_mode=np.full(n, float(MODES[0]))),
    ]
    assert written(tmp_path, sysids, ticks) == reference_file(sysids, ticks)


def test_rows_thinned_to_the_telemetry_rate_byte_equal(tmp_path: Path):
    rng = np.random.default_rng(5)
    sysids = [1, 2, 3, 4]
    ticks = [random_tick(rng, 4, 0.02 * k, "mission", odd=0.1) for k in range(50)]
    rec = Recorder(tmp_path / "run", sysids, "name: rows\n", telemetry_rate=10.0)
    for r in ticks:
        rec.tick(r)
        rec.flush()
    rec.close()
    kept = [r for k, r in enumerate(ticks) if k % 5 == 0]
    assert (tmp_path / "run" / "telemetry.csv").read_bytes() == reference_file(sysids, kept)
