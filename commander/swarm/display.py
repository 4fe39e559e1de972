"""What the operator sees during a run: a live fleet table, plain lines, JSON lines, or nothing.

In a terminal the mission loop shows a table with one row per vehicle (mode, armed, in
the formation or why not, slot error, link age, data latency and loss, battery) under a
header (phase, mission time, arrival progress, formation error, minimum separation, solver
time). When
stdout is not a terminal (a pipe, a log file) only the event lines are printed; ``json``
prints events and statuses as JSON lines; ``quiet`` prints nothing.

The table must not disturb the control loop, so drawing is split in two:

- the loop takes a :class:`FleetSnapshot` (arrays copied, a few microseconds) only when a
  refresh is due (at most ``TABLE_RATE`` per second);
- the drawing runs in the loop's idle time after the tick's setpoints are out, and only
  when the time left before the next tick exceeds ``COST_MARGIN`` times the expected cost
  of a drawing; otherwise it waits for a later tick. The control loop always wins: a
  table that cannot be drawn without delaying a tick is drawn late.

Rows are laid out with fixed widths and handed to rich as styled segments (``Lines``)
rather than as a ``rich.table.Table``: the Table measures every cell on every refresh,
about 2.5 ms per row on the 2-core test machine (240 ms for 100 vehicles), the segments
about 0.1 ms per row (``benchmarks/display_cost.py``). The rows shown are limited to the
terminal's height, the vehicles that need attention first (see ``pick_rows``).

Every text names vehicles by their MAVLink system id ("vehicle 3" is system id 3), as the
events, the summary and PX4's own messages do.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
from rich.console import Console, ConsoleOptions, RenderableType, RenderResult
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.segment import Segment
from rich.style import Style
from rich.table import Table
from rich.text import Text
from scipy.spatial.distance import pdist

from ..dialect.px4 import mode_name
from ..failsafe import Status

if TYPE_CHECKING:
    from ..arrival import ArrivalJudge
    from .run import SwarmRun

TABLE_RATE = 4.0
"""[Hz] most refreshes of the live table per second."""
STATUS_PERIOD = 0.5
"""[s] between JSON status lines (and between progress lines)."""
COST_MARGIN = 1.5
"""A drawing starts only if the idle time before the next tick is this many times its
expected cost."""
COST_GUESS = 0.005
"""[s] expected cost of the first drawing (the median of the last ``COST_MEMORY`` after)."""
COST_MEMORY = 8
LATENCY_COLUMN_WIDTH = 107
"""Terminal width from which the table shows the data age column (``lat ms``: the median
over the vehicle's last ticks): narrower, it would cut the reasons a vehicle is out."""
HEADER_LINES = 6
"""Lines of the table that are not vehicle rows (header, column names, footer, spare)."""

STATUS_STYLE = {Status.FORMATION: "green", Status.LOST: "bold red", Status.OUT: "yellow",
                Status.RELEASED: "magenta", Status.DOWN: "dim"}


@dataclass(frozen=True)
class FleetSnapshot:
    """One refresh of the live table, copied out of the control loop; row i = vehicle i.

    Everything is a copy, so the drawing reads nothing the loop goes on writing.
    """

    phase: str
    t: float
    """Mission time [s]."""
    arrival_time: float
    """[s] mission time the leader reaches the end of its path."""
    hold: float
    """[s] the arrival judge's window after that."""
    sysid: np.ndarray
    """(N,) MAVLink system ids."""
    custom_mode: np.ndarray
    """(N,) PX4 custom_mode of the last heartbeat."""
    armed: np.ndarray
    """(N,) bool."""
    status: np.ndarray
    """(N,) :class:`commander.failsafe.Status`."""
    why: tuple[str, ...]
    """(N,) why each vehicle left the formation ("" if it did not)."""
    slot_error: np.ndarray
    """(N,) |p_i - P_i| [m], NaN out of the formation."""
    on_slot: np.ndarray
    """(N,) bool: low-passed slot error within the arrival tolerance."""
    link_age: np.ndarray
    """(N,) [s] since the last position was received."""
    link_loss: np.ndarray
    """(N,) share of the vehicle's messages missing (sequence numbers), NaN if none heard."""
    battery: np.ndarray
    """(N,) remaining charge [0..1], NaN if unknown."""
    min_separation: float
    """[m] smallest distance between two vehicles not on the ground, NaN if fewer than two."""
    solver_ms: float
    overruns: int
    stale_timeout: float = math.inf
    """[s] the failsafe's silence limit (colours the link age)."""
    low_battery: float = 0.0
    """The failsafe's low-battery threshold (colours the battery)."""
    mirror: dict | None = None
    """The ground-station mirror's counters, if one is attached."""
    refused: int | None = None
    """Frames refused by the signing check so far (None: signing off)."""
    latency: np.ndarray | None = None
    """(N,) [s] median data age over the vehicle's last ticks in the formation (now minus
    the instant its position was measured), NaN if none; None: not measured."""

    @property
    def n(self) -> int:
        return int(self.sysid.shape[0])

    @property
    def in_formation(self) -> np.ndarray:
        return self.status == Status.FORMATION

    @property
    def formation_error(self) -> float:
        """Mean slot error over the vehicles in the formation [m]."""
        e = self.slot_error[self.in_formation]
        e = e[np.isfinite(e)]
        return float(e.mean()) if e.size else math.nan

    @property
    def arrival_progress(self) -> float:
        """Share of the way to the earliest moment the formation can be judged arrived."""
        end = self.arrival_time + self.hold
        return 1.0 if end <= 0 else min(max(self.t / end, 0.0), 1.0)

    def status_fields(self) -> dict[str, Any]:
        """The JSON status line (the same fields as the one-line status always had)."""
        out: dict[str, Any] = {"phase": self.phase, "t": self.t,
                               "healthy": int(self.in_formation.sum()), "n": self.n,
                               "err": self.formation_error, "ms": self.solver_ms,
                               "overruns": self.overruns}
        if self.refused is not None:
            out["refused"] = self.refused
        if self.mirror is not None:
            out["mirror"] = {k: self.mirror[k] for k in ("forwarded", "dropped", "passed")}
        return out

    @classmethod
    def take(cls, run: SwarmRun, t: float, err: np.ndarray, judge: ArrivalJudge,
             solver_ms: float, refused: int | None = None) -> FleetSnapshot:
        """Copy what the table shows out of the run, in the control loop."""
        view = run.view
        assert view is not None
        status = run.status.copy()
        active = status == Status.FORMATION
        now = run.now()
        pos = run.positions()
        up = (status != Status.DOWN) & np.all(np.isfinite(pos), axis=1)
        sep = float(pdist(pos[up]).min()) if up.sum() >= 2 else math.nan
        links = run.links()
        rx = np.array([lk.counters.rx_messages for lk in links], dtype=float)
        lost = np.array([lk.counters.rx_lost for lk in links], dtype=float)
        with np.errstate(invalid="ignore", divide="ignore"):
            loss = np.where(rx > 0, lost / (rx + lost), np.nan)
        mirror = run.mirror.summary() if run.mirror is not None else None
        return cls(
            phase=run.phase, t=float(t), arrival_time=float(judge.arrival_time),
            hold=(judge.window - 1) * judge.dt, sysid=np.asarray(run.sysids),
            custom_mode=view.custom_mode.copy(), armed=view.armed.copy(), status=status,
            why=tuple(run.why.get(s, "") for s in run.sysids),
            slot_error=np.where(active, err, np.nan),
            on_slot=active & (judge.err_f <= judge.rule.tolerance),
            link_age=now - view.t_position, link_loss=loss, battery=view.battery.copy(),
            min_separation=sep, solver_ms=float(solver_ms), overruns=int(run.overruns),
            stale_timeout=run.safety.stale_timeout,
            low_battery=run.safety.low_battery_threshold, mirror=mirror, refused=refused,
            latency=run.recent_age())


# --- drawing ------------------------------------------------------------------------------

def pick_rows(snap: FleetSnapshot, max_rows: int) -> np.ndarray:
    """Rows to show when not all fit, in system id order: vehicles out of the formation
    first, then those off their slots, then the largest slot errors."""
    if snap.n <= max_rows:
        return np.arange(snap.n)
    err = np.nan_to_num(snap.slot_error, nan=0.0)
    order = np.lexsort((-err, snap.on_slot, snap.in_formation))
    return np.sort(order[:max(max_rows, 0)])


def _fmt(x: float, spec: str, width: int) -> str:
    return f"{x:>{width}{spec}}" if math.isfinite(x) else f"{'-':>{width}}"


_STYLES: dict[str, Style | None] = {}


def _style(name: str) -> Style | None:
    """A parsed style, once per name (parsing is most of the cost of a styled span)."""
    if name not in _STYLES:
        _STYLES[name] = Style.parse(name) if name else None
    return _STYLES[name]


class Lines:
    """Lines of (text, style) pieces, rendered straight to segments.

    The table's columns have fixed widths, so nothing needs measuring or wrapping; a
    ``Text`` with one span per cell spends most of a refresh finding each span's style.
    Lines wider than the terminal are cropped by the console.
    """

    def __init__(self) -> None:
        self.lines: list[list[tuple[str, Style | None]]] = []

    def add(self, *pieces: str | tuple[str, str]) -> None:
        line: list[tuple[str, Style | None]] = []
        for p in pieces:
            text, style = (p, None) if isinstance(p, str) else (p[0], _style(p[1]))
            if line and line[-1][1] is style:  # one segment for a run of one style
                line[-1] = (line[-1][0] + text, style)
            else:
                line.append((text, style))
        self.lines.append(line)

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        new_line = Segment.line()
        for line in self.lines:
            for text, style in line:
                yield Segment(text, style)
            yield new_line


def _bar(share: float, width: int) -> list[tuple[str, str]]:
    done = round(share * width)
    return [("━" * done, "green" if share >= 1 else "magenta"), ("─" * (width - done), "grey37")]


def render_header(snap: FleetSnapshot, out: Lines) -> None:
    on = int(snap.on_slot.sum())
    k = int(snap.in_formation.sum())
    p = snap.arrival_progress
    out.add((snap.phase, "bold"), f"  t {snap.t:6.1f} s  arrival {snap.arrival_time:.1f} s  ",
            *_bar(p, 24), f"  {p:4.0%}  on slot {on}/{k}")
    out.add("in formation ", (f"{k}/{snap.n}", "green" if k == snap.n else "yellow"),
            f"   formation error {_fmt(snap.formation_error, '.3f', 0)} m"
            f"   min separation {_fmt(snap.min_separation, '.2f', 0)} m"
            f"   solver {snap.solver_ms:.1f} ms   overruns ",
            (str(snap.overruns), "red" if snap.overruns else ""))
    extra: list[str | tuple[str, str]] = []
    if snap.refused is not None:
        extra.append((f"refused frames {snap.refused}   ", "red" if snap.refused else ""))
    if snap.mirror is not None:
        extra.append(f"mirror: {snap.mirror['forwarded']} datagrams out; from the ground "
                     f"station {snap.mirror['dropped']} dropped, {snap.mirror['passed']} "
                     "passed")
    if extra:
        out.add(*extra)


def render_rows(snap: FleetSnapshot, rows: np.ndarray, out: Lines, width: int = 100) -> None:
    """The vehicle rows as fixed-width columns; ``width``: characters available."""
    # The data age column only where it leaves the reasons their room.
    with_lat = snap.latency is not None and width >= LATENCY_COLUMN_WIDTH
    why_w = min(max(width - (73 if with_lat else 66), 16), 48)
    lat_head = f"{'lat ms':>6} " if with_lat else ""
    out.add((f"{'sys':>4} {'mode':<13} {'armed':<5} {'formation':<{why_w}} {'slot err':>8} "
             f"{'age s':>6} {lat_head}{'loss':>6} {'batt':>5}", "bold"))
    lat = snap.latency if snap.latency is not None else np.full(snap.n, np.nan)
    for i in rows.tolist():
        st = Status(int(snap.status[i]))
        why = "in formation" if st == Status.FORMATION else (
            f"{st.name.lower()}: {snap.why[i]}" if snap.why[i] else st.name.lower())
        if len(why) > why_w:
            why = why[:why_w - 1] + "…"
        err, age = float(snap.slot_error[i]), float(snap.link_age[i])
        loss, batt = float(snap.link_loss[i]), float(snap.battery[i])
        lat_ms = 1e3 * float(lat[i])
        out.add(
            f"{int(snap.sysid[i]):>4} {mode_name(int(snap.custom_mode[i])):<13} "
            f"{'yes' if snap.armed[i] else 'no':<5} ",
            (f"{why:<{why_w}}", STATUS_STYLE[st]), " ",
            (_fmt(err, ".3f", 8), "" if snap.on_slot[i] or not math.isfinite(err)
             else "yellow"), " ",
            (_fmt(age, ".2f", 6), "red" if age > snap.stale_timeout else
             "yellow" if age > 0.5 * snap.stale_timeout else ""), " ",
            _fmt(lat_ms, ".0f", 6) + " " if with_lat else "",
            (_fmt(100 * loss, ".1f", 5) + ("%" if math.isfinite(loss) else " "),
             "yellow" if loss > 0.05 else ""), " ",
            (_fmt(100 * batt, ".0f", 4) + ("%" if math.isfinite(batt) else " "),
             "red" if batt <= snap.low_battery else
             "yellow" if batt <= snap.low_battery + 0.1 else ""))


def render_table(snap: FleetSnapshot, width: int = 100,
                 max_rows: int | None = None) -> Lines:
    """Header and vehicle rows; at most ``max_rows`` rows (the rest summed up in a line)."""
    rows = pick_rows(snap, snap.n if max_rows is None else max(max_rows - 1, 1))
    out = Lines()
    render_header(snap, out)
    render_rows(snap, rows, out, width)
    hidden = snap.n - rows.size
    if hidden:
        out.add((f"… {hidden} more vehicle(s) in the formation and on their slots"
                 if np.all(snap.on_slot[np.setdiff1d(np.arange(snap.n), rows)])
                 else f"… {hidden} more vehicle(s) not shown", "dim"))
    return out


def render_progress(phase: str, done: int, total: int) -> RenderableType:
    grid = Table.grid(padding=(0, 2))
    grid.add_row(Text(f"{phase:<9}", style="bold"),
                 ProgressBar(total=max(total, 1), completed=done, width=30),
                 Text(f"{done}/{total}"))
    return grid


# --- the display --------------------------------------------------------------------------

class Display:
    """Status output: the live table (a terminal), plain event lines (not a terminal),
    JSON lines, or nothing."""

    def __init__(self, mode: str, stream: TextIO | None = None, *,
                 console: Console | None = None,
                 timer: Callable[[], float] = time.perf_counter):
        """``mode``: ``live``, ``quiet`` or ``json``. ``console``: draw the table there
        (tests record one); by default a table is drawn only when ``stream`` is a terminal.
        ``timer`` measures the cost of a drawing."""
        self.mode = mode
        self.out = stream or sys.stdout
        self.table = mode == "live" and (console is not None or self.out.isatty())
        self.console = console if console is not None else (
            Console(file=self.out, highlight=False) if self.table else None)
        self.period = 1.0 / TABLE_RATE if self.table else STATUS_PERIOD
        self._timer = timer
        self._last = -math.inf
        self._live: Live | None = None
        self.cost = 0.0
        """Measured cost of the last drawing [s]."""
        self._costs: deque[float] = deque([COST_GUESS], maxlen=COST_MEMORY)
        self.draws = 0

    @property
    def expected_cost(self) -> float:
        """[s] what the next drawing should take: the median of the last few, so that one
        drawing slowed by another process does not hold the table back for long."""
        return float(np.median(self._costs))

    def due(self, now_wall: float, idle: float = math.inf) -> bool:
        """Whether a status is wanted now; ``idle`` [s]: time left before the next tick."""
        if self.mode == "quiet" or (self.mode == "live" and not self.table):
            return False
        if now_wall - self._last < self.period:
            return False
        return not self.table or idle >= COST_MARGIN * self.expected_cost

    def event(self, t: float, kind: str, text: str, **fields: Any) -> None:
        if self.mode == "json":
            print(json.dumps({"t": round(t, 3), "event": kind, "text": text, **fields},
                             default=str), file=self.out, flush=True)
        elif self.mode == "live":
            line = f"[{t:7.2f}] {text}"
            if self.console is not None:
                self.console.print(Text(line))
            else:
                print(line, file=self.out, flush=True)

    def status(self, now_wall: float, snap: FleetSnapshot) -> None:
        """Show a snapshot (the caller asked ``due`` first)."""
        self._last = now_wall
        if self.mode == "json":
            print(json.dumps({"status": snap.status_fields()}, default=str), file=self.out,
                  flush=True)
        elif self.table:
            assert self.console is not None
            size = self.console.size
            self._draw(render_table(snap, size.width, size.height - HEADER_LINES))

    def progress(self, now_wall: float, phase: str, done: int, total: int) -> None:
        if not self.due(now_wall):
            return
        self._last = now_wall
        if self.mode == "json":
            print(json.dumps({"status": {"phase": phase, "done": done, "total": total}}),
                  file=self.out, flush=True)
        elif self.table:
            self._draw(render_progress(phase, done, total))

    def _draw(self, renderable: RenderableType) -> None:
        t0 = self._timer()
        if self._live is None:
            self._live = Live(renderable, console=self.console, auto_refresh=False,
                              vertical_overflow="crop")
            self._live.start()
        else:
            self._live.update(renderable)
        self._live.refresh()
        self.cost = self._timer() - t0
        if self.draws == 0:
            self._costs.clear()
        self._costs.append(self.cost)
        self.draws += 1

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None
