"""Replay: the control law of today run again on a recorded flight.

``swarm replay RUN_DIR`` feeds every recorded mission tick (mission time, the positions
and velocities the tick measured, the active set, each vehicle's data age and uplink
delay, the vehicles outside the formation as obstacles) through
:class:`commander.tick.FormationControl` built from the mission as flown, with the
solver's random stream restored to where it stood at the first tick, and compares the
setpoints it commands with the ones the flight sent. A difference means the law changed
(or its inputs were not recorded exactly); the first tick where it exceeds a tolerance is
where today's code would have started to fly differently.

Sources, best first:

- ``ticks.npz`` (written by :class:`commander.record.Recorder`): every tick at full
  precision with the solver's random state; replaying unchanged code gives exactly zero.
  Format 1 records (flown before data age and uplink were measured) replay with the
  tick given no velocities, age or uplink (the control law's defaults: zero), which is
  what their flight's tick was given; the report says so. A newer format than
  ``TICKS_FORMAT`` is refused with the version it needs.
- ``telemetry.csv`` (older run directories): rounded to 1e-4, thinned to the mission's
  ``recording.telemetry_rate`` and without the dropped-vehicle obstacles, so the replay is
  approximate and the report says so. The random stream is the one ``swarm run`` derives
  from ``simulation.seed`` (a ``--seed`` given on the command line is not in the record).

Nothing here opens a socket or reads a clock: a replay is a pure function of the record.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .mission import Mission, load_mission
from .record import TICKS_FORMAT, read_telemetry
from .tick import FormationControl

REPLAY_TOLERANCE = 1e-9
"""[m/s] a setpoint that differs by more than this has diverged. Replaying unchanged code
on an exact record gives 0.0; the margin only keeps a report readable when a platform's
floating point differs in the last bit."""

RUN_RNG_STREAM = 3
"""Which child of ``SeedSequence(seed).spawn(4)`` seeds the solver in ``swarm run``; used
only for telemetry.csv records, which predate the recorded random state."""

SOURCES = ("auto", "ticks", "csv")


class ReplayError(ValueError):
    """The run directory cannot be replayed (missing or malformed files)."""


@dataclass
class FlightRecord:
    """What a run directory says about its mission ticks; arrays (T, N, ...) by sysid."""

    run_dir: Path
    mission: Mission
    method: str
    sysids: list[int]
    t: np.ndarray
    """(T,) mission time of each tick [s]."""
    pos: np.ndarray
    """(T, N, 3) positions the tick measured, mission frame [m]."""
    active: np.ndarray
    """(T, N) in the formation at that tick."""
    cmd: np.ndarray
    """(T, N, 3) the setpoints the flight sent [m/s]."""
    others_centre: np.ndarray
    """(T, N, 3) vehicles outside the formation as obstacles, rows 0..count-1 used."""
    others_radius: np.ndarray
    others_count: np.ndarray
    rng: np.random.Generator
    """The solver's generator as it stood before the first tick."""
    exact: bool
    source: str
    slots: np.ndarray | None = None
    true_pos: np.ndarray | None = None
    solver_ms: np.ndarray | None = None
    vel: np.ndarray | None = None
    """(T, N, 3) velocities the tick measured [m/s, NED]."""
    age: np.ndarray | None = None
    """(T, N) [s] data age each tick was given; None: not recorded (ticks.npz format 1,
    telemetry.csv), the tick was given none. A tick whose row is all NaN was given none."""
    uplink: np.ndarray | None = None
    """(T, N) [s] uplink delay each tick was given; None as ``age``."""
    accuracy: np.ndarray | None = None
    """(T, N) [m] reported horizontal accuracy each tick was given (NaN: none); None: not
    recorded (ticks.npz before format 3, telemetry.csv), the ticks were given none."""
    format: int = TICKS_FORMAT

    @property
    def latency_recorded(self) -> bool:
        """Whether the ticks' velocities, data age and uplink delay are in the record."""
        return self.age is not None and self.uplink is not None and self.vel is not None

    def latency_inputs(self, k: int) -> dict[str, np.ndarray]:
        """The keyword inputs tick ``k`` was given: velocities, age and uplink, as
        ``swarm run`` passed them (zeros outside the formation); none if not recorded."""
        if not self.latency_recorded:
            return {}
        assert self.age is not None and self.uplink is not None and self.vel is not None
        age, up = self.age[k], self.uplink[k]
        if np.isnan(age).all() and np.isnan(up).all():
            return {}
        act = self.active[k]
        inputs = {"velocities": np.where(act[:, None], self.vel[k], 0.0),
                  "age": age.copy(), "uplink": up.copy()}
        if self.accuracy is not None:
            inputs["accuracy"] = self.accuracy[k].copy()
        return inputs

    @property
    def n(self) -> int:
        return len(self.sysids)


def _generator(state: dict[str, Any]) -> np.random.Generator:
    bit = getattr(np.random, state["bit_generator"])()
    bit.state = state
    return np.random.Generator(bit)


def _run_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[RUN_RNG_STREAM])


def _summary_solver(run_dir: Path) -> str | None:
    try:
        return json.loads((run_dir / "summary.json").read_text(encoding="utf-8")).get("solver")
    except (OSError, ValueError):
        return None


def load_record(run_dir: str | Path, source: str = "auto") -> FlightRecord:
    """Read a run directory for replay; ``source`` is one of :data:`SOURCES`."""
    from .mission import MissionError

    run_dir = Path(run_dir)
    if source not in SOURCES:
        raise ReplayError(f"unknown source {source!r} (choose from {', '.join(SOURCES)})")
    try:
        mission = load_mission(run_dir / "mission.yaml")
    except (OSError, MissionError) as e:
        raise ReplayError(f"{run_dir}: the mission as flown: {e}") from e
    ticks = run_dir / "ticks.npz"
    if source == "ticks" or (source == "auto" and ticks.exists()):
        return _from_ticks(run_dir, mission, ticks)
    return _from_csv(run_dir, mission)


def _from_ticks(run_dir: Path, mission: Mission, path: Path) -> FlightRecord:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ReplayError(f"{path}: {e}") from e
    meta = json.loads(str(data["meta"]))
    if "rng_state" not in meta:
        raise ReplayError(f"{path}: no solver random state recorded")
    fmt = int(meta.get("format", 1))
    if fmt > TICKS_FORMAT:
        raise ReplayError(f"{path}: ticks.npz format {fmt} is newer than this commander "
                          f"reads (up to {TICKS_FORMAT}); replay it with the ivyswarm "
                          "version that flew it, or a newer one")
    latency = fmt >= 2 and "age" in data and "uplink" in data
    return FlightRecord(
        run_dir=run_dir, mission=mission, method=meta["method"], sysids=list(meta["sysids"]),
        t=data["t"], pos=data["pos"], active=data["active"].astype(bool), cmd=data["cmd"],
        others_centre=data["others_centre"], others_radius=data["others_radius"],
        others_count=data["others_count"], rng=_generator(meta["rng_state"]), exact=True,
        source="ticks.npz", slots=data["slots"], true_pos=data["true_pos"],
        solver_ms=data["solver_ms"], vel=data["vel"] if latency else None,
        age=data["age"] if latency else None, uplink=data["uplink"] if latency else None,
        accuracy=data["accuracy"] if fmt >= 3 and "accuracy" in data else None, format=fmt)


def _from_csv(run_dir: Path, mission: Mission) -> FlightRecord:
    try:
        tel = read_telemetry(run_dir)
    except (OSError, ValueError) as e:
        raise ReplayError(f"{run_dir}: {e}") from e
    mask = tel["phase"] == "mission"
    if not mask.any():
        raise ReplayError(f"{run_dir}: telemetry.csv has no mission ticks")

    def vec(*cols: str) -> np.ndarray:
        return np.stack([tel[c] for c in cols], axis=-1)[mask]

    t_n, n = int(mask.sum()), len(tel["sysids"])
    return FlightRecord(
        run_dir=run_dir, mission=mission,
        method=_summary_solver(run_dir) or mission.solver.name,
        sysids=[int(s) for s in tel["sysids"]], t=tel["t"][mask], pos=vec("x", "y", "z"),
        active=tel["active"][mask] > 0.5, cmd=vec("cmd_vx", "cmd_vy", "cmd_vz"),
        others_centre=np.full((t_n, n, 3), np.nan), others_radius=np.full((t_n, n), np.nan),
        others_count=np.zeros(t_n, dtype=np.int64), rng=_run_rng(mission.simulation.seed),
        exact=False, source="telemetry.csv", slots=vec("slot_x", "slot_y", "slot_z"),
        true_pos=vec("true_x", "true_y", "true_z"),
        solver_ms=np.nanmax(tel["solver_ms"][mask], axis=1), vel=vec("vx", "vy", "vz"),
        age=_ms_column(tel, "age_ms", mask), uplink=_ms_column(tel, "uplink_ms", mask),
        format=0)


def _ms_column(tel: dict[str, np.ndarray], name: str, mask: np.ndarray) -> np.ndarray | None:
    """A latency column of telemetry.csv in seconds (T, N); None when the file predates it.
    Outside the formation the tick was given 0."""
    ms = tel[name][mask]
    if not np.isfinite(ms).any():
        return None
    return np.nan_to_num(ms) / 1e3


@dataclass
class ReplayReport:
    """How far the replayed setpoints are from the recorded ones."""

    source: str
    exact: bool
    method: str
    tolerance: float
    ticks: int
    vehicles: list[dict[str, Any]]
    """Per vehicle: sysid, ticks compared, max/mean/rms of |v_today - v_recorded| [m/s],
    first_divergence_t [s] (None if within the tolerance throughout)."""
    max: float
    mean: float
    rms: float
    first_divergence_t: float | None
    first_divergence_sysids: list[int] = field(default_factory=list)
    overrides: dict[str, Any] = field(default_factory=dict)
    latency_recorded: bool = True
    """The ticks' velocities, data age and uplink delay came from the record (else the
    tick was given none, as the flight's was)."""
    diff: np.ndarray | None = field(default=None, repr=False)
    """(T, N) |v_today - v_recorded| per tick and vehicle, NaN where inactive."""
    v_today: np.ndarray | None = field(default=None, repr=False)

    @property
    def diverged(self) -> bool:
        return self.first_divergence_t is not None

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source, "exact": self.exact, "method": self.method,
            "overrides": self.overrides, "tolerance": self.tolerance, "ticks": self.ticks,
            "max": self.max, "mean": self.mean, "rms": self.rms,
            "first_divergence_t": self.first_divergence_t,
            "first_divergence_sysids": self.first_divergence_sysids,
            "latency_recorded": self.latency_recorded,
            "vehicles": self.vehicles,
        }

    def table(self) -> str:
        """The report as an aligned text table, one row per vehicle."""
        head = (f"replay of {self.ticks} ticks from {self.source} "
                f"({'exact inputs' if self.exact else 'approximate inputs'}), "
                f"solver {self.method}")
        if self.overrides:
            head += ", with " + ", ".join(f"{k}={v}" for k, v in self.overrides.items())
        if not self.latency_recorded:
            head += "; no data age or uplink in the record (replayed as 0)"
        rows = [head,
                f"{'sysid':>5}  {'ticks':>5}  {'max m/s':>10}  {'mean m/s':>10}  "
                f"{'rms m/s':>10}  {'diverges at':>11}"]
        for v in self.vehicles:
            first = v["first_divergence_t"]
            rows.append(f"{v['sysid']:>5}  {v['ticks']:>5}  {v['max']:>10.3g}  "
                        f"{v['mean']:>10.3g}  {v['rms']:>10.3g}  "
                        f"{'-' if first is None else f'{first:.3f} s':>11}")
        if self.diverged:
            rows.append(f"first divergence (> {self.tolerance:g} m/s) at t = "
                        f"{self.first_divergence_t:.3f} s, system id(s) "
                        f"{', '.join(map(str, self.first_divergence_sysids))}")
        else:
            rows.append(f"no divergence: every setpoint within {self.tolerance:g} m/s")
        return "\n".join(rows)


def replay(record: FlightRecord, *, method: str | None = None,
           overrides: dict[str, Any] | None = None,
           tolerance: float = REPLAY_TOLERANCE) -> ReplayReport:
    """Run today's control law over ``record`` and compare its setpoints with the flight's.

    ``method`` and ``overrides`` (``Mission.with_overrides`` keys, e.g. ``{"eta2": 2.0}``)
    ask what a different solver or setting would have commanded on the same inputs. The
    record's generator is copied, so a record can be replayed more than once.
    """
    from .mission import MissionError
    from .solvers import REGISTRY

    overrides = dict(overrides or {})
    try:
        mission = record.mission.with_overrides(**overrides) if overrides else record.mission
    except (TypeError, ValueError, MissionError) as e:
        raise ReplayError(f"setting {overrides}: {e}") from e
    method = method or record.method
    if method not in REGISTRY:
        raise ReplayError(f"unknown solver {method!r} (choose from {', '.join(REGISTRY)})")
    rng = _generator(record.rng.bit_generator.state)
    control = FormationControl(mission, method, rng)
    t_n, n = len(record.t), record.n
    if control.n != n:
        raise ReplayError(f"the mission has {control.n} vehicles, the record {n}")
    v_today = np.zeros((t_n, n, 3))
    for k in range(t_n):
        act = record.active[k]
        m = int(record.others_count[k])
        others = ((record.others_centre[k, :m].copy(), record.others_radius[k, :m].copy())
                  if m else None)
        # The tick is given zeros for the vehicles outside the formation, as in swarm run.
        pos = np.where(act[:, None], record.pos[k], 0.0)
        v_today[k] = control.step(float(record.t[k]), pos, act, others,
                                  **record.latency_inputs(k)).v_cmd
    diff = np.linalg.norm(v_today - record.cmd, axis=-1)  # (T, N)
    diff = np.where(record.active, diff, np.nan)
    over = np.nan_to_num(diff, nan=0.0) > tolerance  # (T, N)
    vehicles = []
    for i, sysid in enumerate(record.sysids):
        d = diff[:, i][np.isfinite(diff[:, i])]
        hit = np.flatnonzero(over[:, i])
        vehicles.append({
            "sysid": sysid, "ticks": int(d.size),
            "max": float(d.max()) if d.size else 0.0,
            "mean": float(d.mean()) if d.size else 0.0,
            "rms": float(np.sqrt(np.mean(d**2))) if d.size else 0.0,
            "first_divergence_t": float(record.t[hit[0]]) if hit.size else None,
        })
    all_d = diff[np.isfinite(diff)]
    first = np.flatnonzero(over.any(axis=1))
    return ReplayReport(
        source=record.source, exact=record.exact, method=method, tolerance=tolerance,
        ticks=t_n, vehicles=vehicles,
        max=float(all_d.max()) if all_d.size else 0.0,
        mean=float(all_d.mean()) if all_d.size else 0.0,
        rms=float(np.sqrt(np.mean(all_d**2))) if all_d.size else 0.0,
        first_divergence_t=float(record.t[first[0]]) if first.size else None,
        first_divergence_sysids=([record.sysids[i] for i in np.flatnonzero(over[first[0]])]
                                 if first.size else []),
        overrides=overrides, latency_recorded=record.latency_recorded, diff=diff,
        v_today=v_today)


def write_report(report: ReplayReport, path: Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps(report.to_dict(), indent=2, allow_nan=False) + "\n",
                    encoding="utf-8")
    return path


def redraw_figures(record: FlightRecord, out_dir: Path | None = None) -> list[Path]:
    """The run's figures again, from the record, with the positions the run's metrics used:
    the emulator's true state where it was recorded, else the smoothed reports."""
    from . import plot
    from .metrics import POSITION_FILTER_TAU, smooth_positions

    m = record.mission
    true = record.true_pos
    if true is not None and np.isfinite(true).any():
        pos, raw = true, None
    else:
        pos, raw = smooth_positions(record.t, record.pos, POSITION_FILTER_TAU), record.pos
    slots = record.slots if record.slots is not None else np.full_like(record.pos, np.nan)
    slots = np.where(record.active[..., None], slots, np.nan)
    ms = record.solver_ms if record.solver_ms is not None else np.full(len(record.t), math.nan)
    return plot.run_figures(out_dir or record.run_dir, record.t, pos, slots, record.active,
                            m.obstacle_set(), ms, m.vehicles.radius,
                            title=f"{m.name} ({record.method})", raw_pos=raw)
