"""``swarm bench faults``: fault campaigns flown in-process.

Every selected mission (``paper_20``, ``narrow_passage``, the ``random_obstacles`` family
of ``paper_20`` with its own pillar layout per seed, or a YAML path) is flown under every
selected fault profile with the same seeds, by :func:`commander.sim.simulate` through the
bench's runner (:func:`commander.bench.runner.run_map`: serial, a local Dask cluster or
the one at ``--scheduler``; where a run flies changes no number). The conditions are the
bench's common ones (:data:`COMMON`, :data:`BUDGET`) with the profile's on top, then the
command line's ``--iterations`` / ``--time-limit``.

Profiles. A profile is a name, a description and conditions: overrides of mission
sections (``simulation``, ``safety``, ``controller``, ``avoidance``, ``game``), merged
into the mission key by key (a nested mapping such as ``simulation.wind`` is merged too,
a list such as ``simulation.dropouts`` replaces the mission's). A profile file is YAML::

    default: [defaults, loss20]          # optional: flown without --profiles
    profiles:
      - name: loss20
        description: 20 % of the setpoints lost, 20 ms one way, sigma 5 cm
        conditions:
          simulation: {delay: 0.02, packet_loss: 0.2, pos_noise: 0.05}

A profile may set any field of those sections, ``simulation.estimate_error`` and
``estimate_error_tau`` included. The built-in profiles beyond the default set are flown
by name, e.g. ``swarm bench faults --profiles estimate_error`` (the position estimates
off the truth by a slowly varying bias, as PX4's EKF2 on SITL; add ``--profile-file``
with a profile whose conditions set ``controller: {estimator_accuracy: false}`` to fly it
with the margins ignoring the reported accuracy), or all of them with ``--profiles all``.

Its profiles are added to the built-in ones (:data:`BUILTIN_PROFILES`, also written as
``benchmarks/faults/profiles.yaml``; a file profile of the same name replaces the
built-in one). Conditions are checked by applying them to each mission flown
(``Mission.with_overrides``), so a bad value is named by its path in the file and its
field in the mission, e.g. ``profiles[1] (loss20).conditions.simulation.packet_loss: must
be < 1 (got 1.5)``; every problem is collected into one :class:`ProfileError`.

What a run reports (one row of ``runs`` in the JSON), from ``SimRun.metrics`` and the
record's last sample (true states):

* ``pair_contacts``: distinct vehicle-pair contact events (separation < 2 x radius, every
  vehicle physically present, in the formation or not; ``metrics.collisions``);
* ``obstacle_contacts``: distinct vehicle-obstacle contact events
  (``metrics.obstacle_collisions``);
* ``min_separation_m``, ``min_obstacle_clearance_m`` (surface to surface; None without
  obstacles), ``mean_formation_error_m`` (mean over the run of the mean slot error of the
  vehicles in the formation), ``completed`` (the arrival rule ended the run);
* ``vehicles_lost``: vehicles no longer in the formation at the end (dropped out, link
  cut, false landing); ``out_of_formation``: vehicles still in the formation but more
  than :data:`OUT_OF_FORMATION_M` (0.3 m) from their slot at the end;
* ``degraded``: the run completed, and ``vehicles_lost`` or ``out_of_formation`` is not 0.
  A run that did not complete is not degraded, it failed.

The exit status of ``swarm bench faults`` is 1 if any run had a contact (pair or
obstacle), 0 otherwise, 2 for bad input (an unknown profile, a malformed profile file or
mission), before anything flies.

Resuming. A full campaign is thousands of runs, so each finished run is appended to a
journal, ``OUT/faults.partial.jsonl``, as it arrives. A campaign stopped half-way (Ctrl-C,
a lost worker, a reboot) and started again with the same ``--out`` flies only the runs
the journal does not hold. A journal entry is reused only by the same job (mission data,
profile, seed, solver) flown by the same code (:func:`commander.bench.runner.code_digest`:
every source file of ``commander`` and ``sitl`` and the numerical libraries' versions);
a journal of other code is set aside and everything flies again. ``--fresh`` ignores the
journal. It is removed once ``faults.json`` is written.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from commander.mission import MissionError, Simulation

from .conditions import BUDGET, COMMON, DEFAULT_OUT, DOWNWASH, MISSIONS, ROOT, SCENARIOS, SEED_BASE
from .report import jsonable, write_json
from .runner import code_digest, machine_info, run_map
from .scenarios import apply_common, mission_path, random_obstacle_mission, scenario_name

if TYPE_CHECKING:
    from commander.mission import Mission

FAULT_SEEDS = 200
"""Seeds per (mission, profile) of the full campaign."""

OUT_OF_FORMATION_M = 0.3
"""A vehicle in the formation farther than this from its slot at the end is out of it [m]
(the widest threshold of the threshold accuracy, ``commander.metrics.THRESHOLDS_M``)."""

GUST_SIGMA = 0.5
"""Gust strength of the ``gusts`` profile [m/s] (``simulation.wind.gust_sigma``)."""

ESTIMATE_ERROR = 0.3
"""Horizontal RMS of the position-estimate bias of the ``estimate_error`` profile [m]
(``simulation.estimate_error``; PX4 SITL's EKF2 reported about 0.29 m)."""

ESTIMATE_ERROR_TAU: float = Simulation.model_fields["estimate_error_tau"].default
"""Its time constant [s]: the mission's default (``simulation.estimate_error_tau``)."""

PX4_SIH_DRAG = 1.0
"""Linear drag of PX4's SIH quadrotor [1/s] (SIH_KDV / SIH_MASS), for the ``px4_loop``
profiles."""

PX4_SIH_VEHICLE = {"velocity_loop": "px4", "drag": PX4_SIH_DRAG}
"""``simulation.vehicle`` of the ``px4_loop`` profiles: PX4's velocity PID with its
default gains (``sitl.physics``)."""

JOURNAL = "faults.partial.jsonl"
"""The journal of an unfinished campaign, in its output directory."""

PROFILE_FILE = ROOT / "benchmarks" / "faults" / "profiles.yaml"
"""The built-in profiles as a file (a template for one's own)."""

CONDITION_SECTIONS = ("simulation", "safety", "controller", "avoidance", "game")
"""Mission sections a profile may change."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def _sim(delay: float, loss: float, noise: float, **more: Any) -> dict:
    return {"simulation": {"delay": delay, "packet_loss": loss, "pos_noise": noise, **more}}


BUILTIN_PROFILES: dict[str, dict[str, Any]] = {
    "defaults": {"description": "the common bench conditions: 20 ms one way, no loss, σ 5 cm",
                 "conditions": _sim(0.02, 0.0, 0.05)},
    "loss20": {"description": "20 % of the setpoints lost, 20 ms one way, σ 5 cm",
               "conditions": _sim(0.02, 0.2, 0.05)},
    "delay100": {"description": "100 ms one way, no loss, σ 5 cm",
                 "conditions": _sim(0.1, 0.0, 0.05)},
    "noise10": {"description": "position noise σ 10 cm, 20 ms one way, no loss",
                "conditions": _sim(0.02, 0.0, 0.1)},
    "loss20_delay100_noise10": {"description": "20 % loss, 100 ms one way, σ 10 cm",
                                "conditions": _sim(0.1, 0.2, 0.1)},
    "delay150_loss30": {"description": "150 ms one way, 30 % loss, σ 5 cm",
                        "conditions": _sim(0.15, 0.3, 0.05)},
    "gusts": {"description": f"wind gusts σ {GUST_SIGMA:g} m/s, 20 ms one way, σ 5 cm",
              "conditions": _sim(0.02, 0.0, 0.05, wind={"gust_sigma": GUST_SIGMA})},
    "downwash": {"description": "the downwash model of Table 3 (radius 0.3 m, depth 1.5 m, "
                                "2 m/s² at the rotor), 20 ms one way, σ 5 cm",
                 "conditions": _sim(0.02, 0.0, 0.05, downwash=dict(DOWNWASH))},
    "dropouts": {"description": "vehicle 1 leaves the formation at 10 s and vehicle 3 at "
                                "20 s (each lands in place), 20 ms one way, σ 5 cm",
                 "conditions": _sim(0.02, 0.0, 0.05, dropouts=[{"vehicle": 1, "time": 10.0},
                                                             {"vehicle": 3, "time": 20.0}])},
    "false_landing": {"description": "the land detector of vehicle 2 reports landed in the "
                                     "air at 12 s; PX4 disarms 2 s later and it falls",
                      "conditions": _sim(0.02, 0.0, 0.05,
                                         false_landings=[{"vehicle": 2, "time": 12.0}])},
    "link_cut": {"description": "the link of vehicle 2 is down both ways from 12 s to "
                                "22 s (offboard loss, hold, then land)",
                 "conditions": _sim(0.02, 0.0, 0.05,
                                    link_cuts=[{"vehicle": 2, "start": 12.0, "end": 22.0}])},
    "station_lag": {"description": "a busy ground station: each tick's setpoints leave "
                                   "50-200 ms after its samples were read, 20 ms one way, "
                                   "σ 5 cm",
                    "conditions": _sim(0.02, 0.0, 0.05, station_lag=[0.05, 0.2])},
    "estimate_error": {"description": f"PX4 SITL's EKF2: position estimates "
                                      f"{ESTIMATE_ERROR:g} m (RMS) off the truth, wandering "
                                      f"over {ESTIMATE_ERROR_TAU:g} s, and reported; 20 ms "
                                      "one way, σ 5 cm",
                       "conditions": _sim(0.02, 0.0, 0.05, estimate_error=ESTIMATE_ERROR,
                                          estimate_error_tau=ESTIMATE_ERROR_TAU)},
    "px4_loop": {"description": "the vehicles fly PX4's velocity PID against SIH's drag "
                                f"({PX4_SIH_DRAG:g} /s, not cancelled) instead of the "
                                "idealised lag; 20 ms one way, σ 5 cm",
                 "conditions": _sim(0.02, 0.0, 0.05, vehicle=dict(PX4_SIH_VEHICLE))},
    "px4_loop_delay150_loss30": {"description": "the px4_loop vehicles on the worst link: "
                                                "150 ms one way, 30 % loss, σ 5 cm",
                                 "conditions": _sim(0.15, 0.3, 0.05,
                                                    vehicle=dict(PX4_SIH_VEHICLE))},
}
"""The built-in profiles (name -> description and conditions)."""

DEFAULT_PROFILES = ("defaults", "loss20", "delay100", "noise10", "loss20_delay100_noise10",
                    "delay150_loss30")
"""Flown without ``--profiles``; the others are chosen by name (or ``--profiles all``)."""


class ProfileError(MissionError):
    """Profiles that cannot be flown; ``problems`` lists every reason with its field path
    (reported like a mission's problems)."""

    def __init__(self, problems: list[str], source: str = "<profiles>"):
        super().__init__(problems, source)


@dataclass(frozen=True)
class FaultProfile:
    """One set of fault conditions."""

    name: str
    description: str = ""
    conditions: dict = field(default_factory=dict)
    """Section name -> overrides of that mission section."""
    where: str = ""
    """Where it was written (``FILE: profiles[2]``), for messages."""

    def as_dict(self) -> dict:
        return {"name": self.name, "description": self.description,
                "conditions": copy.deepcopy(self.conditions)}


@dataclass(frozen=True)
class ProfileSet:
    """Profiles by name, and the names flown when none are chosen."""

    profiles: dict[str, FaultProfile]
    default: tuple[str, ...]

    def select(self, names: Sequence[str] | None) -> list[FaultProfile]:
        """The profiles ``names`` (``["all"]``: every one; None: the default set)."""
        if not names:
            names = self.default
        elif list(names) == ["all"]:
            names = tuple(self.profiles)
        unknown = [n for n in names if n not in self.profiles]
        if unknown:
            raise ProfileError([f"--profiles: unknown profile {n!r} (choose from "
                                f"{', '.join(self.profiles)} or all)" for n in unknown],
                               "swarm bench faults")
        seen: dict[str, FaultProfile] = {}
        for n in names:
            seen.setdefault(n, self.profiles[n])
        return list(seen.values())

    def to_dict(self) -> dict:
        return {"default": list(self.default),
                "profiles": [p.as_dict() for p in self.profiles.values()]}

    def merged(self, other: ProfileSet, default: tuple[str, ...] | None = None) -> ProfileSet:
        """These profiles with ``other``'s added (same name: ``other``'s)."""
        return ProfileSet({**self.profiles, **other.profiles},
                          self.default if default is None else default)


def _fmt(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def parse_profiles(data: Any, source: str = "<profiles>",
                   known: Iterable[str] = ()) -> ProfileSet:
    """Validate the structure of profile data (a mapping with ``profiles`` and optionally
    ``default``, or a bare list of profiles) into a :class:`ProfileSet`.

    Field values are checked against the missions later (:func:`apply_profile`); here:
    unknown keys, types, names (non-empty, unique, letters, digits and ``_.+-``), the
    sections of ``conditions`` and that ``default`` names profiles (of this data or
    ``known``). Raises :class:`ProfileError` with every problem.
    """
    problems: list[str] = []
    default: list[str] | None = None
    if isinstance(data, list):
        entries = data
    elif isinstance(data, dict):
        for key in sorted(set(data) - {"profiles", "default"}, key=str):
            problems.append(f"{key}: unknown field (got {_fmt(data[key])})")
        entries = data.get("profiles")
        if "profiles" not in data:
            problems.append("profiles: required field missing")
            entries = []
        elif not isinstance(entries, list):
            problems.append(f"profiles: must be a list of profiles (got {_fmt(entries)})")
            entries = []
        if "default" in data:
            d = data["default"]
            if not isinstance(d, list) or not all(isinstance(x, str) for x in d):
                problems.append(f"default: must be a list of profile names (got {_fmt(d)})")
            else:
                default = d
    else:
        raise ProfileError([f"<profiles>: must be a mapping with a list under profiles "
                            f"(got {_fmt(data)})"], source)
    out: dict[str, FaultProfile] = {}
    for k, entry in enumerate(entries):
        where = f"profiles[{k}]"
        if not isinstance(entry, dict):
            problems.append(f"{where}: must be a mapping (got {_fmt(entry)})")
            continue
        name = entry.get("name")
        if isinstance(name, str) and name:
            where = f"profiles[{k}] ({name})"
        for key in sorted(set(entry) - {"name", "description", "conditions"}, key=str):
            problems.append(f"{where}.{key}: unknown field (got {_fmt(entry[key])})")
        ok = True
        if "name" not in entry:
            problems.append(f"{where}.name: required field missing")
            ok = False
        elif not isinstance(name, str) or not _NAME.match(name):
            problems.append(f"{where}.name: must be a name of letters, digits and _.+- "
                            f"(got {_fmt(name)})")
            ok = False
        elif name == "all" or name in out:
            problems.append(f"{where}.name: {'reserved' if name == 'all' else 'duplicate'} "
                            f"profile name (got {name!r})")
            ok = False
        desc = entry.get("description", "")
        if not isinstance(desc, str):
            problems.append(f"{where}.description: must be a string (got {_fmt(desc)})")
            ok = False
        cond = entry.get("conditions", {})
        if cond is None:
            cond = {}
        if not isinstance(cond, dict):
            problems.append(f"{where}.conditions: must be a mapping of mission sections "
                            f"(got {_fmt(cond)})")
            ok = False
        else:
            for sec, value in cond.items():
                if sec not in CONDITION_SECTIONS:
                    problems.append(f"{where}.conditions.{sec}: unknown field (choose from "
                                    f"{', '.join(CONDITION_SECTIONS)}) (got {_fmt(value)})")
                    ok = False
                elif not isinstance(value, dict):
                    problems.append(f"{where}.conditions.{sec}: must be a mapping "
                                    f"(got {_fmt(value)})")
                    ok = False
        if ok:
            out[name] = FaultProfile(name, desc, copy.deepcopy(cond), f"{source}: {where}")
    if default is not None:
        names = set(out) | set(known)
        for i, d in enumerate(default):
            if d not in names:
                problems.append(f"default[{i}]: unknown profile (got {d!r})")
    if problems:
        raise ProfileError(problems, source)
    return ProfileSet(out, tuple(default) if default is not None else tuple(out))


def builtin_profiles() -> ProfileSet:
    """The built-in profiles (:data:`BUILTIN_PROFILES`, default :data:`DEFAULT_PROFILES`)."""
    data = {"default": list(DEFAULT_PROFILES),
            "profiles": [{"name": k, **copy.deepcopy(v)} for k, v in BUILTIN_PROFILES.items()]}
    return parse_profiles(data, "built-in profiles")


def load_profiles(path: str | Path) -> ProfileSet:
    """Read a profile file (see the module docstring); raises :class:`ProfileError`."""
    from commander.mission import read_yaml

    p = Path(path)
    data = read_yaml(p, ProfileError)
    return parse_profiles(data, str(p), known=BUILTIN_PROFILES)


def profile_set(path: str | Path | None = None) -> ProfileSet:
    """The built-in profiles, plus those of the file at ``path``; the default set is the
    file's ``default`` (or all of its profiles) when a file is given."""
    base = builtin_profiles()
    if path is None:
        return base
    extra = load_profiles(path)
    return base.merged(extra, extra.default)


def profiles_yaml(profiles: ProfileSet | None = None) -> str:
    """A profile file holding ``profiles`` (default: the built-in ones), one block per
    profile with each condition section on one line."""
    ps = profiles or builtin_profiles()

    def flow(v: Any) -> str:
        text = yaml.safe_dump(v, default_flow_style=True, allow_unicode=True, sort_keys=False,
                              width=10_000)
        return text.removesuffix("\n...\n").strip()  # a plain scalar ends its document

    lines = [
        "# Fault profiles of `swarm bench faults`: the built-in set (commander/bench/faults.py).",
        "# Copy and edit, then fly it with --profile-file FILE (its profiles are added to the",
        "# built-in ones; one of the same name replaces the built-in profile).",
        "#",
        "# default:    profiles flown without --profiles (optional; default: all of the file's)",
        "# profiles:   a list; each profile has",
        "#   name:         letters, digits and _.+- (unique; 'all' is reserved)",
        "#   description:  one line for the report",
        "#   conditions:   mission sections merged into every mission flown:",
        "#                 " + ", ".join(CONDITION_SECTIONS),
        "#                 (nested mappings merge key by key; lists such as dropouts replace)",
        "#",
        "# Times are mission times [s], delay is one way [s], packet_loss a probability,",
        "# pos_noise / vel_noise the standard deviation per axis [m, m/s].",
        f"default: {flow(list(ps.default))}",
        "profiles:",
    ]
    for p in ps.profiles.values():
        lines += [f"  - name: {p.name}", f"    description: {flow(p.description)}"]
        if p.conditions:
            lines.append("    conditions:")
            lines += [f"      {sec}: {flow(value)}" for sec, value in p.conditions.items()]
    return "\n".join(lines) + "\n"


def _deep_merge(base: Mapping[str, Any], new: Mapping[str, Any]) -> dict:
    out = dict(base)
    for k, v in new.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def apply_profile(mission: Mission, profile: FaultProfile, overrides: Mapping[str, Any]
                  | None = None) -> Mission:
    """``mission`` under ``profile``'s conditions, then ``overrides`` (``iterations``,
    ``time_limit``, as ``Mission.with_overrides``). A mission problem the conditions cause
    is raised as :class:`ProfileError` naming the profile's field path and the mission."""

    data = mission.to_dict()
    sections = {sec: _deep_merge(data.get(sec, {}), value)
                for sec, value in profile.conditions.items()}
    try:
        out = mission.with_overrides(**sections) if sections else mission
    except MissionError as e:
        where = profile.where or f"profile {profile.name}"
        raise ProfileError([f"{where}.conditions.{p} [mission {mission.name}]"
                            for p in e.problems], where.split(": ")[0]) from None
    if overrides:
        out = out.with_overrides(**overrides)
    return out


# ---------------------------------------------------------------------------------------
# The campaign


@dataclass(frozen=True)
class FaultJob:
    """One mission instance flown under one profile with one seed."""

    mission: str
    """Scenario name (``paper_20``, ``random_obstacles``, a YAML file's stem)."""
    profile: str
    index: int
    seed: int
    data: dict
    """Mission.to_dict() of the mission as flown (parsed again in the worker)."""
    method: str | None = None
    """Solver (registry name); None: the mission's own."""


def fly_fault_job(job: FaultJob) -> dict:
    """Fly one job and return its row of the campaign (plain numbers, no arrays).

    Module-level, so a Dask worker finds it by name.
    """
    from commander.mission import parse_mission
    from commander.sim import simulate

    mission = parse_mission(job.data, source=f"{job.mission} ({job.profile})")
    t0 = time.perf_counter()
    run = simulate(mission, seed=job.seed, solver=job.method)
    wall = time.perf_counter() - t0
    m = run.metrics
    rec = run.record
    active_end = np.asarray(rec.active[-1], bool)
    err_end = np.linalg.norm(np.asarray(rec.pos[-1], float) - np.asarray(rec.slots[-1], float),
                             axis=-1)
    lost = int(mission.n - active_end.sum())
    out_of_formation = int(np.sum(active_end & (err_end > OUT_OF_FORMATION_M)))
    completed = bool(m["completed"])
    return {
        "mission": job.mission, "profile": job.profile, "index": job.index, "seed": job.seed,
        "method": run.method, "vehicles": mission.n,
        "completed": completed,
        "degraded": completed and (lost > 0 or out_of_formation > 0),
        "vehicles_lost": lost, "out_of_formation": out_of_formation,
        "pair_contacts": int(m["collisions"]),
        "obstacle_contacts": int(m["obstacle_collisions"]),
        "min_separation_m": m["min_separation_m"],
        "min_obstacle_clearance_m": m["min_obstacle_clearance_m"],
        "mean_formation_error_m": m["mean_formation_error_m"],
        "terminal_error_mean_m": m["terminal_error_mean_m"],
        "total_time_s": m["total_time_s"],
        "mission_time_s": run.mission_time,
        "safety_filter_interventions": int(m["safety_filter_interventions"]),
        "setpoints_lost": int(np.sum(run.solver["lost"])),
        "events": [[float(t), e] for t, e in run.events],
        "wall_s": wall,
    }


def _base_missions(spec: str, seeds: Sequence[int]) -> list[Mission]:
    """One base mission per seed (the same object for a fixed mission), common conditions
    applied."""
    from commander.mission import load_mission

    if spec == "random_obstacles":
        base = load_mission(MISSIONS / "paper_20.yaml")
        return [apply_common(random_obstacle_mission(s, base)) for s in seeds]
    m = apply_common(load_mission(mission_path(spec)))
    return [m] * len(seeds)


def campaign_jobs(missions: Sequence[str], profiles: Sequence[FaultProfile],
                  seeds: Sequence[int], overrides: Mapping[str, Any] | None = None,
                  method: str | None = None) -> list[FaultJob]:
    """Every (mission, profile, seed) job, missions outermost and seeds innermost.

    Every profile is applied to every mission before anything flies: all problems are
    raised together as one :class:`ProfileError` (mission problems as ``MissionError``).
    """
    jobs: list[FaultJob] = []
    problems: list[str] = []
    source = "profiles"
    for spec in missions:
        name = scenario_name(spec)
        bases = _base_missions(spec, seeds)
        for prof in profiles:
            cache: dict[int, dict] = {}
            for k, (s, base) in enumerate(zip(seeds, bases, strict=True)):
                try:
                    if id(base) not in cache:
                        cache[id(base)] = apply_profile(base, prof, overrides).to_dict()
                except ProfileError as e:
                    problems += [p for p in e.problems if p not in problems]
                    source = e.source
                    break
                jobs.append(FaultJob(name, prof.name, k, int(s), cache[id(base)], method))
    if problems:
        raise ProfileError(problems, source)
    return jobs


def summarize_runs(rows: Sequence[dict]) -> dict:
    """The summary of a group of runs: counts summed, minima over the runs (None if no run
    has a value), mean (and std) of the per-run mean formation error."""
    def values(key: str) -> np.ndarray:
        v = [r[key] for r in rows if r.get(key) is not None]
        return np.asarray(v, float)

    def minimum(key: str) -> float | None:
        v = values(key)
        return float(v.min()) if v.size else None

    err = values("mean_formation_error_m")
    wall = values("wall_s")
    return {
        "runs": len(rows),
        "pair_contacts": int(sum(r["pair_contacts"] for r in rows)),
        "obstacle_contacts": int(sum(r["obstacle_contacts"] for r in rows)),
        "runs_with_contact": int(sum(bool(r["pair_contacts"] or r["obstacle_contacts"])
                                     for r in rows)),
        "min_separation_m": minimum("min_separation_m"),
        "min_obstacle_clearance_m": minimum("min_obstacle_clearance_m"),
        "completed": int(sum(r["completed"] for r in rows)),
        "degraded": int(sum(r["degraded"] for r in rows)),
        "failed": int(sum(not r["completed"] for r in rows)),
        "vehicles_lost": int(sum(r["vehicles_lost"] for r in rows)),
        "mean_formation_error_m": float(err.mean()) if err.size else None,
        "mean_formation_error_std_m": float(err.std()) if err.size else None,
        "wall_s_mean": float(wall.mean()) if wall.size else None,
    }


def summarize_campaign(rows: Sequence[dict], missions: Sequence[str],
                       profiles: Sequence[str]) -> dict:
    """``{"profiles": {profile: summary over every mission}, "missions": {mission:
    {profile: summary}}}``, in the order flown."""
    by_profile = {p: summarize_runs([r for r in rows if r["profile"] == p]) for p in profiles}
    by_mission = {m: {p: summarize_runs([r for r in rows
                                         if r["mission"] == m and r["profile"] == p])
                      for p in profiles} for m in missions}
    return {"profiles": by_profile, "missions": by_mission}


def _num(v: float | None, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _table(summary: Mapping[str, dict], title: str) -> list[str]:
    lines = [f"#### {title}", "",
             "| Profile | Runs | Pair contacts | Obstacle contacts | Min separation [m] | "
             "Min obstacle clearance [m] | Completed | Degraded | Mean formation error [m] | "
             "Wall per run [s] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, s in summary.items():
        err = ("–" if s["mean_formation_error_m"] is None else
               f"{s['mean_formation_error_m']:.3f} ± {s['mean_formation_error_std_m']:.3f}")
        lines.append(
            f"| `{name}` | {s['runs']} | {s['pair_contacts']} | {s['obstacle_contacts']} | "
            f"{_num(s['min_separation_m'])} | {_num(s['min_obstacle_clearance_m'])} | "
            f"{s['completed']}/{s['runs']} | {s['degraded']} | {err} | "
            f"{_num(s['wall_s_mean'], 1)} |")
    lines.append("")
    return lines


def faults_markdown(data: dict) -> str:
    """The Markdown of a faults JSON (what ``faults.md`` holds)."""
    meta = data["meta"]
    seeds = meta["seeds"]
    seed_text = (f"{len(seeds)} seed{'s' if len(seeds) != 1 else ''} per mission and "
                 f"profile, seeds {seeds[0]}-{seeds[-1]}" if seeds else "no seeds")
    over = meta.get("overrides") or {}
    its = over.get("iterations", meta["budget"]["iterations"])
    parts = [f"### Fault campaign ({seed_text})", "",
             f"Regenerate: `{meta['command']}`. Solver {meta['method']}, budget population "
             f"{meta['budget']['population']}, {its} iterations"
             + (f", time limit {over['time_limit']:g} s" if "time_limit" in over else "")
             + ". Pair contacts: distinct contact events of two vehicles (centres closer "
             "than 2 x radius, every vehicle in the air counts); obstacle contacts: distinct "
             "vehicle-obstacle contact events; minima over every run; mean formation error: "
             "mean ± std over the runs of each run's mean slot error. "
             f"Degraded: {meta['degraded_definition']}", "",
             "Profiles:", ""]
    for name, p in meta["profiles"].items():
        parts.append(f"- `{name}`: {p['description']}")
    parts.append("")
    parts += _table(data["summary"]["profiles"], "Every mission")
    for mission, summary in data["summary"]["missions"].items():
        parts += _table(summary, f"Mission `{mission}`")
    c = data["contacts"]
    parts.append(f"Runs with a contact: {c['runs_with_contact']} of {c['runs']} "
                 f"({c['pair_contacts']} pair, {c['obstacle_contacts']} obstacle contacts).")
    tp = meta.get("throughput") or {}
    if tp.get("per_core"):
        parts += ["", f"Throughput: {tp['per_core']:.2f} mission-seconds per wall-second per "
                      f"core; {tp['campaign']:.2f} for the campaign as a whole "
                      f"({tp['runs']} runs flown, {tp['mission_s']:.0f} mission-s in "
                      f"{tp['wall_s']:.0f} s)."]
    return "\n".join(parts) + "\n"


DEGRADED_DEFINITION = (
    f"completed, but at the end a vehicle is out of the formation (dropped out, link cut, "
    f"false landing) or a vehicle in it is more than {OUT_OF_FORMATION_M:g} m from its slot "
    f"(true positions at the last sample). A run that did not complete is failed, not "
    f"degraded.")


@dataclass
class FaultConfig:
    """What a campaign flies; the defaults are the full campaign."""

    seeds: int = FAULT_SEEDS
    seed_base: int = SEED_BASE
    missions: Sequence[str] = SCENARIOS
    profiles: Sequence[str] | None = None
    """Profile names (None: the set's default; ``["all"]``: every one)."""
    profile_file: str | Path | None = None
    method: str | None = None
    out: Path | None = DEFAULT_OUT
    json_path: Path | None = None
    """Default ``out / "faults.json"``."""
    workers: int | None = None
    scheduler: str | None = None
    quiet: bool = False
    overrides: dict = field(default_factory=dict)
    """Mission overrides applied last (``iterations``, ``time_limit``)."""
    fresh: bool = False
    """Fly every run, even those the journal of an interrupted campaign holds."""

    def seed_list(self) -> list[int]:
        return list(range(self.seed_base, self.seed_base + self.seeds))


def plan(cfg: FaultConfig) -> tuple[list[FaultProfile], list[FaultJob]]:
    """The profiles and jobs of ``cfg``; raises ProfileError / MissionError on bad input."""
    profiles = profile_set(cfg.profile_file).select(cfg.profiles)
    jobs = campaign_jobs(cfg.missions, profiles, cfg.seed_list(), cfg.overrides, cfg.method)
    return profiles, jobs


def fault_campaign(cfg: FaultConfig | None = None, command: str = "swarm bench faults"
                   ) -> dict:
    """Fly the campaign of ``cfg``; write ``faults.md`` to ``cfg.out`` and the JSON to
    ``cfg.json_path`` (default ``out / "faults.json"``). Returns the JSON with its Markdown
    under "markdown": {"meta", "runs": [one row per run], "summary": {"profiles",
    "missions"}, "contacts": {"runs", "runs_with_contact", "pair_contacts",
    "obstacle_contacts"}}. Raises ProfileError / MissionError before flying on bad input.
    """
    cfg = cfg or FaultConfig()
    profiles, jobs = plan(cfg)
    journal = Journal(Path(cfg.out) / JOURNAL) if cfg.out is not None else None
    keys = [job_key(j) for j in jobs]
    held = journal.open(fresh=cfg.fresh) if journal is not None else {}
    todo = [k for k, key in enumerate(keys) if key not in held]
    if held and not cfg.quiet:
        print(f"faults: {len(jobs) - len(todo)} of {len(jobs)} runs taken from {journal.path} "
              "(an interrupted campaign of this code); --fresh flies them again",
              file=sys.stderr)
    t0 = time.perf_counter()

    def keep(k: int, row: dict) -> None:
        if journal is not None:
            journal.add(keys[todo[k]], row)

    flown = run_map(fly_fault_job, [jobs[k] for k in todo],
                    [f"{jobs[k].profile} {jobs[k].mission}" for k in todo],
                    cfg.workers, scheduler=cfg.scheduler, quiet=cfg.quiet, label="faults",
                    on_result=keep)
    wall = time.perf_counter() - t0
    new = dict(zip(todo, flown, strict=True))
    rows = [jsonable(new[k]) if k in new else held[key] for k, key in enumerate(keys)]
    names = [scenario_name(m) for m in cfg.missions]
    method = rows[0]["method"] if rows else (cfg.method or "mission's own")
    meta = {
        "command": command, "seeds": cfg.seed_list(), "missions": names, "method": method,
        "profiles": {p.name: {"description": p.description, "conditions": p.conditions}
                     for p in profiles},
        "budget": BUDGET, "common_conditions": COMMON, "overrides": dict(cfg.overrides),
        "degraded_definition": DEGRADED_DEFINITION,
        "out_of_formation_m": OUT_OF_FORMATION_M,
        "wall_time_s": wall, "resumed_runs": len(jobs) - len(todo),
        "throughput": throughput([new[k] for k in todo], wall),
        "machine": machine_info(),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }
    data = {
        "meta": meta, "runs": rows,
        "summary": summarize_campaign(rows, names, [p.name for p in profiles]),
        "contacts": {
            "runs": len(rows),
            "runs_with_contact": sum(bool(r["pair_contacts"] or r["obstacle_contacts"])
                                     for r in rows),
            "pair_contacts": sum(r["pair_contacts"] for r in rows),
            "obstacle_contacts": sum(r["obstacle_contacts"] for r in rows),
        },
    }
    md = faults_markdown(data)
    if cfg.out is not None:
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "faults.md").write_text(md)
    json_path = cfg.json_path if cfg.json_path is not None else (
        Path(cfg.out) / "faults.json" if cfg.out is not None else None)
    write_json(json_path, data)
    if journal is not None:
        journal.remove()
    data["markdown"] = md
    return data


def throughput(rows: Sequence[dict], wall: float) -> dict:
    """How fast the runs of this invocation flew: mission seconds per wall second, per
    core (each run's mission time over its own wall time on the core that flew it) and
    for the whole campaign (over the campaign's wall time, every core together)."""
    mission = float(sum(r["mission_time_s"] for r in rows))
    busy = float(sum(r["wall_s"] for r in rows))
    return {"runs": len(rows), "mission_s": mission, "run_wall_s": busy, "wall_s": wall,
            "per_core": mission / busy if busy > 0 else None,
            "campaign": mission / wall if rows and wall > 0 else None}


def job_key(job: FaultJob) -> str:
    """What identifies a run in the journal: the job and the code that flies it."""
    spec = json.dumps([job.mission, job.profile, job.seed, job.method, job.data],
                      sort_keys=True, default=str)
    return hashlib.sha256(spec.encode()).hexdigest()


class Journal:
    """The runs of an unfinished campaign, one JSON line each after a header line naming
    the code that flew them (:func:`commander.bench.runner.code_digest`)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.code = code_digest()

    def open(self, fresh: bool = False) -> dict[str, dict]:
        """The rows it holds for this code, by job key ({} if none, other code, or
        ``fresh``); afterwards new rows are appended to it."""
        held: dict[str, dict] = {}
        if not fresh and self.path.exists():
            lines = self.path.read_text().splitlines()
            try:
                header = json.loads(lines[0]) if lines else {}
            except json.JSONDecodeError:
                header = {}
            if header.get("code") == self.code:
                for line in lines[1:]:
                    try:
                        entry = json.loads(line)
                        held[entry["key"]] = entry["row"]
                    except (json.JSONDecodeError, KeyError, TypeError):
                        continue  # a line cut short when the campaign was stopped
            elif lines:
                aside = self.path.with_suffix(".other-code.jsonl")
                self.path.replace(aside)
                print(f"faults: {self.path} was flown by other code; set aside as {aside}",
                      file=sys.stderr)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("w") as f:
            f.write(json.dumps({"journal": 1, "code": self.code}) + "\n")
            for key, row in held.items():
                f.write(json.dumps({"key": key, "row": row}) + "\n")
        return held

    def add(self, key: str, row: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"key": key, "row": jsonable(row)}) + "\n")

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def exit_status(data: dict) -> int:
    """1 if any run of the campaign had a contact (pair or obstacle), else 0."""
    return 1 if data["contacts"]["runs_with_contact"] else 0
