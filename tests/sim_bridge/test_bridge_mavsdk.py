"""sim-bridge against MAVSDK 4.x (the C++ core through its ctypes binding), as a user script would.

Discover the autopilot, read position and attitude, arm, start offboard with
``set_actuator_control``, see the altitude change, stop offboard (-> HOLD, held by the
bridge's fallback controller).
"""

from __future__ import annotations

import asyncio
import math
import socket

import pytest

from tests.sim_bridge.test_bridge_pymavlink import BridgeProcess

mavsdk = pytest.importorskip("mavsdk.asyncio")

pytestmark = pytest.mark.integration


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def _poll(fn, pred, timeout_s: float, period_s: float = 0.05):
    """Await ``fn()`` until ``pred(value)``; returns the value or raises AssertionError."""
    loop = asyncio.get_running_loop()
    t_end = loop.time() + timeout_s
    value = None
    while loop.time() < t_end:
        try:
            value = await fn()
        except Exception:       # no data yet
            value = None
        if value is not None and pred(value):
            return value
        await asyncio.sleep(period_s)
    raise AssertionError(f"condition not met within {timeout_s} s; last value {value!r}")


async def _fly(port: int) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup

    out = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        pos = await _poll(tel.position, lambda p: p.latitude_deg is not None and abs(p.latitude_deg) > 1.0, 10.0)
        out["lat0"], out["alt0"] = pos.latitude_deg, pos.relative_altitude_m
        att = await _poll(tel.attitude_euler, lambda a: a.roll_deg is not None and math.isfinite(a.roll_deg), 5.0)
        out["roll0"], out["pitch0"] = att.roll_deg, att.pitch_deg

        await action.arm()
        await _poll(tel.armed, lambda a: a is True, 5.0)

        def group(u):
            return ActuatorControl([ActuatorControlGroup([u] * 4 + [0.0] * 4)])

        await offboard.set_actuator_control(group(0.0))
        await asyncio.sleep(1.3)                    # PX4 wants setpoints streaming before OFFBOARD
        await offboard.start()
        mode = await _poll(tel.flight_mode, lambda f: f.name == "OFFBOARD", 5.0)
        out["mode_offboard"] = mode.name

        await offboard.set_actuator_control(group(0.78))
        climbed = await _poll(tel.position, lambda p: p.relative_altitude_m > out["alt0"] + 0.5, 6.0)
        out["alt_climb"] = climbed.relative_altitude_m
        await offboard.set_actuator_control(group(0.72))
        await offboard.stop()
        mode = await _poll(tel.flight_mode, lambda f: f.name == "HOLD", 5.0)
        out["mode_after_stop"] = mode.name
        out["armed_after_stop"] = await tel.armed()
        await asyncio.sleep(2.0)                     # the fallback controller holds
        out["alt_hold"] = (await tel.position()).relative_altitude_m
    return out


def test_mavsdk_discovers_arms_flies_offboard_and_stops():
    port = _free_udp_port()
    bridge = BridgeProcess("--api-url", f"udpout:127.0.0.1:{port}", "--gcs-url", "none")
    try:
        out = asyncio.run(asyncio.wait_for(_fly(port), timeout=60.0))
        stats = bridge.stop()
    finally:
        bridge.kill()
    assert abs(out["lat0"] - 47.397742) < 1e-4
    assert abs(out["alt0"]) < 0.3 and abs(out["roll0"]) < 1.0 and abs(out["pitch0"]) < 1.0
    assert out["alt_climb"] > out["alt0"] + 0.5
    assert out["armed_after_stop"] is True
    # HOLD keeps the vehicle in the air, near where offboard stopped (it was still climbing)
    assert out["alt_hold"] > out["alt0"] + 0.5, out
    assert stats["setpoints_valid"] > 20 and stats["failsafes"] == 0
