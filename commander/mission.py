"""Missions: YAML in, one typed and validated :class:`Mission` out.

The simulator, the ground station and the benchmarks all read the same object, built
once at load time. Every problem with the input (unknown keys, wrong types, bad ranges,
obstacles on top of the start, formations that do not fit the fleet, unknown solvers) is
collected and raised together as one :class:`MissionError` whose lines each name the
field path and the offending value, e.g. ``formations[1].spacing: must be > 0 (got -1.0)``.

Frame: the mission frame is NED (x north, y east, z down) [m], anchored at an optional
geographic ``origin``; the ground is ``z = 0``, altitude is ``-z``. Points can be written
as NED lists ``[n, e, d]`` or as ``{north, east, alt}`` mappings; leader waypoints may
also be ``[n, e]`` (flown at ``leader.altitude``). Angles in YAML are degrees.

Parameters: the sections ``game``, ``avoidance`` and ``controller``, and the fields of
``safety`` and ``simulation`` that set a module's parameters, are generated from that
module's parameter dataclass (``commander.params``), which holds each default, unit,
range and reason; ``Mission.game_params()`` and its siblings build the dataclasses back.
``DERIVED`` states the few values the mission computes. The game weights and avoidance
gains that used to sit in ``controller`` are still read there until the next release,
with a :class:`MissionDeprecationWarning` (see ``LEGACY_CONTROLLER_KEYS``).
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainValidator,
    SerializeAsAny,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from commander import formation as fm
from commander.arrival import ArrivalRule
from commander.avoidance import AvoidanceParams
from commander.controller import ControllerParams
from commander.failsafe import DroppedObstacleParams, SafetySettings
from commander.game import GameParams
from commander.metrics import RunRecord
from commander.obstacles import REQUIRED, SHAPES, ObstacleSet, Shape
from commander.params import build, fields_of, section, take
from commander.solvers import MODES, Budget, available
from sitl.estimator import POSITION_ERROR_TAU
from sitl.faults import FaultSpecError, VehicleFaults, parse_faults
from sitl.physics import PhysicsParams


class MissionError(ValueError):
    """A mission that cannot be flown; ``problems`` lists every reason, one per line."""

    def __init__(self, problems: list[str], source: str = "<mission>"):
        self.problems = list(problems)
        self.source = source
        n = len(self.problems)
        head = f"{source}: {n} problem{'s' if n != 1 else ''}"
        super().__init__(head + "".join(f"\n  - {p}" for p in self.problems))


def available_solvers() -> list[str]:
    """Names of the solvers a mission may select (the registry's)."""
    return available()


# ---------------------------------------------------------------------------------------
# Field types


def _point(value: Any) -> Any:
    """Accept ``{north, east[, alt]}`` for a point; returns an NED list (or [n, e])."""
    if isinstance(value, dict):
        keys = set(value)
        if not {"north", "east"} <= keys or keys - {"north", "east", "alt"}:
            raise ValueError("a point mapping has keys north, east and optionally alt")
        out = [value["north"], value["east"]]
        if "alt" in value:
            alt = value["alt"]
            out.append(-alt if isinstance(alt, int | float) and not isinstance(alt, bool) else alt)
        return out
    return value


Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
PosInt = Annotated[int, Field(ge=1)]
Unit = Annotated[float, Field(ge=0, le=1)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Point3 = Annotated[list[float], BeforeValidator(_point), Field(min_length=3, max_length=3)]
Point23 = Annotated[list[float], BeforeValidator(_point), Field(min_length=2, max_length=3)]
Range = Annotated[list[float], Field(min_length=2, max_length=2)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


# ---------------------------------------------------------------------------------------
# Sections


class Origin(_Model):
    """Geographic anchor of the mission frame (WGS84 degrees, AMSL metres)."""

    lat: Annotated[float, Field(ge=-90, le=90)]
    lon: Annotated[float, Field(ge=-180, le=180)]
    alt: float = 0.0


class Layout(_Model):
    """Where the vehicles stand before take-off, on the ground (z = 0 unless given)."""

    type: Literal["grid", "explicit"] = "grid"
    rows: PosInt | None = None
    columns: PosInt | None = None
    spacing: Pos = 1.0
    """Distance between neighbours in a row [m]."""
    row_spacing: Pos | None = None
    """Distance between rows [m] (default: spacing)."""
    origin: Vec2 = [0.0, 0.0]
    """[north, east] of the centre of the layout [m]."""
    heading: float = 0.0
    """Direction the rows face [deg, 0 = north]."""
    positions: list[Point23] | None = None
    """Explicit positions [n, e] or [n, e, d] (or {north, east, alt}) [m]."""

    @model_validator(mode="after")
    def _form(self) -> Layout:
        if self.type == "explicit" and self.positions is None:
            raise ValueError("an explicit layout needs positions")
        if self.type == "grid" and self.positions is not None:
            raise ValueError("positions belong to an explicit layout (type: explicit)")
        return self


class Vehicles(_Model):
    count: PosInt
    radius: Pos = 0.15
    """Vehicle radius [m]; two vehicles collide below 2 * radius."""
    layout: Layout = Layout()


class Trigger(_Model):
    """When a formation takes over: from the start, at a waypoint index, or at a time."""

    waypoint: Annotated[int, Field(ge=0)] | None = None
    time: NonNeg | None = None

    @model_validator(mode="before")
    @classmethod
    def _start(cls, value: Any) -> Any:
        if value == "start" or value is None:
            return {}
        if isinstance(value, str):
            raise ValueError("use 'start', {waypoint: k} or {time: t}")
        return value

    @model_validator(mode="after")
    def _one(self) -> Trigger:
        if self.waypoint is not None and self.time is not None:
            raise ValueError("give either waypoint or time, not both")
        return self

    @property
    def is_start(self) -> bool:
        return self.waypoint is None and self.time is None


class Formation(_Model):
    """One formation of the sequence; offsets are in the leader frame (fwd, right, down)."""

    shape: str
    spacing: Pos = 1.0
    """Neighbour distance across the shape [m]."""
    row_spacing: Pos | None = None
    """Distance between rows along the direction of travel [m]."""
    rows: PosInt | None = None
    columns: PosInt | None = None
    angle: Annotated[float, Field(gt=0, lt=90)] = 45.0
    """V half-angle [deg]."""
    radius: Pos | None = None
    """Circle radius [m] (default from spacing)."""
    offsets: list[Vec3] | None = None
    """Custom slots [forward, right, down] [m]."""
    at: Trigger = Trigger()

    @field_validator("shape")
    @classmethod
    def _shape(cls, v: str) -> str:
        if v not in fm.FORMATIONS:
            raise ValueError(f"unknown formation shape (choose from {', '.join(fm.FORMATIONS)})")
        return v

    @model_validator(mode="after")
    def _offsets(self) -> Formation:
        if self.shape == "custom" and not self.offsets:
            raise ValueError("a custom formation needs offsets")
        if self.shape != "custom" and self.offsets is not None:
            raise ValueError("offsets belong to a custom formation (shape: custom)")
        return self

    def spec(self) -> fm.FormationSpec:
        return fm.FormationSpec(
            shape=self.shape,
            spacing=self.spacing,
            row_spacing=self.row_spacing,
            rows=self.rows,
            columns=self.columns,
            angle=self.angle,
            radius=self.radius,
            offsets=None if self.offsets is None else tuple(tuple(o) for o in self.offsets),
        )


def _heading(value: Any) -> Any:
    if value in ("path", "along_path"):
        return "path"
    if isinstance(value, dict) and set(value) == {"fixed"}:
        value = value["fixed"]
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    raise ValueError("heading is 'path' or a fixed heading in degrees")


class Leader(_Model):
    """The virtual leader the formation follows."""

    waypoints: Annotated[list[Point23], Field(min_length=1)]
    """[n, e] (at ``altitude``), [n, e, d] NED, or {north, east, alt} [m]."""
    speed: Pos
    """Leader ground speed [m/s]."""
    altitude: Pos = 1.5
    """Flight altitude for waypoints given without one [m]."""
    heading: Annotated[Literal["path"] | float, BeforeValidator(_heading)] = "path"
    """'path' (face along the current segment) or a fixed heading [deg]."""
    start_delay: NonNeg = 0.0
    """Time the leader waits at the first waypoint while the swarm assembles [s]."""

    def waypoints_ned(self) -> np.ndarray:
        """(K, 3) [m, NED]."""
        return np.array([w if len(w) == 3 else [*w, -self.altitude] for w in self.waypoints])


# Obstacles: the YAML model of each shape is generated from the shape's own mission keys
# (``Shape.mission``, ``Shape.from_mission`` in commander.obstacles), and an entry is
# routed to it by its ``type`` through SHAPES when it is validated, so a shape registered
# there is a mission obstacle with no line here.

_OBSTACLE_FORMS: dict[str, Any] = {
    "point": Point3,
    "xy": Vec2,
    "length": Pos,
    "lengths": Annotated[list[Pos], Field(min_length=3, max_length=3)],
    "altitude": float,
}
"""The field type of each form of ``obstacles.MissionField``."""


class ObstacleEntry(_Model):
    """One entry of the ``obstacles`` list: ``type`` (a name the shape is registered under),
    the shape's mission keys, and an optional ``name``. One subclass per shape class,
    made by :func:`obstacle_model`."""

    @model_validator(mode="after")
    def _describes_a_shape(self) -> ObstacleEntry:
        self.shape()  # raises the shape's own ValueError for keys that make no shape
        return self

    def shape(self) -> Shape:
        cls = SHAPES[self.type]
        return cls.from_mission(**{key: getattr(self, key) for key in cls.mission})


@functools.cache
def obstacle_model(cls: type[Shape]) -> type[ObstacleEntry]:
    """The YAML model of the entries of shape ``cls``, generated from ``cls.mission``."""
    keys: dict[str, Any] = {}
    for key, f in cls.mission.items():
        kind = _OBSTACLE_FORMS[f.form]
        if f.default is REQUIRED:
            keys[key] = (kind, Field(description=f.doc))
        else:
            keys[key] = (kind | None if f.default is None else kind,
                         Field(f.default, description=f.doc))
    return create_model(f"{cls.__name__}Obstacle", __base__=ObstacleEntry,
                        __doc__=cls.__doc__, __module__=__name__,
                        type=(Literal[cls.names], ...), **keys, name=(str | None, None))


def _obstacle_entry(value: Any) -> ObstacleEntry:
    if isinstance(value, ObstacleEntry):
        return value
    kind = value.get("type") if isinstance(value, dict) else None
    cls = SHAPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise PydanticCustomError("obstacle_type", "unknown obstacle type")
    return obstacle_model(cls).model_validate(value)


ObstacleSpec = Annotated[SerializeAsAny[ObstacleEntry], PlainValidator(_obstacle_entry)]
"""An entry of the ``obstacles`` list, validated by the model of the shape its type names."""


class Solver(section("SolverFields", {
    "name": (str, "ivya-nash"),
    # The budget as commander.solvers declares it; a mission asks for at least one of each
    # (a field such as apf takes no budget, and the searches refuse a population below 2).
    "population": take(Budget, "population", ge=1),
    "iterations": take(Budget, "iterations", ge=1),
    "mode": (Literal[MODES] | None, Field(None, description=(
        "None: the solver's own default."))),
    "warm_start": (bool, Field(False, description=(
        "Seed each tick's search with the previous tick's solution (reported as such)."))),
    "uncoupled": (Literal["closed_form", "search"], Field("closed_form", description=(
        "Per-vehicle mode: a vehicle with no other vehicle and no obstacle within reach "
        "this tick takes its exact closed-form best response and the search runs for "
        "the others only (closed_form), or the search runs for every vehicle (search)."))),
    "p_chaos": (Unit | None, Field(None, description=(
        "Chaotic perturbation probability of IVYA-C (None: solver default)."))),
    "options": (dict[str, Any], Field({}, description=(
        "Further solver-specific options, passed through by name."))),
}, base=_Model)):
    """The solver of the per-tick game, selected by registry name, and its budget."""

    @field_validator("name")
    @classmethod
    def _known(cls, v: str) -> str:
        names = available_solvers()
        if v not in names:
            raise ValueError(f"unknown solver (choose from {', '.join(names)})")
        return v


# Parameter sections. Each is generated from the parameter dataclass of the module that
# uses it (commander.params): type, default, range, unit and reason come from there, and
# only what a mission alone has is declared here. Values the mission computes instead of
# taking them from a field are the rules of DERIVED.

DERIVED: dict[str, str] = {
    "GameParams.v_max": "controller.v_max (one speed bound for strategies and commands)",
    "AvoidanceParams.v_m": "avoidance.v_m; null (the default) is controller.v_max",
    "ControllerParams.dt": "1 / controller.rate; rate defaults to 1 / ControllerParams.dt",
    "ControllerParams.geofence": "safety.geofence as an NED box (lo, hi)",
    "SafetySettings.geofence": "safety.geofence as an NED box (lo, hi)",
    "PhysicsParams.max_substep": "(1 + 1e-9) / simulation.physics_rate, a hair above one "
    "substep so that a segment of exactly k substeps is not split into k + 1 by rounding in "
    "physics.step's ceil(dt / max_substep); physics_rate defaults to 1 / max_substep",
}
"""Parameters of the modules that a mission computes, and the rule for each."""


class Game(section("GameFields", fields_of(GameParams, exclude=("v_max",)), base=_Model)):
    """Weights of the per-tick game (DESIGN 5.2), declared by ``commander.game.GameParams``;
    its speed bound is ``controller.v_max``."""

    @model_validator(mode="after")
    def _relations(self) -> Game:
        build(GameParams, self)  # ranges hold here; this checks eta1 + eta2 > 0
        return self


class Avoidance(section(
    "AvoidanceFields",
    fields_of(AvoidanceParams, v_m=take(AvoidanceParams, "v_m", annotation=float | None,
                                        default=None)),
    base=_Model,
)):
    """Gains of the avoidance field (DESIGN 5.4), declared by
    ``commander.avoidance.AvoidanceParams``; ``v_m`` null is ``controller.v_max``."""

    @model_validator(mode="after")
    def _relations(self) -> Avoidance:
        build(AvoidanceParams, self, v_m=AvoidanceParams.v_m)  # checks d2 > mu
        return self


class Controller(section(
    "ControllerFields",
    fields_of(ControllerParams, exclude=("dt", "min_separation", "geofence")),
    base=_Model,
)):
    """The total controller (DESIGN 5.5), declared by ``commander.controller.ControllerParams``;
    its separation distance and fence are in ``safety``."""

    rate: Pos = 1.0 / ControllerParams.dt
    """Control rate [Hz] (ControllerParams.dt = 1 / rate)."""


class Geofence(_Model):
    north: Range
    east: Range
    alt: Range

    @model_validator(mode="after")
    def _ordered(self) -> Geofence:
        for axis in ("north", "east", "alt"):
            lo, hi = getattr(self, axis)
            if lo >= hi:
                raise ValueError(f"{axis} range must be [min, max] with min < max (got {lo}, {hi})")
        return self

    def box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """NED corners (lo, hi)."""
        return (
            (self.north[0], self.east[0], -self.alt[1]),
            (self.north[1], self.east[1], -self.alt[0]),
        )


class LowBattery(section(
    "LowBatteryFields",
    {"threshold": take(SafetySettings, "low_battery_threshold"),
     "action": take(SafetySettings, "low_battery_action")},
    base=_Model,
)):
    """What a vehicle with a low battery does."""


class Safety(section(
    "SafetyFields",
    {
        # A mission always flies with the separation filter (0 would switch it off).
        "min_separation": take(ControllerParams, "min_separation", gt=0),
        "link_loss": take(SafetySettings, "link_loss"),
        "stale_timeout": take(SafetySettings, "stale_timeout"),
        "min_vehicles": take(SafetySettings, "min_vehicles"),
        "mode_change": take(SafetySettings, "mode_change"),
        "dropped_uncertainty_growth": take(DroppedObstacleParams, "growth"),
        "dropped_uncertainty_max": take(DroppedObstacleParams, "max_radius"),
    },
    base=_Model,
)):
    """Failsafe rules (``commander.failsafe``) and the separation filter's distance."""

    geofence: Geofence | None = None
    low_battery: LowBattery = LowBattery()
    land_timeout: Pos = 30.0
    """Time PX4 may take, after the descent, to detect the landing and disarm [s] (PX4 v1.15
    SITL disarmed 12-26 s after LAND from 1.5 m). The wait is height / 0.5 m/s + this."""
    arm_timeout: Pos = 60.0
    """How long preflight waits for PX4's pre-arm checks and arming is retried while PX4
    answers 'temporarily rejected' [s] (PX4 v1.15 SIH SITL: 31-39 s after launch)."""


class Downwash(section(
    "DownwashFields",
    {"radius": take(PhysicsParams, "downwash_radius"),
     "depth": take(PhysicsParams, "downwash_depth"),
     "accel": take(PhysicsParams, "downwash_accel")},
    base=_Model,
)):
    """Downwash below every flying vehicle (``sitl.physics``)."""


class Wind(section(
    "WindFields",
    {"mean": take(PhysicsParams, "wind_mean", annotation=Point3),
     "gust_sigma": take(PhysicsParams, "gust_sigma"),
     "gust_tau": take(PhysicsParams, "gust_tau")},
    base=_Model,
)):
    """Steady wind and gusts (``sitl.physics``); ``mean`` may be a {north, east, alt} mapping."""


class Vehicle(section(
    "VehicleFields",
    {name: take(PhysicsParams, name) for name in (
        "velocity_loop", "vel_tau", "drag", "xy_vel_p_acc", "xy_vel_i_acc", "xy_vel_d_acc",
        "z_vel_p_acc", "z_vel_i_acc", "z_vel_d_acc", "tilt_max", "thr_hover", "thr_min")},
    base=_Model,
)):
    """How the simulated vehicles follow their velocity setpoints (``sitl.physics``): the
    idealised lag, or PX4's velocity PID against the airframe's drag (PX4's SIH SITL:
    ``velocity_loop: px4``, ``drag: 1.0``, its SIH_KDV / SIH_MASS)."""

    @model_validator(mode="after")
    def _thrust(self) -> Vehicle:
        if self.thr_min >= self.thr_hover:
            raise ValueError(f"thr_min must be < thr_hover ({self.thr_hover:g}) "
                             f"(got {self.thr_min:g})")
        return self


class Dropout(_Model):
    """A vehicle leaving the formation (lands in place) at a mission time."""

    vehicle: Annotated[int, Field(ge=0)]
    time: NonNeg


class LinkCut(_Model):
    """The link of one vehicle down both ways over [start, end) (in-process simulation):
    no setpoint reaches it (PX4's offboard-loss failsafe: hold, then land) and the ground
    station gets no fresh sample of it (it leaves the formation once its data is older
    than ``safety.stale_timeout``)."""

    vehicle: Annotated[int, Field(ge=0)]
    start: NonNeg
    end: NonNeg

    @field_validator("end")
    @classmethod
    def _after_start(cls, v: float, info: Any) -> float:
        start = info.data.get("start")
        if start is not None and v <= start:
            raise ValueError(f"must be > start ({start:g})")
        return v


class FalseLanding(_Model):
    """The land detector of one vehicle reports landed in the air at a mission time
    (in-process simulation): PX4 disarms ``COM_DISARM_LAND`` (2 s) later and the vehicle
    falls; the ground station sees it leave the formation at the report."""

    vehicle: Annotated[int, Field(ge=0)]
    time: NonNeg


class Simulation(section(
    "SimulationFields",
    {"pos_noise": take(PhysicsParams, "pos_noise"),
     "vel_noise": take(PhysicsParams, "vel_noise"),
     "arrival_tolerance": take(ArrivalRule, "tolerance"),
     "arrival_hold": take(ArrivalRule, "hold"),
     "arrival_share": take(ArrivalRule, "share"),
     "arrival_tau": take(ArrivalRule, "tau")},
    base=_Model,
)):
    """The in-process simulation and the emulator: noise, link, environment, and the
    arrival rule that ends a run (``commander.arrival``)."""

    delay: NonNeg = 0.02
    """One-way link latency [s], applied to telemetry and to setpoints."""
    packet_loss: Annotated[float, Field(ge=0, lt=1)] = 0.0
    """Probability that a setpoint is lost (the vehicle keeps its previous one)."""
    downwash: Downwash = Downwash()
    wind: Wind = Wind()
    vehicle: Vehicle = Vehicle()
    seed: Annotated[int, Field(ge=0)] = 0
    speed_factor: Pos = 1.0
    """Emulator/commander time scale (PX4_SIM_SPEED_FACTOR); no effect in-process."""
    physics_rate: Pos = 1.0 / PhysicsParams.max_substep
    """Physics integration rate [Hz] (longest physics substep = 1 / rate)."""
    time_limit: Pos | None = None
    """Give up after this mission time [s] (default: 1.5 x arrival time + 30 s)."""
    dropouts: list[Dropout] = Field(default_factory=list)
    link_cuts: list[LinkCut] = Field(default_factory=list)
    """In-process only (``swarm run`` injects link faults with ``--cut``)."""
    false_landings: list[FalseLanding] = Field(default_factory=list)
    """In-process only (``swarm run``: ``--false-landing``)."""
    station_lag: NonNeg | Annotated[list[NonNeg], Field(min_length=2, max_length=2)] = 0.0
    """In-process only: how long after a tick reads its samples its setpoints leave [s],
    a fixed time or ``[min, max]`` drawn uniformly each tick (a busy ground station: its
    tick starts late and computes slowly). The ground station estimates it from the
    ticks before, as ``swarm run`` does from its own clock."""
    estimate_error: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    """In-process only: horizontal RMS [m] of a slowly varying bias of every vehicle's
    position estimate (PX4's EKF2 on SITL: 0.15-0.55 m median); 0 = off. The reported
    positions are the truth plus the bias plus ``pos_noise``, and each vehicle reports its
    accuracy ``sqrt(2 pos_noise^2 + estimate_error^2)`` (ESTIMATOR_STATUS, used by
    ``controller.estimator_accuracy``). The bias is ``sitl.estimator``'s, the emulator's
    ``estimate_error`` fault (``swarm sitl`` / ``swarm run --estimate-error``)."""
    estimate_error_tau: Annotated[float, Field(gt=0, allow_inf_nan=False)] = POSITION_ERROR_TAU
    """Time constant of the ``estimate_error`` bias [s] (first-order Gauss-Markov per axis)."""
    faults: list[Any] = Field(default_factory=list)
    """Faults of the bundled emulator (``swarm run`` without ``--connect``): the list of
    ``sitl.faults``, as ``swarm sitl --faults FILE`` takes it (loss, latency, cuts,
    failures, false landings, pilots, lost links, estimate errors), added to those of the
    command line's flags. The in-process ``simulate`` does not read it; it has
    ``dropouts``, ``link_cuts``, ``false_landings`` and ``estimate_error``."""

    @field_validator("station_lag")
    @classmethod
    def _lag_range(cls, v: Any) -> Any:
        if isinstance(v, list) and v[0] > v[1]:
            raise ValueError(f"[min, max] with min <= max (got {v})")
        return v

    @property
    def station_lag_range(self) -> tuple[float, float]:
        """(min, max) of ``station_lag`` [s]."""
        v = self.station_lag
        return (float(v[0]), float(v[1])) if isinstance(v, list) else (float(v), float(v))


class Recording(_Model):
    output_dir: str = "runs"
    telemetry_rate: Pos | None = None
    """Rows per vehicle and second of the telemetry CSV [Hz]; null: one per control tick."""
    tlog: bool = True
    plots: bool = True
    nash_gap_every: Annotated[int, Field(ge=0)] = 1
    """Compute the Nash gap of the solution every k-th control tick (0: never). It is a
    diagnostic (N best responses per tick), kept out of the solver's time."""


class MetricsOptions(section(
    "MetricsFields",
    {"eps_rec": take(RunRecord, "eps_rec"), "rec_hold": take(RunRecord, "rec_hold")},
    base=_Model,
)):
    """How the run's metrics are judged (``commander.metrics``)."""


class Mission(_Model):
    """A validated mission. Build with :func:`load_mission` or :func:`parse_mission`."""

    name: str
    description: str = ""
    origin: Origin | None = None
    vehicles: Vehicles
    formations: Annotated[list[Formation], Field(min_length=1)]
    leader: Leader
    obstacles: list[ObstacleSpec] = []
    solver: Solver = Solver()
    game: Game = Game()
    avoidance: Avoidance = Avoidance()
    controller: Controller = Controller()
    safety: Safety = Safety()
    simulation: Simulation = Simulation()
    recording: Recording = Recording()
    metrics: MetricsOptions = MetricsOptions()

    # -- geometry --------------------------------------------------------------------

    @property
    def n(self) -> int:
        return self.vehicles.count

    def initial_positions(self) -> np.ndarray:
        """Where the vehicles stand before take-off, (N, 3) [m, NED]."""
        return _layout_positions(self.vehicles)

    def leader_path(self) -> fm.LeaderPath:
        h = self.leader.heading
        return fm.LeaderPath(
            waypoints=self.leader.waypoints_ned(),
            speed=self.leader.speed,
            heading=None if h == "path" else math.radians(h),
            start_delay=self.leader.start_delay,
        )

    def formation_schedule(self) -> fm.FormationSchedule:
        times = self.leader_path().waypoint_times()
        stages = []
        for f in self.formations:
            if f.at.waypoint is not None:
                t0 = float(times[min(f.at.waypoint, len(times) - 1)])
            else:
                t0 = f.at.time or 0.0
            stages.append(fm.FormationStage(spec=f.spec(), start_time=t0))
        return fm.FormationSchedule(tuple(stages))

    def closest_slots(self) -> float:
        """[m] the smallest distance between two slots of any of the mission's formations
        (inf for one vehicle)."""
        return min((_min_pair_distance(f.spec().slots(self.n)) for f in self.formations),
                   default=math.inf)

    @property
    def arrival_time(self) -> float:
        return self.leader_path().arrival_time

    @property
    def time_limit(self) -> float:
        tl = self.simulation.time_limit
        return tl if tl is not None else 1.5 * self.arrival_time + 30.0

    @property
    def spacing(self) -> float:
        """Nominal neighbour spacing L of the first formation [m]."""
        return self.formations[0].spacing

    def obstacle_set(self) -> ObstacleSet:
        return ObstacleSet([o.shape() for o in self.obstacles])

    def geofence_box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        g = self.safety.geofence
        return None if g is None else g.box()

    # -- parameters of the other modules (the rules of DERIVED) ----------------------

    def game_params(self) -> GameParams:
        return build(GameParams, self.game, v_max=self.controller.v_max)

    def avoidance_params(self) -> AvoidanceParams:
        v_m = self.avoidance.v_m
        return build(AvoidanceParams, self.avoidance,
                     v_m=self.controller.v_max if v_m is None else v_m)

    @property
    def dt(self) -> float:
        """The control period [s], ``ControllerParams.dt``: 1 / controller.rate."""
        return 1.0 / self.controller.rate

    def controller_params(self) -> ControllerParams:
        return build(ControllerParams, self.controller, self.safety,
                     dt=self.dt, geofence=self.geofence_box())

    def arrival_rule(self) -> ArrivalRule:
        return build(ArrivalRule, self.simulation)

    def safety_settings(self) -> SafetySettings:
        return build(SafetySettings, self.safety, self.safety.low_battery,
                     geofence=self.geofence_box())

    def dropped_obstacle_params(self) -> DroppedObstacleParams:
        return build(DroppedObstacleParams, self.safety)

    def emulator_faults(self) -> list[VehicleFaults] | None:
        """``simulation.faults`` per vehicle (validated with the mission), or None when
        the mission has none."""
        if not self.simulation.faults:
            return None
        return parse_faults(self.simulation.faults, self.n, path="simulation.faults")

    def physics_params(self) -> PhysicsParams:
        s = self.simulation
        return build(PhysicsParams, s, s.wind, s.downwash, s.vehicle,
                     max_substep=(1.0 + 1e-9) / s.physics_rate)

    @property
    def solver_name(self) -> str:
        return self.solver.name

    def solver_options(self, method: str | None = None) -> dict[str, Any]:
        """Keyword arguments for ``commander.solvers.solve`` (without game, rng, warm_start).

        Options that belong to the mission's own solver (``p_chaos``, ``options``) are
        left out when another ``method`` is asked for, so any registry method can fly
        the mission with the same budget.
        """
        s = self.solver
        own = method is None or method == s.name
        out: dict[str, Any] = {"population": s.population, "iterations": s.iterations}
        if own:
            out["mode"] = s.mode
            if s.p_chaos is not None:
                out["p_chaos"] = s.p_chaos
            out.update(s.options)
        return out

    # -- serialisation ---------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists, dicts, numbers, strings) that parses back to this mission.

        A field left at a default of None is left out; a None that replaces another
        default (``controller.horizon: null``) is kept, or it would not parse back.
        """
        return _drop_default_nones(self, self.model_dump(mode="json"))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def with_overrides(self, **overrides: Any) -> Mission:
        """A copy with fields replaced, validated again.

        A key is a section name with a mapping (``simulation={"delay": 0.0}``) or a field
        name that occurs in exactly one section (``iterations=20``, ``time_limit=5.0``);
        ``solver="ga"`` selects a solver by name. The old keys of the ``controller`` section
        (see LEGACY_CONTROLLER_KEYS) go to their sections, with the same warning as in YAML.
        """
        data = self.to_dict()
        fields = type(self).model_fields
        sections = [k for k, f in fields.items() if _is_section(f.annotation)]
        for key, value in overrides.items():
            if key == "solver" and isinstance(value, str):
                data["solver"] = {**data.get("solver", {}), "name": value}
            elif key == "controller" and isinstance(value, dict):
                kept, moved = _split_legacy(value)
                _warn_moved(f"{self.name} (overridden)", moved, stacklevel=2)
                for name, part in {"controller": kept, **moved}.items():
                    data[name] = {**data.get(name, {}), **part}
            elif key in fields:
                if isinstance(value, dict) and key in sections:
                    data[key] = {**data.get(key, {}), **value}
                else:
                    data[key] = value
            else:
                owners = [s for s in sections if key in fields[s].annotation.model_fields]
                if len(owners) != 1:
                    where = "no section" if not owners else f"sections {owners}"
                    raise TypeError(f"override {key!r} matches {where}")
                data[owners[0]] = {**data.get(owners[0], {}), key: value}
        return parse_mission(data, source=f"{self.name} (overridden)")


def _drop_default_nones(model: BaseModel, plain: dict[str, Any]) -> dict[str, Any]:
    """``plain`` (the JSON dump of ``model``) without the fields that are None by default."""
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        if value is None and info.default is None:
            plain.pop(name, None)
        elif isinstance(value, BaseModel):
            _drop_default_nones(value, plain[name])
        elif isinstance(value, list):
            for item, out in zip(value, plain[name], strict=True):
                if isinstance(item, BaseModel):
                    _drop_default_nones(item, out)
    return plain


# ---------------------------------------------------------------------------------------
# The controller section before the game and avoidance sections existed


LEGACY_CONTROLLER_KEYS: dict[str, str] = {
    **dict.fromkeys(("eta1", "eta2", "eta3", "eta4", "d_sep", "d_obs", "spread"), "game"),
    **dict.fromkeys(("k_a", "k_r", "k_v", "d_safe", "mu", "d2", "v_m", "hard_radius",
                     "hard_ramp", "tie_break", "feedforward"), "avoidance"),
}
"""Keys the ``controller`` section held until the game weights and the avoidance gains got
sections of their own, and the section each now belongs to. They are still read in the
``controller`` section, with a :class:`MissionDeprecationWarning`, until the next release."""


class MissionDeprecationWarning(FutureWarning):
    """A mission spells something the old way; it works until the next release.

    A FutureWarning (shown by default) and not a DeprecationWarning (hidden outside
    ``__main__``): the reader is whoever wrote the mission, not a programmer. It is the one
    mechanism; the command line prints it to stderr like any warning.
    """


def _split_legacy(controller: dict[str, Any]) -> tuple[dict[str, Any], dict[str, dict]]:
    """The ``controller`` mapping without its old keys, and those keys by new section."""
    kept = {k: v for k, v in controller.items() if k not in LEGACY_CONTROLLER_KEYS}
    moved: dict[str, dict[str, Any]] = {}
    for k, v in controller.items():
        if k in LEGACY_CONTROLLER_KEYS:
            moved.setdefault(LEGACY_CONTROLLER_KEYS[k], {})[k] = v
    return kept, moved


def _warn_moved(source: str, moved: dict[str, dict[str, Any]], stacklevel: int) -> None:
    if moved:
        keys = ", ".join(f"controller.{k} -> {sec}.{k}" for sec, part in moved.items()
                         for k in part)
        warnings.warn(f"{source}: moved to their own sections: {keys}; the controller "
                      "section reads them until the next release", MissionDeprecationWarning,
                      stacklevel=stacklevel + 1)


def _upgrade(data: dict[str, Any], source: str) -> tuple[dict[str, Any], list[str]]:
    """``data`` with the old ``controller`` keys moved to their sections (warned about),
    and a problem for each key given both in the old and in the new place."""
    controller = data.get("controller")
    if not isinstance(controller, dict):
        return data, []
    kept, moved = _split_legacy(controller)
    if not moved:
        return data, []
    _warn_moved(source, moved, stacklevel=3)  # the caller of parse_mission
    data = {**data, "controller": kept}
    problems = []
    for name, part in moved.items():
        target = data.get(name, {})
        if not isinstance(target, dict):
            continue  # the section's own type error is reported
        for k, v in part.items():
            if k in target:
                problems.append(f"controller.{k} and {name}.{k}: the same parameter given "
                                f"twice, keep {name}.{k} (got {_fmt(v)} and {_fmt(target[k])})")
        data[name] = {**part, **target}
    return data, problems


def _is_section(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, _Model)


def _layout_positions(v: Vehicles) -> np.ndarray:
    lay = v.layout
    if lay.type == "explicit":
        pts = np.array([[*p, 0.0] if len(p) == 2 else p for p in lay.positions or []], float)
        return pts.reshape(-1, 3)
    spec = fm.FormationSpec(
        shape="grid",
        spacing=lay.spacing,
        row_spacing=lay.row_spacing,
        rows=lay.rows,
        columns=lay.columns,
    )
    r = fm.formation_offsets(spec, v.count)  # (N, 3) forward, right, down
    ground = np.array([lay.origin[0], lay.origin[1], 0.0])
    return fm.slot_positions(ground, math.radians(lay.heading), r)


# ---------------------------------------------------------------------------------------
# Errors


def _fmt(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "<mission>"


_MESSAGES = {
    "extra_forbidden": "unknown field",
    "missing": "required field missing",
    "float_type": "must be a number",
    "int_type": "must be an integer",
    "bool_type": "must be true or false",
    "string_type": "must be a string",
    "list_type": "must be a list",
    "dict_type": "must be a mapping",
    "model_type": "must be a mapping",
    "model_attributes_type": "must be a mapping",
    "finite_number": "must be a finite number",
}


def _problem(err: dict[str, Any]) -> str:
    kind, ctx, loc = err["type"], err.get("ctx") or {}, tuple(err["loc"])
    value = err.get("input")
    if kind == "obstacle_type":
        loc = (*loc, "type")
        value = value.get("type") if isinstance(value, dict) else value
        msg = f"unknown obstacle type (choose from {', '.join(SHAPES)})"
    elif kind in _MESSAGES:
        msg = _MESSAGES[kind]
    elif kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<"}.get(kind, "<=")
        bound = next(iter(ctx.values()))
        shown = f"{bound:g}" if isinstance(bound, int | float) else bound
        msg = f"must be {op} {shown}"
    elif kind == "literal_error":
        msg = f"must be one of {ctx.get('expected')}"
    elif kind == "too_short":
        msg = f"must have at least {ctx.get('min_length')} items"
    elif kind == "too_long":
        msg = f"must have at most {ctx.get('max_length')} items"
    elif kind in ("value_error", "assertion_error"):
        msg = str(ctx.get("error", err["msg"]))
    else:
        msg = err["msg"]
    if kind == "missing":
        return f"{_path(loc)}: {msg}"
    return f"{_path(loc)}: {msg} (got {_fmt(value)})"


# ---------------------------------------------------------------------------------------
# Cross-field checks, run on every section that parsed


def _semantic_problems(sec: dict[str, Any]) -> list[str]:
    """The cross-field checks of every section in ``sec`` (those that parsed), in the order
    of the mission: vehicles, formations, obstacles, safety, simulation."""
    veh: Vehicles | None = sec.get("vehicles")
    forms: list[tuple[int, Formation]] | None = sec.get("formations")
    leader: Leader | None = sec.get("leader")
    obstacles: list[tuple[int, Any]] = sec.get("obstacles", [])
    safety: Safety | None = sec.get("safety", Safety())
    sim: Simulation | None = sec.get("simulation", Simulation())

    out, start = _vehicle_problems(veh) if veh is not None else ([], None)
    if forms is not None:
        for i, f in forms:
            out += _formation_problems(i, f, veh, leader)
        if leader is not None:
            out += _formation_order_problems(forms, leader)
    if obstacles and veh is not None and start is not None:
        out += _obstacle_problems(obstacles, veh, start, leader, forms)
    if safety is not None and veh is not None:
        out += _safety_problems(safety, veh)
    if safety is not None and safety.geofence is not None:
        out += _geofence_problems(safety.geofence, leader, start)
    if sim is not None and veh is not None:
        out += _dropout_problems(sim, veh)
        out += _emulator_fault_problems(sim, veh)
    return out


def _emulator_fault_problems(sim: Simulation, veh: Vehicles) -> list[str]:
    """``simulation.faults`` as ``sitl.faults.parse_faults`` checks it, each problem with
    its field path."""
    if not sim.faults:
        return []
    try:
        parse_faults(sim.faults, veh.count, path="simulation.faults")
    except FaultSpecError as e:
        return list(e.problems)
    return []


def _vehicle_problems(veh: Vehicles) -> tuple[list[str], np.ndarray | None]:
    """Problems of the fleet's start, and the start positions (N, 3) when there is one."""
    out = _layout_problems(veh)
    if out:
        return out, None
    start = _layout_positions(veh)
    return _start_separation_problems(veh, start), start


def _layout_problems(veh: Vehicles) -> list[str]:
    """A layout with a place for every vehicle."""
    lay = veh.layout
    if lay.type == "explicit":
        got = len(lay.positions or [])
        if got != veh.count:
            return [f"vehicles.layout.positions: {got} positions for {veh.count} vehicles "
                    f"(got {got})"]
    elif lay.rows is not None and lay.columns is not None and lay.rows * lay.columns < veh.count:
        return [f"vehicles.layout: a {lay.rows}x{lay.columns} grid has fewer places than "
                f"{veh.count} vehicles (got rows={lay.rows}, columns={lay.columns})"]
    return []


def _start_separation_problems(veh: Vehicles, start: np.ndarray) -> list[str]:
    d = _min_pair_distance(start)
    if d < 2 * veh.radius:
        return [f"vehicles.layout: vehicles closer than 2 * radius = {2 * veh.radius:g} m "
                f"at the start (got {d:.3g} m)"]
    return []


def _formation_problems(i: int, f: Formation, veh: Vehicles | None,
                        leader: Leader | None) -> list[str]:
    """Formation ``i`` on its own: its trigger, and its slots against the fleet."""
    where = f"formations[{i}]"
    out = []
    if i == 0 and not f.at.is_start:
        out.append(f"{where}.at: the first formation applies from the start "
                   f"(got {f.at.model_dump(exclude_none=True)})")
    if i > 0 and f.at.is_start:
        out.append(f"{where}.at: only the first formation applies from the start")
    if leader is not None and f.at.waypoint is not None and f.at.waypoint >= len(leader.waypoints):
        out.append(f"{where}.at.waypoint: index beyond the {len(leader.waypoints)} waypoints "
                   f"(got {f.at.waypoint})")
    if veh is not None:
        out += _slot_problems(where, f, veh)
    return out


def _slot_problems(where: str, f: Formation, veh: Vehicles) -> list[str]:
    """One slot per vehicle, no two slots closer than two vehicle radii (first failure)."""
    cap = f.spec().capacity()
    if cap is not None and cap != veh.count:
        what = "more" if cap > veh.count else "fewer"
        return [f"{where}: the {f.shape} has {what} slots than vehicles "
                f"(got {cap} slots for {veh.count} vehicles)"]
    if f.shape in ("grid", "square") and (f.rows or 0) > veh.count:
        return [f"{where}.rows: more rows than vehicles (got {f.rows} for {veh.count} vehicles)"]
    d = _min_pair_distance(f.spec().slots(veh.count))
    if d < 2 * veh.radius:
        return [f"{where}: slots closer than 2 * radius = {2 * veh.radius:g} m (got {d:.3g} m)"]
    return []


def _formation_order_problems(forms: list[tuple[int, Formation]], leader: Leader) -> list[str]:
    """Formations take over in the order they are listed."""
    times = fm.LeaderPath(leader.waypoints_ned(), leader.speed).waypoint_times()
    times = times + leader.start_delay
    t = [float(times[min(f.at.waypoint, len(times) - 1)]) if f.at.waypoint is not None
         else (f.at.time or 0.0) for _, f in forms]
    return [f"formations[{forms[k][0]}].at: starts before formations[{forms[k - 1][0]}]"
            f" (got t={t[k]:g} s < {t[k - 1]:g} s)"
            for k in range(1, len(t)) if t[k] < t[k - 1]]


def _start_probes(veh: Vehicles, start: np.ndarray, leader: Leader | None,
                  forms: list[tuple[int, Formation]] | None) -> list[tuple[str, np.ndarray]]:
    """Where the vehicles are before the mission moves: on the ground, in the hover at the
    first waypoint's altitude, and in the first formation's slots at t = 0."""
    probes = [("initial position", start)]
    if leader is None:
        return probes
    hover = start.copy()
    hover[:, 2] = leader.waypoints_ned()[0, 2]
    probes.append(("hover position", hover))
    if forms and forms[0][0] == 0:
        try:
            heading = None if leader.heading == "path" else math.radians(leader.heading)
            pose = fm.LeaderPath(leader.waypoints_ned(), leader.speed, heading).pose(0.0)
            r = forms[0][1].spec().slots(veh.count)
            probes.append(("first slot", fm.slot_positions(pose.pos, pose.heading, r)))
        except fm.FormationShapeError:
            pass
    return probes


def _obstacle_problems(obstacles: list[tuple[int, Any]], veh: Vehicles, start: np.ndarray,
                       leader: Leader | None,
                       forms: list[tuple[int, Formation]] | None) -> list[str]:
    """Obstacles on top of the start (at most three vehicles named per obstacle)."""
    oset = ObstacleSet([o.shape() for _, o in obstacles])
    probes = _start_probes(veh, start, leader, forms)
    dists = np.stack([oset.distance(pts)[0] for _, pts in probes])  # (P, N, K)
    worst = dists.argmin(axis=0)  # (N, K) probe with the least clearance
    out = []
    for col, j in enumerate(oset.order):  # columns are in ObstacleSet order
        k = obstacles[j][0]
        hit = np.flatnonzero(dists[:, :, col].min(axis=0) < veh.radius)
        for i in hit[:3]:
            w = worst[i, col]
            what, pts = probes[w]
            out.append(
                f"obstacles[{k}]: overlaps the {what} of vehicle {i + 1} at "
                f"{np.round(pts[i], 3).tolist()} (got clearance {dists[w, i, col]:.3g} m, "
                f"radius {veh.radius:g} m)"
            )
        if len(hit) > 3:
            out.append(f"obstacles[{k}]: overlaps {len(hit) - 3} more vehicles at the start")
    return out


def _safety_problems(safety: Safety, veh: Vehicles) -> list[str]:
    out = []
    if safety.min_vehicles > veh.count:
        out.append(f"safety.min_vehicles: more than the {veh.count} vehicles "
                   f"(got {safety.min_vehicles})")
    if safety.min_separation < 2 * veh.radius:
        out.append(f"safety.min_separation: must be >= 2 * vehicles.radius = "
                   f"{2 * veh.radius:g} m (got {safety.min_separation})")
    return out


def _geofence_problems(fence: Geofence, leader: Leader | None,
                       start: np.ndarray | None) -> list[str]:
    """Waypoints inside the fence; start positions inside its footprint (they stand on the
    ground, which may be below the fence's floor)."""
    lo, hi = (np.array(c) for c in fence.box())
    out = []
    if leader is not None:
        for i, p in enumerate(leader.waypoints_ned()):
            if np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9):
                out.append(f"leader.waypoints[{i}]: outside the geofence "
                           f"(got {np.round(p, 3).tolist()} NED)")
    for i, p in enumerate(start if start is not None else []):
        outside = np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9)
        if outside and not np.all((p[:2] >= lo[:2]) & (p[:2] <= hi[:2])):
            out.append(f"vehicles.layout: vehicle {i + 1} start outside the geofence "
                       f"(got {np.round(p, 3).tolist()} NED)")
    return out


def _dropout_problems(sim: Simulation, veh: Vehicles) -> list[str]:
    return [f"simulation.{key}[{i}].vehicle: no such vehicle among {veh.count} "
            f"(got {d.vehicle})"
            for key in ("dropouts", "link_cuts", "false_landings")
            for i, d in enumerate(getattr(sim, key)) if d.vehicle >= veh.count]


def _min_pair_distance(p: np.ndarray) -> float:
    if len(p) < 2:
        return math.inf
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    return float(d[np.triu_indices(len(p), 1)].min())


# ---------------------------------------------------------------------------------------
# Entry points


def parse_mission(data: Any, source: str = "<dict>") -> Mission:
    """Validate plain data (as loaded from YAML) into a :class:`Mission`.

    Raises :class:`MissionError` with every problem found: structural problems of all
    sections, and the cross-field checks of every section that parsed on its own. Keys of
    the old ``controller`` section are moved first (see LEGACY_CONTROLLER_KEYS).
    """
    if not isinstance(data, dict):
        raise MissionError([f"<mission>: must be a mapping (got {_fmt(data)})"], source)
    data, problems = _upgrade(data, source)
    try:
        mission = Mission.model_validate(data)
    except ValidationError as exc:
        problems += [_problem(e) for e in exc.errors()]
        sections = _parse_sections(data)
    else:
        sections = {
            "vehicles": mission.vehicles,
            "formations": list(enumerate(mission.formations)),
            "leader": mission.leader,
            "obstacles": list(enumerate(mission.obstacles)),
            "safety": mission.safety,
            "simulation": mission.simulation,
        }
    problems += [p for p in _semantic_problems(sections) if p not in problems]
    if problems:
        raise MissionError(problems, source)
    return mission


def _parse_sections(data: dict[str, Any]) -> dict[str, Any]:
    """Each section that validates on its own, for the cross-field checks."""
    from pydantic import TypeAdapter

    out: dict[str, Any] = {}
    for name, info in Mission.model_fields.items():
        if name not in data:
            if not info.is_required():
                out[name] = info.get_default(call_default_factory=True)
            continue
        value = data[name]
        if name in ("formations", "obstacles") and isinstance(value, list):
            # Item by item, so one bad formation does not hide the checks of the others.
            item = TypeAdapter(Formation if name == "formations" else ObstacleSpec)
            good = []
            for i, v in enumerate(value):
                try:
                    good.append((i, item.validate_python(v, strict=True)))
                except ValidationError:
                    pass
            out[name] = good
            continue
        try:
            out[name] = TypeAdapter(info.rebuild_annotation()).validate_python(value, strict=True)
        except ValidationError:
            pass
    return out


def read_yaml(path: str | Path, error: Callable[[list[str], str], Exception]) -> Any:
    """The YAML document in ``path``; an unreadable file or a syntax error raises
    ``error(problems, source)`` with the line and column."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise error([f"{p}: cannot read ({exc.strerror})"], str(p)) from None
    try:
        return yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown line"
        raise error([f"{p.name}: YAML syntax error at {where}: {exc.problem or exc}"],
                    str(p)) from None
    except yaml.YAMLError as exc:
        raise error([f"{p.name}: YAML error: {exc}"], str(p)) from None


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission YAML file."""
    return parse_mission(read_yaml(path, MissionError), source=str(Path(path)))
