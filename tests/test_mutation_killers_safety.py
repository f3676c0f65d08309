"""The safety filter's edges, where planted bugs survived the older tests (docs/testing.md): GIVEN / WHEN / THEN."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.core.params import Geofence, SafetyParams
from companion.core.safety import SafetyFilter, SafetyOutput, SafetyReason
from companion.core.types import PursuerState

PARAMS = SafetyParams()  # fence N [-2.5, 2.5], E [-2.4, 2.4], altitude [0.3, 2.7]; 3 / 1.5 up / 1.0 down m/s
NO_BLACKOUT = dataclasses.replace(PARAMS, blackout_s=0.0, blackout_overrun_m=10.0)  # the braking curve alone


def at(p: tuple[float, float, float], v: tuple[float, float, float] = (0.0, 0.0, 0.0), t: float = 1.0) -> PursuerState:
    return PursuerState(t, np.array(p), np.array(v), 0.0, 0.0, 0.0)


CENTRE = (0.0, 0.0, -1.5)


@pytest.mark.parametrize("cmd", [(1.8, 2.4, 0.0), (0.0, 0.0, -1.5), (0.0, 0.0, 1.0)])
def test_a_command_exactly_at_a_speed_limit_passes_unchanged(cmd: tuple[float, float, float]) -> None:
    """GIVEN a command exactly at the horizontal (3 m/s), climb (1.5) or descent (1.0) limit, far from the walls
    WHEN the filter runs
    THEN it passes unchanged and no limit is reported."""
    out = SafetyFilter(NO_BLACKOUT, response_lag_s=0.01).apply(1.0, np.array(cmd), at(CENTRE))
    np.testing.assert_array_equal(out.v_ned_m_s, cmd)
    assert out.reasons == frozenset()


def test_telemetry_exactly_at_the_stale_age_is_still_used() -> None:
    """GIVEN telemetry exactly stale_pursuer_s old (0.25 s, exact in binary)
    WHEN the filter runs
    THEN it is used (stale means older than that)."""
    sf = SafetyFilter(SafetyParams(stale_pursuer_s=0.25))
    assert not sf.apply(1.25, np.array([0.2, 0.0, 0.0]), at(CENTRE, t=1.0)).hold
    assert sf.apply(1.2501, np.array([0.2, 0.0, 0.0]), at(CENTRE, t=1.0)).hold


@pytest.mark.parametrize("p", [(-2.5, 0.0, -1.5), (2.5, 0.0, -1.5), (0.0, 0.0, -2.7), (0.0, 0.0, -0.3)])
def test_a_vehicle_exactly_on_a_wall_is_inside_and_may_not_move_into_it(p: tuple[float, float, float]) -> None:
    """GIVEN a vehicle exactly on a wall
    WHEN it is commanded into the wall
    THEN it counts as inside (no outside reason), gets zero speed into the wall and a brake reason."""
    axis = 0 if p[0] else 2
    into = np.zeros(3)
    into[axis] = math.copysign(0.5, p[axis]) if axis == 0 else (-0.5 if p[2] < -1.5 else 0.5)
    out = SafetyFilter(PARAMS).apply(1.0, into, at(p))
    assert out.v_ned_m_s[axis] == 0.0
    assert out.reasons == {SafetyReason.GEOFENCE_BRAKE}


@pytest.mark.parametrize("cmd", [-1.0, 0.0, 1.0])
def test_outside_the_negative_wall_only_a_slow_return_is_allowed(cmd: float) -> None:
    """GIVEN a vehicle 0.2 m beyond the south wall (north_min)
    WHEN any north speed is commanded
    THEN the command is clamped to [0, return speed]: never further out, back in slowly; the reason is outside."""
    out = SafetyFilter(PARAMS, return_speed_m_s=0.3).apply(1.0, np.array([cmd, 0.0, 0.0]), at((-2.7, 0.0, -1.5)))
    assert out.v_ned_m_s[0] == pytest.approx(min(max(cmd, 0.0), 0.3))
    assert out.reasons == {SafetyReason.OUTSIDE_GEOFENCE}


def test_outside_a_narrow_fence_the_return_is_towards_the_inside() -> None:
    """GIVEN a fence 0.5 m wide north-south and a vehicle 0.2 m beyond its north wall
    WHEN a speed north is commanded
    THEN it gets none (the wall it is beyond decides, however near the other wall is); south it gets the return."""
    sf = SafetyFilter(SafetyParams(geofence=Geofence(0.0, 0.5, -2.0, 2.0, 0.3, 2.7)), return_speed_m_s=0.3)
    assert sf.apply(1.0, np.array([1.0, 0.0, 0.0]), at((0.7, 0.0, -1.5))).v_ned_m_s[0] == 0.0
    assert sf.apply(1.0, np.array([-1.0, 0.0, 0.0]), at((0.7, 0.0, -1.5))).v_ned_m_s[0] == pytest.approx(-0.3)


def test_the_default_excess_gain_is_two() -> None:
    """GIVEN a vehicle 0.3 m/s faster towards a wall than the braking curve allows, and the default settings
    WHEN it is commanded on
    THEN the command is the curve less twice the excess (the documented default excess_gain 2)."""
    sf = SafetyFilter(PARAMS)
    allow = sf.v_allow_m_s(1.0)
    out = sf.apply(1.0, np.array([0.0, 2.0, 0.0]), at((0.0, 1.4, -1.5), v=(0.0, allow + 0.3, 0.0)))
    assert out.v_ned_m_s[1] == pytest.approx(allow - 0.6)


def test_the_keyword_settings_override_the_params() -> None:
    """GIVEN a filter built with a brake acceleration and a return speed of its own
    WHEN it computes the braking curve and the return
    THEN it uses them, not the SafetyParams defaults: sqrt(2 a d') where that is the smaller term."""
    sf = SafetyFilter(NO_BLACKOUT, brake_accel_m_s2=0.1, return_speed_m_s=0.2)
    assert sf.v_allow_m_s(1.0) == pytest.approx(math.sqrt(2.0 * 0.1 * 0.95))
    # and the blackout's brake too: v (1 s + 0.3 s) + v^2 / (2 a) = d' + 0.25
    v = SafetyFilter(PARAMS, brake_accel_m_s2=0.1).v_allow_m_s(1.0)
    assert v * 1.3 + v * v / 0.2 == pytest.approx(0.95 + 0.25)
    out = sf.apply(1.0, np.array([-1.0, 0.0, 0.0]), at((2.7, 0.0, -1.5)))
    assert out.v_ned_m_s[0] == pytest.approx(-0.2)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"response_lag_s": -1.0}, "safety response lag must be > 0, got -1.0"),
        ({"brake_accel_m_s2": 0.0}, "safety brake acceleration must be > 0, got 0.0"),
        ({"return_speed_m_s": math.inf}, "safety return speed must be > 0, got inf"),
        ({"excess_gain": math.inf}, "safety excess gain must be >= 0, got inf"),
        ({"excess_gain": -0.5}, "safety excess gain must be >= 0, got -0.5"),
        ({"wall_margin_m": math.inf}, "safety wall margin must be >= 0 m, got inf"),
    ],
)
def test_each_bad_setting_is_named_in_its_error(kw: dict[str, float], message: str) -> None:
    """GIVEN one bad filter setting WHEN the filter is built THEN a ValueError names it and its value."""
    with pytest.raises(ValueError) as err:
        SafetyFilter(PARAMS, **kw)
    assert str(err.value) == message


def test_a_hold_is_a_three_vector_of_zeros() -> None:
    """GIVEN untrusted input WHEN the filter holds THEN the output is a 3-vector, like every other output."""
    out = SafetyFilter(PARAMS).apply(1.0, np.array([math.nan, 0.0, 0.0]), at(CENTRE))
    assert out.v_ned_m_s.shape == (3,) and not out.v_ned_m_s.any()


def test_clamp_point_centres_an_axis_narrower_than_twice_the_margin() -> None:
    """GIVEN a fence 0.2 m wide north-south, off the origin, and a 0.3 m margin
    WHEN a point is clamped
    THEN its north is the fence's centre (0.1 m); a column vector is accepted as a point too."""
    sf = SafetyFilter(SafetyParams(geofence=Geofence(0.0, 0.2, -2.0, 2.0, 0.3, 2.7)))
    out = sf.clamp_point(np.array([[5.0], [0.0], [-1.0]]), margin_m=0.3)
    assert out.shape == (3,)
    assert out[0] == pytest.approx(0.1)


def test_contains_is_the_geofence_with_a_tolerance() -> None:
    """GIVEN the default fence WHEN asked about points THEN inside, outside, and outside within tolerance are told."""
    sf = SafetyFilter(PARAMS)
    assert sf.contains(np.array(CENTRE))
    assert not sf.contains(np.array([2.6, 0.0, -1.5]))
    assert sf.contains(np.array([2.6, 0.0, -1.5]), tol_m=0.2)


def test_a_vehicle_far_from_both_walls_descending_too_fast_is_commanded_up_at_the_ceilings_curve() -> None:
    """GIVEN a vehicle midway between floor and ceiling (1.2 m from each) descending at 3 m/s, far above the floor's
    braking curve
    WHEN any vertical command is given
    THEN the command is a climb at the ceiling's curve: the most braking allowed without risking the ceiling."""
    sf = SafetyFilter(PARAMS)
    allow = sf.v_allow_m_s(1.2)
    out = sf.apply(1.0, np.array([0.0, 0.0, 0.5]), at((0.0, 0.0, -1.5), v=(0.0, 0.0, 3.0)))
    assert out.v_ned_m_s[2] == pytest.approx(-allow)
    assert out.reasons == {SafetyReason.GEOFENCE_BRAKE}


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_a_command_exactly_on_the_braking_curve_passes_unchanged(sign: float) -> None:
    """GIVEN a vehicle at rest 0.4 m from the north or south wall
    WHEN it is commanded towards that wall at exactly v_allow(0.4)
    THEN the command passes unchanged, with no brake reason."""
    sf = SafetyFilter(PARAMS)
    p = sign * 2.1
    d = 2.5 - p if sign > 0 else p - -2.5  # as the filter computes it, to the last bit
    v = sign * sf.v_allow_m_s(d)
    out = sf.apply(1.0, np.array([v, 0.0, 0.0]), at((p, 0.0, -1.5)))
    assert out.v_ned_m_s[0] == v
    assert out.reasons == frozenset()


def test_the_output_carries_each_walls_braking_curve_per_axis() -> None:
    """GIVEN the pursuer at rest at a different distance from each of the six walls (N 3.5 / 1.5 m, E 1.9 / 2.9 m,
    down 1.5 / 0.9 m), and then 0.1 m past the north wall
    WHEN the filter runs
    THEN the output's range on each axis is the braking curve of that axis's walls, and outside it is only the way
    back in."""
    sf = SafetyFilter(PARAMS)
    out = sf.apply(1.0, np.zeros(3), at((1.0, -0.5, -1.2)))
    assert out.hi_m_s == pytest.approx(tuple(sf.v_allow_m_s(d) for d in (1.5, 2.9, 0.9)), abs=1e-12)
    assert out.lo_m_s == pytest.approx(tuple(-sf.v_allow_m_s(d) for d in (3.5, 1.9, 1.5)), abs=1e-12)
    past = sf.apply(1.0, np.zeros(3), at((2.6, -0.5, -1.2)))
    assert (past.lo_m_s[0], past.hi_m_s[0]) == (-PARAMS.return_speed_m_s, 0.0)


def test_bound_clamps_each_axis_into_its_range_and_leaves_a_velocity_inside_alone() -> None:
    """GIVEN an output with a different range on each axis
    WHEN a velocity inside (also exactly on a limit), or out of range on one axis only, is bounded
    THEN inside gives None (nothing to change), and out of range is clamped on that axis alone, from above or below."""
    out = SafetyOutput(np.zeros(3), frozenset(), (-1.0, -2.0, -0.5), (1.5, 0.5, 0.25))
    assert out.bound(np.array([-1.0, 0.5, 0.0])) is None  # exactly on two limits
    assert out.bound(np.array([1.5, -2.0, 0.25])) is None
    np.testing.assert_array_equal(out.bound(np.array([0.0, 0.9, 0.0])), [0.0, 0.5, 0.0])
    np.testing.assert_array_equal(out.bound(np.array([0.0, -2.5, 0.0])), [0.0, -2.0, 0.0])
    np.testing.assert_array_equal(out.bound(np.array([-3.0, 0.0, 0.0])), [-1.0, 0.0, 0.0])
