"""The supervisor: GIVEN a state, WHEN a trigger arrives, THEN the right state and actions, and nothing else."""

from __future__ import annotations

import pytest

from companion.supervisor import Action, State, Supervisor, Trigger

T = Trigger


def flying(**kw: object) -> Supervisor:
    sv = Supervisor(**kw)  # type: ignore[arg-type]
    sv.handle(0, T.AUTOPILOT_CONNECTED)
    assert sv.handle(1, T.CMD_START) == [Action.ARM]
    assert sv.handle(2, T.ARMED) == [Action.TAKEOFF]
    assert sv.handle(3, T.AIRBORNE) == [Action.START_OFFBOARD]
    sv.handle(4, T.OFFBOARD_STARTED)
    assert sv.state is State.TRACKING
    return sv


def test_waits_for_the_autopilot_then_for_a_command():
    sv = Supervisor()
    assert sv.state is State.WAITING_FOR_AUTOPILOT
    assert sv.handle(0, T.CMD_START) == []  # nothing to command yet
    assert sv.handle(1, T.AUTOPILOT_CONNECTED) == [] and sv.state is State.READY


def test_auto_takeoff_and_auto_start_fly_by_themselves():
    sv = Supervisor(auto_takeoff=True, auto_start=True)
    assert sv.handle(0, T.AUTOPILOT_CONNECTED) == [Action.ARM]
    assert sv.handle(1, T.ARMED) == [Action.TAKEOFF]
    assert sv.handle(2, T.AIRBORNE) == [Action.START_OFFBOARD]
    sv.handle(3, T.OFFBOARD_STARTED)
    assert sv.state is State.TRACKING
    assert [tr.dst for tr in sv.history] == [State.READY, State.ARMING, State.TAKING_OFF, State.TRACKING]


def test_auto_takeoff_without_auto_start_hovers_and_waits():
    sv = Supervisor(auto_takeoff=True)
    sv.handle(0, T.AUTOPILOT_CONNECTED)
    sv.handle(1, T.ARMED)
    assert sv.handle(2, T.AIRBORNE) == [] and sv.state is State.HOLDING
    assert sv.handle(3, T.CMD_START) == [Action.START_OFFBOARD]


def test_a_restart_in_flight_never_takes_offboard_by_itself():
    sv = Supervisor(auto_takeoff=True, auto_start=True)
    assert sv.handle(0, T.AUTOPILOT_CONNECTED_IN_AIR) == []
    assert sv.state is State.HOLDING
    for trig in (T.AIRBORNE, T.ARMED, T.TARGET_LOST_TOO_LONG, T.GEOFENCE):
        assert Action.START_OFFBOARD not in sv.handle(1, trig)
    assert sv.handle(2, T.CMD_START) == [Action.START_OFFBOARD]


def test_after_the_pilot_takes_over_only_an_explicit_start_resumes():
    sv = flying(auto_start=True)
    assert sv.handle(5, T.PILOT_TOOK_OVER, "mode POSCTL") == [Action.STOP_COMMANDING]
    assert sv.state is State.FAILSAFE
    for trig in (T.AIRBORNE, T.ARMED, T.AUTOPILOT_CONNECTED, T.CMD_HOLD, T.TARGET_LOST_TOO_LONG):
        assert Action.START_OFFBOARD not in sv.handle(6, trig), trig
    assert sv.handle(7, T.CMD_START) == [Action.START_OFFBOARD]
    sv.handle(8, T.OFFBOARD_STARTED)
    assert sv.state is State.TRACKING


@pytest.mark.parametrize(
    ("on_stop", "action", "state"), [("hold", Action.HOLD, State.HOLDING), ("land", Action.LAND, State.LANDING)]
)
def test_shutdown_in_flight_does_the_configured_action_then_exits(on_stop, action, state):
    sv = flying(on_stop=on_stop)
    assert sv.handle(9, T.SHUTDOWN) == [action, Action.EXIT]
    assert sv.state is state


def test_shutdown_on_the_ground_just_exits():
    sv = Supervisor()
    sv.handle(0, T.AUTOPILOT_CONNECTED)
    assert sv.handle(1, T.SHUTDOWN) == [Action.STOP_COMMANDING, Action.EXIT]


@pytest.mark.parametrize(
    ("trig", "kw", "action", "state"),
    [
        (T.CMD_HOLD, {}, Action.HOLD, State.HOLDING),
        (T.CMD_STOP, {"on_stop": "land"}, Action.LAND, State.LANDING),
        (T.TARGET_LOST_TOO_LONG, {}, Action.HOLD, State.HOLDING),
        (T.TARGET_LOST_TOO_LONG, {"lost_action": "land"}, Action.LAND, State.LANDING),
        (T.GEOFENCE, {}, Action.HOLD, State.HOLDING),
        (T.LOW_HEALTH, {}, Action.LAND, State.LANDING),
        (T.CMD_LAND, {}, Action.LAND, State.LANDING),
        (T.ERROR, {}, Action.HOLD, State.FAILSAFE),
        (T.AUTOPILOT_LOST, {}, Action.STOP_COMMANDING, State.FAILSAFE),
    ],
)
def test_events_while_tracking(trig, kw, action, state):
    sv = flying(**kw)
    assert sv.handle(5, trig) == [action]
    assert sv.state is state
    assert sv.history[-1].trigger is trig


def test_an_arm_refusal_on_the_ground_returns_to_ready():
    sv = Supervisor()
    sv.handle(0, T.AUTOPILOT_CONNECTED)
    sv.handle(1, T.CMD_START)
    assert sv.handle(2, T.ERROR, "arm refused: preflight checks") == [] and sv.state is State.READY


def test_landing_then_landed_then_a_new_start():
    sv = flying()
    sv.handle(5, T.CMD_LAND)
    sv.handle(6, T.LANDED)
    assert sv.state is State.LANDED
    assert sv.handle(7, T.CMD_START) == [Action.ARM]


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="on_stop"):
        Supervisor(on_stop="explode")


def test_a_failed_preflight_keeps_it_out_of_ready_and_nothing_arms():
    sv = Supervisor(auto_takeoff=True, auto_start=True)
    assert sv.handle(0, T.PREFLIGHT_FAILED, "COM_OBL_RC_ACT = 0") == []
    assert sv.state is State.PREFLIGHT_FAILED
    for trig in (T.AUTOPILOT_CONNECTED, T.CMD_START, T.ARMED, T.AIRBORNE):
        assert sv.handle(1, trig) == [] and sv.state is State.PREFLIGHT_FAILED
    assert sv.handle(2, T.SHUTDOWN) == [Action.STOP_COMMANDING, Action.EXIT]  # it can still stop


def test_low_battery_while_tracking_stops_tracking_and_lands_once():
    sv = flying(low_battery_fraction=0.2)
    assert sv.low_battery(None) is None and sv.low_battery(0.2) is None  # unknown, or not below
    why = sv.low_battery(0.19)
    assert why == "battery 19 % below 20 %"
    assert sv.handle(5, T.LOW_BATTERY, why) == [Action.LAND] and sv.state is State.LANDING
    assert sv.low_battery(0.1) is None  # latched: reported once
    assert sv.handle(6, T.LANDED) == [] and sv.state is State.LANDED
    assert sv.handle(7, T.CMD_START) == []  # no new flight on a low battery
    assert sv.state is State.LANDED


def test_low_battery_on_the_ground_refuses_a_start_and_auto_takeoff():
    sv = Supervisor(auto_takeoff=True, low_battery_fraction=0.3)
    assert sv.handle(0, T.LOW_BATTERY, "battery 25 % below 30 %") == []
    assert sv.handle(1, T.AUTOPILOT_CONNECTED) == [] and sv.state is State.READY
    assert sv.handle(2, T.CMD_START) == [] and sv.state is State.READY


def test_low_battery_threshold_zero_never_triggers():
    assert Supervisor().low_battery(0.0) is None


def test_the_tick_policy_while_tracking_fence_first_then_lost_too_long():
    """GIVEN tracking WHEN the tick reports the pursuer outside the fence THEN GEOFENCE; WHEN the target has been
    LOST for lost_timeout_s THEN TARGET_LOST_TOO_LONG, and not a tick before; outside TRACKING nothing."""
    sv = flying(lost_timeout_s=5.0)
    assert sv.tick_trigger(lost_for_s=None, outside_geofence=False) is None
    assert sv.tick_trigger(lost_for_s=4.99, outside_geofence=False) is None
    trig, detail = sv.tick_trigger(lost_for_s=5.0, outside_geofence=False)  # type: ignore[misc]
    assert trig is T.TARGET_LOST_TOO_LONG and "5 s" in detail
    assert sv.tick_trigger(lost_for_s=None, outside_geofence=True) == (T.GEOFENCE, "pursuer outside the geofence")
    assert sv.tick_trigger(lost_for_s=9.0, outside_geofence=True)[0] is T.GEOFENCE  # type: ignore[index]
    sv.handle(5, T.CMD_HOLD)
    assert sv.state is State.HOLDING
    assert sv.tick_trigger(lost_for_s=99.0, outside_geofence=True) is None
    # a zero timeout acts at the first LOST tick, never while the target is not lost
    sv0 = flying(lost_timeout_s=0.0)
    assert sv0.tick_trigger(lost_for_s=None, outside_geofence=False) is None
    assert sv0.tick_trigger(lost_for_s=0.0, outside_geofence=False) is not None


def test_an_autopilot_never_ready_is_a_failsafe_on_the_ground_until_it_is():
    """GIVEN connected but no telemetry WHEN ready_timeout_s passes THEN FAILSAFE (nothing is flying, a start does
    nothing, a shutdown just exits); WHEN the autopilot becomes ready later THEN READY, as after a normal start."""
    sv = Supervisor(auto_takeoff=True)
    assert sv.handle(0, T.READY_TIMEOUT, "no telemetry") == []
    assert sv.state is State.FAILSAFE and not sv.flying
    assert sv.handle(1, T.CMD_START) == [] and sv.state is State.FAILSAFE
    assert sv.handle(2, T.CMD_LAND) == [] and sv.state is State.FAILSAFE
    assert sv.handle(3, T.AUTOPILOT_CONNECTED) == [Action.ARM]  # auto_takeoff, as from WAITING
    assert sv.state is State.ARMING and sv.flying is False
    sv2 = Supervisor()
    sv2.handle(0, T.READY_TIMEOUT)
    assert sv2.handle(1, T.SHUTDOWN) == [Action.STOP_COMMANDING, Action.EXIT]
    sv3 = Supervisor()
    sv3.handle(0, T.READY_TIMEOUT)
    sv3.handle(1, T.AUTOPILOT_CONNECTED_IN_AIR)
    assert sv3.state is State.HOLDING and sv3.flying


def test_a_failed_preflight_after_a_ready_timeout_still_keeps_it_grounded():
    sv = Supervisor(auto_takeoff=True)
    sv.handle(0, T.READY_TIMEOUT, "no telemetry")
    assert sv.state is State.FAILSAFE
    assert sv.handle(1, T.PREFLIGHT_FAILED, "GF_ACTION = 1") == [] and sv.state is State.PREFLIGHT_FAILED
    assert sv.handle(2, T.AUTOPILOT_CONNECTED) == [] and sv.state is State.PREFLIGHT_FAILED


@pytest.mark.parametrize("on_stop", ["hold", "land"])
@pytest.mark.parametrize("src", [State.TRACKING, State.TAKING_OFF, State.HOLDING])
def test_a_stop_after_a_takeover_leaves_the_vehicle_to_the_pilot(on_stop: str, src: State) -> None:
    """GIVEN the pilot took the vehicle (in OFFBOARD, during the takeoff, or while it held after it) WHEN the service
    is stopped (systemctl stop, a `stop`) THEN it stops commanding and exits: the configured Hold or Land would take
    the vehicle out of the pilot's hands."""
    sv = Supervisor(on_stop=on_stop)  # type: ignore[arg-type]
    sv.state = src
    assert sv.handle(1.0, T.PILOT_TOOK_OVER, "mode POSCTL") == [Action.STOP_COMMANDING]
    assert sv.hands_off
    assert sv.handle(2.0, T.SHUTDOWN, "SIGTERM") == [Action.STOP_COMMANDING, Action.EXIT]
    assert sv.state is State.FAILSAFE
    # a low battery still lands it: nobody may be flying it
    sv2 = Supervisor(on_stop=on_stop, low_battery_fraction=0.2)  # type: ignore[arg-type]
    sv2.state = src
    sv2.handle(1.0, T.PILOT_TOOK_OVER)
    assert sv2.handle(2.0, T.LOW_BATTERY, "battery 15 %") == [Action.LAND]


def test_a_stop_after_a_restart_in_the_air_exits_without_commanding() -> None:
    """GIVEN the service restarted with the vehicle in the air (held by PX4's failsafe, or flown by a pilot) WHEN it
    is stopped before anyone sent `start` THEN it exits without commanding a mode; after a `start` the stop is the
    configured one again."""
    sv = Supervisor(on_stop="land")  # type: ignore[arg-type]
    sv.handle(0.0, T.AUTOPILOT_CONNECTED_IN_AIR)
    assert sv.hands_off and sv.handle(1.0, T.SHUTDOWN) == [Action.STOP_COMMANDING, Action.EXIT]
    sv = Supervisor(on_stop="land")  # type: ignore[arg-type]
    sv.handle(0.0, T.AUTOPILOT_CONNECTED_IN_AIR)
    assert sv.handle(1.0, T.CMD_START) == [Action.START_OFFBOARD]
    assert not sv.hands_off
    assert sv.handle(2.0, T.SHUTDOWN) == [Action.LAND, Action.EXIT]


def test_a_start_overruled_in_failsafe_is_a_takeover_too() -> None:
    """GIVEN the vehicle in FAILSAFE and a `start` WHEN the pilot switches mode during its offboard start (the link
    abandons it: Overruled) THEN the supervisor counts it as the pilot's, and a stop leaves the vehicle alone."""
    sv = Supervisor()
    sv.state = State.FAILSAFE
    assert sv.handle(1.0, T.CMD_START) == [Action.START_OFFBOARD]
    assert sv.handle(2.0, T.PILOT_TOOK_OVER, "start_offboard: switched to posctl") == []
    assert sv.hands_off and sv.state is State.FAILSAFE
    assert sv.handle(3.0, T.SHUTDOWN) == [Action.STOP_COMMANDING, Action.EXIT]
    assert sv.handle(4.0, T.AIRBORNE) == []  # no START_OFFBOARD of its own either
