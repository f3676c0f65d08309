"""The supervisor's pilot rules under planted bugs (docs/testing.md): GIVEN a state, WHEN a trigger, THEN the rule.

The takeover-then-land path, decided here (docs/testing.md, "Decided behaviour"): after the pilot takes over, the
takeover stands until a `start` is given in the air. A `start` from the ground after such a flight arms and takes
off, then holds at the takeoff altitude; tracking (OFFBOARD) begins only on the next `start`. The pilot who took
the vehicle away sees it hover before the companion commands it again.
"""

from __future__ import annotations

from test_supervisor import flying as tracking

from companion.supervisor import Action, State, Trigger

T = Trigger


def test_start_while_landing_is_refused() -> None:
    """GIVEN a vehicle landing on a `land` command
    WHEN `start` arrives before it is down
    THEN nothing happens: no arming, no offboard, still landing (a new flight starts from the ground)."""
    sv = tracking()
    assert sv.handle(5, T.CMD_LAND) == [Action.LAND]
    assert sv.handle(6, T.CMD_START) == []
    assert sv.state is State.LANDING


def test_a_start_from_the_ground_after_a_takeover_takes_off_and_holds() -> None:
    """GIVEN the pilot took over in flight and then landed the vehicle
    WHEN `start` is sent on the ground
    THEN the vehicle arms and takes off, but hovers in HOLDING: the companion does not take OFFBOARD back
    AND only a second `start`, in the air, starts tracking."""
    sv = tracking(auto_start=True)
    assert sv.handle(5, T.PILOT_TOOK_OVER, "mode POSCTL") == [Action.STOP_COMMANDING]
    assert sv.handle(6, T.LANDED) == [] and sv.state is State.LANDED
    assert sv.handle(7, T.CMD_START) == [Action.ARM]
    assert sv.handle(8, T.ARMED) == [Action.TAKEOFF]
    assert sv.handle(9, T.AIRBORNE) == []
    assert sv.state is State.HOLDING
    assert sv.handle(10, T.CMD_START) == [Action.START_OFFBOARD]
    sv.handle(11, T.OFFBOARD_STARTED)
    assert sv.state is State.TRACKING


def test_the_start_in_the_air_clears_the_takeover_for_the_next_flight() -> None:
    """GIVEN a takeover that was ended by a `start` in the air, then a normal landing
    WHEN `start` is sent on the ground
    THEN the new flight takes off and tracks at once, like any flight without a takeover."""
    sv = tracking()
    sv.handle(5, T.PILOT_TOOK_OVER)
    assert sv.handle(6, T.CMD_START) == [Action.START_OFFBOARD]
    sv.handle(7, T.OFFBOARD_STARTED)
    sv.handle(8, T.CMD_LAND)
    sv.handle(9, T.LANDED)
    assert sv.handle(10, T.CMD_START) == [Action.ARM]
    sv.handle(11, T.ARMED)
    assert sv.handle(12, T.AIRBORNE) == [Action.START_OFFBOARD]
