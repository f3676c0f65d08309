"""Invariants of the flight-critical rules, over random inputs (hypothesis): each is a rule a pilot relies on."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from companion.core.geometry import default_camera
from companion.core.params import Geofence, SafetyParams, TargetModelParams, TrackerParams
from companion.core.safety import SafetyFilter
from companion.core.tracker import Tracker
from companion.core.types import Mode, PursuerState, TargetEstimate
from companion.supervisor import Action, State, Supervisor, Trigger

PARAMS = SafetyParams()
GF = PARAMS.geofence
LO = np.array(GF.lo_ned_m)
HI = np.array(GF.hi_ned_m)
SPEED = st.floats(-20.0, 20.0, allow_nan=False)
VEC = st.tuples(SPEED, SPEED, SPEED)
UNIT = st.floats(0.0, 1.0)
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


def inside(u: tuple[float, float, float]) -> np.ndarray:
    return LO + np.array(u) * (HI - LO)


@settings(deadline=None)
@given(cmd=VEC, u=st.tuples(UNIT, UNIT, UNIT), vp=VEC, age=st.floats(0.0, PARAMS.stale_pursuer_s))
def test_the_filter_never_commands_towards_a_wall_faster_than_its_braking_curve(cmd, u, vp, age) -> None:
    """GIVEN any finite command and a fresh pursuer state, inside the fence where its velocity carries it
    WHEN the filter runs
    THEN on every axis the speed towards each wall is at most v_allow(distance to that wall)."""
    sf = SafetyFilter(PARAMS)
    vp_a = np.array(vp)
    p_now = inside(u)
    pursuer = PursuerState(10.0, p_now - vp_a * age, vp_a, 0.0, 0.0, 0.0)
    out = sf.apply(10.0 + age, np.array(cmd), pursuer)
    assert not out.hold
    v = out.v_ned_m_s
    for i in range(3):
        assert v[i] <= sf.v_allow_m_s(HI[i] - p_now[i]) + 1e-9
        assert -v[i] <= sf.v_allow_m_s(p_now[i] - LO[i]) + 1e-9


@st.composite
def untrusted(draw):
    """A command and pursuer state with at least one non-finite number somewhere, and the time of the call."""
    cmd = list(draw(VEC))
    p = list(inside(draw(st.tuples(UNIT, UNIT, UNIT))))
    v = list(draw(VEC))
    times = [10.0, 10.05]  # pursuer time, time of the call
    where = draw(st.sampled_from(["cmd", "p", "v", "t"]))
    seq = {"cmd": cmd, "p": p, "v": v, "t": times}[where]
    seq[draw(st.integers(0, len(seq) - 1))] = draw(NON_FINITE)
    return np.array(cmd), PursuerState(times[0], np.array(p), np.array(v), 0.0, 0.0, 0.0), times[1]


@settings(deadline=None)
@given(case=untrusted())
def test_any_non_finite_input_gives_hold(case) -> None:
    """GIVEN a NaN or infinity in the command, the pursuer's position, velocity or time, or the time of the call
    WHEN the filter runs
    THEN the output is a hold: zero velocity and a hold reason."""
    cmd, pursuer, t_now = case
    out = SafetyFilter(PARAMS).apply(t_now, cmd, pursuer)
    assert out.hold
    np.testing.assert_array_equal(out.v_ned_m_s, 0.0)


TICK = st.tuples(
    st.booleans(),  # detected in this frame
    st.tuples(st.floats(-2.5, 4.0), st.floats(-2.5, 2.5), st.floats(-2.7, 0.0)),  # target estimate
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-1.0, 1.0)),  # its velocity
    st.floats(1e-4, 0.5),  # its standard deviation
    st.tuples(st.floats(-2.4, 2.4), st.floats(-2.3, 2.3), st.floats(-2.6, -0.4)),  # pursuer
)


@settings(deadline=None)
@given(
    kind=st.sampled_from(["svt", "baseline"]),
    vmax=st.floats(0.1, 2.0),
    v_max=st.floats(0.5, 4.0),
    ticks=st.lists(TICK, min_size=1, max_size=40),
)
def test_the_tracker_never_commands_beyond_the_pursuers_limits(kind, vmax, v_max, ticks) -> None:
    """GIVEN any sequence of detections, estimates and pursuer positions
    WHEN the tracker runs tick by tick (50 ms apart)
    THEN its command is finite; in VISUAL its camera-axis speed is at most vmax; recovering or searching its speed is
    at most the pursuer's speed limit; otherwise it is zero."""
    tr = Tracker(
        TrackerParams(kind=kind, vmax_axis_m_s=vmax, pursuer_v_max_m_s=v_max),
        TargetModelParams(),
        default_camera(),
        Geofence(),
    )
    t_det = -math.inf
    for i, (det, p, v, sig, pp) in enumerate(ticks):
        t = 0.05 * i
        tr.notify_frame(t, det)
        t_det = t if det else t_det
        est = TargetEstimate(t, np.array(p), np.array(v), np.eye(6) * sig**2, t_det)
        pursuer = PursuerState(t, np.array(pp), np.zeros(3), 0.0, 0.0, 0.0)
        out = tr.update(t, pursuer, est if t_det > -math.inf else None)
        cmd = out.v_cmd_ned_m_s
        assert np.all(np.isfinite(cmd))
        if out.mode is Mode.VISUAL:
            assert abs(float(cmd @ tr.axis_ned)) <= vmax + 1e-9
        elif out.mode in (Mode.RECOVERY, Mode.SEARCH):
            assert float(np.linalg.norm(cmd)) <= v_max + 1e-9
        else:
            np.testing.assert_array_equal(cmd, 0.0)


@settings(deadline=None)
@given(
    auto=st.tuples(st.booleans(), st.booleans()),
    trigs=st.lists(st.sampled_from([t for t in Trigger if t is not Trigger.OFFBOARD_STARTED]), max_size=40),
)
def test_after_a_takeover_only_a_start_re_enters_offboard(auto, trigs) -> None:
    """GIVEN any sequence of commands and vehicle events, where the service reports OFFBOARD_STARTED after it
    carried out START_OFFBOARD
    WHEN the pilot takes over at any point
    THEN until a `start` is answered with START_OFFBOARD, no other trigger starts OFFBOARD and the supervisor never
    gets to TRACKING."""
    sv = Supervisor(auto_takeoff=auto[0], auto_start=auto[1])
    taken_over = False
    for i, trig in enumerate(trigs):
        before = sv.state
        actions = sv.handle(float(i), trig)
        if trig is Trigger.PILOT_TOOK_OVER and sv.state is State.FAILSAFE and before is not State.FAILSAFE:
            taken_over = True
        if taken_over:
            assert Action.START_OFFBOARD not in actions or trig is Trigger.CMD_START, (trig, before)
            assert sv.state is not State.TRACKING
        if Action.START_OFFBOARD in actions:
            taken_over = False
            sv.handle(float(i) + 0.5, Trigger.OFFBOARD_STARTED)


@settings(deadline=None)
@given(
    auto=st.tuples(st.booleans(), st.booleans()),
    on_stop=st.sampled_from(["hold", "land"]),
    trigs=st.lists(st.sampled_from(list(Trigger)), max_size=40),
)
@example(  # found by CI: OFFBOARD started again (we fly it), then a stop
    auto=(False, False),
    on_stop="land",
    trigs=[Trigger.AUTOPILOT_CONNECTED_IN_AIR, Trigger.OFFBOARD_STARTED, Trigger.CMD_STOP],
)
def test_hands_off_after_a_takeover_until_the_ground_gives_a_command(auto, on_stop, trigs) -> None:
    """GIVEN any sequence of commands and vehicle events
    WHEN the pilot takes over in flight, or the service starts with the vehicle in the air
    THEN until a `start` or `land` is answered, nothing puts the vehicle in Hold, and only a low battery (or low
    health) lands it: a stop exits and leaves the vehicle's mode to whoever flies it."""
    sv = Supervisor(auto_takeoff=auto[0], auto_start=auto[1], on_stop=on_stop)  # type: ignore[arg-type]
    hands_off = False
    for i, trig in enumerate(trigs):
        before = sv.state
        actions = sv.handle(float(i), trig)
        flying = before in (State.TRACKING, State.TAKING_OFF, State.HOLDING, State.FAILSAFE)
        if (trig is Trigger.PILOT_TOOK_OVER and flying and not sv._not_ready) or (
            trig is Trigger.AUTOPILOT_CONNECTED_IN_AIR and sv.state is State.HOLDING and before is not State.HOLDING
        ):
            hands_off = True
        elif (trig in (Trigger.CMD_START, Trigger.CMD_LAND) and actions) or sv.state is State.TRACKING:
            hands_off = False  # the ground's command, or OFFBOARD started: the companion flies it again
        assert sv.hands_off == hands_off, (trig, before)
        if hands_off:
            assert Action.HOLD not in actions, (trig, before)
            if trig not in (Trigger.LOW_BATTERY, Trigger.LOW_HEALTH):
                assert Action.LAND not in actions, (trig, before)
