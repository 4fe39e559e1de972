"""The vehicle's position estimate is off the truth, and it says by how much.

PX4 SIH's EKF2 position was seen 0.2 m (median) to 0.8 m (p95) off the truth, varying over
tens of seconds, while its ESTIMATOR_STATUS reported ``pos_horiz_accuracy`` of about 0.29 m.
The emulator streams ESTIMATOR_STATUS at PX4's onboard-mode 1 Hz, and the
``estimate_error`` fault (``sitl.faults``, ``sitl.estimator``) adds a slowly varying
horizontal bias to the estimate, reported in that accuracy. Here: the fault's spec, the
bias as a process (stationary RMS, correlation time), where it acts (the estimate, never
the truth), the stream over UDP, and a long run in which the reported accuracy matches
the error of what is reported.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
from conftest import geo_offset
from pymavlink import mavutil
from test_autopilot import DT, Harness

from commander.dialect import Codec
from sitl import cli, estimator
from sitl.autopilot import ESTIMATOR_AIDING, ESTIMATOR_NOT_AIDING, Mode
from sitl.faults import FaultSpecError, VehicleFaults, faults_from_flags, parse_faults
from sitl.fleet import Fleet, FleetConfig
from sitl.physics import PhysicsParams

mav = mavutil.mavlink
EST = mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS
NOISE = PhysicsParams().pos_noise
"""The default white position noise per axis [m]."""


def accuracy(sigma: float, noise: float = NOISE) -> float:
    """The horizontal accuracy a vehicle should report [m]."""
    return math.sqrt(2.0 * noise ** 2 + sigma ** 2)


# --- the fault's spec -------------------------------------------------------------------


def test_estimate_error_forms_and_how_entries_combine():
    out = parse_faults([
        {"vehicles": 0, "estimate_error": 0.3},
        {"vehicles": [1, 2], "estimate_error": {"sigma": 0.5, "tau": 40.0}},
        {"vehicles": 2, "estimate_error": {"sigma": 0.2, "tau": 5.0}},  # smaller: ignored
        {"vehicles": 1, "estimate_error": {"sigma": 0.7}},  # larger: wins, default tau
        {"vehicles": 3, "estimate_error": 0},
    ], 5)
    got = [(f.estimate_error, f.estimate_error_tau) for f in out]
    tau = estimator.POSITION_ERROR_TAU
    assert tau == 20.0
    assert got == [(0.3, tau), (0.7, tau), (0.5, 40.0), (0.0, tau), (0.0, tau)]
    assert VehicleFaults().estimate_error == 0.0
    # It is no link fault.
    assert not any(f.any_link_fault for f in out)


@pytest.mark.parametrize(("value", "text"), [
    (-0.1, "faults[0].estimate_error: must be a number >= 0 [m] or {sigma: M, tau: S} "
           "(got -0.1)"),
    ("big", "faults[0].estimate_error: must be a number >= 0 [m] or {sigma: M, tau: S} "
            "(got 'big')"),
    (True, "faults[0].estimate_error: must be a number >= 0 [m] or {sigma: M, tau: S} "
           "(got True)"),
    (math.inf, "faults[0].estimate_error: must be a number >= 0 [m] or {sigma: M, tau: S} "
               "(got inf)"),
    ({"sigma": -1}, "faults[0].estimate_error.sigma: must be a number >= 0 [m] (got -1)"),
    ({"sigma": "x"}, "faults[0].estimate_error.sigma: must be a number >= 0 [m] (got 'x')"),
    ({"sigma": 0.3, "tau": 0}, "faults[0].estimate_error.tau: must be a number > 0 [s] "
                               "(got 0)"),
    ({"sigma": 0.3, "tau": -5.0}, "faults[0].estimate_error.tau: must be a number > 0 [s] "
                                  "(got -5.0)"),
    ({"sigma": 0.3, "tau": "slow"}, "faults[0].estimate_error.tau: must be a number > 0 [s] "
                                    "(got 'slow')"),
    ({"tau": 20.0}, "faults[0].estimate_error.sigma: missing (the horizontal RMS error [m])"),
    ({"sigma": 0.3, "rms": 1}, "faults[0].estimate_error.rms: unknown key (got 1)"),
])
def test_bad_estimate_error_is_named_with_its_value(value, text):
    with pytest.raises(FaultSpecError) as e:
        parse_faults([{"vehicles": "all", "estimate_error": value}], 2)
    assert e.value.problems == [text]


def test_a_fleet_refuses_an_estimate_error_built_wrong_in_code():
    for bad in (VehicleFaults(estimate_error=-0.1), VehicleFaults(estimate_error_tau=0.0),
                VehicleFaults(estimate_error=math.nan)):
        with pytest.raises(ValueError, match="estimate_error must be >= 0"):
            Fleet(FleetConfig(count=1, faults=[bad]))


def test_every_bad_field_is_reported_at_once():
    with pytest.raises(FaultSpecError) as e:
        parse_faults([{"estimate_error": {"sigma": -1, "tau": 0}},
                      {"vehicles": 1, "estimate_error": "x"}], 2)
    assert e.value.problems == [
        "faults[0].estimate_error.sigma: must be a number >= 0 [m] (got -1)",
        "faults[0].estimate_error.tau: must be a number > 0 [s] (got 0)",
        "faults[1].estimate_error: must be a number >= 0 [m] or {sigma: M, tau: S} "
        "(got 'x')",
    ]


def test_estimate_error_from_flags():
    entries = faults_from_flags(3, estimate_errors=["all:0.3", "1:0.5:40"])
    assert entries == [{"vehicles": "all", "estimate_error": {"sigma": 0.3}},
                       {"vehicles": [1], "estimate_error": {"sigma": 0.5, "tau": 40.0}}]
    args = argparse.ArgumentParser()
    cli.add_arguments(args)
    cfg = cli.config_from_args(args.parse_args(
        ["-n", "3", "--estimate-error", "all:0.3", "--estimate-error", "1:0.5:40"]))
    assert [(f.estimate_error, f.estimate_error_tau) for f in cfg.faults] == [
        (0.3, 20.0), (0.5, 40.0), (0.3, 20.0)]
    for bad, text in (("0", "--estimate-error: expected VEHICLES:SIGMA[:TAU] (got '0')"),
                      ("0:x", "--estimate-error: SIGMA and TAU must be numbers (got '0:x')")):
        with pytest.raises(FaultSpecError) as e:
            faults_from_flags(1, estimate_errors=[bad])
        assert e.value.problems == [text]
    with pytest.raises(FaultSpecError) as e:
        parse_faults(faults_from_flags(1, estimate_errors=["0:0.3:0"]), 1, path="flags")
    assert e.value.problems == ["flags[0].estimate_error.tau: must be a number > 0 [s] (got 0.0)"]


# --- the bias as a process --------------------------------------------------------------


def test_bias_is_gauss_markov_with_rms_sigma_and_correlation_time_tau():
    """Many vehicles at once: stationary from the start, horizontal RMS sigma (sigma/sqrt 2
    per axis), autocorrelation exp(-lag/tau), independent of the step."""
    n, sigma, tau = 4000, 0.3, 20.0
    rng = np.random.default_rng(2)
    sig, taus = np.full(n, sigma), np.full(n, tau)
    b0 = estimator.initial_position_error(sig, rng)
    assert b0.shape == (n, 2)
    # Horizontal RMS over vehicles; the standard error of a mean square over 2n
    # independent normal draws is sqrt(2 / 2n) of it: 4 of them is 4.5 %.
    assert np.sqrt(np.mean(np.sum(b0 ** 2, axis=1))) == pytest.approx(sigma, rel=0.045)
    b = b0
    for _ in range(int(round(tau / 0.5))):  # to t = tau in coarse steps ...
        b = estimator.advance_position_error(b, 0.5, sig, taus, rng)
    c = b0
    for _ in range(int(round(tau / DT))):  # ... and in the physics' steps
        c = estimator.advance_position_error(c, DT, sig, taus, rng)
    for later in (b, c):
        assert np.sqrt(np.mean(np.sum(later ** 2, axis=1))) == pytest.approx(sigma, rel=0.045)
        corr = float(np.sum(b0 * later) / np.sqrt(np.sum(b0 ** 2) * np.sum(later ** 2)))
        assert corr == pytest.approx(math.exp(-1.0), abs=0.04)  # 1/sqrt(2n) = 0.011
    # One step of the physics moves it by about sigma sqrt(dt / tau) = 3 % of sigma (a
    # white error would be new every step).
    d = estimator.advance_position_error(b0, DT, sig, taus, rng)
    a = math.exp(-DT / tau)
    step = sigma / math.sqrt(2) * math.sqrt(1 - a * a)
    assert float(np.sqrt(np.mean((d - a * b0) ** 2))) == pytest.approx(step, rel=0.045)
    # Without the fault: zero, and nothing is drawn.
    state = rng.bit_generator.state
    zero = estimator.initial_position_error(np.zeros(3), rng)
    assert (estimator.advance_position_error(zero, DT, np.zeros(3), np.full(3, tau), rng)
            == 0).all()
    assert rng.bit_generator.state == state


# --- the truth/estimate boundary in memory ----------------------------------------------


# A run of the fleet before the estimate error existed (seed 11, gusts, default noise,
# vehicle 0 arms and takes off, 3 s hover): the estimate and the truth it produced. Bit for
# bit on the kind of CPU they were recorded on (AVX-512); numpy's vectorised exp rounds
# otherwise on another (2.2e-16 m apart on an AMD EPYC), hence BEFORE_ATOL.
BEFORE_SENSE = np.array([[0.04652310898145033, -0.02290668976519277, -3.0408655187079607],
                         [-0.07195965277228449, -0.08315433778103842, 0.6620161359288725]])
BEFORE_TRUTH = np.array([[0.056060925656899185, -0.016379253583614233, -2.502748329091045],
                         [-0.01838346015182062, 1.9798616463485508, 0.0]])
BEFORE_ATOL = 1e-12
"""[m] The CPU's rounding, not a change of the flight."""


def _flown(faults=None) -> Harness:
    h = Harness(n=2, seed=11, physics=PhysicsParams(gust_sigma=0.3),
                rates={"HEARTBEAT": 1.0, "SYS_STATUS": 1.0}, faults=faults)
    h.takeoff(0)
    h.run(3.0)
    return h


def test_a_fleet_without_the_fault_repeats_its_earlier_runs_bit_for_bit():
    h = _flown()
    np.testing.assert_allclose(np.array([ap._sense.pos for ap in h.fleet.autopilots]),
                               BEFORE_SENSE, rtol=0, atol=BEFORE_ATOL)
    np.testing.assert_allclose(h.fleet.state.pos, BEFORE_TRUTH, rtol=0, atol=BEFORE_ATOL)
    assert (h.fleet.estimate_bias() == 0).all()
    # The fault on one vehicle leaves the other's estimate and truth, and the physics'
    # random stream, exactly as they were.
    g = _flown([VehicleFaults(), VehicleFaults(estimate_error=0.3)])
    np.testing.assert_array_equal(g.fleet.autopilots[0]._sense.pos,
                                  h.fleet.autopilots[0]._sense.pos)
    np.testing.assert_array_equal(g.fleet.state.pos[0], h.fleet.state.pos[0])
    assert g.fleet._rng.bit_generator.state == h.fleet._rng.bit_generator.state
    # The faulty one stands on the ground: truth unchanged, estimate off by the bias.
    np.testing.assert_array_equal(g.fleet.state.pos[1], h.fleet.state.pos[1])
    bias = g.fleet.estimate_bias()[1]
    assert 0 < np.hypot(*bias) < 1.5
    np.testing.assert_allclose(g.fleet.autopilots[1]._sense.pos,
                               h.fleet.autopilots[1]._sense.pos + np.array([*bias, 0.0]),
                               atol=1e-12)


def test_the_estimate_carries_the_bias_and_the_vehicle_controls_on_it():
    """Reported positions (local and global), home at arming and position control are in
    the estimate; the truth is off by the bias; height is untouched."""
    tau = 1e9  # the bias stays put during the test (moves by < 1e-4 m)
    h = Harness(n=2, seed=4, rates={"HEARTBEAT": 1.0, "SYS_STATUS": 1.0,
                                    "LOCAL_POSITION_NED": 10.0, "GLOBAL_POSITION_INT": 10.0,
                                    "ESTIMATOR_STATUS": 1.0},
                faults=[VehicleFaults(estimate_error=0.5, estimate_error_tau=tau),
                        VehicleFaults()])
    h.run(1.0)
    bias = h.fleet.estimate_bias()
    assert bias.shape == (2, 2) and (bias[1] == 0).all() and np.hypot(*bias[0]) > 0.05
    for i in range(2):
        lp = h.take("LOCAL_POSITION_NED", i)[-1]
        gp = h.take("GLOBAL_POSITION_INT", i)[-1]
        est = h.local(i)[:2] + bias[i]
        assert (lp.x, lp.y) == pytest.approx(tuple(est), abs=1e-4)
        assert lp.z == pytest.approx(h.fleet.height_bias()[i], abs=1e-4)  # height: as before
        o = h.ap(i).config.origin
        north, east = geo_offset(o.lat, o.lon, gp.lat / 1e7, gp.lon / 1e7)
        assert (north, east) == pytest.approx(tuple(est), abs=0.02)
        es = h.take("ESTIMATOR_STATUS", i)[-1]
        assert es.pos_horiz_accuracy == pytest.approx((0.5, 0.0)[i], rel=1e-6)  # no noise here
    assert h.fleet.stats()["vehicles"][0]["estimate_bias"] == [round(float(c), 3)
                                                               for c in bias[0]]
    # Home at arming is the estimate, and HOLD holds the estimate there: in truth the
    # vehicle hovers -bias away from home.
    h.takeoff(0)
    h.run(6.0)
    assert h.ap(0).mode is Mode.HOLD
    np.testing.assert_allclose(h.ap(0).home_local[:2], bias[0], atol=1e-3)
    np.testing.assert_allclose(h.ap(0)._sense.pos[:2], bias[0], atol=0.02)
    np.testing.assert_allclose(h.local(0)[:2], [0.0, 0.0], atol=0.02)
    # An offboard position setpoint is reached in the estimate, missed in truth.
    h.stream(0.3, (0, 0, 0))
    assert h.set_mode(Mode.OFFBOARD) == mav.MAV_RESULT_ACCEPTED
    for _ in range(40):
        h.send(h.mav.set_position_target_local_ned_encode(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b100111111000, 3.0, -2.0, -2.5,
            0, 0, 0, 0, 0, 0, 0.0, 0))
        h.run(0.25)
    lp = h.take("LOCAL_POSITION_NED")[-1]
    assert (lp.x, lp.y) == pytest.approx((3.0, -2.0), abs=0.03)
    np.testing.assert_allclose(h.local(0)[:2], np.array([3.0, -2.0]) - bias[0], atol=0.03)


# --- the stream over UDP ----------------------------------------------------------------


async def test_estimator_status_at_1hz_with_flags_and_accuracy(start_fleet):
    sigma = 0.3
    rig = await start_fleet(2, faults=[VehicleFaults(), VehicleFaults(estimate_error=sigma)])
    ready = rig.fleet.config.ready_after
    for k, c in enumerate(rig.clients):
        sysid = 1 + k
        first = await c.wait_for("ESTIMATOR_STATUS", sysid=sysid, since=0,
                                 timeout=rig.wall(1.0))
        assert first.flags == ESTIMATOR_NOT_AIDING  # EKF2 still without GPS
        msgs = await c.collect("ESTIMATOR_STATUS", int(ready) + 4, sysid=sysid, since=0,
                               timeout=rig.wall(ready + 5.0))
        t = np.array([m.time_usec for m in msgs]) / 1e6  # [s, vehicle time]
        assert t[0] < 0.1
        np.testing.assert_allclose(np.diff(t), 1.0, atol=0.021)  # one physics step
        for m, tm in zip(msgs, t, strict=True):
            assert m.flags == (ESTIMATOR_AIDING if tm >= ready else ESTIMATOR_NOT_AIDING)
            assert m.pos_horiz_accuracy == pytest.approx(accuracy((0.0, sigma)[k]), rel=1e-6)
            assert m.pos_vert_accuracy == pytest.approx(NOISE, rel=1e-6)
            for ratio in ("vel_ratio", "pos_horiz_ratio", "pos_vert_ratio", "mag_ratio",
                          "hagl_ratio", "tas_ratio"):
                assert 0 < getattr(m, ratio) < 1
        assert msgs[-1].flags & mav.ESTIMATOR_POS_HORIZ_ABS
        assert not msgs[-1].flags & mav.ESTIMATOR_CONST_POS_MODE


async def test_estimator_status_rate_is_set_disabled_restored_and_requested(start_fleet):
    rig = await start_fleet(1, speed=8.0)
    (c,) = rig.clients
    await c.wait_for("ESTIMATOR_STATUS", since=0, timeout=rig.wall(1.0))
    since = c.mark()
    assert await c.command(1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, EST) == mav.MAV_RESULT_ACCEPTED
    mi = await c.wait_for("MESSAGE_INTERVAL", since=since)
    assert mi.message_id == EST and mi.interval_us == 1_000_000
    # 5 Hz.
    assert (await c.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, EST, 200_000)
            == mav.MAV_RESULT_ACCEPTED)
    msgs = await c.collect("ESTIMATOR_STATUS", 6, timeout=rig.wall(2.0))
    np.testing.assert_allclose(np.diff([m.time_usec for m in msgs]) / 1e6, 0.2, atol=0.021)
    # Off: nothing in the next 3 s of vehicle time, but one on request.
    assert (await c.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, EST, -1)
            == mav.MAV_RESULT_ACCEPTED)
    since = c.mark()
    t_off = (await c.wait_for("ATTITUDE", since=since)).time_boot_ms
    await c.wait_for("ATTITUDE", lambda m: m.time_boot_ms >= t_off + 3000, since=since,
                     timeout=rig.wall(3.5))
    assert not c.messages("ESTIMATOR_STATUS", since=since)
    assert await c.command(1, mav.MAV_CMD_REQUEST_MESSAGE, EST) == mav.MAV_RESULT_ACCEPTED
    await c.wait_for("ESTIMATOR_STATUS", since=since, timeout=rig.wall(0.5))
    # 0: back to the default 1 Hz.
    assert (await c.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, EST, 0)
            == mav.MAV_RESULT_ACCEPTED)
    msgs = await c.collect("ESTIMATOR_STATUS", 3, timeout=rig.wall(3.5))
    np.testing.assert_allclose(np.diff([m.time_usec for m in msgs]) / 1e6, 1.0, atol=0.021)


async def test_reported_position_carries_the_bias_over_udp(start_fleet):
    rig = await start_fleet(1, physics=PhysicsParams(pos_noise=0.0, vel_noise=0.0),
                            faults=[VehicleFaults(estimate_error=0.4, estimate_error_tau=1e9)])
    (c,) = rig.clients
    lp = await c.wait_for("LOCAL_POSITION_NED", since=0, timeout=rig.wall(1.0))
    bias = rig.fleet.estimate_bias()[0]
    assert np.hypot(*bias) > 0.01
    assert (lp.x, lp.y) == pytest.approx(tuple(bias), abs=1e-4)  # truth: the origin
    assert rig.fleet.state.pos[0, :2] == pytest.approx((0.0, 0.0))
    es = await c.wait_for("ESTIMATOR_STATUS", since=0, timeout=rig.wall(1.5))
    assert es.pos_horiz_accuracy == pytest.approx(0.4, rel=1e-6)
    assert es.pos_vert_accuracy == 0.0


# --- a long run: the reported accuracy is the error of what is reported -----------------


def test_over_a_long_run_the_error_matches_the_reported_accuracy():
    """20 vehicles, 400 s, each with sigma 0.3 m and tau 20 s, on top of the default white
    noise. The horizontal RMS of (reported - truth) over the run must be the reported
    ``pos_horiz_accuracy``; the error must stay correlated over tau; the height must be
    exactly as without the fault."""
    n, sigma, tau, seconds, dt = 20, 0.3, 20.0, 400, 0.2
    rates = {"ESTIMATOR_STATUS": 1.0, "LOCAL_POSITION_NED": 1.0}

    def run(faults):
        fleet = Fleet(FleetConfig(count=n, seed=9, rate=1 / dt, rates=rates, faults=faults))
        rx = Codec(255, 190)
        err: list[list[np.ndarray]] = [[] for _ in range(n)]  # per vehicle, each 1 s [m]
        acc: list[tuple[float, float]] = []
        for _ in range(int(round(seconds / dt))):
            fleet.tick(dt)
            truth = fleet.state.pos - fleet.origins
            for i, data, _ in fleet.outbox:
                for m in rx.decode(data):
                    if m.get_type() == "LOCAL_POSITION_NED":
                        err[i].append(np.array([m.x, m.y, m.z]) - truth[i])
                    elif m.get_type() == "ESTIMATOR_STATUS":
                        acc.append((m.pos_horiz_accuracy, m.pos_vert_accuracy))
            fleet.outbox.clear()
        assert {len(e) for e in err} == {seconds + 1}  # the first step, then every second
        return np.stack([np.array(e) for e in err], axis=1), np.array(acc), fleet

    err, acc, fleet = run([VehicleFaults(estimate_error=sigma, estimate_error_tau=tau)] * n)
    np.testing.assert_allclose(acc[:, 0], accuracy(sigma), rtol=1e-6)
    np.testing.assert_allclose(acc[:, 1], NOISE, rtol=1e-6)
    horiz = err[:, :, :2]
    rms = float(np.sqrt(np.mean(np.sum(horiz ** 2, axis=2))))
    # Mean square of a Gauss-Markov axis over T has relative variance 2 tau / T; over
    # 2 n axes, tau / (n T): 0.25 % here, so the RMS is within 2.5 % (1 sigma); 4 of them.
    assert rms == pytest.approx(acc[0, 0], rel=0.10), (rms, acc[0, 0])
    # Correlated over tau, not white: the autocorrelation of the error at lag L is
    # sigma^2 exp(-L / tau) / accuracy^2 (the white noise is new every sample). Bartlett's
    # formula for 2 n series of T samples: standard errors 0.004, 0.027, 0.035 below.
    x = horiz  # its mean is 0: estimating it would bias the autocorrelation down

    def autocorr(lag: int) -> float:
        return float(np.sum(x[lag:] * x[:-lag]) / np.sum(x * x))

    share = sigma ** 2 / accuracy(sigma) ** 2
    assert autocorr(1) == pytest.approx(share * math.exp(-1 / tau), abs=0.05)
    assert autocorr(int(tau)) == pytest.approx(share * math.exp(-1.0), abs=0.1)
    assert abs(autocorr(int(5 * tau))) < 0.15
    # The height is not touched: bit for bit the same as without the fault.
    plain, _, plain_fleet = run(None)
    np.testing.assert_array_equal(err[:, :, 2], plain[:, :, 2])
    np.testing.assert_array_equal(fleet.height_bias(), plain_fleet.height_bias())
    assert float(np.sqrt(np.mean(plain[:, :, :2] ** 2 * 2))) == pytest.approx(
        accuracy(0.0), rel=0.05)
