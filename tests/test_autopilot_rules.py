"""PX4's rules in the mock's pure state machine: GIVEN a state, WHEN a command or time passes, THEN PX4's answer."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from px4_sitl_mock.autopilot import (
    Autopilot,
    AutopilotParams,
    BatteryWarning,
    CommandResult,
    DemandKind,
    FenceAction,
    FlightMode,
    LandedState,
    Setpoint,
    SetpointFrame,
    VehicleState,
    mode_from_main_sub,
    with_param,
)

GROUND = VehicleState(np.zeros(3), np.zeros(3), 0.0)


def air(alt: float = 1.5, n: float = 0.0, e: float = 0.0, yaw: float = 0.0) -> VehicleState:
    return VehicleState(np.array([n, e, -alt]), np.zeros(3), yaw)


def vel_sp(v: tuple[float, float, float] = (0.0, 0.0, 0.0), frame: SetpointFrame = SetpointFrame.LOCAL_NED) -> Setpoint:
    return Setpoint(frame, None, v, 0.0, None)


HOLD_ON_LOSS = AutopilotParams(takeoff_alt_m=1.5, offboard_loss_action=5)  # COM_OBL_RC_ACT 5: Hold


def flying(params: AutopilotParams | None = None) -> tuple[Autopilot, float]:
    """An autopilot that has taken off and holds at 1.5 m; returns it and the time."""
    ap = Autopilot(params or HOLD_ON_LOSS)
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


def test_offboard_refused_without_a_setpoint_or_with_a_stale_one() -> None:
    """offboardCheck.cpp: available iff the last setpoint is younger than COM_OF_LOSS_T."""
    ap, t = flying()
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    ap.setpoint(t, vel_sp())
    assert ap.set_mode(t + 1.01, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED  # 1.01 s > 1 s old
    assert not ap.setpoint(t + 1.02, vel_sp((math.nan, 0.0, 0.0)))  # an invalid one does not count
    assert ap.set_mode(t + 1.03, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    assert ap.mode is FlightMode.HOLD


def test_one_setpoint_then_start_at_once_is_accepted_like_px4() -> None:
    """What MAVSDK's offboard examples do: one setpoint, then offboard.start() right away."""
    ap, t = flying()
    ap.setpoint(t, vel_sp())
    assert ap.set_mode(t + 0.001, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    ap2, t2 = flying(replace_params(offboard_loss_s=0.3))
    ap2.setpoint(t2, vel_sp())
    assert ap2.set_mode(t2 + 0.29, FlightMode.OFFBOARD) is CommandResult.ACCEPTED  # within a shorter COM_OF_LOSS_T


def test_offboard_on_the_ground_is_accepted_and_climbs() -> None:
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    ap.arm(0.1, True)
    ap.setpoint(0.2, vel_sp((0.0, 0.0, -1.0)))
    assert ap.set_mode(0.2, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    d = ap.step(0.25, GROUND)
    assert d.kind is DemandKind.VELOCITY and d.vec[2] == pytest.approx(-1.0)


def replace_params(**kw: Any) -> AutopilotParams:
    from dataclasses import replace

    return replace(HOLD_ON_LOSS, **kw)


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


@pytest.mark.parametrize(
    ("obl", "rcl", "mode", "armed"),
    [
        (5, 2, FlightMode.HOLD, True),  # COM_OBL_RC_ACT Hold
        (4, 2, FlightMode.LAND, True),  # Land
        (0, 2, FlightMode.LAND, True),  # PX4's defaults, no RC: Position needs sticks -> NAV_RCL_ACT Return -> lands
        (0, 1, FlightMode.HOLD, True),  # Position, no RC, NAV_RCL_ACT Hold
        (1, 3, FlightMode.LAND, True),  # Altitude, no RC, NAV_RCL_ACT Land
        (0, 0, FlightMode.LAND, True),  # NAV_RCL_ACT disabled: the fallback chain ends in Return -> lands
        (3, 1, FlightMode.LAND, True),  # Return (not emulated) -> lands
        (7, 1, FlightMode.HOLD, False),  # Disarm: motors off
    ],
)
def test_offboard_loss_action_follows_com_obl_rc_act_and_without_rc_nav_rcl_act(
    obl: int, rcl: int, mode: FlightMode, armed: bool
) -> None:
    ap, t = flying(replace_params(offboard_loss_action=obl, rc_loss_action=rcl))
    t = offboard(ap, t)
    ap.step(t + 0.9, air())
    assert ap.mode is FlightMode.OFFBOARD
    ap.step(t + 1.1, air())
    assert ap.mode is mode and ap.armed is armed
    assert any("offboard signal lost" in text for _, text in ap.statustexts)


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
    ap, t = flying(replace_params(fence_ne_m=(-2.0, 2.0, -2.0, 2.0), fence_action=action))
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
    ap, t = flying(replace_params(fence_alt_max_m=2.0))
    t = offboard(ap, t)
    ap.step(t + 0.02, air(alt=2.1))
    assert ap.mode is FlightMode.HOLD


def test_land_then_auto_disarm() -> None:
    ap, t = flying(replace_params(disarm_land_s=2.0))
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


def test_takeoff_above_the_fence_is_accepted_and_the_fence_stops_the_climb() -> None:
    """takeoff.cpp does not check the fence: the climb goes on until the geofence failsafe (GF_ACTION Hold)."""
    ap = Autopilot(replace_params(fence_alt_max_m=2.0))
    ap.step(0.0, GROUND)
    ap.arm(0.1, True)
    assert ap.takeoff(0.2, 4.0) is CommandResult.ACCEPTED
    assert ap.step(1.0, air(1.9)).vec[2] == pytest.approx(-4.0)
    ap.step(1.1, air(2.05))
    assert ap.mode is FlightMode.HOLD and ap.fence_breached


def test_reposition_inside_the_fence_goes_there_outside_it_holds_with_a_statustext() -> None:
    ap, t = flying(replace_params(fence_ne_m=(-2.0, 2.0, -2.0, 2.0)))
    assert ap.reposition(t, np.array([1.0, 1.0, -1.0])) is CommandResult.ACCEPTED
    d = ap.step(t + 0.1, air())
    assert ap.mode is FlightMode.HOLD and d.kind is DemandKind.POSITION
    np.testing.assert_allclose(d.vec, [1.0, 1.0, -1.0])
    assert ap.reposition(t + 0.2, np.array([3.0, 0.0, -1.0])) is CommandResult.ACCEPTED
    d = ap.step(t + 0.3, air())
    np.testing.assert_allclose(d.vec, [1.0, 1.0, -1.0])  # ignored: Hold keeps the point it had
    assert any("Reposition is outside geofence" in text for _, text in ap.statustexts)


def test_velocity_setpoints_are_limited_to_the_mpc_envelope() -> None:
    ap, t = flying(replace_params(xy_vel_max_m_s=1.0, z_vel_max_up_m_s=0.5, z_vel_max_dn_m_s=0.3))
    t = offboard(ap, t)
    ap.setpoint(t, vel_sp((3.0, 4.0, -2.0)))
    d = ap.step(t + 0.01, air())
    np.testing.assert_allclose(d.vec, [0.6, 0.8, -0.5])  # direction kept, 1 m/s horizontally, 0.5 m/s up
    ap.setpoint(t + 0.02, vel_sp((0.0, 0.0, 2.0)))
    assert ap.step(t + 0.03, air()).vec[2] == pytest.approx(0.3)


def test_battery_drains_with_armed_time_and_warns_at_px4s_thresholds() -> None:
    ap = Autopilot(replace_params(battery_endurance_s=100.0))
    ap.step(0.0, GROUND)
    ap.step(50.0, GROUND)
    assert ap.battery == 1.0  # disarmed: no drain
    ap.arm(50.0, True)
    ap.takeoff(50.0)
    ap.step(51.0, air(0.5))
    ap.step(60.0, air())
    assert ap.battery == pytest.approx(0.9)
    ap.set_battery(0.149)
    ap.step(60.1, air())
    assert ap.battery_warning is BatteryWarning.LOW and ap.mode is FlightMode.HOLD  # COM_LOW_BAT_ACT 0: warning
    ap.set_battery(0.5)
    ap.step(60.2, air())
    assert ap.battery_warning is BatteryWarning.LOW  # armed: the warning does not clear


@pytest.mark.parametrize(
    ("act", "level", "acts"), [(0, 0.06, False), (2, 0.06, True), (3, 0.06, True), (3, 0.04, True)]
)
def test_low_battery_action_after_com_fail_act_t_of_hold(act: int, level: float, acts: bool) -> None:
    """COM_LOW_BAT_ACT: 0 warns only; 2 lands at critical; 3 returns at critical (not emulated: lands) and lands at
    emergency. The action comes after COM_FAIL_ACT_T (5 s) of Hold, as framework.cpp delays user-overridable ones."""
    ap, t = flying(replace_params(low_bat_action=act))
    t = offboard(ap, t)
    ap.set_battery(level)
    ap.step(t + 0.05, air())
    assert ap.battery_warning is (BatteryWarning.CRITICAL if level > 0.05 else BatteryWarning.EMERGENCY)
    during = FlightMode.HOLD if acts else FlightMode.OFFBOARD
    assert ap.mode is during
    ap.setpoint(t + 4.9, vel_sp())
    ap.step(t + 4.9, air())
    assert ap.mode is during
    ap.step(t + 5.2, air())
    assert ap.mode is (FlightMode.LAND if acts else FlightMode.OFFBOARD)


def test_arming_refused_with_a_critical_battery() -> None:
    ap = Autopilot(HOLD_ON_LOSS)
    ap.set_battery(0.06)
    ap.step(0.0, GROUND)
    assert ap.arm(0.1, True) is CommandResult.DENIED and not ap.armed


def test_parameters_by_px4_name_with_type_checks() -> None:
    p = with_param(AutopilotParams(), "COM_OBL_RC_ACT", 5)
    assert p.offboard_loss_action == 5
    assert with_param(p, "GF_ACTION", 5).fence_action is FenceAction.LAND
    with pytest.raises(ValueError, match="integer"):
        with_param(p, "COM_OBL_RC_ACT", 2.5)
    with pytest.raises(ValueError, match="read-only"):
        with_param(p, "SYS_AUTOSTART", 1)
    with pytest.raises(ValueError, match="unknown"):
        with_param(p, "NOT_A_PARAM", 1)
