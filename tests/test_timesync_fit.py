"""The clock estimate's small-window arithmetic: the drift line and the round-trip
quantile against numpy's (np.polyfit, np.percentile) and against exact rational
arithmetic, and a TimeSync fed the same answers as one computing them with numpy."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from commander.link import timesync as ts_mod
from commander.link.timesync import (
    DRIFT_FIT,
    DRIFT_RTT_SLACK,
    DRIFT_SPAN,
    MAX_DRIFT,
    RTT_QUANTILE,
    TimeSync,
    fit_line,
    quantile,
)


def exact_line(x: list[float], y: list[float]) -> tuple[float, float]:
    """The least-squares line of the given doubles in rational arithmetic, rounded once."""
    fx, fy = [Fraction(v) for v in x], [Fraction(v) for v in y]
    n = len(fx)
    xm, ym = sum(fx) / n, sum(fy) / n
    sxx = sum((a - xm) ** 2 for a in fx)
    slope = sum((a - xm) * (b - ym) for a, b in zip(fx, fy, strict=True)) / sxx
    return float(slope), float(ym - slope * xm)


def windows(rng: np.random.Generator) -> list[tuple[str, list[float], list[float]]]:
    """(name, times since the first [s], offsets [s]) of 2..16 answers."""
    out = []
    for n in range(2, 17):
        for _ in range(4):
            t = np.sort(rng.uniform(0.0, 16.0, n))
            t[-1] = t[0] + max(t[-1] - t[0], 0.5)  # the code requires a span
            x = (t - t[0]).tolist()
            base = float(rng.choice([0.0, -3.2, 1234.5678, 1.7e9, -1e9]))
            drift = float(rng.choice([0.0, 5e-5, -5e-5, 0.23, -0.3]))
            noise = float(rng.choice([0.0, 1e-4, 3e-3]))
            o = (base + drift * np.array(x) + rng.normal(0.0, noise, n)).tolist()
            out.append((f"n={n} base={base} drift={drift} noise={noise}", x, o))
        x = np.linspace(0.0, 15.0, n).tolist()
        out.append((f"n={n} equal offsets", x, [42.125] * n))
        out.append((f"n={n} 1e9 s, 50 ppm", x, [1e9 + 5e-5 * v for v in x]))
        jump = [0.01 * v + (0.8 if k >= n // 2 else 0.0) for k, v in enumerate(x)]
        out.append((f"n={n} a jump", x, jump))
    # irregular receive times, as a real link gives them
    out.append(("jittered", [0.0, 1.003, 2.0101, 2.998, 4.02, 5.0, 6.7], [
        -1.7e9 + 1e-3 * k for k in range(7)]))
    return out


@pytest.mark.parametrize("case", windows(np.random.default_rng(7)), ids=lambda c: c[0])
def test_line_matches_polyfit(case: tuple[str, list[float], list[float]]):
    _, x, o = case
    slope, icpt = fit_line(x, o)
    ref_slope, ref_icpt = np.polyfit(np.array(x), np.array(o), 1)
    ex_slope, ex_icpt = exact_line(x, o)
    # What the doubles of the offsets can tell apart: their rounding over the span.
    span = max(x) - min(x)
    scale = max(abs(v) for v in o)
    slope_tol = 1e-12 * abs(ex_slope) + 1e-15 * scale / span
    assert abs(slope - ex_slope) <= slope_tol
    assert abs(slope - ref_slope) <= slope_tol + abs(ref_slope - ex_slope)
    icpt_tol = 1e-12 * max(abs(ex_icpt), scale) + 1e-15 * scale
    assert abs(icpt - ex_icpt) <= icpt_tol
    assert abs(icpt - ref_icpt) <= icpt_tol + abs(ref_icpt - ex_icpt)


def test_line_well_conditioned_to_1e12_of_polyfit():
    """Offsets near zero (the usual case once the first offset is known): 1e-12 of
    numpy's line."""
    rng = np.random.default_rng(11)
    for n in range(2, 17):
        for _ in range(50):
            x = np.sort(rng.uniform(0.0, 16.0, n))
            x = (x - x[0]) * (1.0 if x[-1] - x[0] > 0.5 else 30.0)
            o = rng.uniform(-2.0, 2.0) + rng.uniform(-0.3, 0.3) * x + rng.normal(0, 1e-3, n)
            slope, icpt = fit_line(x.tolist(), o.tolist())
            ref_slope, ref_icpt = np.polyfit(x, o, 1)
            assert slope == pytest.approx(ref_slope, rel=1e-12, abs=1e-14)
            assert icpt == pytest.approx(ref_icpt, rel=1e-12, abs=1e-14)


def test_line_exact_cases():
    assert fit_line([0.0, 1.0], [3.0, 5.0]) == (2.0, 3.0)
    assert fit_line([0.0, 4.0, 8.0, 12.0], [7.5] * 4) == (0.0, 7.5)
    with pytest.raises(ZeroDivisionError):  # no span: the caller never fits one
        fit_line([2.0, 2.0], [1.0, 3.0])


def rtt_windows(rng: np.random.Generator) -> list[list[float]]:
    out = []
    for n in range(1, 17):
        out.append(rng.uniform(0.001, 0.05, n).tolist())
        out.append(rng.exponential(0.01, n).tolist())
        out.append([0.004] * n)  # equal round trips
        out.append(sorted(rng.uniform(0.0, 1.0, n).tolist(), reverse=True))
        out.append([0.002] * (n - 1) + [2.5])  # one answer that waited a tick
        out.append(rng.choice([0.0, 1e-9, 0.003, 1e3], size=n).tolist())
    return out


@pytest.mark.parametrize("q", [0.0, 25.0, 50.0, 75.0, 95.0, 100.0, 12.5, 100 / 3])
def test_quantile_matches_percentile(q: float):
    for values in rtt_windows(np.random.default_rng(int(q * 10))):
        got = quantile(values, q / 100.0)
        ref = float(np.percentile(values, q))
        assert got == pytest.approx(ref, rel=1e-12, abs=1e-300), values
        assert min(values) <= got <= max(values)


def test_quantile_of_the_window_is_numpys_bit_for_bit():
    """The round trip of the estimate: np.percentile's own interpolation, the same bits."""
    for values in rtt_windows(np.random.default_rng(3)):
        assert quantile(values, RTT_QUANTILE / 100.0) == float(
            np.percentile(values, RTT_QUANTILE))


class NumpyTimeSync(TimeSync):
    """TimeSync with the drift line and the round-trip quantile from numpy."""

    def _fit_drift(self) -> None:
        least = min(x.rtt for x in self.recent)
        fast = [e for e in self.recent if e.rtt <= 2.0 * least + DRIFT_RTT_SLACK]
        if len(fast) < 4 or fast[-1].t - fast[0].t < DRIFT_SPAN:
            return
        t = np.array([e.t for e in fast])
        o = np.array([e.offset for e in fast])
        slope, icpt = np.polyfit(t - t[0], o, 1)
        resid = np.abs(o - (icpt + slope * (t - t[0]))).max()
        if resid > DRIFT_FIT + 2.0 * min(e.rtt for e in fast) or abs(slope) > MAX_DRIFT:
            self.drift = 0.0
            self.recent.clear()
            self.recent.append(fast[-1])
        else:
            self.drift = float(slope)

    def _estimate(self) -> None:
        best = min(self.exchanges, key=lambda e: e.rtt)
        self.offset, self.best_rtt, self.t_ref = best.offset, best.rtt, best.t
        self.rtt = float(np.percentile([e.rtt for e in self.exchanges], RTT_QUANTILE))


@pytest.mark.parametrize("boot,rate,jump_at", [
    (0.0, 1.0, None), (-1e3, 1.0 - 5e-5, None), (1.7e9, 1.0 + 5e-5, 40),
    (0.0, 0.77, 25), (5e5, 1.0, 30)])
def test_timesync_follows_its_numpy_twin(boot: float, rate: float, jump_at: int | None):
    """Fed the same answers (jitter, answers that waited a tick, a clock that jumps), the
    estimate equals that of the numpy arithmetic throughout."""
    rng = np.random.default_rng(int(rate * 100) + (jump_at or 0))
    ours, twin = TimeSync(), NumpyTimeSync()
    for k in range(80):
        now = 10.0 + k * (1.0 + rng.uniform(-0.05, 0.05))
        rtt = rng.uniform(0.002, 0.01) + (0.03 if rng.random() < 0.2 else 0.0)
        clock = boot + (now + rtt / 2) * rate + (7.0 if jump_at and k >= jump_at else 0.0)
        tc1 = int(round(clock * 1e9))
        a, b = ours.request(now), twin.request(now)
        assert a == b
        ea, eb = ours.answer(tc1, a, now + rtt), twin.answer(tc1, b, now + rtt)
        assert ea == eb
        assert ours.offset == twin.offset and ours.t_ref == twin.t_ref
        assert ours.resets == twin.resets and len(ours.recent) == len(twin.recent)
        assert ours.rtt == twin.rtt
        # polyfit's own error grows with the offset (1e-7 at 1.7e9 s): the line from the
        # centred sums is the exact one (to rounding), numpy's is within its error of it.
        scale = 1e-15 * max(1.0, abs(ours.offset))
        assert abs(ours.drift - twin.drift) <= 1e-9 * abs(twin.drift) + scale
        least = min(e.rtt for e in ours.recent)
        fast = [e for e in ours.recent if e.rtt <= 2.0 * least + DRIFT_RTT_SLACK]
        if ours.drift != 0.0 and len(fast) >= 4 and fast[-1].t - fast[0].t >= DRIFT_SPAN:
            x = [e.t - fast[0].t for e in fast]
            exact = exact_line(x, [e.offset for e in fast])[0]
            assert ours.drift == pytest.approx(exact, rel=1e-12, abs=1e-20)
    if jump_at is None:
        assert ours.rate == pytest.approx(rate, rel=1e-5)


def test_answer_does_no_array_work(monkeypatch: pytest.MonkeyPatch):
    """An answer costs no numpy call (the module keeps numpy for the run's statistics)."""
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("numpy called per answer")

    monkeypatch.setattr(ts_mod.np, "polyfit", refuse)
    monkeypatch.setattr(ts_mod.np, "percentile", refuse)
    monkeypatch.setattr(ts_mod.np, "array", refuse)
    sync = TimeSync()
    for k in range(30):
        now = float(k)
        ts1 = sync.request(now)
        sync.answer(int((now * 0.999 + 3.0) * 1e9), ts1, now + 0.004)
    assert math.isfinite(sync.offset) and sync.drift == pytest.approx(1e-3, rel=1e-3)
