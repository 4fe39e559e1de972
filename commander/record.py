"""The run directory: what a flight leaves behind for the people who study it.

``runs/<mission>-<timestamp>/`` holds

- ``mission.yaml``: the mission as flown (after CLI overrides);
- ``telemetry.csv``: one row per vehicle per control tick (time, reported and commanded
  state, slot, true state when the emulator is in-process, solver statistics);
- ``events.jsonl``: phases, failsafes, lost vehicles, errors, one JSON object a line;
- ``flight.tlog``: every MAVLink frame in and out, each after an 8-byte big-endian
  microsecond UNIX timestamp (the format of pymavlink's ``mavlogdump.py`` and MAVExplorer);
- ``summary.json``: ``metrics`` (the same keys as ``commander.sim.simulate``), ``outcome``,
  ``vehicles`` (each with its ``latency``), ``latency``, ``link``; and the PNG figures of
  ``commander.plot``;
- ``ticks.npz``: every mission tick at full precision, with what the control law was given
  (positions, velocities, the active set, each vehicle's data age and uplink delay, the
  vehicles outside the formation as obstacles) and the solver's random state at the first
  tick: what ``swarm replay`` needs to run the law again exactly (telemetry.csv is rounded
  and thinned to ``telemetry_rate``). ``meta.format`` is ``TICKS_FORMAT``; format 1 (before
  data age and uplink were measured) has no ``age`` and ``uplink`` arrays, and its ticks
  were given neither (nor the velocities); format 2 has no ``accuracy`` (its ticks were
  given none).

Ticks are buffered in memory and written in batches by ``flush()``, which the caller runs
outside its control tick; every file is flushed on close, including after an abort.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .dialect.px4 import mode_name

TELEMETRY_COLUMNS = [
    "t", "phase", "sysid", "active", "mode", "armed",
    "x", "y", "z", "vx", "vy", "vz",
    "cmd_vx", "cmd_vy", "cmd_vz",
    "slot_x", "slot_y", "slot_z",
    "true_x", "true_y", "true_z",
    "solver_ms", "nash_gap", "fitness", "interventions", "age_ms", "uplink_ms",
]


TICKS_FORMAT = 3
"""Version of ``ticks.npz``: 2 added ``age`` and ``uplink`` (T, N) [s], and the tick was
given ``vel`` (zeros outside the formation) as its velocities; 3 added ``accuracy`` (T, N)
[m], the autopilots' reported horizontal accuracy the tick was given (NaN: none)."""


def run_dir_name(mission_name: str, when: float | None = None) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when if when is not None else
                                                          time.time()))
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in mission_name)
    return f"{safe}-{stamp}"


@dataclass
class TickRecord:
    """Arrays of one control tick (shapes (N, 3) / (N,)), kept for metrics and plots."""

    t: float
    phase: str
    active: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    cmd: np.ndarray
    slots: np.ndarray
    true_pos: np.ndarray | None
    solver_ms: float
    nash_gap: float
    fitness: float
    interventions: int
    custom_mode: np.ndarray | None = None
    """PX4 custom_mode of every vehicle, (N,); turned into names only when written."""
    armed: np.ndarray | None = None
    others: tuple[np.ndarray, np.ndarray] | None = None
    """The ``others`` the control tick was given: vehicles outside the formation as
    obstacles, (centres (M, 3), radii (M,)), in the order the tick saw them."""
    age: np.ndarray | None = None
    """(N,) [s] the data age the tick was given (0 outside the formation)."""
    uplink: np.ndarray | None = None
    """(N,) [s] the uplink delay the tick was given (0 outside the formation)."""
    accuracy: np.ndarray | None = None
    """(N,) [m] the reported horizontal accuracy the tick was given (NaN: none)."""


class Recorder:
    """Writes one run directory."""

    def __init__(self, out_dir: Path, sysids: list[int], mission_yaml: str,
                 telemetry_rate: float | None = None):
        """``telemetry_rate`` [Hz]: rows of telemetry.csv per vehicle and second (None: every
        tick); every tick is kept in memory for the metrics either way."""
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=False)
        self.sysids = list(sysids)
        (self.dir / "mission.yaml").write_text(mission_yaml, encoding="utf-8")
        self._csv_file = open(self.dir / "telemetry.csv", "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(TELEMETRY_COLUMNS)
        self._sysid_cells = np.array([_csv_field(s) + "," for s in self.sysids], dtype=object)
        self._mode_cells: dict[Any, str] = {}
        """custom_mode -> its mode name as a cell of telemetry.csv (and the comma)."""
        self._events = open(self.dir / "events.jsonl", "w", encoding="utf-8")
        self._tlog = open(self.dir / "flight.tlog", "wb")
        self._tlog_buf = io.BytesIO()
        self.ticks: list[TickRecord] = []
        self._pending: list[TickRecord] = []
        self._row_period = 1.0 / telemetry_rate if telemetry_rate else 0.0
        self._last_row_t = -math.inf
        self.closed = False
        self.t0_wall = time.time()
        self.control: dict[str, Any] | None = None
        """How the control law was set up (``begin_control``), for ``ticks.npz``."""

    # --- streams ----------------------------------------------------------------------

    def tlog_tap(self, direction: str, frame: bytes) -> None:
        """Transport tap: one timestamped frame (both directions share the file)."""
        self._tlog_buf.write(struct.pack(">Q", int(time.time() * 1e6)))
        self._tlog_buf.write(frame)

    def event(self, t: float, kind: str, **fields: Any) -> None:
        """An event is written and flushed at once: it must survive a crash."""
        rec = {"t": round(t, 4), "wall": round(time.time(), 3), "event": kind, **fields}
        self._events.write(json.dumps(rec, default=_jsonable) + "\n")
        self._events.flush()

    def begin_control(self, method: str, rng: np.random.Generator) -> None:
        """Note the solver and its random state just before the first mission tick: with
        the mission as flown and the recorded inputs, that makes the run replayable."""
        self.control = {"method": method, "rng_state": rng.bit_generator.state}

    def tick(self, rec: TickRecord) -> None:
        self.ticks.append(rec)
        if rec.t - self._last_row_t >= self._row_period - 1e-9 or rec.phase != "mission":
            self._pending.append(rec)
            self._last_row_t = rec.t

    def flush(self) -> None:
        """Write the buffered rows and tlog frames. Cheap when called every tick: rows come
        at ``telemetry_rate``, so the cost is spread instead of arriving in bursts that
        would delay a control tick."""
        if self.closed:
            return
        if self._pending:
            self._csv_file.write("".join(self._tick_text(rec) for rec in self._pending))
            self._pending = []
            self._csv_file.flush()
        data = self._tlog_buf.getvalue()
        if data:
            self._tlog.write(data)
            self._tlog.flush()
            self._tlog_buf = io.BytesIO()

    def _tick_text(self, r: TickRecord) -> str:
        """The tick's rows of telemetry.csv, as ``csv.writer`` would write them from the
        cells ``f"{v:g}"`` ("" for None and NaN) of the rounded values, built a column at
        a time: a fleet's rows are written within the control loop."""
        n = len(self.sysids)
        out = np.empty((n, _ROW_PARTS), dtype=object)  # the row's pieces, joined at the end
        out[:, 0] = _csv_field(f"{r.t:.3f}") + "," + _csv_field(r.phase) + ","
        out[:, 1] = self._sysid_cells
        out[:, 2] = _int_cells(r.active)
        out[:, 3] = self._mode_cells_of(r.custom_mode) if r.custom_mode is not None else ","
        out[:, 4] = _int_cells(r.armed) if r.armed is not None else "0,"
        if r.true_pos is not None:
            num = np.concatenate([r.pos, r.vel, r.cmd, r.slots, r.true_pos], axis=1)  # (N, 15)
        else:  # the true position's cells are empty; the rest rounded as if NaN were there
            parts = [r.pos, r.vel, r.cmd, r.slots]
            num = np.concatenate(parts, axis=1, dtype=np.result_type(*parts, np.float64))
            out[:, 29:35] = ["", ","] * 3
        cols = 2 * num.shape[1]
        _g_cells(np.round(num, 4), 4, ",", out[:, 5:5 + cols:2], out[:, 6:5 + cols:2])
        out[:, 35] = "".join(_csv_field(c) + "," for c in (
            _cell(r.solver_ms), _cell(r.nash_gap), _cell(r.fitness), r.interventions))
        for col, x, tail in ((36, r.age, ","), (38, r.uplink, "\r\n")):
            if x is None:
                out[:, col], out[:, col + 1] = "", tail
            else:  # round(float(x) * 1e3, 2), each
                ms = _round2(np.asarray(x, dtype=np.float64) * 1e3)
                _g_cells(ms, 2, tail, out[:, col], out[:, col + 1])
        return "".join(out.ravel().tolist())

    def _mode_cells_of(self, custom_mode: np.ndarray) -> np.ndarray:
        """The mode name of every vehicle as a cell (with its comma); a fleet holds few
        distinct modes, each named once."""
        modes, where = np.unique(np.asarray(custom_mode), return_inverse=True)
        cells = np.empty(len(modes), dtype=object)
        for k, c in enumerate(modes.tolist()):
            cell = self._mode_cells.get(c)
            if cell is None:
                cell = self._mode_cells[c] = _csv_field(mode_name(int(c))) + ","
            cells[k] = cell
        return cells[where.reshape(-1)]

    def write_summary(self, summary: dict) -> None:
        with open(self.dir / "summary.json", "w", encoding="utf-8") as f:
            json.dump(summary, f, indent=2, default=_jsonable)

    def close(self) -> None:
        if self.closed:
            return
        self.flush()
        self.closed = True
        for f in (self._csv_file, self._events, self._tlog):
            f.close()
        if self.control is not None:
            self._write_ticks()

    def _write_ticks(self) -> None:
        """``ticks.npz``: the mission ticks at full precision, and the control set-up."""
        recs = [r for r in self.ticks if r.phase == "mission"]
        n = len(self.sysids)
        t_n = len(recs)
        others_c = np.full((t_n, n, 3), np.nan)  # (T, N, 3) rows 0..M-1 used
        others_r = np.full((t_n, n), np.nan)
        others_n = np.zeros(t_n, dtype=np.int64)
        for k, r in enumerate(recs):
            if r.others is not None:
                m = len(r.others[0])
                others_c[k, :m], others_r[k, :m], others_n[k] = r.others[0], r.others[1], m
        a = self.arrays("mission")
        meta = {**(self.control or {}), "sysids": self.sysids, "format": TICKS_FORMAT}
        np.savez_compressed(
            self.dir / "ticks.npz", meta=np.array(json.dumps(meta, default=_jsonable)),
            t=a["t"], pos=a["pos"], vel=a["vel"], cmd=a["cmd"], slots=a["slots"],
            true_pos=a["true_pos"], active=a["active"], solver_ms=a["solver_ms"],
            nash_gap=a["nash_gap"], interventions=a["interventions"], age=a["age"],
            uplink=a["uplink"], accuracy=a["accuracy"], others_centre=others_c,
            others_radius=others_r, others_count=others_n)

    # --- arrays for metrics and plots -------------------------------------------------

    def arrays(self, phase: str | None = "mission") -> dict[str, np.ndarray]:
        """Stacked tick arrays of one phase (all phases with ``None``)."""
        recs = [r for r in self.ticks if phase is None or r.phase == phase]
        n = len(self.sysids)
        if not recs:
            empty3 = np.zeros((0, n, 3))
            return {"t": np.zeros(0), "pos": empty3, "vel": empty3, "cmd": empty3,
                    "slots": empty3, "true_pos": empty3, "active": np.zeros((0, n), bool),
                    "solver_ms": np.zeros(0), "nash_gap": np.zeros(0),
                    "interventions": np.zeros(0, int), "age": np.zeros((0, n)),
                    "uplink": np.zeros((0, n)), "accuracy": np.zeros((0, n))}
        return {
            "t": np.array([r.t for r in recs]),
            "pos": np.stack([r.pos for r in recs]),
            "vel": np.stack([r.vel for r in recs]),
            "cmd": np.stack([r.cmd for r in recs]),
            "slots": np.stack([r.slots for r in recs]),
            "true_pos": np.stack([r.true_pos if r.true_pos is not None
                                  else np.full((n, 3), np.nan) for r in recs]),
            "active": np.stack([r.active for r in recs]),
            "solver_ms": np.array([r.solver_ms for r in recs]),
            "nash_gap": np.array([r.nash_gap for r in recs]),
            "interventions": np.array([r.interventions for r in recs]),
            "age": np.stack([r.age if r.age is not None else np.full(n, np.nan)
                             for r in recs]),
            "uplink": np.stack([r.uplink if r.uplink is not None else np.full(n, np.nan)
                                for r in recs]),
            "accuracy": np.stack([r.accuracy if r.accuracy is not None
                                  else np.full(n, np.nan) for r in recs]),
        }


def _cell(v: float) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:g}"


_ROW_PARTS = 40
"""Pieces of a row of telemetry.csv as ``_tick_text`` builds it: the time and phase,
sysid, active, mode and armed; an integer part and a fraction (with the comma) for each of
the 15 rounded values; the solver's four cells; age and uplink as two pieces each."""


def _csv_field(value: Any) -> str:
    """One field as ``csv.writer`` (the default dialect) writes it: ``str`` (``repr`` for
    a float, "" for None), quoted when it holds a comma, a quote or a line break."""
    buf = io.StringIO()
    csv.writer(buf).writerow([value, ""])
    return buf.getvalue()[:-3]  # without the empty second field's ",\r\n"


def _int_cells(x: Any) -> np.ndarray | list[str]:
    """``int(v)`` of every value, each with its comma."""
    a = np.asarray(x)
    if a.dtype == bool:
        return _BOOL_CELLS[a.astype(np.intp)]
    return [f"{int(v)}," for v in a.tolist()]


_BOOL_CELLS = np.array(["0,", "1,"], dtype=object)


@functools.cache
def _digit_tables(decimals: int, tail: str) -> tuple[np.ndarray, np.ndarray]:
    """The integer parts of |v| < 10**(6 - decimals), each sign ("-0" included), and the
    fractions k / 10**decimals (0 <= k < 10**decimals) without their trailing zeros and
    followed by ``tail``: the pieces ``f"{v:g}"`` writes for such v (six digits at most).
    The last integer part is "" (NaN: an empty cell)."""
    m = 10 ** (6 - decimals)
    ints = np.array([str(i) for i in range(m)] + [f"-{i}" for i in range(m)] + [""],
                    dtype=object)
    fracs = np.array([tail] + [("." + f"{k:0{decimals}d}").rstrip("0") + tail
                               for k in range(1, 10 ** decimals)], dtype=object)
    return ints, fracs


def _g_cells(v: np.ndarray, decimals: int, tail: str, ints: np.ndarray,
             fracs: np.ndarray) -> None:
    """``f"{x:g}"`` ("" for NaN) of every value of ``v`` as two pieces, its integer part
    into ``ints`` and the rest and ``tail`` into ``fracs`` (views of the same shape).

    A value that is a whole number of 10**-decimals (the nearest double to k /
    10**decimals, as the rounding leaves it) with six digits at most is written from
    tables; any other (larger, finer, infinite) is formatted on its own."""
    v = np.asarray(v, dtype=np.float64)
    scale = 10.0 ** decimals
    with np.errstate(invalid="ignore", over="ignore"):
        k = np.rint(v * scale)
        table = (np.abs(k) < 1e6) & (k / scale == v)  # False for NaN and inf
    whole, frac = np.divmod(np.where(table, np.abs(k), 0.0).astype(np.int64), 10 ** decimals)
    int_t, frac_t = _digit_tables(decimals, tail)
    m = 10 ** (6 - decimals)
    ints[...] = int_t[np.where(table, whole + np.signbit(v) * m, 2 * m)]  # 2m: ""
    fracs[...] = frac_t[frac]
    other = ~table & (v == v)  # neither in the tables nor NaN
    if other.any():
        ints[other] = [f"{x:g}" for x in v[other].tolist()]


def _round2(z: np.ndarray) -> np.ndarray:
    """``round(x, 2)`` of every value (Python's: the decimal rounding of the double,
    half to even). ``rint(100 x) / 100`` is the same where 100 x is far enough from a
    half; the others are rounded one by one."""
    z = np.asarray(z, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        y = z * 100.0
        out = np.rint(y) / 100.0
        # |y| < 1e9: 100 x is off by less than 1e-7, so away from a half it rounds alike.
        sure = (np.abs(y) < 1e9) & (np.abs(np.abs(y - np.trunc(y)) - 0.5) > 1e-6)
    if not sure.all():
        doubt = ~sure
        out[doubt] = [round(x, 2) for x in z[doubt].tolist()]
    return out


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_telemetry(run_dir: Path) -> dict[str, np.ndarray]:
    """telemetry.csv back into arrays: t (T,), and (T, N, ...) per column, by sysid order."""
    path = Path(run_dir) / "telemetry.csv"
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no telemetry rows")
    sysids = sorted({int(r["sysid"]) for r in rows})
    col = {s: k for k, s in enumerate(sysids)}
    times = sorted({float(r["t"]) for r in rows})
    row_of = {t: k for k, t in enumerate(times)}
    T, N = len(times), len(sysids)
    out: dict[str, np.ndarray] = {"t": np.array(times), "sysids": np.array(sysids)}
    num_cols = [c for c in TELEMETRY_COLUMNS if c not in ("t", "phase", "sysid", "mode")]
    for c in num_cols:
        out[c] = np.full((T, N), np.nan)
    phase = np.full(T, "", dtype=object)
    for r in rows:
        k, i = row_of[float(r["t"])], col[int(r["sysid"])]
        phase[k] = r["phase"]
        for c in num_cols:
            v = r.get(c) or ""  # age_ms, uplink_ms: absent from older files
            if v != "":
                out[c][k, i] = float(v)
    out["phase"] = phase
    return out
