"""The mock's PX4 rules under planted bugs (docs/testing.md): GIVEN a state, WHEN a command or time, THEN PX4's
answer."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from test_autopilot_rules import GROUND, HOLD_ON_LOSS, air, flying, offboard, replace_params, stream, vel_sp

from px4_sitl_mock.autopilot import (
    PX4_PARAM_BY_NAME,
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
    param_value,
    with_param,
)

# north [-1, 4] m, east [-2, 2] m: a point at 3 m is inside northwards and outside eastwards
ASYMMETRIC = AutopilotParams(takeoff_alt_m=1.5, fence_ne_m=(-1.0, 4.0, -2.0, 2.0))


@pytest.mark.parametrize(
    ("n", "e", "breached"),
    [(3.0, 0.0, False), (0.0, 3.0, True), (-1.5, 0.0, True), (0.0, -1.5, False), (0.0, -2.5, True)],
)
def test_the_fence_box_is_north_by_east_not_east_by_north(n: float, e: float, breached: bool) -> None:
    """GIVEN a fence box longer north than east
    WHEN the vehicle is at (n, e)
    THEN the fence is breached exactly when n is outside the north range or e outside the east range."""
    ap, t = flying(ASYMMETRIC)
    ap.step(t + 0.1, air(1.5, n, e))
    assert ap.fence_breached is breached
    assert any("Geofence breached" in text for _, text in ap.statustexts) is breached


def test_offboard_is_refused_when_a_long_enough_stream_has_stopped() -> None:
    """GIVEN setpoints streamed at 20 Hz for 1.2 s (enough proof of life), then nothing for 1 s
    WHEN OFFBOARD is requested
    THEN PX4 refuses it (TEMPORARILY_REJECTED): the stream must still be arriving, not only have run long enough."""
    ap, t = flying(ASYMMETRIC)
    t = stream(ap, t, 1.2)
    ap.step(t + 1.0, air())
    assert ap.set_mode(t + 1.0, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    assert ap.mode is FlightMode.HOLD
    # and the same stream, still arriving, is accepted
    t = stream(ap, t + 1.0, 1.2)
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.ACCEPTED


# --- what a fresh autopilot is, and the first state --------------------------------------------------------------


def test_a_fresh_autopilot_is_disarmed_on_the_ground_in_hold_inside_the_fence() -> None:
    """GIVEN a new autopilot
    WHEN nothing has happened yet, and then the first state (on the floor) arrives
    THEN it is disarmed (False, as the control port's `state` reports it), on the ground, in Hold, inside the fence,
    with a full battery and no warning, and the first state is no landing (no "Landing detected")."""
    ap = Autopilot(AutopilotParams())
    assert ap.armed is False and ap.fence_breached is False
    assert ap.mode is FlightMode.HOLD and ap.landed_state is LandedState.ON_GROUND
    assert ap.battery == 1.0 and ap.battery_warning is BatteryWarning.NONE
    d = ap.step(0.0, GROUND)
    assert d.kind is DemandKind.IDLE
    np.testing.assert_array_equal(d.vec, np.zeros(3))
    assert ap.landed_state is LandedState.ON_GROUND
    ap.step(30.0, GROUND)  # disarmed on the ground for a long time: no auto-disarm of a disarmed vehicle
    assert not ap.statustexts


def test_before_the_first_state_the_vehicle_is_taken_to_be_at_home_facing_north() -> None:
    """GIVEN an armed autopilot that has had no state yet (the world starts the vehicle at home, yaw 0)
    WHEN a body-frame position setpoint arrives and OFFBOARD starts
    THEN the setpoint is an offset from home along north/east/down, not rotated."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.arm(0.0, True)
    assert ap.setpoint(0.0, Setpoint(SetpointFrame.BODY_NED, (1.0, 2.0, -1.0), None, None, None)) is True
    assert ap.set_mode(0.0, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    d = ap.step(0.01, GROUND)
    assert d.kind is DemandKind.POSITION
    np.testing.assert_allclose(d.vec, [1.0, 2.0, -1.0])


def test_a_mode_change_before_the_first_state_holds_home_facing_north() -> None:
    """GIVEN an autopilot switched to Position mode before its first state
    WHEN it is armed and the vehicle is found in the air (lifted off the floor)
    THEN it holds home with heading 0: where it was taken to be when the mode began."""
    ap = Autopilot(HOLD_ON_LOSS)
    assert ap.set_mode(0.0, FlightMode.POSCTL) is CommandResult.ACCEPTED
    ap.arm(0.0, True)
    d = ap.step(0.1, air(1.0, 0.5, 0.5, yaw=0.7))
    assert d.kind is DemandKind.POSITION and d.yaw_rad == 0.0
    np.testing.assert_allclose(d.vec, [0.0, 0.0, 0.0])


def test_until_a_mode_change_the_hold_point_is_where_the_first_state_was() -> None:
    """GIVEN an autopilot whose first state is 1 m up, 0.5 m north, heading 0.7 rad (the vehicle on a stand)
    WHEN it is armed and stays in the boot mode (Hold) in the air
    THEN it holds that first point and heading."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, air(1.0, 0.5, 0.0, yaw=0.7))
    ap.arm(0.1, True)
    d = ap.step(0.2, air(1.2, 0.6, 0.1, yaw=0.9))
    assert ap.landed_state is LandedState.IN_AIR and d.kind is DemandKind.POSITION
    np.testing.assert_allclose(d.vec, [0.5, 0.0, -1.0])
    assert d.yaw_rad == 0.7


def test_entering_hold_keeps_the_heading_it_had() -> None:
    """GIVEN a vehicle flying with heading 0.7 rad
    WHEN the pilot switches to Position mode
    THEN it holds that point and that heading (centred sticks)."""
    ap, t = flying()
    ap.step(t + 0.1, air(1.5, 0.3, -0.2, yaw=0.7))
    assert ap.set_mode(t + 0.2, FlightMode.POSCTL) is CommandResult.ACCEPTED
    d = ap.step(t + 0.3, air(1.5, 0.3, -0.2, yaw=0.7))
    np.testing.assert_allclose(d.vec, [0.3, -0.2, -1.5])
    assert d.yaw_rad == 0.7


def test_the_statustext_buffer_keeps_the_newest_64() -> None:
    """GIVEN a ground station that never drains the STATUSTEXTs
    WHEN 100 refusals are said
    THEN the buffer stays bounded at 64 (memory does not grow with the mock's uptime)."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    for k in range(100):
        ap.set_mode(float(k), FlightMode.OFFBOARD)
    assert len(ap.statustexts) == 64


# --- what the ground station is told (STATUSTEXT: MAV_SEVERITY, text) ---------------------------------------------
# Refusals are WARNING (4), failsafes ERROR (3), motors off in the air and a critical battery CRITICAL (2), an
# emergency battery ALERT (1), state changes INFO (6); the texts are PX4's where PX4 has one.


def _refused_arming_in_the_air() -> Autopilot:
    ap, t = flying()
    ap.arm(t, False, force=True)  # motors off in the air (a kill)
    assert ap.arm(t + 0.01, True) is CommandResult.DENIED and not ap.armed
    return ap


def _refused_arming_low_battery() -> Autopilot:
    ap = Autopilot(HOLD_ON_LOSS)
    ap.set_battery(0.06)
    ap.step(0.0, GROUND)
    ap.arm(0.1, True)
    return ap


def _armed() -> Autopilot:
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    ap.arm(0.1, True)
    return ap


def _refused_disarming() -> Autopilot:
    ap, t = flying()
    assert ap.arm(t, False) is CommandResult.DENIED
    return ap


def _disarmed_on_the_ground() -> Autopilot:
    ap = _armed()
    assert ap.arm(0.2, False) is CommandResult.ACCEPTED and not ap.armed
    return ap


def _preflight_disarm() -> Autopilot:
    ap = _armed()
    ap.step(10.2, GROUND)
    assert not ap.armed
    return ap


def _landed_and_disarmed() -> Autopilot:
    ap, t = flying()
    ap.land(t)
    ap.step(t + 1.0, GROUND)
    ap.step(t + 3.5, GROUND)
    assert not ap.armed
    return ap


def _refused_takeoff() -> Autopilot:
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    assert ap.takeoff(0.1) is CommandResult.DENIED
    return ap


def _takeoff() -> Autopilot:
    ap = _armed()
    ap.takeoff(0.2)
    return ap


def _takeoff_complete() -> Autopilot:
    ap = _takeoff()
    ap.step(2.0, air(1.5))
    return ap


def _reposition_outside() -> Autopilot:
    ap, t = flying()
    ap.reposition(t, np.array([9.0, 0.0, -1.5]))
    return ap


def _offboard_unavailable() -> Autopilot:
    ap, t = flying()
    ap.set_mode(t, FlightMode.OFFBOARD)
    return ap


def _offboard_outside_the_fence() -> Autopilot:
    ap, t = flying(replace_params(fence_action=FenceAction.WARNING))
    ap.step(t + 0.1, air(1.5, 3.0))
    t = stream(ap, t + 0.2, 0.2, state=air(1.5, 3.0))
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.DENIED
    return ap


def _offboard_ended_by_a_client() -> Autopilot:
    ap, t = flying()
    t = offboard(ap, t)
    ap.set_mode(t, FlightMode.POSCTL)
    return ap


def _landing_detected() -> Autopilot:
    ap, t = flying()
    ap.land(t)
    ap.step(t + 1.0, GROUND)
    return ap


def _geofence_breached() -> Autopilot:
    ap, t = flying()
    ap.step(t + 0.1, air(1.5, 9.0))
    return ap


def _offboard_lost(obl: int, rcl: int = 2) -> Autopilot:
    ap, t = flying(replace_params(offboard_loss_action=obl, rc_loss_action=rcl))
    t = offboard(ap, t)
    ap.step(t + 1.1, air())
    return ap


def _battery(level: float, act: int = 0) -> Autopilot:
    ap, t = flying(replace_params(low_bat_action=act))
    ap.set_battery(level)
    ap.step(t + 0.1, air())
    return ap


def _battery_action_taken() -> Autopilot:
    ap, t = flying(replace_params(low_bat_action=2))
    ap.set_battery(0.06)
    ap.step(t + 0.1, air())
    ap.step(t + 5.2, air())
    assert ap.mode is FlightMode.LAND
    ap.step(t + 5.3, air(1.4))  # and the rules go on after the delayed action
    return ap


@pytest.mark.parametrize(
    ("make", "severity", "text"),
    [
        (_refused_arming_in_the_air, 4, "Arming denied: vehicle not landed"),
        (_refused_arming_low_battery, 4, "Arming denied: battery level too low"),
        (_armed, 6, "Armed by external command"),
        (_refused_disarming, 4, "Disarming denied: not landed"),
        (_disarmed_on_the_ground, 6, "Disarmed by external command"),
        (_preflight_disarm, 6, "Disarmed by auto preflight disarming"),
        (_landed_and_disarmed, 6, "Disarmed by landing"),
        (_refused_takeoff, 4, "Takeoff denied: disarmed"),
        (_takeoff, 6, "Using default takeoff altitude: 1.5 m"),
        (_takeoff, 6, "Takeoff detected"),
        (_takeoff_complete, 6, "Takeoff complete, holding"),
        (_reposition_outside, 3, "Reposition is outside geofence"),
        (_offboard_unavailable, 4, "Switching to Offboard is currently not available"),
        (_offboard_outside_the_fence, 4, "Offboard denied: outside geofence"),
        (_offboard_ended_by_a_client, 6, "Offboard ended: switched to POSCTL"),
        (_landing_detected, 6, "Landing detected"),
        (_geofence_breached, 3, "Geofence breached"),
        (lambda: _offboard_lost(5), 3, "Failsafe activated: offboard signal lost, switching to Hold"),
        (lambda: _offboard_lost(4), 3, "Failsafe activated: offboard signal lost, landing"),
        (
            lambda: _offboard_lost(3),
            3,
            "Failsafe activated: offboard signal lost, landing (Return not emulated: landing here)",
        ),
        (lambda: _offboard_lost(7), 2, "Failsafe activated: offboard signal lost, disarming"),
        # COM_OBL_RC_ACT 4 is Land whatever NAV_RCL_ACT says; 0 (Position) without RC takes NAV_RCL_ACT's action
        (lambda: _offboard_lost(4, rcl=1), 3, "Failsafe activated: offboard signal lost, landing"),
        (lambda: _offboard_lost(0, rcl=3), 3, "Failsafe activated: offboard signal lost, landing"),
        (lambda: _offboard_lost(0, rcl=5), 2, "Failsafe activated: offboard signal lost, disarming"),
        (lambda: _offboard_lost(0, rcl=6), 2, "Failsafe activated: offboard signal lost, disarming"),
        (lambda: _offboard_lost(7), 6, "Disarmed by failsafe"),
        (lambda: _battery(0.149), 4, "Battery low: 15% remaining"),
        (lambda: _battery(0.06), 2, "Battery critical: 6% remaining"),
        (lambda: _battery(0.04), 1, "Battery emergency: 4% remaining"),
        (lambda: _battery(0.06, act=2), 3, "Failsafe: battery critical, land in 5 s"),
        (lambda: _battery(0.04, act=3), 3, "Failsafe: battery emergency, land in 5 s"),
        (lambda: _battery(0.06, act=1), 3, "Failsafe: battery critical, return in 5 s"),
        (lambda: _battery(0.04, act=1), 3, "Failsafe: battery emergency, return in 5 s"),
        (lambda: _battery(0.04, act=2), 3, "Failsafe: battery emergency, land in 5 s"),
        (_battery_action_taken, 3, "Failsafe activated: battery critical, landing"),
        (_geofence_breached, 3, "Failsafe activated: geofence breached, switching to Hold"),
        (lambda: _offboard_lost(6, rcl=1), 2, "Failsafe activated: offboard signal lost, disarming"),
    ],
)
def test_each_event_is_told_with_its_text_and_severity(make: Callable[[], Autopilot], severity: int, text: str) -> None:
    """GIVEN the state each case builds
    WHEN its event happens (a refusal, a state change, a failsafe, a battery warning)
    THEN the ground station gets exactly that STATUSTEXT at that MAV_SEVERITY."""
    ap = make()
    assert (severity, text) in ap.statustexts, list(ap.statustexts)


# --- modes by number ---------------------------------------------------------------------------------------------


def test_every_mode_is_found_by_its_custom_mode_and_its_main_and_sub_mode() -> None:
    """GIVEN each PX4 mode the mock has
    WHEN a client asks for it by custom_mode (SET_MODE) or by main and sub mode (DO_SET_MODE)
    THEN that mode is found; an unknown custom_mode, or AUTO without a sub mode (PX4: Mission, not emulated), is not."""
    for m in FlightMode:
        assert FlightMode.from_custom_mode(m.value) is m
        assert mode_from_main_sub((m.value >> 16) & 0xFF, (m.value >> 24) & 0xFF) is m
    assert FlightMode.from_custom_mode(12345) is None
    assert mode_from_main_sub(4, 0) is None


# --- offboard setpoints ------------------------------------------------------------------------------------------


def _in_offboard(yaw: float = 0.3, n: float = 0.5, e: float = -0.3) -> tuple[Autopilot, float]:
    ap, t = flying()
    t = offboard(ap, t)
    ap.step(t, air(1.5, n, e, yaw))
    return ap, t


def test_a_local_position_setpoint_is_flown_with_its_yaw_and_yaw_rate() -> None:
    """GIVEN OFFBOARD, the vehicle heading 0.3 rad
    WHEN a LOCAL_NED position setpoint with a yaw, then one with a yaw rate, arrives
    THEN it is accepted and flown as given: a position demand, not rotated, yaw and yaw rate passed on."""
    ap, t = _in_offboard()
    assert ap.setpoint(t, Setpoint(SetpointFrame.LOCAL_NED, (1.0, -0.5, -2.0), None, 0.4, None)) is True
    d = ap.step(t + 0.01, air(1.5, 0.5, -0.3, 0.3))
    assert d.kind is DemandKind.POSITION and d.yaw_rad == 0.4 and d.yaw_rate_rad_s is None
    np.testing.assert_allclose(d.vec, [1.0, -0.5, -2.0])
    assert ap.setpoint(t + 0.02, Setpoint(SetpointFrame.LOCAL_NED, (1.0, -0.5, -2.0), None, None, 0.2)) is True
    d = ap.step(t + 0.03, air(1.5, 0.5, -0.3, 0.3))
    assert d.yaw_rad is None and d.yaw_rate_rad_s == 0.2


def test_a_body_position_setpoint_is_an_offset_rotated_by_the_heading() -> None:
    """GIVEN OFFBOARD, the vehicle at (0.5, -0.3, -1.5) heading 0.3 rad
    WHEN a BODY_NED position (2, 0.5, -0.2) with yaw and yaw rate arrives
    THEN the demand is that offset, rotated by the heading, from where the vehicle was; yaw and yaw rate kept."""
    ap, t = _in_offboard()
    assert ap.setpoint(t, Setpoint(SetpointFrame.BODY_NED, (2.0, 0.5, -0.2), None, 0.25, 0.1)) is True
    d = ap.step(t + 0.01, air(1.6, 0.7, -0.1, 0.3))  # the vehicle moves on: the offset was taken on arrival
    c, s = math.cos(0.3), math.sin(0.3)
    assert d.kind is DemandKind.POSITION and d.yaw_rad == 0.25 and d.yaw_rate_rad_s == 0.1
    np.testing.assert_allclose(d.vec, [0.5 + c * 2.0 - s * 0.5, -0.3 + s * 2.0 + c * 0.5, -1.5 - 0.2])


def test_velocity_setpoints_body_rotated_local_not_with_yaw_and_yaw_rate() -> None:
    """GIVEN OFFBOARD, the vehicle heading 0.3 rad
    WHEN a BODY_NED velocity (2, 0.5, 0.2) and then a LOCAL_NED one arrive, with a yaw and a yaw rate
    THEN the body one is rotated by the heading (z kept), the local one is flown as given; yaw and rate passed on."""
    ap, t = _in_offboard()
    ap.setpoint(t, Setpoint(SetpointFrame.BODY_NED, None, (2.0, 0.5, 0.2), 0.6, None))
    d = ap.step(t + 0.01, air(1.5, 0.5, -0.3, 0.3))
    c, s = math.cos(0.3), math.sin(0.3)
    assert d.kind is DemandKind.VELOCITY and d.yaw_rad == 0.6 and d.yaw_rate_rad_s is None
    np.testing.assert_allclose(d.vec, [c * 2.0 - s * 0.5, s * 2.0 + c * 0.5, 0.2])
    ap.setpoint(t + 0.02, Setpoint(SetpointFrame.LOCAL_NED, None, (1.0, 0.5, 0.2), None, -0.2))
    d = ap.step(t + 0.03, air(1.5, 0.5, -0.3, 0.3))
    assert d.yaw_rad is None and d.yaw_rate_rad_s == -0.2
    np.testing.assert_allclose(d.vec, [1.0, 0.5, 0.2])


def test_offboard_is_refused_once_the_last_setpoint_is_exactly_com_of_loss_t_old() -> None:
    """GIVEN one setpoint at t (COM_OF_LOSS_T 1 s)
    WHEN OFFBOARD is requested at exactly t + 1 s
    THEN it is refused: offboardCheck.cpp needs now < timestamp + COM_OF_LOSS_T."""
    ap, t = flying()
    ap.setpoint(t, vel_sp())
    assert ap.set_mode(t + 1.0, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED


# --- parameters and their checks ---------------------------------------------------------------------------------


def test_parameters_read_by_px4_name() -> None:
    """GIVEN the parameters
    WHEN one is read by its PX4 name
    THEN a settable one gives its field's value and the read-only SYS_AUTOSTART gives 4001 (quadrotor x)."""
    p = AutopilotParams(takeoff_alt_m=1.7)
    assert param_value(p, PX4_PARAM_BY_NAME["MIS_TAKEOFF_ALT"]) == 1.7
    assert param_value(p, PX4_PARAM_BY_NAME["SYS_AUTOSTART"]) == 4001.0


def test_a_bad_parameter_value_is_refused_with_a_message_naming_the_problem() -> None:
    """GIVEN the parameters
    WHEN an integer parameter gets a fraction, a real one a non-finite value, or GF_ACTION an unknown action
    THEN a ValueError says which and why; an integer parameter set to 5.0 is stored as the integer 5."""
    p = AutopilotParams()
    with pytest.raises(ValueError, match=r"^parameter COM_OBL_RC_ACT must be an integer, got 2.5$"):
        with_param(p, "COM_OBL_RC_ACT", 2.5)
    with pytest.raises(ValueError, match=r"^parameter MIS_TAKEOFF_ALT must be finite, got nan$"):
        with_param(p, "MIS_TAKEOFF_ALT", math.nan)
    with pytest.raises(ValueError, match=r"^GF_ACTION must be 0\.\.5, got 9$"):
        with_param(p, "GF_ACTION", 9)
    v = with_param(p, "COM_OBL_RC_ACT", 5.0).offboard_loss_action
    assert v == 5 and type(v) is int


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_the_positive_parameters_refuse_zero_negative_and_non_finite(bad: float) -> None:
    """GIVEN a time, speed or altitude parameter that must be positive
    WHEN it is 0, negative, NaN or infinite
    THEN the parameters are refused, naming it."""
    with pytest.raises(ValueError, match=r"^autopilot land_speed_m_s must be > 0, got "):
        AutopilotParams(land_speed_m_s=bad)


def test_the_tilt_limit_must_lie_strictly_between_0_and_90_degrees() -> None:
    """GIVEN MPC_TILTMAX_AIR
    WHEN it is 0, 90 or 90.5 degrees
    THEN it is refused with a message naming it; 0.5 and 89.5 degrees are accepted."""
    for bad in (0.0, 90.0, 90.5):
        with pytest.raises(ValueError, match=r"^autopilot MPC_TILTMAX_AIR must be within \(0, 90\) deg, got "):
            AutopilotParams(tilt_max_air_deg=bad)
    assert AutopilotParams(tilt_max_air_deg=0.5).tilt_max_air_deg == 0.5
    assert AutopilotParams(tilt_max_air_deg=89.5).tilt_max_air_deg == 89.5


def test_gf_action_given_as_a_number_becomes_the_action() -> None:
    """GIVEN GF_ACTION as the number 5 (as the command line or PARAM_SET gives it)
    WHEN the parameters are made
    THEN it is FenceAction.LAND; a number that is no action is refused."""
    assert AutopilotParams(fence_action=5).fence_action is FenceAction.LAND  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        AutopilotParams(fence_action=9)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "box", [(1.0, 1.0, -1.0, 1.0), (-1.0, 1.0, 1.0, 1.0), (1.0, -1.0, -1.0, 1.0), (-1.0, 1.0, 1.0, -1.0)]
)
def test_a_fence_box_needs_min_below_max_on_both_axes(box: tuple[float, float, float, float]) -> None:
    """GIVEN a fence box whose north or east range is empty (min >= max)
    WHEN the parameters are made
    THEN it is refused, naming the box; no fence (None) is accepted."""
    with pytest.raises(ValueError, match=r"^geofence box must have min < max, got "):
        AutopilotParams(fence_ne_m=box)
    assert AutopilotParams(fence_ne_m=None).fence_ne_m is None


def test_the_battery_charge_is_a_fraction_from_0_to_1() -> None:
    """GIVEN the control port's `battery FRACTION`
    WHEN it is 0 or 1 THEN it is taken; WHEN it is above 1, below 0 or NaN THEN it is refused, naming the range."""
    ap = Autopilot(AutopilotParams())
    ap.set_battery(0.0)
    assert ap.battery == 0.0
    ap.set_battery(1.0)
    assert ap.battery == 1.0
    for bad in (1.5, -0.1, math.nan):
        with pytest.raises(ValueError, match=r"^battery fraction must be within \[0, 1\], got "):
            ap.set_battery(bad)


# --- arming, takeoff, landing ------------------------------------------------------------------------------------


def test_force_arms_in_the_air_and_with_a_critical_battery_and_force_disarms_in_the_air() -> None:
    """GIVEN a flying vehicle
    WHEN it is disarmed with force (21196) THEN the motors stop in the air;
    WHEN it is armed without force THEN that is refused (not landed); with force THEN it is armed again.
    And a critical battery refuses arming only without force."""
    ap, t = flying()
    assert ap.arm(t, False, force=True) is CommandResult.ACCEPTED and not ap.armed
    assert ap.arm(t + 0.01, True) is CommandResult.DENIED and not ap.armed
    assert ap.arm(t + 0.02, True, force=True) is CommandResult.ACCEPTED and ap.armed
    low = Autopilot(HOLD_ON_LOSS)
    low.set_battery(0.06)
    low.step(0.0, GROUND)
    assert low.arm(0.1, True, force=True) is CommandResult.ACCEPTED and low.armed


def test_armed_on_the_ground_the_motors_idle_and_disarming_is_accepted() -> None:
    """GIVEN an armed vehicle on the ground in Hold
    WHEN time passes THEN the demand is idle (spinning, not climbing), with no vector;
    WHEN it is disarmed without force THEN that is accepted."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    ap.arm(0.1, True)
    d = ap.step(0.2, GROUND)
    assert d.kind is DemandKind.IDLE
    np.testing.assert_array_equal(d.vec, np.zeros(3))
    assert ap.arm(0.3, False) is CommandResult.ACCEPTED and not ap.armed


def test_a_takeoff_before_the_first_state_climbs_from_home() -> None:
    """GIVEN an armed autopilot that has had no state yet (the vehicle starts at home)
    WHEN a takeoff is commanded
    THEN it climbs to MIS_TAKEOFF_ALT above home: a 3-d position demand straight up."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.arm(0.0, True)
    assert ap.takeoff(0.0) is CommandResult.ACCEPTED
    d = ap.step(0.1, GROUND)
    np.testing.assert_array_equal(d.vec, [0.0, 0.0, -1.5])


def test_the_takeoff_is_complete_exactly_at_takeoff_reached_below_the_target() -> None:
    """GIVEN a takeoff to 1.5 m (done within takeoff_reached_m, 0.15 m)
    WHEN the vehicle is exactly 0.15 m below it
    THEN the takeoff is complete: in the air, holding at 1.5 m."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    ap.arm(0.1, True)
    ap.takeoff(0.2)
    d = ap.step(1.0, air(1.5 - HOLD_ON_LOSS.takeoff_reached_m))
    assert ap.landed_state is LandedState.IN_AIR and ap.mode is FlightMode.HOLD
    assert d.vec[2] == pytest.approx(-1.5)


def test_offboard_from_the_ground_leaves_it_above_the_landed_height_plus_5_cm() -> None:
    """GIVEN an armed vehicle on the ground in OFFBOARD (landed below landed_alt_m 0.05 m)
    WHEN it climbs to 0.1 m THEN it is still on the ground (5 cm of hysteresis);
    WHEN it reaches 0.11 m THEN it is in the air, and stays so at 0.5 m."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    ap.arm(0.0, True)
    ap.setpoint(0.0, vel_sp((0.0, 0.0, -0.5)))
    assert ap.set_mode(0.0, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    for k, (alt, state) in enumerate(
        [
            (0.05, LandedState.ON_GROUND),
            (0.1, LandedState.ON_GROUND),
            (0.11, LandedState.IN_AIR),
            (0.5, LandedState.IN_AIR),
        ]
    ):
        ap.setpoint(0.1 * (k + 1), vel_sp((0.0, 0.0, -0.5)))
        ap.step(0.1 * (k + 1), air(alt))
        assert ap.landed_state is state, alt


def test_a_land_demand_is_straight_down_at_mpc_land_speed() -> None:
    """GIVEN Land in the air
    WHEN the rules step
    THEN the demand is a velocity straight down at MPC_LAND_SPEED (no horizontal part)."""
    ap, t = flying(replace_params(land_speed_m_s=0.6))
    ap.land(t)
    d = ap.step(t + 0.1, air(1.2))
    assert d.kind is DemandKind.VELOCITY
    np.testing.assert_array_equal(d.vec, [0.0, 0.0, 0.6])


def test_landing_is_detected_at_the_landed_height_only_when_nearly_still() -> None:
    """GIVEN a vehicle landing
    WHEN it is exactly at landed_alt_m (5 cm) still sinking at 0.5 m/s, or at exactly 0.1 m/s
    THEN it has not landed yet; WHEN it is there sinking slower than 0.1 m/s THEN it has landed."""
    ap, t = flying()
    ap.land(t)
    for k, vz in enumerate((0.5, 0.1)):
        ap.step(t + 0.1 * (k + 1), VehicleState(np.array([0.0, 0.0, -0.05]), np.array([0.0, 0.0, vz]), 0.0))
        assert ap.landed_state is LandedState.LANDING, vz
    ap.step(t + 0.3, VehicleState(np.array([0.0, 0.0, -0.05]), np.array([0.0, 0.0, 0.09]), 0.0))
    assert ap.landed_state is LandedState.ON_GROUND


def test_a_vehicle_whose_motors_stopped_in_the_air_is_on_the_ground_at_the_floor() -> None:
    """GIVEN a vehicle disarmed in the air (a terminate), falling
    WHEN it reaches landed_alt_m still moving at 0.5 m/s
    THEN it is on the ground; re-armed there without a takeoff, it disarms after COM_DISARM_PRFLT."""
    ap, t = flying()
    ap.arm(t, False, force=True)
    ap.step(t + 0.5, VehicleState(np.array([0.0, 0.0, -0.05]), np.array([0.0, 0.0, 0.5]), 0.0))
    assert ap.landed_state is LandedState.ON_GROUND
    assert ap.arm(t + 1.0, True) is CommandResult.ACCEPTED
    ap.step(t + 10.9, GROUND)
    assert ap.armed
    ap.step(t + 11.1, GROUND)
    assert not ap.armed


def test_the_preflight_disarm_counts_from_the_arming() -> None:
    """GIVEN a vehicle armed on the ground at t = 5 s and never taking off (COM_DISARM_PRFLT 10 s)
    WHEN it is 14.9 s THEN it is still armed; WHEN it is 15.1 s THEN it has disarmed."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    ap.step(5.0, GROUND)
    ap.arm(5.0, True)
    ap.step(14.9, GROUND)
    assert ap.armed
    ap.step(15.1, GROUND)
    assert not ap.armed


def test_reposition_needs_the_vehicle_armed_and_in_the_air() -> None:
    """GIVEN a vehicle armed on the ground, or disarmed
    WHEN DO_REPOSITION arrives
    THEN it is DENIED."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    assert ap.reposition(0.1, np.array([1.0, 0.0, -1.0])) is CommandResult.DENIED
    ap.arm(0.2, True)
    assert ap.reposition(0.3, np.array([1.0, 0.0, -1.0])) is CommandResult.DENIED


def test_only_leaving_offboard_says_offboard_ended() -> None:
    """GIVEN a vehicle in Hold
    WHEN the pilot switches to Position mode
    THEN no "Offboard ended" is said (it was not in OFFBOARD)."""
    ap, t = flying()
    ap.set_mode(t, FlightMode.POSCTL)
    assert not any("Offboard ended" in text for _, text in ap.statustexts)


# --- the fence's edges -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "e", "alt"), [(-1.0, 0.0, 1.5), (4.0, 0.0, 1.5), (0.0, -2.0, 1.5), (0.0, 2.0, 1.5), (0.0, 0.0, 3.0)]
)
def test_on_the_fence_is_inside(n: float, e: float, alt: float) -> None:
    """GIVEN the fence box north [-1, 4], east [-2, 2], at most 3 m up
    WHEN the vehicle is exactly on a wall or at exactly the maximum altitude
    THEN the fence is not breached: it acts when crossed."""
    ap, t = flying(ASYMMETRIC)
    ap.step(t + 0.1, air(alt, n, e))
    assert not ap.fence_breached and ap.mode is FlightMode.HOLD


# --- the battery -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("soc", "warning"),
    [
        (0.15, BatteryWarning.NONE),
        (0.07, BatteryWarning.LOW),
        (0.05, BatteryWarning.CRITICAL),
        (0.049, BatteryWarning.EMERGENCY),
    ],
)
def test_a_warning_starts_below_its_threshold_not_at_it(soc: float, warning: BatteryWarning) -> None:
    """GIVEN BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07, BAT_EMERGEN_THR 0.05
    WHEN the charge is exactly at a threshold
    THEN the warning is the one above it (battery.cpp determineWarning: below the threshold)."""
    ap = Autopilot(HOLD_ON_LOSS)
    ap.set_battery(soc)
    ap.step(0.0, GROUND)
    assert ap.battery_warning is warning


def test_the_battery_drains_by_armed_time_whatever_the_step_rate() -> None:
    """GIVEN an armed vehicle with a 100 s endurance
    WHEN the rules step every 0.1 s for 10 s
    THEN 10 % of the charge is gone."""
    ap = Autopilot(replace_params(battery_endurance_s=100.0, disarm_preflight_s=60.0))
    ap.step(0.0, GROUND)
    ap.arm(0.0, True)
    for k in range(1, 101):
        ap.step(0.1 * k, GROUND)
    assert ap.battery == pytest.approx(0.9)


def test_a_battery_warning_is_said_once_and_with_the_charge_left() -> None:
    """GIVEN a disarmed vehicle with BAT_LOW_THR 0.9
    WHEN the charge is 0.8 for several steps
    THEN "Battery low: 80% remaining" is said once, not at every step."""
    ap = Autopilot(replace_params(bat_low_thr=0.9))
    ap.set_battery(0.8)
    for k in range(5):
        ap.step(0.1 * k, GROUND)
    assert list(ap.statustexts) == [(4, "Battery low: 80% remaining")]


@pytest.mark.parametrize(
    ("delay_s", "mode", "text"),
    [
        (0.0, FlightMode.LAND, "Failsafe activated: battery critical, landing"),
        (1.0, FlightMode.HOLD, "Failsafe: battery critical, land in 1 s"),
    ],
)
def test_without_com_fail_act_t_the_battery_action_is_at_once(delay_s: float, mode: FlightMode, text: str) -> None:
    """GIVEN COM_LOW_BAT_ACT 2 (Land) and COM_FAIL_ACT_T 0
    WHEN the battery turns critical in OFFBOARD
    THEN the vehicle lands at once, saying why; with COM_FAIL_ACT_T 1 s it holds first."""
    ap, t = flying(replace_params(low_bat_action=2, failsafe_delay_s=delay_s))
    t = offboard(ap, t)
    ap.set_battery(0.06)
    ap.step(t + 0.05, air())
    assert ap.mode is mode
    assert (3, text) in ap.statustexts


def test_auto_disarm_comes_once_its_time_is_reached() -> None:
    """GIVEN a vehicle that landed at t_l (COM_DISARM_LAND 2 s), and one armed on the ground at t_a (COM_DISARM_PRFLT
    10 s)
    WHEN it is exactly t_l + 2 s, or t_a + 10 s
    THEN it disarms: Commander.cpp handleAutoDisarm runs a hysteresis, which switches once now >= change + time
    (lib/hysteresis/hysteresis.cpp)."""
    ap, t = flying()
    ap.land(t)
    t_l = t + 1.0
    ap.step(t_l, GROUND)
    assert ap.landed_state is LandedState.ON_GROUND and ap.armed
    ap.step(t_l + 2.0, GROUND)
    assert not ap.armed
    ap = Autopilot(HOLD_ON_LOSS)
    ap.step(0.0, GROUND)
    t_a = 0.25
    ap.arm(t_a, True)
    ap.step(t_a + 10.0, GROUND)
    assert not ap.armed


@pytest.mark.parametrize("off", [0.0, -1.0])
def test_auto_disarm_of_zero_or_less_is_off(off: float) -> None:
    """GIVEN COM_DISARM_LAND or COM_DISARM_PRFLT set to 0 or less
    WHEN the vehicle has landed, or was armed on the ground and never took off, a minute ago
    THEN it is still armed: Commander.cpp handleAutoDisarm only runs the rule for a value > 0."""
    ap, t = flying(replace_params(disarm_land_s=off))
    ap.land(t)
    ap.step(t + 1.0, GROUND)
    ap.step(t + 60.0, GROUND)
    assert ap.landed_state is LandedState.ON_GROUND and ap.armed
    ap = Autopilot(replace_params(disarm_preflight_s=off))
    ap.step(0.0, GROUND)
    ap.arm(0.0, True)
    ap.step(60.0, GROUND)
    assert ap.armed


def test_do_set_mode_ignores_the_sub_mode_except_for_auto() -> None:
    """GIVEN DO_SET_MODE with a main mode other than AUTO and some sub mode (a ground station that fills it in)
    WHEN it is decoded
    THEN the main mode alone names the mode, as Commander.cpp's DO_SET_MODE does (PX4 commit 0066393); for AUTO the
    sub mode names it, and one the mock has not (Mission, Follow) is no mode."""
    assert mode_from_main_sub(3, 1) is FlightMode.POSCTL
    assert mode_from_main_sub(6, 7) is FlightMode.OFFBOARD
    assert mode_from_main_sub(1, 2) is FlightMode.MANUAL
    assert mode_from_main_sub(4, 4) is None  # AUTO.MISSION
    assert mode_from_main_sub(4, 8) is None  # AUTO.FOLLOW_TARGET


def test_a_failsafe_delay_of_0_1_s_is_no_delay_and_the_delayed_action_comes_exactly_when_due() -> None:
    """GIVEN COM_LOW_BAT_ACT 2 (Land)
    WHEN COM_FAIL_ACT_T is 0.1 s THEN a critical battery lands at once (framework.cpp delays only for a value
    > 0.1 s); WHEN it is 5 s THEN the landing starts at exactly 5 s after the warning (framework.cpp updateDelay
    counts the delay down to 0 when the elapsed time reaches it)."""
    ap, t = flying(replace_params(low_bat_action=2, failsafe_delay_s=0.1))
    ap.set_battery(0.06)
    ap.step(t + 0.1, air())
    assert ap.mode is FlightMode.LAND
    ap, t = flying(replace_params(low_bat_action=2, failsafe_delay_s=5.0))
    ap.set_battery(0.06)
    t_w = t + 0.1
    ap.step(t_w, air())
    assert ap.mode is FlightMode.HOLD
    ap.step(t_w + 5.0, air())
    assert ap.mode is FlightMode.LAND


def test_a_vehicle_that_settled_on_the_floor_in_hold_keeps_the_point_where_it_landed() -> None:
    """GIVEN a vehicle holding 3 cm above the floor, so that it lands in Hold
    WHEN it is then pushed along the floor and lifted (no mode change)
    THEN it holds the point where it landed, not where it was pushed to."""
    ap, t = flying()
    assert ap.reposition(t, np.array([0.5, 0.0, -0.03])) is CommandResult.ACCEPTED
    ap.step(t + 1.0, air(0.03, 0.5))
    assert ap.landed_state is LandedState.ON_GROUND and ap.mode is FlightMode.HOLD
    ap.step(t + 1.1, air(0.0, 0.7))
    d = ap.step(t + 1.2, air(0.2, 0.7))
    assert ap.landed_state is LandedState.IN_AIR and d.kind is DemandKind.POSITION
    np.testing.assert_allclose(d.vec, [0.5, 0.0, -0.03])


def test_an_auto_disarm_time_under_a_second_is_honoured() -> None:
    """GIVEN COM_DISARM_LAND 0.5 s, and another vehicle with COM_DISARM_PRFLT 0.5 s
    WHEN 0.6 s pass after the landing, or after the arming on the ground
    THEN each has disarmed (any value > 0 turns the rule on)."""
    ap, t = flying(replace_params(disarm_land_s=0.5))
    ap.land(t)
    ap.step(t + 1.0, GROUND)
    ap.step(t + 1.6, GROUND)
    assert not ap.armed
    ap = Autopilot(replace_params(disarm_preflight_s=0.5))
    ap.step(0.0, GROUND)
    ap.arm(0.0, True)
    ap.step(0.6, GROUND)
    assert not ap.armed
