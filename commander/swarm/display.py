"""What the operator sees during a run: a live terminal line, JSON lines, or nothing.

Every text names vehicles by their MAVLink system id ("vehicle 3" is system id 3), as the
events, the summary and PX4's own messages do.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any, TextIO


class Display:
    """Status output: a live terminal line, JSON lines, or nothing."""

    def __init__(self, mode: str, stream: TextIO | None = None):
        self.mode = mode
        self.out = stream or sys.stdout
        self._live = mode == "live" and self.out.isatty()
        self._last = -math.inf

    def event(self, t: float, kind: str, text: str, **fields: Any) -> None:
        if self.mode == "json":
            print(json.dumps({"t": round(t, 3), "event": kind, "text": text, **fields},
                             default=str), file=self.out, flush=True)
        elif self.mode == "live":
            if self._live:
                self.out.write("\r\x1b[2K")
            print(f"[{t:7.2f}] {text}", file=self.out, flush=True)

    def status(self, now_wall: float, **s: Any) -> None:
        if now_wall - self._last < 0.5:
            return
        self._last = now_wall
        if self.mode == "json":
            print(json.dumps({"status": s}, default=str), file=self.out, flush=True)
        elif self._live:
            line = (f"{s['phase']:<8} t={s['t']:6.1f}s  in formation {s['healthy']}/{s['n']}  "
                    f"form.err {s['err']:.3f} m  solver {s['ms']:.1f} ms  overruns "
                    f"{s['overruns']}")
            self.out.write("\r\x1b[2K" + line)
            self.out.flush()

    def progress(self, now_wall: float, phase: str, done: int, total: int) -> None:
        if now_wall - self._last < 0.5:
            return
        self._last = now_wall
        if self.mode == "json":
            print(json.dumps({"status": {"phase": phase, "done": done, "total": total}}),
                  file=self.out, flush=True)
        elif self._live:
            bar = "#" * int(20 * done / max(total, 1))
            self.out.write(f"\r\x1b[2K{phase:<9} [{bar:<20}] {done}/{total}")
            self.out.flush()

    def close(self) -> None:
        if self._live:
            self.out.write("\n")
            self.out.flush()
