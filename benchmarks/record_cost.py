"""What writing telemetry.csv costs the control loop: ``Recorder.tick`` and ``flush`` of one
tick, per vehicle row and per tick.

A live flight's tick at N vehicles (default 100 and 1,000): positions of a grid formation
tens of metres across, velocities and setpoints, slots (NaN outside the formation), no
true positions (the emulator in another process), PX4 modes, armed, data age and uplink.
Each repeat records ``--ticks`` ticks into a fresh run directory, flushing after every
tick as the mission loop does; printed: the median over ``--repeats`` of µs per vehicle
row and ms per tick, and the spread (min..max) of the per-tick figure.

    .venv/bin/python benchmarks/record_cost.py [--sizes 100 1000] [--ticks 20]
        [--repeats 7]

``commander`` is imported from the path (``PYTHONPATH``), so the same script measures
another tree: ``PYTHONPATH=/path/to/tree .venv/bin/python benchmarks/record_cost.py``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import commander
from commander.dialect.px4 import MODE_IDS, encode_custom_mode
from commander.record import Recorder, TickRecord


def live_tick(n: int, t: float, rng: np.random.Generator) -> TickRecord:
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack([np.arange(n) % side * 2.0, np.arange(n) // side * 2.0,
                     np.full(n, -2.0)], axis=1)  # (N, 3) [m, NED]
    active = rng.random(n) < 0.95
    shift = np.array([0.5 * t, 0.0, 0.0])  # the formation moving along x
    pos = grid + shift + rng.normal(0.0, 0.3, (n, 3))
    vel = rng.normal(0.0, 0.5, (n, 3))
    cmd = vel + rng.normal(0.0, 0.1, (n, 3))
    slots = np.where(active[:, None], grid + shift, np.nan)
    mode = np.full(n, encode_custom_mode(*MODE_IDS["OFFBOARD"]))
    mode[~active] = encode_custom_mode(*MODE_IDS["POSCTL"])
    return TickRecord(
        t=t, phase="mission", active=active, pos=pos, vel=vel, cmd=cmd, slots=slots,
        true_pos=None, solver_ms=float(rng.uniform(1.0, 20.0)), nash_gap=float("nan"),
        fitness=float(rng.uniform(0.0, 5.0)), interventions=int(rng.integers(0, 3)),
        custom_mode=mode, armed=np.ones(n, bool),
        age=np.where(active, rng.uniform(0.005, 0.08, n), 0.0),
        uplink=np.where(active, rng.uniform(0.002, 0.02, n), 0.0))


def tick_ms(n: int, ticks: int, rng: np.random.Generator) -> float:
    """[ms] per tick, mean over ``ticks`` ticks recorded and flushed one at a time."""
    recs = [live_tick(n, 0.1 * k, rng) for k in range(ticks)]
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(Path(tmp) / "run", list(range(1, n + 1)), "name: cost\n")
        spent = 0.0
        for r in recs:
            start = time.perf_counter()
            rec.tick(r)
            rec.flush()
            spent += time.perf_counter() - start
        rec.close()
    return spent / ticks * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    print(f"commander from {Path(commander.__file__).parent}")
    rng = np.random.default_rng(1)
    for n in args.sizes:
        tick_ms(n, 2, rng)  # warm up (imports, tables)
        per_tick = [tick_ms(n, args.ticks, rng) for _ in range(args.repeats)]
        med = statistics.median(per_tick)
        print(f"N={n:5d}: {med * 1e3 / n:7.2f} µs per row, {med:7.3f} ms per tick "
              f"(min {min(per_tick):.3f}, max {max(per_tick):.3f}; "
              f"median of {args.repeats} x {args.ticks} ticks)")


if __name__ == "__main__":
    main()
