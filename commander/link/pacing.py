"""How many requests a ground station has in flight at once, and how long it waits for
their answers: the fleet's command window (sans-IO, no clock of its own).

A request is something a vehicle answers: a COMMAND_LONG (answered by COMMAND_ACK) or a
PARAM_REQUEST_READ (answered by PARAM_VALUE). Sent all at once, a thousand vehicles'
connect requests (streams, home, parameters: about 16 each) are 16,000 datagrams in a
second into whatever carries them, and on a busy emulator host they were answered seconds
late; each request then timed out, was sent again (another datagram in the backlog, and
another answer to read), and every arm command ran out of tries although the vehicles
were only slow. The same happens wherever the vehicles' side takes in less than the ground
sends: a shared telemetry radio, a saturated companion router, a busy autopilot.

So requests wait their turn at the station (``Pacer.waiting``, in the order asked, the
commands before the parameter reads) and go out while fewer than ``window`` are
unanswered, as TCP paces a connection:

- the window starts at ``INITIAL_WINDOW``, grows by one per answer while below
  ``threshold`` (doubling per round trip: 32 to 1,024 in five round trips) and by
  1/window per answer above it, while requests are waiting for it (a window nobody fills
  is not grown);
- a request that goes unanswered past its deadline (a retry or a give-up) halves the
  window, once per round of sends (a burst of timeouts from one window cuts it once);
- the first wait for an answer is ``rto``: the smoothed round trip plus four times its
  deviation (Jacobson/Karels, round trips measured on requests answered on their first
  try only, Karn's rule), never less than the request's own timeout and at most
  ``RTO_MAX``. Each cut doubles it until a round trip is measured again (``backoff``),
  and each vehicle's link doubles it for its own next requests after each it left
  unanswered (``VehicleLink.backoff``): on a link slower than the first wait every
  request would otherwise be retried before its answer comes, and a retried request's
  answer is no measure (TCP's backed-off timer, RFC 6298 5.5, 5.7);
- a loss cuts the window (and backs its waits off) only if its vehicle was heard after
  the request went out (it is alive, its answer did not come): a vehicle that went
  silent is not congestion, and slows only itself.

On a link that answers in milliseconds nothing changes (the 0.5 s floor); on a slow one a
request is not declared lost while its answer is merely late.

The links keep their own retries and give-ups (``VehicleLink``); a retry replaces its
request in flight and takes no new place in the window. What brings a vehicle down or
holds it (LAND, RTL, a mode change, a disarm) never waits: it goes out at once, ahead of
whatever the window holds back.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Protocol

INITIAL_WINDOW = 32
"""Requests in flight when nothing is known of the link yet."""
MIN_WINDOW = 4
"""The window is never cut below this."""
MAX_WINDOW = 4096
"""The window never grows beyond this."""
RTO_MAX = 10.0
"""[s] longest first wait for an answer, however slow the round trips measured."""
RTT_GAIN = 0.125
"""Weight of a new round trip in the smoothed one (TCP's 1/8)."""
RTTVAR_GAIN = 0.25
"""Weight of a new deviation in the smoothed deviation (TCP's 1/4)."""


class Request(Protocol):
    """What the pacer needs of a request (``PendingCommand``, ``ParamRead``)."""

    done: bool
    slot: bool
    """Holds a place in the window (sent and not answered, not timed out)."""
    attempts: int
    t_last: float
    """[s] when it was last sent."""


class Starter(Protocol):
    def _start(self, req: Any, now: float) -> None: ...


class Pacer:
    """The window of requests in flight across one station's vehicles."""

    def __init__(self, window: int = INITIAL_WINDOW, min_window: int = MIN_WINDOW,
                 max_window: int = MAX_WINDOW):
        self.window = float(window)
        self.min_window = min_window
        self.max_window = max_window
        self.threshold = math.inf
        """Slow start below, one per round trip above (TCP's ssthresh)."""
        self.in_flight = 0
        self.waiting: deque[tuple[Starter, Request]] = deque()
        """Commands asked for and not sent yet, oldest first, with their links."""
        self.waiting_low: deque[tuple[Starter, Request]] = deque()
        """Requests that go after every waiting command (parameter reads): a thousand
        vehicles' parameters must not hold back the commands the phases wait for."""
        self.released: list[Any] = []
        """Links a waiting request was sent on since the last ``take_released``: their
        output is due now (the driver sends it after an answer, ``Transport._settle``)."""
        self.srtt: float | None = None
        """[s] smoothed round trip of first-try answers; None before the first."""
        self.rttvar = 0.0
        self.backoff = 1.0
        """Factor on the first wait, doubled by each cut and back to 1 with the next round
        trip measured: when every request's answer comes after its first wait, every one
        is retried, a retried request's answer is no measure (Karn), and without this the
        wait would never grow (TCP's backed-off timer, RFC 6298 5.5, 5.7). Seen at 1,000
        vehicles on a saturated emulator host: 89 cuts, no round trip measured, the window
        at its minimum and 9,996 requests waiting at arm_timeout."""
        self._t_cut = -math.inf
        # What the run reports (``stats``).
        self.sent = 0
        self.queued = 0
        self.cuts = 0
        self.max_in_flight = 0
        self.max_waiting = 0
        self.max_rtt = 0.0
        self.min_seen_window = float(window)

    # --- sending --------------------------------------------------------------------

    def take(self, link: Starter, req: Request, urgent: bool = False,
             low: bool = False) -> bool:
        """A place in the window for ``req`` now (True: the caller sends it), else it waits
        its turn and the pacer sends it (``link._start``) when a place frees. ``urgent``
        (landing, holding, disarming): sent now whatever the window, ahead of every
        request waiting; it still counts as in flight. ``low`` (a parameter read): after
        every command waiting."""
        ahead = self.waiting or (low and self.waiting_low)
        if urgent or (not ahead and self.in_flight < self.window):
            self._hold(req)
            return True
        (self.waiting_low if low else self.waiting).append((link, req))
        self.queued += 1
        held = len(self.waiting) + len(self.waiting_low)
        if held > self.max_waiting:
            self.max_waiting = held
        return False

    def holding(self, low: bool = True) -> bool:
        """Requests wait for the window: commands, or (``low``) any request."""
        return bool(self.waiting) or (low and bool(self.waiting_low))

    def _hold(self, req: Request) -> None:
        req.slot = True
        self.in_flight += 1
        self.sent += 1
        if self.in_flight > self.max_in_flight:
            self.max_in_flight = self.in_flight

    def _dispatch(self, now: float) -> None:
        for waiting in (self.waiting, self.waiting_low):
            while waiting and self.in_flight < self.window:
                link, req = waiting.popleft()
                if req.done:
                    continue  # superseded or failed while it waited
                self._hold(req)
                link._start(req, now)
                self.released.append(link)

    def take_released(self) -> list[Any]:
        out, self.released = self.released, []
        return out

    # --- answers and losses -----------------------------------------------------------

    def finish(self, req: Request, now: float, answered: bool) -> None:
        """``req`` needs its place no more: answered (a round-trip sample if on its first
        try, and the window grows), or given up, superseded, failed. Waiting requests take
        the places freed."""
        if not req.slot:
            return
        req.slot = False
        full = bool(self.waiting) or self.in_flight >= self.window - 1.0
        self.in_flight -= 1
        if answered:
            if req.attempts == 1:
                self._sample(now - req.t_last)
            if full:
                grow = 1.0 if self.window < self.threshold else 1.0 / self.window
                self.window = min(float(self.max_window), self.window + grow)
        self._dispatch(now)

    def lost(self, req: Request, now: float) -> None:
        """``req``'s deadline passed without an answer (it is retried or given up): the
        window is halved, unless it was already cut after ``req`` was sent."""
        if req.t_last < self._t_cut:
            return
        self._t_cut = now
        self.cuts += 1
        self.backoff = min(self.backoff * 2.0, 64.0)
        self.threshold = max(float(self.min_window), min(self.window, self.in_flight) / 2.0)
        self.window = max(float(self.min_window), min(self.window, self.threshold))
        self.min_seen_window = min(self.min_seen_window, self.window)

    def _sample(self, rtt: float) -> None:
        if not math.isfinite(rtt) or rtt < 0.0:
            return
        self.max_rtt = max(self.max_rtt, rtt)
        self.backoff = 1.0
        if self.srtt is None:
            self.srtt, self.rttvar = rtt, rtt / 2.0
            return
        self.rttvar += RTTVAR_GAIN * (abs(self.srtt - rtt) - self.rttvar)
        self.srtt += RTT_GAIN * (rtt - self.srtt)

    def rto(self, floor: float) -> float:
        """[s] the first wait for an answer: ``floor`` (the request's own timeout) until a
        round trip is measured, then the smoothed round trip plus four deviations, not
        below ``floor``; times ``backoff``; at most ``RTO_MAX`` (or ``floor``, if that is
        longer)."""
        base = floor if self.srtt is None else max(floor, self.srtt + 4.0 * self.rttvar)
        return max(floor, min(RTO_MAX, base * self.backoff))

    def stats(self) -> dict:
        return {"window": round(self.window, 1), "backoff": self.backoff,
                "smallest_window": round(self.min_seen_window, 1),
                "cuts": self.cuts, "sent": self.sent, "waited": self.queued,
                "max_in_flight": self.max_in_flight, "max_waiting": self.max_waiting,
                "rtt_ms": None if self.srtt is None else round(self.srtt * 1e3, 1),
                "max_rtt_ms": round(self.max_rtt * 1e3, 1)}
