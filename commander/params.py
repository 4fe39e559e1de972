"""Parameters declared once, in the module that uses them.

A module's tunables are one frozen dataclass whose fields are made with :func:`param`: the
default, the unit, the reason and the valid range sit together on the field. Two readers
use that one declaration:

* the dataclass itself, whose ``__post_init__`` calls :func:`check`, so a parameter set
  built directly (tests, benchmarks, the emulator's command line) is held to the same
  ranges as a mission;
* the mission (``commander.mission``), whose YAML sections are generated from the
  dataclasses with :func:`section` and turned back into them with :func:`build`; a
  default, a bound or a description is never copied into the mission.

This module imports only the standard library (pydantic on the first :func:`section`), so
that the emulator (``sitl.physics``) can declare its parameters here without importing
the commander's numerics.
"""

from __future__ import annotations

import dataclasses
import numbers
import typing
from collections.abc import Mapping
from typing import Any

_KEY = "ivyswarm.param"
_BOUNDS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}


@dataclasses.dataclass(frozen=True)
class ParamInfo:
    """What a field of a parameter dataclass carries besides its default."""

    doc: str
    """Why the parameter exists and why its default is what it is."""
    unit: str = ""
    """Unit of the value ('' for a count, a flag, a choice or a pure number)."""
    bounds: Mapping[str, float] = dataclasses.field(default_factory=dict)
    """Valid range as pydantic spells it: gt, ge, lt, le."""

    @property
    def description(self) -> str:
        return f"{self.doc} [{self.unit}]" if self.unit else self.doc


def param(default: Any, *, doc: str, unit: str = "", gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None) -> Any:
    """A dataclass field with its unit, its reason and its valid range (None: no bound)."""
    bounds = {k: v for k, v in (("gt", gt), ("ge", ge), ("lt", lt), ("le", le)) if v is not None}
    return dataclasses.field(default=default,
                             metadata={_KEY: ParamInfo(doc=doc, unit=unit, bounds=bounds)})


def info(owner: type, name: str) -> ParamInfo:
    """The :class:`ParamInfo` of field ``name`` of the parameter dataclass ``owner``."""
    for f in dataclasses.fields(owner):
        if f.name == name:
            if _KEY not in f.metadata:
                raise TypeError(f"{owner.__name__}.{name} is not declared with param()")
            return f.metadata[_KEY]
    raise AttributeError(f"{owner.__name__} has no parameter {name!r}")


def _shown(bound: float) -> str:
    return f"{bound:g}"


def _range_text(bounds: Mapping[str, float]) -> str:
    """'>= 0', '> 0' or 'in (0, 1]' (both ends, the form people read as a range)."""
    lower = next(((k, v) for k, v in bounds.items() if k in ("gt", "ge")), None)
    upper = next(((k, v) for k, v in bounds.items() if k in ("lt", "le")), None)
    if lower and upper:
        left = "(" if lower[0] == "gt" else "["
        right = ")" if upper[0] == "lt" else "]"
        return f"in {left}{_shown(lower[1])}, {_shown(upper[1])}{right}"
    kind, bound = lower or upper  # type: ignore[misc]
    return f"{_BOUNDS[kind]} {_shown(bound)}"


def _within(value: float, bounds: Mapping[str, float]) -> bool:
    # Written so that NaN fails every bound.
    tests = {"gt": lambda b: value > b, "ge": lambda b: value >= b,
             "lt": lambda b: value < b, "le": lambda b: value <= b}
    return all(tests[k](b) for k, b in bounds.items())


def problems(obj: Any) -> list[str]:
    """Fields of a parameter dataclass instance outside their declared range, one line each
    (``smoothing must be in (0, 1] (got 0.0)``); None (where a field allows it) passes."""
    out = []
    for f in dataclasses.fields(obj):
        pi = f.metadata.get(_KEY)
        value = getattr(obj, f.name)
        if pi is None or not pi.bounds or value is None or isinstance(value, bool):
            continue
        if isinstance(value, numbers.Real) and not _within(value, pi.bounds):
            out.append(f"{f.name} must be {_range_text(pi.bounds)} (got {value})")
    return out


def check(obj: Any, *extra: str) -> None:
    """Raise ValueError naming every field out of range, and the ``extra`` problems of
    relations between fields that the caller found (empty strings are ignored)."""
    found = problems(obj) + [e for e in extra if e]
    if found:
        raise ValueError("; ".join(found))


# ---------------------------------------------------------------------------------------
# Mission sections


_OWN: Any = type("OwnDefault", (), {"__repr__": lambda self: "<the owner's default>"})()
"""Marker of a section field that keeps its dataclass's default."""


@dataclasses.dataclass(frozen=True)
class From:
    """A field of a mission section that is the parameter ``name`` of dataclass ``owner``.

    ``annotation`` replaces the dataclass's type where YAML spells the value differently
    (a point as a list or a {north, east, alt} mapping); ``default`` replaces the default
    where the mission derives it (None: "the same as another field"); ``bounds`` narrow
    the range where a mission must not use a value the module accepts. Each such case is
    a rule of the mission, stated there once.
    """

    owner: type
    name: str
    annotation: Any = None
    default: Any = _OWN
    bounds: Mapping[str, float] = dataclasses.field(default_factory=dict)


def take(owner: type, name: str, *, annotation: Any = None, default: Any = _OWN,
         **bounds: float) -> From:
    """Shorthand for :class:`From` (``take(SafetySettings, "stale_timeout")``)."""
    return From(owner, name, annotation, default, bounds)


def fields_of(owner: type, *, exclude: tuple[str, ...] = (),
              **replace: From) -> dict[str, From]:
    """Every parameter of ``owner`` (but ``exclude``) as a section field of the same name;
    ``replace`` gives the ones the mission takes with another type, default or range."""
    out: dict[str, From] = {}
    for f in dataclasses.fields(owner):
        if f.name not in exclude and _KEY in f.metadata:
            out[f.name] = replace.get(f.name, From(owner, f.name))
    return out


def _yaml_form(value: Any) -> Any:
    """Defaults as plain YAML data has them: a tuple is a list."""
    if isinstance(value, tuple):
        return [_yaml_form(v) for v in value]
    return value


def _yaml_type(annotation: Any) -> Any:
    """A fixed-length tuple type as YAML writes it: a list of that length."""
    from pydantic import Field

    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is tuple and args and Ellipsis not in args \
            and len(set(args)) == 1:
        return typing.Annotated[list[args[0]], Field(min_length=len(args), max_length=len(args))]
    return annotation


def _field(spec: From) -> tuple[Any, Any]:
    from pydantic import Field

    pi = info(spec.owner, spec.name)
    f = next(f for f in dataclasses.fields(spec.owner) if f.name == spec.name)
    hints = typing.get_type_hints(spec.owner)
    annotation = spec.annotation if spec.annotation is not None else _yaml_type(hints[spec.name])
    default = f.default if spec.default is _OWN else spec.default
    bounds = dict(pi.bounds)
    for side in (("gt", "ge"), ("lt", "le")):  # a narrower bound replaces the same side's
        if any(k in spec.bounds for k in side):
            for k in side:
                bounds.pop(k, None)
    bounds.update(spec.bounds)
    meta = Field(description=pi.description, **bounds)
    return typing.Annotated[annotation, meta], _yaml_form(default)


def section(name: str, fields: Mapping[str, From | tuple[Any, Any]], *, base: type,
            doc: str | None = None) -> type:
    """A strict pydantic model named ``name`` with the given fields, in that order.

    A :class:`From` field takes type, default, range and description from its dataclass;
    any other value is a pydantic field definition ``(annotation, default)`` for what only
    the mission has. ``base`` carries the model config (extra keys forbidden, strict
    types). Subclass the result to add validators and methods.
    """
    from pydantic import create_model

    definitions: dict[str, Any] = {}
    owned: dict[str, tuple[type, str]] = {}
    for key, spec in fields.items():
        if isinstance(spec, From):
            definitions[key] = _field(spec)
            owned[key] = (spec.owner, spec.name)
        else:
            definitions[key] = spec
    model = create_model(name, __base__=base, __doc__=doc, __module__=__name__, **definitions)
    model.__param_fields__ = owned
    return model


def owned_fields(model: Any) -> dict[str, tuple[type, str]]:
    """``{section field: (owner dataclass, its field)}`` of a section model or instance."""
    return dict(getattr(model, "__param_fields__", {}))


def build(owner: type, *sections: Any, **derived: Any) -> Any:
    """The ``owner`` dataclass from the fields of ``sections`` that belong to it; ``derived``
    sets the parameters the mission computes (and wins over a section's value)."""
    kwargs: dict[str, Any] = {}
    for sec in sections:
        for key, (cls, name) in owned_fields(sec).items():
            if cls is owner:
                value = getattr(sec, key)
                kwargs[name] = tuple(value) if isinstance(value, list) else value
    kwargs.update(derived)
    return owner(**kwargs)

