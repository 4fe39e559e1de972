"""MAVSDK, a PX4 client nobody here wrote, flies the emulated fleet: the PX4-likeness proof.

One MAVSDK instance, one ``udpin://`` connection per vehicle port (PX4 multi-vehicle SITL's
layout), three vehicles flown at once: discovery, telemetry, arm, takeoff to
MIS_TAKEOFF_ALT, offboard velocity control, offboard stop, land and auto-disarm. Every
await has a wall-clock deadline so that a missing answer is an assertion, not a hang.

The vehicles behave as PX4 SITL does by default, and the test as a MAVSDK user must: it
waits for ``health_all_ok`` before arming (PX4 is not ready for a few seconds after boot),
reads heights relative to home (the height estimate drifts; home moves at arming), and
gives takeoff (spool-up, ramp) and landing (PX4's land detector) their time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable
from typing import Any, TypeVar

import numpy as np
import pytest
from conftest import geo_offset
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError, ActionResult
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

N = 3
SPACING = 2.0
SPEED = 4.0  # MAVSDK streams offboard setpoints at 20 Hz wall: 5 Hz of vehicle time
T = TypeVar("T")


async def until(stream: AsyncIterator[T], pred: Callable[[T], bool], timeout: float,
                what: str) -> T:
    """First item of a MAVSDK subscription that satisfies ``pred``, within ``timeout`` [s]."""
    last: list[Any] = [None]

    async def scan() -> T:
        async with contextlib.aclosing(stream):  # type: ignore[type-var]
            async for item in stream:
                last[0] = item
                if pred(item):
                    return item
        raise AssertionError(f"{what}: subscription ended")

    try:
        return await asyncio.wait_for(scan(), timeout)
    except TimeoutError:
        raise AssertionError(f"{what}: not within {timeout} s (last: {_show(last[0])})") from None


def _show(item: Any) -> str:
    return repr(vars(item)) if hasattr(item, "__dict__") else repr(item)


async def bounded(aw, timeout: float, what: str):
    try:
        return await asyncio.wait_for(aw, timeout)
    except TimeoutError:
        raise AssertionError(f"{what}: no answer within {timeout} s") from None


async def discover(drone: Mavsdk, count: int, timeout: float) -> dict[int, Any]:
    """The connected autopilot systems by system id, once ``count`` are known.

    MAVSDK creates a system, with its autopilot component, when the first datagram arrives,
    and marks it connected only when its own thread has processed the heartbeat (which is
    when ``on_new_system`` fires): on a busy machine ``has_autopilot`` is true well before
    ``is_connected``, so both are waited for, as a MAVSDK user must."""
    news = drone.on_new_system()
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    async with contextlib.aclosing(news):
        while True:
            systems = {}
            for s in await drone.get_systems():
                if await s.has_autopilot() and await s.is_connected():
                    systems[await s.get_system_id()] = s
            if len(systems) >= count:
                return systems
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise AssertionError(f"MAVSDK discovered {sorted(systems)}, wanted {count}")
            # A discovery event, or at the latest half a second, before looking again (an
            # event between the look and the subscription must not be waited for forever).
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(anext(news), min(0.5, remaining))


@pytest.fixture
async def mavsdk_fleet(start_fleet):
    rig = await start_fleet(N, clients=False, speed=SPEED, spacing=SPACING)
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        for i in range(N):
            await bounded(drone.add_any_connection(f"udpin://0.0.0.0:{rig.base_port + i}"),
                          5.0, "add_any_connection")
        systems = await discover(drone, N, timeout=10.0)
        yield rig, systems
    finally:
        drone.destroy()


async def test_mavsdk_discovers_the_fleet_and_reads_telemetry(mavsdk_fleet):
    rig, systems = mavsdk_fleet
    assert sorted(systems) == [1, 2, 3]
    geo = {}
    for sysid, system in systems.items():
        assert await system.is_connected()
        tel = TelemetryAsync(system)
        # Not ready at first: PX4's estimator settles for a few seconds after boot.
        await until(tel.subscribe_health_all_ok(), bool, 10.0, f"{sysid}: health_all_ok")
        pos = await until(tel.subscribe_position(), lambda p: math.isfinite(p.latitude_deg),
                          5.0, f"{sysid}: position")
        # On the ground at home, give or take the height estimate's drift since boot.
        drift = rig.fleet.config.baro_drift_max
        assert abs(pos.relative_altitude_m) <= drift + 0.05
        assert pos.relative_altitude_m == pytest.approx(
            -rig.fleet.height_bias()[sysid - 1], abs=0.05)
        geo[sysid] = (pos.latitude_deg, pos.longitude_deg)
        home = await until(tel.subscribe_home(), lambda h: math.isfinite(h.latitude_deg),
                           5.0, f"{sysid}: home")
        assert home.latitude_deg == pytest.approx(pos.latitude_deg, abs=2e-6)
        pv = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 5.0,
                         f"{sysid}: position_velocity_ned")
        # Each vehicle's local frame starts where it booted.
        assert abs(pv.position.north_m) < 0.3 and abs(pv.position.east_m) < 0.3
        assert not await until(tel.subscribe_in_air(), lambda _: True, 5.0, "in_air")
        assert not await until(tel.subscribe_armed(), lambda _: True, 5.0, "armed")
        assert await until(tel.subscribe_flight_mode(), lambda _: True, 5.0,
                           "flight_mode") == FlightMode.HOLD
        health = await until(tel.subscribe_health(), lambda h: h.is_armable, 5.0,
                             f"{sysid}: armable")
        assert health.is_global_position_ok and health.is_home_position_ok
        assert await bounded(ActionAsync(system).get_takeoff_altitude(), 5.0,
                             "get_takeoff_altitude") == pytest.approx(2.5)
    # Arm and disarm on the ground (MAVSDK's disarm leaves the force flag NaN).
    tel, action = TelemetryAsync(systems[3]), ActionAsync(systems[3])
    await bounded(action.arm(), 5.0, "arm")
    await until(tel.subscribe_armed(), bool, 5.0, "armed")
    await bounded(action.disarm(), 5.0, "disarm")
    await until(tel.subscribe_armed(), lambda a: not a, 5.0, "disarmed")
    battery = await until(tel.subscribe_battery(), lambda b: math.isfinite(b.voltage_v), 5.0,
                          "battery")
    assert battery.voltage_v > 14.0 and battery.remaining_percent > 90.0
    # Global positions lie on the grid (2 columns): 1 at the origin, 2 east, 3 north.
    ne = np.array([geo_offset(*geo[1], *geo[s]) for s in (1, 2, 3)])  # (3, 2)
    np.testing.assert_allclose(ne, [[0, 0], [0, SPACING], [SPACING, 0]], atol=0.3)


async def _fly(system) -> dict[str, float]:
    """One vehicle's whole flight through MAVSDK; returns figures for the caller to check."""
    sysid = await system.get_system_id()
    tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
    who = f"vehicle {sysid}"

    def mode_is(mode: FlightMode) -> Callable[[Any], bool]:
        return lambda m: m == mode

    # A MAVSDK user waits for health before arming: PX4 refuses while it is not ready.
    await until(tel.subscribe_health_all_ok(), bool, 10.0, f"{who}: health_all_ok")
    await until(tel.subscribe_health(), lambda h: h.is_armable, 5.0, f"{who}: armable")
    takeoff_alt = await bounded(action.get_takeoff_altitude(), 5.0, "get_takeoff_altitude")

    await bounded(action.arm(), 5.0, f"{who}: arm")
    await until(tel.subscribe_armed(), bool, 5.0, f"{who}: armed")
    await bounded(action.takeoff(), 5.0, f"{who}: takeoff")
    await until(tel.subscribe_flight_mode(), mode_is(FlightMode.TAKEOFF), 5.0,
                f"{who}: flight mode TAKEOFF")
    # Spool-up and the takeoff ramp first: a few seconds before it leaves the ground.
    await until(tel.subscribe_in_air(), bool, 5.0, f"{who}: in air")
    await until(tel.subscribe_flight_mode(), mode_is(FlightMode.HOLD), 10.0,
                f"{who}: flight mode HOLD after takeoff")
    pos = await until(tel.subscribe_position(), lambda _: True, 5.0, f"{who}: position")
    hover_alt = pos.relative_altitude_m
    # Disarming in the air is refused (an answer, not a timeout).
    with pytest.raises(ActionError) as refused:
        await bounded(action.disarm(), 5.0, f"{who}: disarm in the air")
    assert refused.value.result in (ActionResult.COMMAND_DENIED,
                                    ActionResult.COMMAND_DENIED_NOT_LANDED), refused.value

    await bounded(offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0)), 5.0,
                  f"{who}: set_velocity_ned")
    pv = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 5.0, who)
    north0, east0 = pv.position.north_m, pv.position.east_m
    await bounded(offboard.start(), 5.0, f"{who}: offboard start")
    await until(tel.subscribe_flight_mode(), mode_is(FlightMode.OFFBOARD), 5.0,
                f"{who}: flight mode OFFBOARD")
    pv = await until(tel.subscribe_position_velocity_ned(),
                     lambda p: p.position.north_m > north0 + 2.3, 10.0, f"{who}: 2.3 m north")
    moved_east = pv.position.east_m - east0
    vel_north = pv.velocity.north_m_s
    await bounded(offboard.stop(), 5.0, f"{who}: offboard stop")
    await until(tel.subscribe_flight_mode(), mode_is(FlightMode.HOLD), 5.0,
                f"{who}: flight mode HOLD after offboard")

    await bounded(action.land(), 5.0, f"{who}: land")
    await until(tel.subscribe_flight_mode(), mode_is(FlightMode.LAND), 5.0,
                f"{who}: flight mode LAND")
    # PX4's land detector takes its time (up to ~20 s of vehicle time after touchdown).
    await until(tel.subscribe_in_air(), lambda a: not a, 15.0, f"{who}: landed")
    await until(tel.subscribe_armed(), lambda a: not a, 5.0, f"{who}: disarmed")
    # As PX4, disarming leaves LAND (a mode that prevents arming) for HOLD.
    await until(tel.subscribe_flight_mode(), mode_is(FlightMode.HOLD), 5.0,
                f"{who}: flight mode HOLD after disarming")
    pos = await until(tel.subscribe_position(), lambda _: True, 5.0, f"{who}: position")
    pv = await until(tel.subscribe_position_velocity_ned(), lambda _: True, 5.0, who)
    # The vehicle stops where its (noisy, 0.05 m) estimate says 2.3 m: in truth past 2 m.
    return {"takeoff_alt": takeoff_alt, "hover_alt": hover_alt, "moved_east": moved_east,
            "vel_north": vel_north, "final_alt": pos.relative_altitude_m,
            "final_north": pv.position.north_m}


async def test_mavsdk_flies_three_vehicles_at_once(mavsdk_fleet):
    rig, systems = mavsdk_fleet
    flights = await bounded(asyncio.gather(*(_fly(systems[s]) for s in (1, 2, 3))), 60.0,
                            "three flights")
    for sysid, f in zip((1, 2, 3), flights, strict=True):
        assert f["takeoff_alt"] == pytest.approx(2.5), sysid
        assert f["hover_alt"] == pytest.approx(f["takeoff_alt"], abs=0.3), (sysid, f)
        assert abs(f["moved_east"]) < 0.5, (sysid, f)
        assert f["vel_north"] == pytest.approx(1.0, abs=0.3), (sysid, f)
        assert abs(f["final_alt"]) < 0.2, (sysid, f)
    # The emulator agrees: every vehicle flew, came back down and disarmed.
    fleet = rig.fleet
    assert not any(ap.armed for ap in fleet.autopilots)
    assert all(ap.landed for ap in fleet.autopilots)
    assert all(ap.counters["setpoints"] > 10 for ap in fleet.autopilots)
    north = fleet.state.pos[:, 0] - fleet.start_positions[:, 0]  # (3,)
    assert (north > 2.0).all(), north
    reported = np.array([f["final_north"] for f in flights])  # the vehicles' estimates
    np.testing.assert_allclose(north, reported, atol=0.2)  # position noise 0.05 m


async def test_mavsdk_health_turns_ok_only_once_the_vehicle_is_ready(start_fleet):
    """MAVSDK derives health_all_ok from SYS_STATUS (GPS present and healthy, the inertial
    sensors) and HOME_POSITION, is_armable from PREARM_CHECK's health bit: both false while
    PX4's estimator settles after boot, and arming is refused meanwhile."""
    ready_after = 12.0  # long enough (3 s wall) to watch MAVSDK see the vehicle not ready
    rig = await start_fleet(1, clients=False, speed=SPEED, ready_after=ready_after)
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await bounded(drone.add_any_connection(f"udpin://0.0.0.0:{rig.base_port}"), 5.0,
                      "add_any_connection")
        system = (await discover(drone, 1, timeout=10.0))[1]
        tel, action = TelemetryAsync(system), ActionAsync(system)
        early = await until(tel.subscribe_health(), lambda h: h.is_home_position_ok, 5.0,
                            "health with home")
        assert rig.fleet.sim_time < ready_after
        assert not early.is_global_position_ok and not early.is_armable
        assert not await until(tel.subscribe_health_all_ok(), lambda _: True, 5.0,
                               "health_all_ok")
        with pytest.raises(ActionError) as refused:
            await bounded(action.arm(), 5.0, "arm before ready")
        assert refused.value.result == ActionResult.COMMAND_DENIED, refused.value  # TEMP_REJECTED
        assert not rig.fleet.autopilots[0].armed
        await until(tel.subscribe_health_all_ok(), bool, 10.0, "health_all_ok")
        assert rig.fleet.sim_time >= ready_after
        health = await until(tel.subscribe_health(), lambda h: h.is_armable, 5.0, "armable")
        assert health.is_global_position_ok and health.is_local_position_ok
        await bounded(action.arm(), 5.0, "arm when ready")
        await until(tel.subscribe_armed(), bool, 5.0, "armed")
    finally:
        drone.destroy()
