"""What MAVSDK-Python's published offboard examples do, replayed against the mock with the real MAVSDK 4.x client.

The examples (offboard_velocity_ned.py, offboard_velocity_body.py, offboard_position_ned.py) connect where PX4 SITL
sends, wait for a position estimate and home, arm, send ONE setpoint, start offboard at once, fly a few setpoints
with sleeps between them, stop offboard (MAVSDK then switches to Hold) and, here, land. This is the same sequence of
calls with MAVSDK's plain (blocking) 4.x API, which has the same calls as the examples' gRPC API; the sleeps are
shorter and the distances smaller, the order and the "one setpoint, then start at once" are the examples'. The mock
runs as PX4 SITL does by default: it sends to the client's port (no --bind) and has no geofence (--geofence none).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityBodyYawspeed, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, Telemetry
from mock_process import MockProcess, free_udp_port, start_mock

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(120)]


@pytest.fixture
def sitl() -> Iterator[tuple[MockProcess, Any]]:
    """The mock with PX4's own defaults, PX4 SITL's networking, no fence; MAVSDK listening where it sends."""
    port = free_udp_port()
    with start_mock(
        "--no-camera", "--geofence", "none", "--target", f"127.0.0.1:{port}", bind=False, px4_params=()
    ) as mock:
        md = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        md.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = md.first_autopilot(10.0)
        assert system is not None, "no autopilot"
        try:
            yield mock, system
        finally:
            md.destroy()


def wait_for(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def p_of(mock: MockProcess) -> np.ndarray:
    return np.array(mock.state()["p_ned_m"], dtype=float)


def prologue(system: Any) -> tuple[Action, Offboard, Telemetry]:
    """The examples' start: wait for a global position and home, then arm."""
    action, offboard, telemetry = Action(system), Offboard(system), Telemetry(system)
    wait_for(
        lambda: telemetry.health().is_global_position_ok and telemetry.health().is_home_position_ok, 10.0, "health"
    )
    action.arm()
    return action, offboard, telemetry


def epilogue(mock: MockProcess, action: Action, offboard: Offboard, telemetry: Telemetry) -> None:
    offboard.stop()  # MAVSDK switches to Hold
    wait_for(lambda: telemetry.flight_mode() == FlightMode.HOLD, 3.0, "hold after offboard.stop()")
    assert mock.state()["mode"] == "HOLD"
    action.land()
    mock.wait_for(lambda s: s["landed"] == "ON_GROUND" and not s["armed"], 30.0)


def start_at_once(mock: MockProcess, offboard: Offboard, telemetry: Telemetry) -> None:
    offboard.start()  # raises OffboardError (COMMAND_DENIED) if the autopilot refuses
    wait_for(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 3.0, "offboard in the heartbeat")
    assert mock.state()["mode"] == "OFFBOARD"


def test_offboard_velocity_ned(sitl: tuple[MockProcess, Any]) -> None:
    mock, system = sitl
    action, offboard, telemetry = prologue(system)
    offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    start_at_once(mock, offboard, telemetry)
    offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))  # up
    time.sleep(2.0)
    p_up = p_of(mock)
    assert p_up[2] < -1.0
    offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 90.0))  # north, facing east
    time.sleep(2.0)
    p_n = p_of(mock)
    assert p_n[0] - p_up[0] > 1.0 and abs(mock.state()["yaw_deg"] - 90.0) < 15.0
    offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))
    time.sleep(1.0)
    epilogue(mock, action, offboard, telemetry)


def test_offboard_velocity_body(sitl: tuple[MockProcess, Any]) -> None:
    mock, system = sitl
    action, offboard, telemetry = prologue(system)
    offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    start_at_once(mock, offboard, telemetry)
    offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, -1.0, 0.0))  # climb
    time.sleep(2.0)
    offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 45.0))  # turn right at 45 deg/s
    time.sleep(2.0)
    yaw = mock.state()["yaw_deg"]
    assert 45.0 < yaw < 135.0, yaw
    p0 = p_of(mock)
    offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))  # forward, along the new heading
    time.sleep(2.0)
    d = p_of(mock) - p0
    heading = np.radians(mock.state()["yaw_deg"])
    along = d[0] * np.cos(heading) + d[1] * np.sin(heading)
    assert along > 1.0 and abs(along) > 3 * abs(-d[0] * np.sin(heading) + d[1] * np.cos(heading))
    offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    time.sleep(1.0)
    epilogue(mock, action, offboard, telemetry)


def test_offboard_position_ned(sitl: tuple[MockProcess, Any]) -> None:
    mock, system = sitl
    action, offboard, telemetry = prologue(system)
    offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
    start_at_once(mock, offboard, telemetry)
    for target, dur in (((0.0, 0.0, -2.0), 4.0), ((2.0, 0.0, -2.0), 4.0), ((2.0, 2.0, -2.0), 4.0)):
        offboard.set_position_ned(PositionNedYaw(*target, 90.0))
        time.sleep(dur)
        np.testing.assert_allclose(p_of(mock), np.array(target), atol=0.3)
    epilogue(mock, action, offboard, telemetry)
