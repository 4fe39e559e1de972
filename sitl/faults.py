"""Fault injection for the emulator fleet: lossy links, delays, cuts, vehicle failures and
a wandering position estimate.

Faults come from CLI flags or from YAML, the same list a mission's ``simulation.faults``
holds, so a mission can replay the faults it was tested with::

    faults:
      - vehicles: all        # or a list of 0-based vehicle indices, or one index
        loss: 0.05           # share of datagrams dropped, each direction
        latency: 0.02        # one-way delay [s]
        jitter: 0.005        # standard deviation of the delay [s]
        duplicate: 0.01      # share of datagrams delivered twice
      - vehicles: [3]
        cut: [10.0, 15.0]    # link down both ways from t = 10 s to 15 s (simulated time)
      - vehicles: 7
        fail_at: 30.0        # motors stop at t = 30 s: the vehicle falls
      - vehicles: [1, 2]
        false_landing: 20.0  # at t = 20 s the land detector says "landed" in the air: PX4
                             # auto-disarms COM_DISARM_LAND later and the vehicle falls
      - vehicles: 4
        pilot: 25.0          # at t = 25 s a pilot takes over by RC: POSCTL, sticks centred
      - vehicles: 5
        pilot: {at: 25.0, mode: HOLD}   # or a mode: POSCTL (default), HOLD or LAND
      - vehicles: 6
        lose_link: 12.0      # link dead for good both ways from t = 12 s; a pilot's RC is
                             # present, so PX4's offboard-loss failsafe hovers in position
                             # mode indefinitely (instead of the hold-then-land of a cut)
      - vehicles: all
        estimate_error: 0.3  # the vehicle's position estimate wanders off the truth: a
                             # horizontal bias of RMS 0.3 m, correlated over tau = 20 s
      - vehicles: [0, 1]
        estimate_error: {sigma: 0.3, tau: 40.0}   # or with its time constant [s]

All times are simulated seconds since the fleet started. ``false_landing`` fires at T if
the vehicle is then armed in the air, else as soon as it is after T. A pilot who took over
keeps the vehicle: offboard setpoints are ignored and OFFBOARD is refused from then on.
``estimate_error`` (``sitl.estimator``) acts from boot on what the vehicle believes, never
on where it is: it reports and controls on its biased estimate, and says how large the
error is in ESTIMATOR_STATUS ``pos_horiz_accuracy``, as PX4's EKF2 does.

Entries for the same vehicle combine: rates and delays take the larger value, cuts add up,
of two times for the same event (``fail_at``, ``false_landing``, ``pilot``, ``lose_link``)
the earlier wins, of two ``estimate_error`` the larger ``sigma`` (with its ``tau``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml

from .estimator import POSITION_ERROR_TAU

PILOT_MODES = ("POSCTL", "HOLD", "LAND")
"""Modes a pilot's RC can put a vehicle in (``pilot`` faults); the first is the default."""


class FaultSpecError(ValueError):
    """Invalid fault specification; ``problems`` lists every error with its field path."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("invalid faults:\n  " + "\n  ".join(problems))


@dataclass
class VehicleFaults:
    """Everything injected into one vehicle and its link."""

    loss: float = 0.0
    latency: float = 0.0
    jitter: float = 0.0
    duplicate: float = 0.0
    cuts: list[tuple[float, float]] = field(default_factory=list)
    fail_at: float | None = None
    """Motors stop [s]."""
    false_landing_at: float | None = None
    """The land detector reports landed in the air [s] (then PX4 auto-disarms)."""
    pilot_at: float | None = None
    """A pilot takes over by RC [s] ..."""
    pilot_mode: str = PILOT_MODES[0]
    """... into this mode (one of PILOT_MODES)."""
    lose_link_at: float | None = None
    """The link dies for good both ways [s]; the vehicle has a pilot's RC, so it hovers."""
    estimate_error: float = 0.0
    """Horizontal RMS of the position estimate's slowly varying bias [m]; 0 = none."""
    estimate_error_tau: float = POSITION_ERROR_TAU
    """Its time constant [s]."""

    def link_cut(self, t: float) -> bool:
        if self.lose_link_at is not None and t >= self.lose_link_at:
            return True
        return any(t0 <= t < t1 for t0, t1 in self.cuts)

    @property
    def rc_present(self) -> bool:
        """A pilot's RC is in the loop (pilot takeover, or the link-loss-with-RC scenario)."""
        return self.pilot_at is not None or self.lose_link_at is not None

    def merge(self, other: VehicleFaults) -> VehicleFaults:
        """Add ``other``'s faults to these: rates and delays take the larger value, cuts
        add up, of two times for the same event the earlier wins, of two estimate errors
        the larger sigma (with its tau). Returns self."""
        self.loss = max(self.loss, other.loss)
        self.duplicate = max(self.duplicate, other.duplicate)
        self.latency = max(self.latency, other.latency)
        self.jitter = max(self.jitter, other.jitter)
        self.cuts.extend(other.cuts)
        self.fail_at = _earlier(self.fail_at, other.fail_at)
        self.false_landing_at = _earlier(self.false_landing_at, other.false_landing_at)
        self.lose_link_at = _earlier(self.lose_link_at, other.lose_link_at)
        if other.estimate_error > self.estimate_error:
            self.estimate_error = other.estimate_error
            self.estimate_error_tau = other.estimate_error_tau
        if other.pilot_at is not None and (self.pilot_at is None
                                           or other.pilot_at < self.pilot_at):
            self.pilot_at, self.pilot_mode = other.pilot_at, other.pilot_mode
        return self

    @property
    def any_link_fault(self) -> bool:
        return bool(self.loss or self.latency or self.jitter or self.duplicate or self.cuts
                    or self.lose_link_at is not None)


def _earlier(a: float | None, b: float | None) -> float | None:
    if a is None:
        return b
    return a if b is None else min(a, b)


_KEYS = {"vehicles", "loss", "latency", "jitter", "duplicate", "cut", "fail_at",
         "false_landing", "pilot", "lose_link", "estimate_error"}


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def parse_faults(data: Any, n_vehicles: int, path: str = "faults") -> list[VehicleFaults]:
    """Validate a fault list (or ``{"faults": [...]}``) -> one VehicleFaults per vehicle."""
    if isinstance(data, dict) and set(data) == {"faults"}:
        data = data["faults"]
    out = [VehicleFaults() for _ in range(n_vehicles)]
    if data is None:
        return out
    problems: list[str] = []
    if not isinstance(data, list):
        raise FaultSpecError([f"{path}: must be a list of fault entries (got {data!r})"])
    for k, entry in enumerate(data):
        where = f"{path}[{k}]"
        if not isinstance(entry, dict):
            problems.append(f"{where}: must be a mapping (got {entry!r})")
            continue
        for key in sorted(set(entry) - _KEYS):
            problems.append(f"{where}.{key}: unknown key (got {entry[key]!r})")
        targets = _targets(entry.get("vehicles", "all"), n_vehicles, f"{where}.vehicles", problems)
        spec = VehicleFaults()
        for key in ("loss", "duplicate"):
            if key in entry:
                v = entry[key]
                if not _number(v) or not 0.0 <= v <= 1.0:
                    problems.append(f"{where}.{key}: must be a number in [0, 1] (got {v!r})")
                else:
                    setattr(spec, key, float(v))
        for key in ("latency", "jitter"):
            if key in entry:
                v = entry[key]
                if not _number(v) or v < 0:
                    problems.append(f"{where}.{key}: must be a number >= 0 [s] (got {v!r})")
                else:
                    setattr(spec, key, float(v))
        if "cut" in entry:
            v = entry["cut"]
            if (not isinstance(v, list) or len(v) != 2 or not all(map(_number, v))
                    or v[0] < 0 or v[1] <= v[0]):
                problems.append(f"{where}.cut: must be [t_start, t_end] with 0 <= t_start < "
                                f"t_end (got {v!r})")
            else:
                spec.cuts.append((float(v[0]), float(v[1])))
        for key, attr in (("fail_at", "fail_at"), ("false_landing", "false_landing_at"),
                          ("lose_link", "lose_link_at")):
            if key in entry:
                t = _time(entry[key], f"{where}.{key}", problems)
                if t is not None:
                    setattr(spec, attr, t)
        if "pilot" in entry:
            _pilot(entry["pilot"], f"{where}.pilot", spec, problems)
        if "estimate_error" in entry:
            _estimate_error(entry["estimate_error"], f"{where}.estimate_error", spec, problems)
        for i in targets:
            out[i].merge(spec)
    if problems:
        raise FaultSpecError(problems)
    return out


def _time(v: Any, where: str, problems: list[str]) -> float | None:
    if not _number(v) or not v >= 0 or not math.isfinite(v):
        problems.append(f"{where}: must be a time >= 0 [s] (got {v!r})")
        return None
    return float(v)


def _pilot(v: Any, where: str, spec: VehicleFaults, problems: list[str]) -> None:
    """``pilot: T`` or ``pilot: {at: T, mode: MODE}``."""
    if isinstance(v, dict):
        for key in sorted(set(v) - {"at", "mode"}):
            problems.append(f"{where}.{key}: unknown key (got {v[key]!r})")
        if "at" not in v:
            problems.append(f"{where}.at: missing (the time [s] the pilot takes over)")
            t = None
        else:
            t = _time(v["at"], f"{where}.at", problems)
        mode = v.get("mode", PILOT_MODES[0])
        if mode not in PILOT_MODES:
            problems.append(f"{where}.mode: must be one of {', '.join(PILOT_MODES)} "
                            f"(got {mode!r})")
            return
    else:
        t, mode = _time(v, where, problems), PILOT_MODES[0]
    if t is not None:
        spec.pilot_at, spec.pilot_mode = t, mode


def _finite(v: Any) -> bool:
    return _number(v) and math.isfinite(v)


def _estimate_error(v: Any, where: str, spec: VehicleFaults, problems: list[str]) -> None:
    """``estimate_error: SIGMA`` or ``estimate_error: {sigma: SIGMA, tau: TAU}``."""
    tau = POSITION_ERROR_TAU
    if isinstance(v, dict):
        for key in sorted(set(v) - {"sigma", "tau"}):
            problems.append(f"{where}.{key}: unknown key (got {v[key]!r})")
        ok = True
        if "sigma" not in v:
            problems.append(f"{where}.sigma: missing (the horizontal RMS error [m])")
            ok = False
        elif not _finite(v["sigma"]) or v["sigma"] < 0:
            problems.append(f"{where}.sigma: must be a number >= 0 [m] (got {v['sigma']!r})")
            ok = False
        if "tau" in v:
            if not _finite(v["tau"]) or v["tau"] <= 0:
                problems.append(f"{where}.tau: must be a number > 0 [s] (got {v['tau']!r})")
                ok = False
            else:
                tau = float(v["tau"])
        if not ok:
            return
        sigma = float(v["sigma"])
    elif _finite(v) and v >= 0:
        sigma = float(v)
    else:
        problems.append(f"{where}: must be a number >= 0 [m] or {{sigma: M, tau: S}} "
                        f"(got {v!r})")
        return
    spec.estimate_error, spec.estimate_error_tau = sigma, tau


def _targets(v: Any, n: int, where: str, problems: list[str]) -> list[int]:
    if v == "all":
        return list(range(n))
    items = [v] if isinstance(v, int) and not isinstance(v, bool) else v
    if not isinstance(items, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) for i in items
    ):
        problems.append(f"{where}: must be 'all', an index or a list of indices (got {v!r})")
        return []
    bad = [i for i in items if not 0 <= i < n]
    if bad:
        problems.append(f"{where}: vehicle index out of range 0..{n - 1} (got {bad!r})")
        return [i for i in items if 0 <= i < n]
    return list(items)


def load_faults(path: str, n_vehicles: int) -> list[VehicleFaults]:
    """Read a YAML fault file."""
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise FaultSpecError([f"{path}: not valid YAML: {e}"]) from e
    except OSError as e:
        raise FaultSpecError([f"{path}: cannot read: {e.strerror}"]) from e
    return parse_faults(data, n_vehicles, path=f"{path}: faults")


def _vehicle_list(token: str, n: int, flag: str) -> Sequence[int] | str:
    if token == "all":
        return "all"
    try:
        return [int(x) for x in token.split(",")]
    except ValueError as e:
        raise FaultSpecError([f"{flag}: vehicle must be 'all' or indices (got {token!r})"]) from e


def faults_from_flags(
    n_vehicles: int,
    *,
    loss: float = 0.0,
    latency: float = 0.0,
    jitter: float = 0.0,
    duplicate: float = 0.0,
    cuts: Iterable[str] = (),
    failures: Iterable[str] = (),
    false_landings: Iterable[str] = (),
    pilots: Iterable[str] = (),
    lose_links: Iterable[str] = (),
    estimate_errors: Iterable[str] = (),
) -> list[dict[str, Any]]:
    """CLI flags -> fault entries (``--cut VEH:T1:T2``, ``--fail VEH:T``,
    ``--false-landing VEH:T``, ``--pilot VEH:T[:MODE]``, ``--lose-link VEH:T``,
    ``--estimate-error VEH:SIGMA[:TAU]``); values are checked by ``parse_faults``."""
    entries: list[dict[str, Any]] = []
    link = {k: v for k, v in
            (("loss", loss), ("latency", latency), ("jitter", jitter), ("duplicate", duplicate))
            if v}
    if link:
        entries.append({"vehicles": "all", **link})
    for c in cuts:
        parts = c.split(":")
        if len(parts) != 3:
            raise FaultSpecError([f"--cut: expected VEHICLES:T_START:T_END (got {c!r})"])
        try:
            t0, t1 = float(parts[1]), float(parts[2])
        except ValueError as e:
            raise FaultSpecError([f"--cut: times must be numbers (got {c!r})"]) from e
        entries.append({"vehicles": _vehicle_list(parts[0], n_vehicles, "--cut"),
                        "cut": [t0, t1]})
    for flag, key, items in (("--fail", "fail_at", failures),
                             ("--false-landing", "false_landing", false_landings),
                             ("--lose-link", "lose_link", lose_links)):
        for item in items:
            veh, t = _veh_time(item, flag, n_vehicles)
            entries.append({"vehicles": veh, key: t})
    for item in pilots:
        parts = item.split(":")
        if len(parts) == 3:
            veh, t = _veh_time(":".join(parts[:2]), "--pilot", n_vehicles)
            mode = parts[2].upper()
            if mode not in PILOT_MODES:
                raise FaultSpecError([f"--pilot: MODE must be one of {', '.join(PILOT_MODES)} "
                                      f"(got {parts[2]!r} in {item!r})"])
            entries.append({"vehicles": veh, "pilot": {"at": t, "mode": mode}})
        elif len(parts) == 2:
            veh, t = _veh_time(item, "--pilot", n_vehicles)
            entries.append({"vehicles": veh, "pilot": t})
        else:
            raise FaultSpecError([f"--pilot: expected VEHICLES:TIME[:MODE] (got {item!r})"])
    for item in estimate_errors:
        parts = item.split(":")
        if len(parts) not in (2, 3):
            raise FaultSpecError([f"--estimate-error: expected VEHICLES:SIGMA[:TAU] "
                                  f"(got {item!r})"])
        try:
            numbers = [float(x) for x in parts[1:]]
        except ValueError as e:
            raise FaultSpecError([f"--estimate-error: SIGMA and TAU must be numbers "
                                  f"(got {item!r})"]) from e
        spec = dict(zip(("sigma", "tau"), numbers, strict=False))
        entries.append({"vehicles": _vehicle_list(parts[0], n_vehicles, "--estimate-error"),
                        "estimate_error": spec})
    return entries


def _veh_time(item: str, flag: str, n: int) -> tuple[Sequence[int] | str, float]:
    parts = item.split(":")
    if len(parts) != 2:
        raise FaultSpecError([f"{flag}: expected VEHICLES:TIME (got {item!r})"])
    try:
        t = float(parts[1])
    except ValueError as e:
        raise FaultSpecError([f"{flag}: time must be a number (got {item!r})"]) from e
    return _vehicle_list(parts[0], n, flag), t
