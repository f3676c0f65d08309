"""The safety filter: untrusted input holds with a reason, speed limits, a geofence that the lagged vehicle never
leaves, and clamping of recovery poses."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from companion.core.params import Geofence, SafetyParams
from companion.core.safety import SafetyFilter, SafetyReason
from companion.core.types import PursuerState

PARAMS = SafetyParams()  # fence N [-2.5, 2.5], E [-2.4, 2.4], altitude [0.3, 2.7]; 3 / 1.5 up / 1.0 down m/s
CENTRE = np.array([0.0, 0.0, -1.5])
NO_BLACKOUT = replace(PARAMS, blackout_s=0.0, blackout_overrun_m=10.0)  # the braking curve alone


def state(
    p: Sequence[float] | np.ndarray = CENTRE, v: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0), t: float = 10.0
) -> PursuerState:
    return PursuerState(t, np.asarray(p, dtype=float), np.asarray(v, dtype=float), 0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("cmd", "pursuer", "reason"),
    [
        ([math.nan, 0.0, 0.0], state(), SafetyReason.NAN_COMMAND),
        ([0.0, math.inf, 0.0], state(), SafetyReason.NAN_COMMAND),
        ([0.5, 0.0, 0.0], None, SafetyReason.NO_PURSUER_STATE),
        ([0.5, 0.0, 0.0], state(t=9.7), SafetyReason.STALE_PURSUER_STATE),
        ([0.5, 0.0, 0.0], state(p=[math.nan, 0.0, -1.5]), SafetyReason.NAN_PURSUER_STATE),
        ([0.5, 0.0, 0.0], state(v=[0.0, -math.inf, 0.0]), SafetyReason.NAN_PURSUER_STATE),
        ([0.5, 0.0, 0.0], state(t=math.nan), SafetyReason.NAN_PURSUER_STATE),
    ],
)
def test_untrusted_input_holds_with_its_reason(cmd: list[float], pursuer: PursuerState | None, reason) -> None:
    out = SafetyFilter(PARAMS).apply(10.0, np.array(cmd), pursuer)
    np.testing.assert_array_equal(out.v_ned_m_s, 0.0)
    assert out.reasons == {reason}
    assert out.hold


def test_a_sane_command_passes_unchanged() -> None:
    cmd = np.array([0.4, -0.3, 0.2])
    out = SafetyFilter(PARAMS).apply(10.05, cmd, state())
    np.testing.assert_array_equal(out.v_ned_m_s, cmd)
    assert out.reasons == frozenset() and not out.hold


def test_speed_limits_keep_direction_and_respect_ned_signs() -> None:
    # negligible lag and no blackout budget: the limits alone, far from walls
    sf = SafetyFilter(NO_BLACKOUT, response_lag_s=0.01)
    out = sf.apply(10.0, np.array([3.0, 4.0, 0.0]), state(p=[0.0, 0.0, -1.5]))
    np.testing.assert_allclose(out.v_ned_m_s, [1.8, 2.4, 0.0])
    assert out.reasons == {SafetyReason.SPEED_LIMIT_H}
    up = sf.apply(10.0, np.array([0.0, 0.0, -5.0]), state())  # negative down = climbing
    assert up.v_ned_m_s[2] == pytest.approx(-PARAMS.v_max_up_m_s)
    down = sf.apply(10.0, np.array([0.0, 0.0, 5.0]), state())
    assert down.v_ned_m_s[2] == pytest.approx(PARAMS.v_max_down_m_s)
    assert up.reasons == down.reasons == {SafetyReason.SPEED_LIMIT_V}


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_speed_towards_a_wall_is_limited_and_away_is_not(axis: int, sign: float) -> None:
    sf = SafetyFilter(PARAMS)
    lo = np.array(PARAMS.geofence.lo_ned_m)
    hi = np.array(PARAMS.geofence.hi_ned_m)
    p = CENTRE.copy()
    p[axis] = (hi[axis] - 0.4) if sign > 0 else (lo[axis] + 0.4)
    toward = np.zeros(3)
    toward[axis] = sign * 1.0
    out = sf.apply(10.0, toward, state(p=p))
    assert out.v_ned_m_s[axis] * sign == pytest.approx(sf.v_allow_m_s(0.4))
    assert 0 < sf.v_allow_m_s(0.4) < 1.0
    assert SafetyReason.GEOFENCE_BRAKE in out.reasons
    away = sf.apply(10.0, -0.9 * toward, state(p=p))
    np.testing.assert_allclose(away.v_ned_m_s, -0.9 * toward)
    assert away.reasons == frozenset()


def test_outside_the_fence_only_a_slow_return_is_allowed() -> None:
    sf = SafetyFilter(PARAMS, return_speed_m_s=0.3)
    p = np.array([2.7, 0.0, -1.5])  # 0.2 m beyond north_max
    out = sf.apply(10.0, np.array([1.0, 0.5, 0.0]), state(p=p))
    assert out.v_ned_m_s[0] == 0.0  # no further out
    assert out.v_ned_m_s[1] == pytest.approx(0.5)  # the other axes are inside: free
    assert SafetyReason.OUTSIDE_GEOFENCE in out.reasons
    back = sf.apply(10.0, np.array([-2.0, 0.0, 0.0]), state(p=p))
    assert back.v_ned_m_s[0] == pytest.approx(-0.3)
    below = sf.apply(10.0, np.array([0.0, 0.0, 1.0]), state(p=[0.0, 0.0, -0.1]))  # altitude 0.1 < 0.3
    assert below.v_ned_m_s[2] == 0.0
    climb = sf.apply(10.0, np.array([0.0, 0.0, -1.0]), state(p=[0.0, 0.0, -0.1]))
    assert climb.v_ned_m_s[2] == pytest.approx(-0.3)


def test_position_is_extrapolated_over_the_telemetry_age() -> None:
    """Telemetry 0.15 s old while flying 0.5 m/s east: the vehicle is 0.075 m closer to the wall than reported."""
    sf = SafetyFilter(PARAMS)
    p = np.array([0.0, 1.4, -1.5])
    v = np.array([0.0, 0.5, 0.0])
    fresh = sf.apply(10.0, np.array([0.0, 2.0, 0.0]), state(p=p, v=v, t=10.0))
    old = sf.apply(10.15, np.array([0.0, 2.0, 0.0]), state(p=p, v=v, t=10.0))
    assert fresh.v_ned_m_s[1] == pytest.approx(sf.v_allow_m_s(1.0))
    assert old.v_ned_m_s[1] == pytest.approx(sf.v_allow_m_s(0.925))


def test_a_vehicle_faster_than_the_braking_curve_is_commanded_below_it() -> None:
    sf = SafetyFilter(PARAMS, excess_gain=2.0)
    p = np.array([0.0, 1.4, -1.5])  # 1.0 m from the east wall
    allow = sf.v_allow_m_s(1.0)
    v = np.array([0.0, allow + 0.3, 0.0])
    out = sf.apply(10.0, np.array([0.0, 2.0, 0.0]), state(p=p, v=v))
    assert out.v_ned_m_s[1] == pytest.approx(allow - 2.0 * 0.3)
    # Moving away from that wall, or slower than the curve, changes nothing.
    assert sf.apply(10.0, np.array([0.0, -2.0, 0.0]), state(p=p, v=-v)).v_ned_m_s[1] == pytest.approx(-2.0)


def test_clamp_point_keeps_recovery_poses_inside_the_shrunk_fence() -> None:
    sf = SafetyFilter(PARAMS)
    np.testing.assert_allclose(sf.clamp_point(np.array([-9.0, 9.0, 0.0]), margin_m=0.5), [-2.0, 1.9, -0.8])
    np.testing.assert_allclose(sf.clamp_point(np.array([0.1, -0.2, -1.0])), [0.1, -0.2, -1.0])
    narrow = SafetyFilter(SafetyParams(geofence=Geofence(-0.2, 0.2, -2.0, 2.0, 0.5, 2.5)))
    assert narrow.clamp_point(np.array([5.0, 0.0, -1.0]), margin_m=0.5)[0] == pytest.approx(0.0)


def test_invalid_filter_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="response lag"):
        SafetyFilter(PARAMS, response_lag_s=0.0)
    with pytest.raises(ValueError, match="wall margin"):
        SafetyFilter(PARAMS, wall_margin_m=math.nan)


# -- the closed loop ---------------------------------------------------------------------------------------------

TAU_S = 0.3  # vehicle velocity time constant
A_MAX = 3.0  # vehicle acceleration limit, m/s^2 (norm)
DT_S = 0.005  # vehicle integration step
CONTROL_DT_S = 0.02  # the filter runs at the 50 Hz control rate, the command held in between
LO = np.array(PARAMS.geofence.lo_ned_m)
HI = np.array(PARAMS.geofence.hi_ned_m)
V_FULL = np.array([3.0, 3.0, 1.5])

axis_cmd = st.sampled_from([-1.0, -0.5, 0.0, 0.5, 1.0, 2.0, -2.0])
unit = st.floats(0.0, 1.0)


def fly(
    sf: SafetyFilter,
    p0: np.ndarray,
    cmds: list[np.ndarray],
    seconds_each: float,
    blackout_at_s: float = math.inf,
    blackout_s: float = 1.0,
) -> float:
    """Closed loop v' = (v_cmd - v) / tau with |a| <= A_MAX; returns the smallest distance to any wall (< 0: out).
    From blackout_at_s the companion is gone: its last setpoint is flown for blackout_s (PX4's COM_OF_LOSS_T),
    then the autopilot's failsafe brakes (a zero-velocity setpoint)."""
    p = p0.copy()
    v = np.zeros(3)
    worst = math.inf
    steps_per_cmd = round(seconds_each / DT_S)
    every = round(CONTROL_DT_S / DT_S)
    v_set = np.zeros(3)
    k = 0
    for cmd in cmds:
        for _ in range(steps_per_cmd):
            t = k * DT_S
            if t >= blackout_at_s + blackout_s:
                v_set = np.zeros(3)
            elif k % every == 0 and t < blackout_at_s:
                v_set = sf.apply(t, cmd, state(p=p.copy(), v=v.copy(), t=t)).v_ned_m_s
            a = (v_set - v) / TAU_S
            na = float(np.linalg.norm(a))
            if na > A_MAX:
                a *= A_MAX / na
            v = v + a * DT_S
            p = p + v * DT_S
            worst = min(worst, float(np.min(p - LO)), float(np.min(HI - p)))
            k += 1
    return worst


@settings(max_examples=30, deadline=None)
@given(
    st.tuples(unit, unit, unit),
    st.lists(st.tuples(axis_cmd, axis_cmd, axis_cmd), min_size=1, max_size=3),
)
@example(start=(0.75, 0.0, 0.0), cmds=[(-1.0, 1.0, -1.0), (-1.0, -1.0, -1.0)])  # found by hypothesis: reversal
@example(start=(0.25, 0.25, 0.5), cmds=[(-2.0, 2.0, 0.0), (2.0, -2.0, 2.0), (-2.0, -1.0, 2.0)])
def test_closed_loop_never_leaves_the_fence(start: tuple[float, float, float], cmds: list[tuple[float, ...]]) -> None:
    """GIVEN a first-order-lag vehicle starting at rest anywhere in the fence, commanded at (or beyond) full speed
    towards and along the walls, THEN it never leaves the fence."""
    sf = SafetyFilter(PARAMS)
    p0 = np.clip(LO + np.array(start) * (HI - LO), LO + 1e-3, HI - 1e-3)  # start inside, walls included
    worst = fly(sf, p0, [np.array(c) * V_FULL for c in cmds], seconds_each=2.0)
    assert worst >= 0.0


def test_closed_loop_corner_dive_at_full_speed() -> None:
    """The worst case by hand: from one corner diagonally into the opposite one at full speed on every axis."""
    sf = SafetyFilter(PARAMS)
    worst = fly(sf, LO + 0.01, [V_FULL.copy()], seconds_each=8.0)
    assert 0.0 <= worst < 0.1  # it gets close (the filter is not timid) but stays in


def test_a_lag_ignorant_fence_would_fail_the_same_loop() -> None:
    """The closed-loop test can fail: a filter told the vehicle responds instantly brakes too late."""
    sf = SafetyFilter(PARAMS, response_lag_s=0.02, brake_accel_m_s2=30.0, wall_margin_m=0.0)
    worst = fly(sf, LO + 0.01, [V_FULL.copy()], seconds_each=8.0)
    assert worst < 0.0


def test_braking_curve_alone_fails_when_another_axis_takes_the_acceleration() -> None:
    """Why the excess term exists: reversing east and vertically at full speed while backing north towards the wall
    starves the north brake of the shared (norm-limited) acceleration; without the excess term the vehicle leaves."""
    start = np.clip(LO + np.array([0.25, 0.25, 0.5]) * (HI - LO), LO + 1e-3, HI - 1e-3)
    cmds = [np.array(c) * V_FULL for c in ((-2.0, 2.0, 0.0), (2.0, -2.0, 2.0), (-2.0, -1.0, 2.0))]
    # (the blackout budget slows the approach enough to hide it: the curve is tested alone)
    assert fly(SafetyFilter(NO_BLACKOUT, excess_gain=0.0), start, cmds, seconds_each=2.0) < -0.05
    assert fly(SafetyFilter(NO_BLACKOUT), start, cmds, seconds_each=2.0) >= 0.0


def test_conflicting_corrections_never_command_towards_a_wall_beyond_its_curve() -> None:
    """GIVEN a vehicle at the top wall (no speed allowed upwards) descending faster than the floor's braking curve
    WHEN a climb is commanded (the floor asks for a climb to brake, the ceiling allows none)
    THEN the vertical command is zero, not the midway climb into the ceiling."""
    top = -PARAMS.geofence.alt_max_m
    out = SafetyFilter(PARAMS).apply(10.0, np.array([0.0, 0.0, -0.5]), state(p=[0.0, 0.0, top], v=[0.0, 0.0, 3.0]))
    assert out.v_ned_m_s[2] == 0.0
    assert SafetyReason.GEOFENCE_BRAKE in out.reasons


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(unit, unit, unit),
    st.tuples(axis_cmd, axis_cmd, axis_cmd),
    st.floats(0.0, 3.0),
)
@example(start=(0.5, 1.0, 0.5), cmd=(0.0, -2.0, 0.0), blackout_at=0.9)  # the soak's: full speed across the room
def test_a_blackout_at_any_moment_ends_within_the_overrun(
    start: tuple[float, float, float], cmd: tuple[float, float, float], blackout_at: float
) -> None:
    """Found by the soak: SIGSTOP or kill -9 of the service while it flew 2.6 m/s towards a wall 3 m away; PX4 flew
    that setpoint on for COM_OF_LOSS_T and then braked, 12-32 mm past its own geofence, 0.3 m outside the
    companion's. GIVEN the vehicle commanded at full speed anywhere in the fence, WHEN the companion stops at any
    moment (its last setpoint flown for blackout_s, then the failsafe's brake), THEN it ends at most
    blackout_overrun_m past the companion's fence."""
    sf = SafetyFilter(PARAMS)
    p0 = np.clip(LO + np.array(start) * (HI - LO), LO + 1e-3, HI - 1e-3)
    worst = fly(sf, p0, [np.array(cmd) * V_FULL], seconds_each=3.0 + PARAMS.blackout_s + 2.0, blackout_at_s=blackout_at)
    assert worst >= -PARAMS.blackout_overrun_m


def test_without_the_blackout_term_the_same_blackout_goes_past_the_overrun() -> None:
    """The blackout test can fail: the braking curve alone lets the vehicle reach 2.4 m/s crossing the room, and a
    second of that carries it well past the overrun."""
    p0 = np.array([0.0, HI[1] - 1e-3, -1.5])
    cmds = [np.array([0.0, -2.0, 0.0]) * V_FULL]
    blind = SafetyFilter(NO_BLACKOUT)
    assert fly(blind, p0, cmds, seconds_each=6.0, blackout_at_s=0.9) < -PARAMS.blackout_overrun_m
    assert fly(SafetyFilter(PARAMS), p0, cmds, seconds_each=6.0, blackout_at_s=0.9) >= -PARAMS.blackout_overrun_m


def _within_limits(v: np.ndarray, prm: SafetyParams) -> bool:
    tol = 1e-9
    return (
        math.hypot(v[0], v[1]) <= prm.v_max_h_m_s + tol and -prm.v_max_up_m_s - tol <= v[2] <= prm.v_max_down_m_s + tol
    )


def test_a_corner_at_speed_is_braked_within_the_speed_limits() -> None:
    """GIVEN a vehicle 0.4 m from the north-east top corner flying into it at 3 m/s and climbing at 1.5 m/s
    WHEN it keeps commanding that
    THEN every axis is told to reverse (each wall's brake), yet the setpoint keeps the speed limits: before, the two
    horizontal reversals added up to 3.47 m/s and the ceiling's asked for a 1.34 m/s descent (limit 1.0)."""
    g = PARAMS.geofence
    p = [g.hi_ned_m[0] - 0.4, g.hi_ned_m[1] - 0.4, -(g.alt_max_m - 0.4)]
    v = [2.1, 2.1, -1.5]
    out = SafetyFilter(PARAMS).apply(10.0, np.array(v), state(p=p, v=v))
    assert out.v_ned_m_s[0] < -1.5 and out.v_ned_m_s[1] < -1.5 and out.v_ned_m_s[2] > 0.5  # braking on every axis
    assert math.hypot(out.v_ned_m_s[0], out.v_ned_m_s[1]) == pytest.approx(PARAMS.v_max_h_m_s)
    assert out.v_ned_m_s[2] == pytest.approx(PARAMS.v_max_down_m_s)
    assert {SafetyReason.GEOFENCE_BRAKE, SafetyReason.SPEED_LIMIT_H, SafetyReason.SPEED_LIMIT_V} <= out.reasons


def test_the_axis_braking_for_a_wall_keeps_its_share_of_the_speed_limit() -> None:
    """GIVEN a corridor 40 m long (east) and 5 m wide (north), a vehicle 0.4 m from its north wall flying into it
    at 2.1 m/s
    WHEN the tracker asks for 2 m/s north and 3 m/s east (east nowhere near a wall)
    THEN north keeps the whole reversal the wall asks for, and east gets only what is left of the 3 m/s."""
    corridor = replace(PARAMS, geofence=Geofence(-2.5, 2.5, -20.0, 20.0, 0.3, 2.7))
    p, v = [2.5 - 0.4, 0.0, -1.5], [2.1, 0.0, 0.0]
    sf = SafetyFilter(corridor)
    out = sf.apply(10.0, np.array([2.0, 3.0, 0.0]), state(p=p, v=v))
    north = sf.apply(10.0, np.array([2.0, 0.0, 0.0]), state(p=p, v=v)).v_ned_m_s[0]  # the wall's reversal alone
    assert north < -2.0
    assert out.v_ned_m_s[0] == pytest.approx(north)
    assert out.v_ned_m_s[1] == pytest.approx(math.sqrt(corridor.v_max_h_m_s**2 - north**2))
    assert SafetyReason.SPEED_LIMIT_H in out.reasons


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(unit, unit, unit),
    st.tuples(*[st.floats(-4.5, 4.5)] * 3),
    st.tuples(*[st.floats(-6.0, 6.0)] * 3),
    st.floats(0.0, 0.2),
)
def test_no_setpoint_leaves_the_speed_limits(
    start: tuple[float, float, float],
    v: tuple[float, float, float],
    cmd: tuple[float, float, float],
    age_s: float,
) -> None:
    """GIVEN any position in the fence (or up to 0.3 m outside it), any velocity up to 4.5 m/s per axis (a vehicle the
    wind or a lag carried past the limits), any command and any telemetry age within the stale limit, THEN the filter's
    output keeps the horizontal and vertical speed limits, and so does any shaped setpoint held by `bound`."""
    lo, hi = np.array(PARAMS.geofence.lo_ned_m) - 0.3, np.array(PARAMS.geofence.hi_ned_m) + 0.3
    p = lo + np.array(start) * (hi - lo)
    out = SafetyFilter(PARAMS).apply(10.0 + age_s, np.array(cmd), state(p=p, v=v, t=10.0))
    assert _within_limits(out.v_ned_m_s, PARAMS)
    shaped = np.array(cmd) * 1.3  # a shaper that overshoots
    held = out.bound(shaped)
    assert _within_limits(shaped if held is None else held, PARAMS)
