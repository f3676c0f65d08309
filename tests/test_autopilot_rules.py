"""PX4's rules in the mock's pure state machine: GIVEN a state, WHEN a command or time passes, THEN PX4's answer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from px4_sitl_mock.autopilot import (
    Autopilot,
    AutopilotParams,
    CommandResult,
    DemandKind,
    FenceAction,
    FlightMode,
    LandedState,
    Setpoint,
    SetpointFrame,
    VehicleState,
    mode_from_main_sub,
)

GROUND = VehicleState(np.zeros(3), np.zeros(3), 0.0)


def air(alt: float = 1.5, n: float = 0.0, e: float = 0.0, yaw: float = 0.0) -> VehicleState:
    return VehicleState(np.array([n, e, -alt]), np.zeros(3), yaw)


def vel_sp(v: tuple[float, float, float] = (0.0, 0.0, 0.0), frame: SetpointFrame = SetpointFrame.LOCAL_NED) -> Setpoint:
    return Setpoint(frame, None, v, 0.0, None)


def flying(params: AutopilotParams | None = None) -> tuple[Autopilot, float]:
    """An autopilot that has taken off and holds at 1.5 m; returns it and the time."""
    ap = Autopilot(params or AutopilotParams(takeoff_alt_m=1.5))
    ap.step(0.0, GROUND)
    assert ap.arm(0.1, True) is CommandResult.ACCEPTED
    assert ap.takeoff(0.2) is CommandResult.ACCEPTED
    ap.step(3.0, air(1.5))
    assert ap.mode is FlightMode.HOLD and ap.landed_state is LandedState.IN_AIR
    return ap, 3.0


def stream(ap: Autopilot, t0: float, dur: float, rate_hz: float = 20.0, state: VehicleState | None = None) -> float:
    t = t0
    while t < t0 + dur:
        ap.setpoint(t, vel_sp())
        ap.step(t, state or air())
        t += 1.0 / rate_hz
    return t


def offboard(ap: Autopilot, t: float) -> float:
    t = stream(ap, t, 1.2)
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    return t


def test_custom_modes_match_px4() -> None:
    assert FlightMode.OFFBOARD.value == 6 << 16
    assert FlightMode.HOLD.value == (4 << 16) | (3 << 24)
    assert mode_from_main_sub(6, 0) is FlightMode.OFFBOARD  # what MAVSDK's offboard.start() sends
    assert mode_from_main_sub(4, 3) is FlightMode.HOLD
    assert mode_from_main_sub(3, 0) is FlightMode.POSCTL
    assert mode_from_main_sub(99, 0) is None


def test_arming_only_when_landed_and_disarm_refused_in_air() -> None:
    ap, t = flying()
    assert ap.arm(t, True) is CommandResult.ACCEPTED  # already armed: idempotent
    assert ap.arm(t, False) is CommandResult.DENIED
    assert ap.armed


def test_takeoff_needs_arming_then_climbs_and_holds() -> None:
    ap = Autopilot(AutopilotParams(takeoff_alt_m=1.5))
    ap.step(0.0, GROUND)
    assert ap.takeoff(0.0) is CommandResult.DENIED
    ap.arm(0.0, True)
    assert ap.takeoff(0.1) is CommandResult.ACCEPTED
    d = ap.step(0.2, GROUND)
    assert ap.mode is FlightMode.TAKEOFF and d.kind is DemandKind.POSITION
    assert d.vec[2] == pytest.approx(-1.5)
    ap.step(2.0, air(1.0))
    assert ap.mode is FlightMode.TAKEOFF and ap.landed_state is LandedState.TAKEOFF
    d = ap.step(3.0, air(1.45))
    assert ap.mode is FlightMode.HOLD and ap.landed_state is LandedState.IN_AIR
    assert d.kind is DemandKind.POSITION and d.vec[2] == pytest.approx(-1.5)


def test_offboard_refused_without_a_prior_stream() -> None:
    ap, t = flying()
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    t = stream(ap, t, 0.5)  # too short
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    t = stream(ap, t, 1.0, rate_hz=1.5)  # too slow (below 2 Hz)
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    assert ap.mode is FlightMode.HOLD


def test_offboard_accepted_after_a_second_of_setpoints_then_follows_velocity() -> None:
    ap, t = flying()
    t = offboard(ap, t)
    ap.setpoint(t, vel_sp((0.5, -0.2, 0.1)))
    d = ap.step(t + 0.01, air())
    assert ap.mode is FlightMode.OFFBOARD and d.kind is DemandKind.VELOCITY
    np.testing.assert_allclose(d.vec, [0.5, -0.2, 0.1])


def test_body_frame_velocity_is_rotated_by_heading() -> None:
    ap, t = flying()
    t = offboard(ap, t)
    ap.setpoint(t, Setpoint(SetpointFrame.BODY_NED, None, (1.0, 0.0, 0.0), None, 0.0))
    d = ap.step(t + 0.01, air(yaw=math.pi / 2))
    np.testing.assert_allclose(d.vec, [0.0, 1.0, 0.0], atol=1e-12)  # forward while facing east = east


def test_offboard_loss_holds_after_com_of_loss_t() -> None:
    ap, t = flying()
    t = offboard(ap, t)
    ap.step(t + 0.9, air())
    assert ap.mode is FlightMode.OFFBOARD
    ap.step(t + 1.1, air())
    assert ap.mode is FlightMode.HOLD
    assert any("offboard signal lost" in text for _, text in ap.statustexts)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_setpoints_are_ignored_and_do_not_keep_offboard_alive(bad: float) -> None:
    ap, t = flying()
    t = offboard(ap, t)
    ap.setpoint(t, vel_sp((0.3, 0.0, 0.0)))
    for k in range(1, 30):  # 1.45 s of NaN setpoints at 20 Hz
        assert not ap.setpoint(t + 0.05 * k, vel_sp((bad, 0.0, 0.0)))
        d = ap.step(t + 0.05 * k, air())
        if ap.mode is FlightMode.OFFBOARD:
            np.testing.assert_allclose(d.vec, [0.3, 0.0, 0.0])  # still the last valid setpoint
    assert ap.mode is FlightMode.HOLD


def test_a_second_client_mode_change_ends_offboard() -> None:
    ap, t = flying()
    t = offboard(ap, t)
    assert ap.set_mode(t + 0.05, FlightMode.POSCTL) is CommandResult.ACCEPTED
    ap.setpoint(t + 0.1, vel_sp((1.0, 0.0, 0.0)))  # the companion keeps sending: ignored outside OFFBOARD
    d = ap.step(t + 0.1, air())
    assert ap.mode is FlightMode.POSCTL and d.kind is DemandKind.POSITION


@pytest.mark.parametrize(("action", "mode"), [(FenceAction.HOLD, FlightMode.HOLD), (FenceAction.LAND, FlightMode.LAND)])
def test_geofence_breach_triggers_the_action(action: FenceAction, mode: FlightMode) -> None:
    ap, t = flying(AutopilotParams(takeoff_alt_m=1.5, fence_ne_m=(-2.0, 2.0, -2.0, 2.0), fence_action=action))
    t = offboard(ap, t)
    ap.step(t + 0.02, air(n=1.9))
    assert ap.mode is FlightMode.OFFBOARD
    ap.setpoint(t + 0.04, vel_sp((1.0, 0.0, 0.0)))
    ap.step(t + 0.04, air(n=2.05))
    assert ap.mode is mode and ap.fence_breached
    # and OFFBOARD cannot be re-entered from outside the fence
    t2 = stream(ap, t + 0.05, 1.2, state=air(n=2.05))
    if mode is FlightMode.HOLD:
        assert ap.set_mode(t2, FlightMode.OFFBOARD) is CommandResult.DENIED


def test_altitude_fence() -> None:
    ap, t = flying(AutopilotParams(takeoff_alt_m=1.5, fence_alt_max_m=2.0))
    t = offboard(ap, t)
    ap.step(t + 0.02, air(alt=2.1))
    assert ap.mode is FlightMode.HOLD


def test_land_then_auto_disarm() -> None:
    ap, t = flying(AutopilotParams(takeoff_alt_m=1.5, disarm_land_s=2.0))
    assert ap.land(t) is CommandResult.ACCEPTED
    d = ap.step(t + 0.1, air(1.0))
    assert ap.mode is FlightMode.LAND and ap.landed_state is LandedState.LANDING
    assert d.kind is DemandKind.VELOCITY and d.vec[2] > 0
    ap.step(t + 3.0, GROUND)
    assert ap.landed_state is LandedState.ON_GROUND and ap.armed
    ap.step(t + 4.0, GROUND)
    assert ap.armed  # COM_DISARM_LAND not over yet
    ap.step(t + 5.1, GROUND)
    assert not ap.armed


def test_armed_on_the_ground_without_takeoff_disarms_after_preflight_timeout() -> None:
    ap = Autopilot(AutopilotParams(disarm_preflight_s=10.0))
    ap.step(0.0, GROUND)
    ap.arm(0.0, True)
    ap.step(9.0, GROUND)
    assert ap.armed
    ap.step(10.5, GROUND)
    assert not ap.armed


def test_disarmed_vehicle_gets_no_thrust() -> None:
    ap = Autopilot(AutopilotParams())
    assert ap.step(0.0, GROUND).kind is DemandKind.IDLE
