"""One vehicle's clock against the commander's, by MAVLink TIMESYNC, sans I/O.

The ground station asks (``tc1 = 0``, ``ts1`` = its own time [ns]); the vehicle answers
with ``ts1`` echoed and ``tc1`` = its own clock [ns] (PX4: ``hrt_absolute_time``, time
since boot, the clock that also stamps ``time_boot_ms``). An answer received at ``t1`` to
a request sent at ``t0`` gives

    rtt    = t1 - t0
    offset = (t0 + t1) / 2 - tc1          (commander time = vehicle boot time + offset)

exact when both directions take equally long; with an uplink ``u`` and a downlink ``d``
the offset is off by ``(d - u) / 2``, which no exchange of two timestamps can observe.
The true offset lies in ``[t0 - tc1, t1 - tc1]`` whatever the split, so the exchange that
travelled fastest brackets it most tightly: the estimate is the offset of the answer with
the least round trip among the last ``window`` (a delayed answer, however late, cannot
move it). Drift of the two clocks over the window is small beside that bracket (50 ppm
over 16 s is 0.8 ms).

The round trip for the uplink estimate is the lower quartile over the window
(``RTT_QUANTILE``): a setpoint sent now takes about the typical one-way delay, not the
luckiest one, but an answer that waited in the commander's socket while a control tick
held the event loop measures the tick, not the link, and such waits hit a share of the
answers as large as the share of time the loop is busy; the lower quartile leaves them
out while following the link's own jitter. A clock that jumps (the
vehicle restarted, an emulator re-anchored its clock) shows as answers whose brackets no
longer overlap the estimate's; after ``JUMP_CONFIRM`` of them in a row the window starts
again from them. Requests unanswered for ``timeout`` are forgotten (``lost``).

A vehicle clock that runs at another rate than the commander's (PX4 SITL short of CPU
runs its lockstep clock, and its physics, slower than real time: 0.77x was measured on a
loaded 2-core machine) makes the offset drift: ``offset(t) = offset + drift (t - t_ref)``.
The drift is the slope of a least-squares line through the offsets of the recent answers
that travelled about as fast as the fastest (round trip at most twice the least plus
``DRIFT_RTT_SLACK``), once they
span ``DRIFT_SPAN`` seconds and the line fits them within ``DRIFT_FIT``; otherwise it is 0.
The answers it comes from survive the window's restarts (every answer looks like a jump
until the drift is known), but not a fit that fails (a real jump). ``rate`` = 1 - drift is
the vehicle clock's speed against the commander's.

Nothing here reads a clock: every call takes ``now``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from operator import attrgetter

import numpy as np

TIMESYNC_INTERVAL = 1.0
"""[s] between two TIMESYNC requests to one vehicle."""
TIMESYNC_WINDOW = 16
"""Answers the estimate is taken from (the newest)."""
TIMESYNC_TIMEOUT = 3.0
"""[s] after which an unanswered request is given up (its answer, if it comes, is
ignored)."""
UNANSWERED_AFTER = 3
"""Requests given up with no answer ever before the vehicle counts as not answering."""
RTT_QUANTILE = 25.0
"""[%] quantile of the window's round trips taken as the round trip (``rtt``)."""
JUMP_TOLERANCE = 0.005
"""[s] by which two answers' offset brackets may miss each other before the clock is
taken to have jumped (timestamp rounding, drift)."""
DRIFT_SPAN = 4.0
"""[s] the recent answers must span this much before a drift is estimated."""
DRIFT_FIT = 0.02
"""[s] largest residual of the drift line (larger: the clock jumped, no drift is taken)."""
DRIFT_RTT_SLACK = 0.005
"""[s] answers up to twice the least round trip plus this go into the drift line."""
MAX_DRIFT = 0.5
"""[s/s] a steeper line is a jump, not a clock running at another rate."""
JUMP_CONFIRM = 1
"""Answers in a row off the current estimate that restart the window."""
MAX_PENDING = 16
"""Requests awaiting an answer at most (the oldest are given up first)."""
RTT_HISTORY = 100_000
"""Round trips kept for the run's statistics (a day at one request a second)."""


_by_rtt = attrgetter("rtt")


def ns(t: float) -> int:
    """Commander time [s] as a TIMESYNC timestamp [ns]."""
    return int(round(t * 1e9))


def fit_line(x: Sequence[float], y: Sequence[float]) -> tuple[float, float]:
    """(slope, intercept) of the least-squares line y = intercept + slope x through two
    or more points not all at one x (``np.polyfit(x, y, 1)``), from the sums about the
    means: an offset of 1e9 s does not swamp a drift of 50 ppm. A window is a few points
    and every answer refits it, so this is plain Python, not an array library's call."""
    n = len(x)
    xm, ym = math.fsum(x) / n, math.fsum(y) / n
    sxx = sxy = 0.0
    for xi, yi in zip(x, y, strict=True):
        dx = xi - xm
        sxx += dx * dx
        sxy += dx * (yi - ym)
    slope = sxy / sxx
    return slope, ym - slope * xm


def quantile(values: Iterable[float], q: float) -> float:
    """The ``q`` quantile (0..1) of one or more values, interpolated linearly between the
    two nearest ranks (``np.quantile``'s default method, and its arithmetic)."""
    a = sorted(values)
    h = (len(a) - 1) * q
    lo = math.floor(h)
    hi = min(lo + 1, len(a) - 1)
    g = h - lo
    d = a[hi] - a[lo]
    return a[hi] - d * (1.0 - g) if g >= 0.5 else a[lo] + d * g


@dataclass(frozen=True)
class Exchange:
    """One answered request."""

    t: float
    """Receive time of the answer [s, commander]."""
    rtt: float
    """[s]"""
    offset: float
    """[s] commander time minus vehicle time, assuming equal delays both ways."""

    @property
    def low(self) -> float:
        """Least offset consistent with the exchange (all the delay on the uplink)."""
        return self.offset - self.rtt / 2

    @property
    def high(self) -> float:
        return self.offset + self.rtt / 2


class TimeSync:
    """TIMESYNC requests and answers of one vehicle, and the clock estimate from them."""

    def __init__(self, window: int = TIMESYNC_WINDOW, timeout: float = TIMESYNC_TIMEOUT):
        self.window = window
        self.timeout = timeout
        self.pending: dict[int, float] = {}
        """Requests awaiting an answer: ts1 [ns] -> send time [s]."""
        self.exchanges: deque[Exchange] = deque(maxlen=window)
        self.rtts: deque[float] = deque(maxlen=RTT_HISTORY)
        """Every round trip measured [s] (statistics of the run; not reset by a jump)."""
        self.requests = 0
        self.answers = 0
        """Answers matched to a request of ours."""
        self.unmatched = 0
        """Answers to no request of ours (another ground station's, or given up)."""
        self.lost = 0
        """Requests given up unanswered."""
        self.resets = 0
        """Times the window restarted on a clock jump (or ``reset``)."""
        self._off: list[Exchange] = []
        """Answers in a row inconsistent with the estimate."""
        self.offset = math.nan
        """[s] commander time minus vehicle time of the least-delayed answer (NaN: none)."""
        self.rtt = math.nan
        """[s] round trip: the ``RTT_QUANTILE`` quantile over the window (NaN: no
        answer)."""
        self.best_rtt = math.nan
        """[s] round trip of the answer the offset comes from."""
        self.t_ref = math.nan
        """[s] commander time at which ``offset`` holds (that answer's receive time)."""
        self.drift = 0.0
        """[s/s] rate of change of the offset (0: the clocks run at the same rate)."""
        self.recent: deque[Exchange] = deque(maxlen=window)
        """The newest answers, kept through the window's restarts (for the drift)."""

    @property
    def answered(self) -> bool:
        """Some request was ever answered."""
        return self.answers > 0

    @property
    def silent(self) -> bool:
        """Not answering: ``UNANSWERED_AFTER`` requests given up and none ever answered."""
        return self.answers == 0 and self.lost >= UNANSWERED_AFTER

    def request(self, now: float) -> int:
        """A request to send now: the ``ts1`` [ns] to put in it (``tc1 = 0``)."""
        self.expire(now)
        ts1 = ns(now)
        while ts1 in self.pending:  # two requests in one nanosecond: keep them apart
            ts1 += 1
        if len(self.pending) >= MAX_PENDING:
            self.pending.pop(next(iter(self.pending)))
            self.lost += 1
        self.pending[ts1] = now
        self.requests += 1
        return ts1

    def expire(self, now: float) -> None:
        """Give up the requests older than ``timeout``."""
        for ts1, t0 in list(self.pending.items()):
            if now - t0 > self.timeout:
                del self.pending[ts1]
                self.lost += 1

    def answer(self, tc1: int, ts1: int, now: float) -> Exchange | None:
        """An answer (``tc1`` [ns] the vehicle's clock, ``ts1`` our echoed stamp) received
        ``now``; the exchange it completes, or None if it answers no request of ours."""
        t0 = self.pending.pop(ts1, None)
        if t0 is None or now < t0:
            self.unmatched += 1
            return None
        self.answers += 1
        rtt = now - t0
        ex = Exchange(now, rtt, (t0 + now) / 2 - tc1 * 1e-9)
        self.rtts.append(rtt)
        self.recent.append(ex)
        self._fit_drift()
        if self.exchanges and not self._consistent(ex):
            self._off.append(ex)
            if len(self._off) < JUMP_CONFIRM:
                return ex
            self.exchanges.clear()
            self.exchanges.extend(self._off)
            self.resets += 1
        else:
            self.exchanges.append(ex)
        self._off = []
        self._estimate()
        return ex

    def _consistent(self, ex: Exchange) -> bool:
        """The exchange's offset bracket meets the current best one's, carried to its
        time by the drift."""
        best = min(self.exchanges, key=_by_rtt)
        shift = self.drift * (ex.t - best.t)
        return (ex.low <= best.high + shift + JUMP_TOLERANCE
                and best.low + shift <= ex.high + JUMP_TOLERANCE)

    def _fit_drift(self) -> None:
        """The drift from the recent answers (see the module notes)."""
        least = min(x.rtt for x in self.recent)
        fast = [e for e in self.recent if e.rtt <= 2.0 * least + DRIFT_RTT_SLACK]
        if len(fast) < 4 or fast[-1].t - fast[0].t < DRIFT_SPAN:
            return  # keep the last estimate until there is enough to fit
        x = [e.t - fast[0].t for e in fast]
        o = [e.offset for e in fast]
        slope, icpt = fit_line(x, o)
        resid = max(abs(oi - (icpt + slope * xi)) for xi, oi in zip(x, o, strict=True))
        if resid > DRIFT_FIT + 2.0 * least or abs(slope) > MAX_DRIFT:
            self.drift = 0.0  # not a line: the clock jumped; fit again from here
            self.recent.clear()
            self.recent.append(fast[-1])
        else:
            self.drift = slope

    @property
    def rate(self) -> float:
        """Speed of the vehicle's clock against the commander's (1: the same)."""
        return 1.0 - self.drift

    def offset_at(self, t: float) -> float:
        """[s] commander time minus vehicle time at commander time ``t`` (NaN: none)."""
        return self.offset + self.drift * (t - self.t_ref)

    def _estimate(self) -> None:
        best = min(self.exchanges, key=_by_rtt)
        self.offset, self.best_rtt, self.t_ref = best.offset, best.rtt, best.t
        self.rtt = quantile([e.rtt for e in self.exchanges], RTT_QUANTILE / 100.0)

    def reset(self) -> None:
        """Forget the estimate (the vehicle restarted: its clock began again); requests
        still pending are answered on the new clock, so they are kept."""
        self.exchanges.clear()
        self.recent.clear()
        self._off = []
        self.offset = self.rtt = self.best_rtt = self.t_ref = math.nan
        self.drift = 0.0
        self.resets += 1

    def to_vehicle_time(self, t: float) -> float:
        """Commander time [s] as the vehicle's clock [s] (NaN until answered)."""
        return t - self.offset_at(t)

    def to_commander_time(self, tv: float) -> float:
        """Vehicle time [s] as commander time [s]: the t with t - offset_at(t) = tv."""
        return (tv + self.offset - self.drift * self.t_ref) / (1.0 - self.drift)

    def stats(self) -> dict[str, float | int | bool | None]:
        """Round-trip statistics of the whole run [ms], counts, and the estimate."""
        r = np.asarray(self.rtts, dtype=float) * 1e3
        q = (np.percentile(r, [50, 95]) if r.size else (math.nan, math.nan))
        return {
            "timesync": self.answered, "requests": self.requests, "samples": self.answers,
            "lost": self.lost, "unmatched": self.unmatched, "resets": self.resets,
            "rtt_ms_min": float(r.min()) if r.size else None,
            "rtt_ms_p50": float(q[0]) if r.size else None,
            "rtt_ms_p95": float(q[1]) if r.size else None,
            "rtt_ms_window": None if math.isnan(self.rtt) else self.rtt * 1e3,
            "offset_s": None if math.isnan(self.offset) else self.offset,
            "clock_rate": self.rate,
        }
