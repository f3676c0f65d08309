"""Every supervisor path, step by step: GIVEN a state, WHEN a trigger (with a detail), THEN exactly these actions,
this state, and this one transition recorded in the history (time, source, destination, trigger, detail) or none.
The history is the supervisor's record of what happened and why; planted bugs in it survived the older tests."""

from __future__ import annotations

import pytest

from companion.supervisor import Action, State, Supervisor, Transition, Trigger

A, S, T = Action, State, Trigger
# the last item: the (trigger, detail) of the one transition recorded, None for none, ... for two (auto_takeoff)
Step = tuple[Trigger, str, list[Action], State, object]


def run(sv: Supervisor, steps: list[Step]) -> None:
    for t, (trig, detail, actions, state, transition) in enumerate(steps):
        src, n = sv.state, len(sv.history)
        assert sv.handle(float(t), trig, detail) == actions, (t, trig)
        assert sv.state is state, (t, trig)
        if transition is ...:
            assert [tr.dst for tr in sv.history[n:]] == [S.READY, S.ARMING], (t, trig)
        elif transition is None:
            assert len(sv.history) == n, (t, trig)
        else:
            assert sv.history[n:] == [Transition(float(t), src, state, *transition)], (t, trig)  # type: ignore[misc]


def test_a_flight_through_every_tracking_exit() -> None:
    run(
        Supervisor(),
        [
            (T.AUTOPILOT_CONNECTED, "", [], S.READY, (T.AUTOPILOT_CONNECTED, "")),
            (T.CMD_START, "c1", [A.ARM], S.ARMING, (T.CMD_START, "c1")),
            (T.ARMED, "armed", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "armed")),
            (T.AIRBORNE, "", [A.START_OFFBOARD], S.TAKING_OFF, None),
            (T.OFFBOARD_STARTED, "ob", [], S.TRACKING, (T.OFFBOARD_STARTED, "ob")),
            (T.CMD_HOLD, "c2", [A.HOLD], S.HOLDING, (T.CMD_HOLD, "c2")),
            (T.CMD_START, "c3", [A.START_OFFBOARD], S.HOLDING, None),
            (T.OFFBOARD_STARTED, "", [], S.TRACKING, (T.OFFBOARD_STARTED, "")),
            (T.GEOFENCE, "out", [A.HOLD], S.HOLDING, (T.GEOFENCE, "out")),
            (T.CMD_START, "", [A.START_OFFBOARD], S.HOLDING, None),
            (T.OFFBOARD_STARTED, "", [], S.TRACKING, (T.OFFBOARD_STARTED, "")),
            (T.TARGET_LOST_TOO_LONG, "gone", [A.HOLD], S.HOLDING, (T.TARGET_LOST_TOO_LONG, "gone")),
            (T.CMD_START, "", [A.START_OFFBOARD], S.HOLDING, None),
            (T.OFFBOARD_STARTED, "", [], S.TRACKING, (T.OFFBOARD_STARTED, "")),
            (T.CMD_STOP, "c4", [A.HOLD], S.HOLDING, (T.CMD_STOP, "c4")),
            (T.CMD_START, "", [A.START_OFFBOARD], S.HOLDING, None),
            (T.OFFBOARD_STARTED, "", [], S.TRACKING, (T.OFFBOARD_STARTED, "")),
            (T.ERROR, "boom", [A.HOLD], S.FAILSAFE, (T.ERROR, "boom")),
            (T.ERROR, "again", [], S.FAILSAFE, None),
            (T.CMD_START, "", [A.START_OFFBOARD], S.FAILSAFE, None),
            (T.OFFBOARD_STARTED, "", [], S.TRACKING, (T.OFFBOARD_STARTED, "")),
            (T.AUTOPILOT_LOST, "", [A.STOP_COMMANDING], S.FAILSAFE, (T.AUTOPILOT_LOST, "autopilot link lost")),
            (T.AUTOPILOT_LOST, "", [A.STOP_COMMANDING], S.FAILSAFE, None),
            (T.LOW_HEALTH, "battery", [A.LAND], S.LANDING, (T.LOW_HEALTH, "battery")),
            (T.LOW_HEALTH, "battery", [], S.LANDING, None),
            (T.CMD_LAND, "", [], S.LANDING, None),
            (T.CMD_START, "", [], S.LANDING, None),
            (T.LANDED, "down", [], S.LANDED, (T.LANDED, "down")),
            (T.LOW_HEALTH, "", [], S.LANDED, None),
            (T.CMD_LAND, "", [], S.LANDED, None),
            (T.SHUTDOWN, "", [A.STOP_COMMANDING, A.EXIT], S.LANDED, None),
        ],
    )


def test_the_link_lost_in_tracking_keeps_a_given_detail() -> None:
    sv = Supervisor(auto_takeoff=True, auto_start=True)
    run(
        sv,
        [
            (T.AUTOPILOT_CONNECTED, "", [A.ARM], S.ARMING, ...),
            (T.ARMED, "", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "")),
            (T.AIRBORNE, "", [A.START_OFFBOARD], S.TAKING_OFF, None),
            (T.OFFBOARD_STARTED, "", [], S.TRACKING, (T.OFFBOARD_STARTED, "")),
            (T.AUTOPILOT_LOST, "heartbeat", [A.STOP_COMMANDING], S.FAILSAFE, (T.AUTOPILOT_LOST, "heartbeat")),
        ],
    )
    # auto_takeoff records both steps of the connection: ready, then arming as if `start` had been sent
    assert sv.history[:2] == [
        Transition(0.0, S.WAITING_FOR_AUTOPILOT, S.READY, T.AUTOPILOT_CONNECTED, ""),
        Transition(0.0, S.READY, S.ARMING, T.CMD_START, "auto_takeoff"),
    ]


def test_refusals_and_errors_on_the_way_up() -> None:
    run(
        Supervisor(auto_takeoff=True),
        [
            (T.CMD_START, "", [], S.WAITING_FOR_AUTOPILOT, None),
            (T.ARMED, "", [], S.WAITING_FOR_AUTOPILOT, None),
            (T.AUTOPILOT_LOST, "", [A.STOP_COMMANDING], S.WAITING_FOR_AUTOPILOT, None),
            (T.AUTOPILOT_CONNECTED, "", [A.ARM], S.ARMING, ...),
            (T.AIRBORNE, "", [], S.ARMING, None),
            (T.OFFBOARD_STARTED, "", [], S.ARMING, None),
            (T.CMD_LAND, "", [], S.ARMING, None),
            (T.LOW_HEALTH, "", [], S.ARMING, None),
            (T.ERROR, "refused", [], S.READY, (T.ERROR, "refused")),
            (T.ARMED, "", [], S.READY, None),
            (T.LANDED, "", [], S.READY, None),
            (T.CMD_START, "c", [A.ARM], S.ARMING, (T.CMD_START, "c")),
            (T.CMD_START, "c", [], S.ARMING, None),
            (T.ARMED, "", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "")),
            (T.ARMED, "", [], S.TAKING_OFF, None),
            (T.CMD_START, "", [], S.TAKING_OFF, None),
            (T.CMD_HOLD, "", [], S.TAKING_OFF, None),
            (T.ERROR, "takeoff", [A.HOLD], S.FAILSAFE, (T.ERROR, "takeoff")),
            (T.AIRBORNE, "", [], S.FAILSAFE, None),
            (T.PILOT_TOOK_OVER, "", [], S.FAILSAFE, None),
            # the pilot has it now: a stop leaves it to them (no Hold)
            (T.SHUTDOWN, "sigterm", [A.STOP_COMMANDING, A.EXIT], S.FAILSAFE, None),
        ],
    )


def test_a_takeoff_without_start_then_landing_from_each_flying_state() -> None:
    run(
        Supervisor(auto_takeoff=True),
        [
            (T.AUTOPILOT_CONNECTED, "", [A.ARM], S.ARMING, ...),
            (T.ARMED, "", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "")),
            (T.AIRBORNE, "x", [], S.HOLDING, (T.AIRBORNE, "airborne, waiting for start")),
            (T.CMD_HOLD, "", [], S.HOLDING, None),
            (T.GEOFENCE, "", [], S.HOLDING, None),
            (T.CMD_LAND, "l", [A.LAND], S.LANDING, (T.CMD_LAND, "l")),
            (T.SHUTDOWN, "", [A.EXIT], S.LANDING, None),
        ],
    )


def test_takeoff_landing_and_takeover_transitions() -> None:
    run(
        Supervisor(auto_takeoff=True),
        [
            (T.AUTOPILOT_CONNECTED, "", [A.ARM], S.ARMING, ...),
            (T.ARMED, "", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "")),
            (T.LANDED, "abort", [], S.LANDED, (T.LANDED, "abort")),
            (T.CMD_START, "", [A.ARM], S.ARMING, (T.CMD_START, "")),
            (T.ARMED, "", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "")),
            (T.PILOT_TOOK_OVER, "", [A.STOP_COMMANDING], S.FAILSAFE, (T.PILOT_TOOK_OVER, "pilot took over")),
            (T.LANDED, "", [], S.LANDED, (T.LANDED, "")),
            (T.CMD_START, "", [A.ARM], S.ARMING, (T.CMD_START, "")),
            (T.ARMED, "", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "")),
            (T.CMD_LAND, "", [A.LAND], S.LANDING, (T.CMD_LAND, "")),
        ],
    )


def test_a_restart_in_the_air_records_why_it_holds() -> None:
    run(
        Supervisor(),
        [
            (
                T.AUTOPILOT_CONNECTED_IN_AIR,
                "",
                [],
                S.HOLDING,
                (T.AUTOPILOT_CONNECTED_IN_AIR, "vehicle already in the air"),
            ),
            (T.PILOT_TOOK_OVER, "mode POSCTL", [A.STOP_COMMANDING], S.FAILSAFE, (T.PILOT_TOOK_OVER, "mode POSCTL")),
            (T.LOW_HEALTH, "", [A.LAND], S.LANDING, (T.LOW_HEALTH, "")),
            (T.LANDED, "", [], S.LANDED, (T.LANDED, "")),
        ],
    )
    run(
        Supervisor(),
        [(T.AUTOPILOT_CONNECTED_IN_AIR, "restart", [], S.HOLDING, (T.AUTOPILOT_CONNECTED_IN_AIR, "restart"))],
    )


@pytest.mark.parametrize("on_stop", ["hold", "land"])
@pytest.mark.parametrize("src", [S.TRACKING, S.HOLDING, S.TAKING_OFF, S.FAILSAFE])
def test_shutdown_from_each_flying_state(on_stop: str, src: State) -> None:
    sv = Supervisor(on_stop=on_stop)
    sv.state = src
    dst, first = (S.LANDING, A.LAND) if on_stop == "land" else (S.HOLDING, A.HOLD)
    assert sv.handle(1.0, T.SHUTDOWN, "sigint") == [first, A.EXIT]
    assert sv.state is dst
    assert sv.history == ([] if src is dst else [Transition(1.0, src, dst, T.SHUTDOWN, "sigint")])


@pytest.mark.parametrize("src", [S.WAITING_FOR_AUTOPILOT, S.READY, S.ARMING, S.LANDED])
def test_shutdown_on_the_ground_only_exits(src: State) -> None:
    sv = Supervisor(on_stop="land")
    sv.state = src
    assert sv.handle(1.0, T.SHUTDOWN) == [A.STOP_COMMANDING, A.EXIT]
    assert sv.state is src and sv.history == []


@pytest.mark.parametrize(
    ("trig", "kw"),
    [
        (T.CMD_STOP, {"on_stop": "land"}),
        (T.TARGET_LOST_TOO_LONG, {"lost_action": "land"}),
    ],
)
def test_the_configured_land_actions(trig: Trigger, kw: dict[str, str]) -> None:
    sv = Supervisor(**kw)  # type: ignore[arg-type]
    sv.state = S.TRACKING
    assert sv.handle(2.0, trig, "d") == [A.LAND]
    assert sv.history == [Transition(2.0, S.TRACKING, S.LANDING, trig, "d")]
    # a GEOFENCE or a hold command always holds, whatever is configured
    for other in (T.GEOFENCE, T.CMD_HOLD):
        sv = Supervisor(on_stop="land", lost_action="land")
        sv.state = S.TRACKING
        assert sv.handle(2.0, other) == [A.HOLD] and sv.state is S.HOLDING


@pytest.mark.parametrize(("trig", "flying"), [(T.LOW_HEALTH, True), (T.CMD_LAND, True)])
@pytest.mark.parametrize("src", [S.TRACKING, S.HOLDING, S.TAKING_OFF, S.FAILSAFE])
def test_land_and_low_health_land_from_each_flying_state(trig: Trigger, flying: bool, src: State) -> None:
    sv = Supervisor()
    sv.state = src
    assert sv.flying is flying
    assert sv.handle(3.0, trig, "why") == [A.LAND]
    assert sv.history == [Transition(3.0, src, S.LANDING, trig, "why")]


@pytest.mark.parametrize("state", list(State))
def test_flying_means_in_the_air(state: State) -> None:
    sv = Supervisor()
    sv.state = state
    in_air = {S.TAKING_OFF, S.TRACKING, S.HOLDING, S.LANDING, S.FAILSAFE}
    assert sv.flying is (state in in_air)


@pytest.mark.parametrize("name", ["on_stop", "lost_action"])
def test_a_bad_setting_is_named_with_its_value(name: str) -> None:
    with pytest.raises(ValueError) as err:
        Supervisor(**{name: "loiter"})  # type: ignore[arg-type]
    assert str(err.value) == f"supervisor {name} must be 'hold' or 'land', got 'loiter'"


def test_a_trigger_without_a_detail_records_the_default_reason() -> None:
    """GIVEN triggers handed in without a detail WHEN they change the state THEN the history carries the
    supervisor's own reason where it has one, else an empty detail."""
    sv = Supervisor()
    sv.handle(0.0, T.AUTOPILOT_CONNECTED_IN_AIR)
    sv.handle(1.0, T.PILOT_TOOK_OVER)
    sv.handle(2.0, T.LANDED)
    assert [tr.detail for tr in sv.history] == ["vehicle already in the air", "pilot took over", ""]


def test_the_history_records_the_wait_for_the_autopilot_its_preflight_and_a_low_battery() -> None:
    """GIVEN a supervisor waiting for its autopilot
    WHEN the wait times out with no detail, then the autopilot turns up (or its pre-flight check fails), or the battery
    runs low in flight
    THEN each transition is recorded with its time, trigger and detail: the time-out as "autopilot not ready", the
    return to the wait as "autopilot ready after all" under the trigger that ended it, the pre-flight failure and the
    landing with the detail they were given."""
    sv = Supervisor()
    sv.handle(1.5, T.READY_TIMEOUT)
    assert sv.history == [Transition(1.5, S.WAITING_FOR_AUTOPILOT, S.FAILSAFE, T.READY_TIMEOUT, "autopilot not ready")]
    sv.handle(2.5, T.AUTOPILOT_CONNECTED, "heartbeat")
    assert sv.history[1:] == [
        Transition(2.5, S.FAILSAFE, S.WAITING_FOR_AUTOPILOT, T.AUTOPILOT_CONNECTED, "autopilot ready after all"),
        Transition(2.5, S.WAITING_FOR_AUTOPILOT, S.READY, T.AUTOPILOT_CONNECTED, "heartbeat"),
    ]

    sv = Supervisor()
    sv.handle(1.0, T.READY_TIMEOUT, "no telemetry")
    sv.handle(4.0, T.PREFLIGHT_FAILED, "COM_OBL_RC_ACT = 0")
    assert sv.history == [
        Transition(1.0, S.WAITING_FOR_AUTOPILOT, S.FAILSAFE, T.READY_TIMEOUT, "no telemetry"),
        Transition(4.0, S.FAILSAFE, S.WAITING_FOR_AUTOPILOT, T.PREFLIGHT_FAILED, "autopilot ready after all"),
        Transition(4.0, S.WAITING_FOR_AUTOPILOT, S.PREFLIGHT_FAILED, T.PREFLIGHT_FAILED, "COM_OBL_RC_ACT = 0"),
    ]

    sv = Supervisor(low_battery_fraction=0.95)
    run(
        sv,
        [
            (T.AUTOPILOT_CONNECTED, "", [], S.READY, (T.AUTOPILOT_CONNECTED, "")),
            (T.CMD_START, "c1", [A.ARM], S.ARMING, (T.CMD_START, "c1")),
            (T.ARMED, "", [A.TAKEOFF], S.TAKING_OFF, (T.ARMED, "")),
            (T.AIRBORNE, "", [A.START_OFFBOARD], S.TAKING_OFF, None),
            (T.OFFBOARD_STARTED, "", [], S.TRACKING, (T.OFFBOARD_STARTED, "")),
        ],
    )
    why = sv.low_battery(0.9)
    assert why == "battery 90 % below 95 %"
    assert sv.handle(7.0, T.LOW_BATTERY, why) == [A.LAND]
    assert sv.history[-1] == Transition(7.0, S.TRACKING, S.LANDING, T.LOW_BATTERY, why)
