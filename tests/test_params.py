"""Parameter declarations: one field carries default, unit, reason and range; sections and
dataclasses are built from it."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest
from pydantic import BaseModel, ConfigDict, ValidationError

from commander.params import (
    build,
    check,
    fields_of,
    info,
    owned_fields,
    param,
    problems,
    section,
    take,
)


@dataclasses.dataclass(frozen=True)
class Pump:
    rate: float = param(2.0, unit="l/s", gt=0, doc="Flow at full power.")
    share: float = param(0.5, ge=0, le=1, doc="Duty cycle.")
    lag: float = param(0.1, unit="s", gt=0, lt=1, doc="Start-up delay.")
    mode: Literal["on", "off"] = param("on", doc="Switch.")
    inlet: tuple[float, float] = param((0.0, 1.0), unit="m", doc="Inlet position.")
    spare: float | None = param(None, unit="s", gt=0, doc="Optional timer.")

    def __post_init__(self) -> None:
        check(self, "" if self.lag < self.rate else "lag must be below rate")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def test_param_carries_unit_reason_and_range():
    pi = info(Pump, "rate")
    assert (pi.unit, pi.doc, dict(pi.bounds)) == ("l/s", "Flow at full power.", {"gt": 2.0 * 0})
    assert pi.description == "Flow at full power. [l/s]"
    assert info(Pump, "share").description == "Duty cycle."
    with pytest.raises(AttributeError, match="no parameter 'flow'"):
        info(Pump, "flow")


def test_check_names_every_field_out_of_range():
    assert problems(Pump()) == []
    bad = Pump.__new__(Pump)  # bypass __post_init__ to see the raw list
    for k, v in {"rate": 0.0, "share": 1.5, "lag": 1.0, "mode": "on", "inlet": (0.0, 0.0),
                 "spare": None}.items():
        object.__setattr__(bad, k, v)
    assert problems(bad) == ["rate must be > 0 (got 0.0)", "share must be in [0, 1] (got 1.5)",
                             "lag must be in (0, 1) (got 1.0)"]
    with pytest.raises(ValueError, match=r"share must be in \[0, 1\] \(got nan\)"):
        Pump(share=float("nan"))
    with pytest.raises(ValueError, match="spare must be > 0"):
        Pump(spare=-1.0)
    with pytest.raises(ValueError, match="lag must be below rate"):
        Pump(rate=0.05)


def test_section_is_built_from_the_dataclass():
    Section = section("PumpSection", fields_of(Pump, exclude=("spare",)), base=_Strict)
    assert list(Section.model_fields) == ["rate", "share", "lag", "mode", "inlet"]
    s = Section()
    assert (s.rate, s.inlet) == (2.0, [0.0, 1.0])  # YAML has lists, not tuples
    assert Section.model_fields["lag"].description == "Start-up delay. [s]"
    assert build(Pump, s) == Pump()
    assert build(Pump, Section(rate=3, inlet=[1.0, 2.0]), spare=4.0) == Pump(
        rate=3, inlet=(1.0, 2.0), spare=4.0)
    for bad in ({"rate": 0}, {"share": 2.0}, {"mode": "auto"}, {"extra": 1}, {"rate": "2"},
                {"inlet": [1.0]}, {"inlet": (1.0, 2.0)}):
        with pytest.raises(ValidationError):
            Section(**bad)


def test_renamed_fields_narrowed_bounds_and_own_defaults():
    Section = section("Renamed", {
        "flow": take(Pump, "rate", gt=1),
        "timer": take(Pump, "spare", default=None),
        "duty": take(Pump, "share", annotation=float),
        "note": (str, ""),
    }, base=_Strict)
    assert owned_fields(Section) == {"flow": (Pump, "rate"), "timer": (Pump, "spare"),
                                     "duty": (Pump, "share")}
    with pytest.raises(ValidationError) as err:
        Section(flow=1.0)
    (e,) = err.value.errors()
    assert e["type"] == "greater_than" and e["ctx"] == {"gt": 1}  # the lower bound replaced
    s = Section(flow=3.0, note="x")
    assert build(Pump, s) == Pump(rate=3.0)
    assert "note" not in owned_fields(s)
