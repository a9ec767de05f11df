"""A client not written here, MAVSDK 4 (its native asyncio API), flies the plant over UDP."""
from __future__ import annotations

import asyncio
import math
import time

import pytest

from conftest import free_udp_port, plant_in_thread
from fields.rotation import quat_to_euler
from sitl_plant.runner import PlantConfig

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mocap import MocapAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.action import ActionError  # noqa: E402
from mavsdk.plugins.mocap import AngleBody, Covariance, PositionBody, VisionPositionEstimate  # noqa: E402

pytestmark = pytest.mark.timeout(90)


async def _first(agen, pred=lambda _: True, timeout=5.0):
    async def first():
        async for item in agen:
            if pred(item):
                return item
    return await asyncio.wait_for(first(), timeout)


async def _fly(plant, port):
    v = plant.vehicles[0]
    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK did not accept the plant as an autopilot"
        tel, act = TelemetryAsync(system), ActionAsync(system)
        off, moc = OffboardAsync(system), MocapAsync(system)

        euler = await _first(tel.subscribe_attitude_euler())
        assert abs(euler.roll_deg) < 1 and abs(euler.pitch_deg) < 1
        with pytest.raises(ActionError):  # pre-arm check: no vision fused yet
            await act.arm()

        async def feed_vision():  # what a mocap bridge does: VISION_POSITION_ESTIMATE, 50 Hz
            while True:
                t = v.truth()
                r, p, y = (float(a) for a in quat_to_euler(t.q))
                await moc.set_vision_position_estimate(VisionPositionEstimate(
                    int(time.time() * 1e6), PositionBody(*t.position), AngleBody(r, p, y),
                    Covariance([math.nan])))
                await asyncio.sleep(0.02)

        feeder = asyncio.create_task(feed_vision())
        try:
            pv = await _first(tel.subscribe_position_velocity_ned())
            assert abs(pv.position.down_m) < 0.01
            await act.arm()
            assert await _first(tel.subscribe_armed(), lambda a: a)
            hover = v.params["MPC_THR_HOVER"]
            await off.set_attitude(Attitude(0.0, 0.0, 0.0, hover + 0.1))
            await asyncio.sleep(1.3)  # PX4 wants > 1 s of setpoints before OFFBOARD
            await off.start()
            await asyncio.sleep(1.5)
            pv = await _first(tel.subscribe_position_velocity_ned())
            assert pv.position.down_m < -0.5 and pv.velocity.down_m_s < -0.5  # climbing
            await off.set_attitude(Attitude(0.0, -8.0, 0.0, hover / math.cos(math.radians(8))))
            await asyncio.sleep(1.5)
            pv = await _first(tel.subscribe_position_velocity_ned())
            assert pv.velocity.north_m_s > 0.5  # tilt -> horizontal motion
            e = await _first(tel.subscribe_attitude_euler())
            assert e.pitch_deg == pytest.approx(-8.0, abs=1.0)
            truth = v.truth()
            assert truth.velocity[0] > 0.5 and truth.position[2] < -0.5
            await off.stop()  # MAVSDK switches to Hold
            mode = await _first(tel.subscribe_flight_mode(), lambda m: m.name == "HOLD")
            assert mode.name == "HOLD"
        finally:
            feeder.cancel()


def test_mavsdk_connects_arms_and_flies_offboard_attitude():
    port = free_udp_port()
    cfg = PlantConfig(mavlink=f"udp://127.0.0.1:{port}?local={free_udp_port()}", natnet=None)
    with plant_in_thread(cfg) as plant:
        asyncio.run(_fly(plant, port))
