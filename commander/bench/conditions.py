"""The fixed conditions every ``swarm bench`` command shares: where missions and results
live, the test seeds, the solver budget, the conditions applied to every scenario, and
the default methods and scenarios of each table.

These are the facts a reader of the committed results needs first, so they sit in one
module that imports nothing else of the bench.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = ROOT / "missions"
DEFAULT_OUT = Path("benchmarks") / "results"


SEED_BASE = 1000
"""First test seed. Seeds below it were used while writing the missions and the code."""

TABLE2_METHODS = ("ivya-nash", "apf", "ipso", "aco", "ga")
"""The paper's Table 2 columns, in its order."""

TABLE3_METHODS = ("ivya-nash", "apf")

CONVERGENCE_METHODS = ("ivya-nash", "ivya", "ipso", "ga", "aco")
"""Figure 9: IVYA-C (``ivya-nash``), the original IVYA and the population baselines."""

SCENARIOS = ("paper_20", "narrow_passage", "random_obstacles")

TABLE3_SCENARIOS = ("paper_20", "paper_20_stacked")
"""Table 3: the reconstruction as flown (one layer) and in two stacked layers, where the
downwash model acts (see :func:`stacked_mission`)."""

BUDGET = {"population": 20, "iterations": 100}
"""Solver budget of every game method (seed Table 1)."""

COMMON = {
    "simulation": {"pos_noise": 0.05, "vel_noise": 0.05, "delay": 0.02, "arrival_hold": 3.0},
    "metrics": {"eps_rec": 0.15, "rec_hold": 1.0},
}
"""Conditions applied to every scenario: the paper's noise and delay (App. A.2), one
recovery tolerance (0.15 m: above the slot-error floor that 5 cm position noise leaves,
see missions/paper_20.yaml), and a 3 s arrival hold. The run ends by the arrival rule of
``commander.arrival`` (the one ``swarm run`` uses): over the hold, every vehicle's
low-passed slot error, as the ground station sees it, within 0.2 m in at least 90 % of the
ticks; with the missions' 1 s a method that closes the last few centimetres only when the
leader stops (APF, which lags its slot in steady flight) would be cut off before its 1 s
recovery hold could be observed."""

DOWNWASH = {"radius": 0.3, "depth": 1.5, "accel": 2.0}
"""The downwash model of Table 3 and ``paper_20_stacked``: radius 0.3 m and depth 1.5 m
below a rotor, 2 m/s^2 at the rotor fading to 0 at that depth (``simulation.downwash``)."""
