"""The velocity shaper: limits hold for any targets, bad input survives, no setpoint jumps across re-targeting."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from companion.core.params import ShaperParams
from companion.core.shaper import VelocityShaper

PARAMS = ShaperParams(dt_s=0.02, a_max_m_s2=(3.0, 3.0, 2.0), j_max_m_s3=(15.0, 15.0, 10.0))
A_MAX = np.array(PARAMS.a_max_m_s2)
J_MAX = np.array(PARAMS.j_max_m_s3)
TOL = 1e-6

speed = st.floats(-6.0, 6.0, allow_nan=False)
vec = st.tuples(speed, speed, speed)
bad = st.sampled_from([math.nan, math.inf, -math.inf, 1e12, -1e300, 1e6])
any_component = st.one_of(speed, bad)
segment = st.tuples(st.tuples(any_component, any_component, any_component), st.integers(1, 40))


def run(shaper: VelocityShaper, targets: list[tuple[float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
    vs = [shaper.v_ned_m_s]
    accs = [shaper.a_ned_m_s2]
    for tgt in targets:
        out = shaper.step(np.array(tgt))
        vs.append(out.v_ned_m_s)
        accs.append(out.a_ned_m_s2)
    return np.array(vs), np.array(accs)


def check_limits(vs: np.ndarray, accs: np.ndarray) -> None:
    dt = PARAMS.dt_s
    assert np.all(np.isfinite(vs)) and np.all(np.isfinite(accs))
    assert np.all(np.abs(accs) <= A_MAX + TOL)
    jerk = np.diff(accs, axis=0) / dt
    assert np.all(np.abs(jerk) <= J_MAX + 1e-3)
    # No setpoint jump: the velocity changes by at most a_max * dt per tick.
    assert np.all(np.abs(np.diff(vs, axis=0)) <= A_MAX * dt + TOL)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(vec, st.integers(1, 60)), min_size=1, max_size=8))
# Found by hypothesis: Ruckig's time synchronisation failed on the 165th tick ("error in step 2 in dof: 1 for t sync");
# the shaper plans that tick again unsynchronised instead of falling back.
@example(
    [
        ((4.90625, -1.8117196202934247, -4.256037080110918), 59),
        ((0.25, -3.7852033207966334, 0.0), 45),
        ((0.0, -1.2063595573657526, 0.7749682309563539), 20),
        ((0.25, -3.7852033207966334, 0.0), 41),
    ]
)
def test_limits_hold_for_random_retargeting(segments: list[tuple[tuple[float, float, float], int]]) -> None:
    """GIVEN any sequence of finite targets, each held for 1-60 ticks (a mode switch is a new target)
    THEN |a| <= a_max, |jerk| <= j_max and the velocity setpoint never jumps; Ruckig never needed a fallback."""
    shaper = VelocityShaper(PARAMS)
    targets = [tgt for tgt, n in segments for _ in range(n)]
    vs, accs = run(shaper, targets)
    check_limits(vs, accs)
    assert shaper.fallbacks == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(segment, min_size=1, max_size=8))
def test_bad_targets_never_escape_and_limits_still_hold(segments: list[tuple[tuple[float, ...], int]]) -> None:
    """GIVEN targets mixing NaN, inf and enormous values THEN step never raises, the output stays finite and
    limited, and every tick Ruckig could not serve is counted as a fallback."""
    shaper = VelocityShaper(PARAMS)
    targets = [tgt for tgt, n in segments for _ in range(n)]
    flagged = 0
    vs = [shaper.v_ned_m_s]
    accs = [shaper.a_ned_m_s2]
    for tgt in targets:
        out = shaper.step(np.array(tgt, dtype=float))
        flagged += out.fallback
        vs.append(out.v_ned_m_s)
        accs.append(out.a_ned_m_s2)
    check_limits(np.array(vs), np.array(accs))
    assert flagged == shaper.fallbacks
    n_nonfinite = sum(1 for tgt in targets if not all(math.isfinite(c) for c in tgt))
    assert shaper.fallbacks >= n_nonfinite


def test_nan_target_brakes_to_zero() -> None:
    shaper = VelocityShaper(PARAMS)
    shaper.reset(np.array([2.0, -1.0, 0.5]), np.zeros(3))
    for _ in range(200):
        out = shaper.step(np.array([math.nan, 0.0, 0.0]))
        assert out.fallback
    np.testing.assert_allclose(out.v_ned_m_s, 0.0, atol=0.05)
    assert shaper.fallbacks == 200


def test_reaches_a_constant_target_in_time_optimal_order() -> None:
    """From rest to 1 m/s north: jerk-limited time = a/j + v/a = 0.2 + 0.333 s; allow a few ticks."""
    shaper = VelocityShaper(PARAMS)
    v, _ = run(shaper, [(1.0, 0.0, 0.0)] * 40)
    first = int(np.argmax(np.abs(v[:, 0] - 1.0) < 1e-6))
    assert 0.5 <= first * PARAMS.dt_s <= 0.62
    np.testing.assert_allclose(v[-1], [1.0, 0.0, 0.0], atol=1e-9)
    # Ruckig does not overshoot a velocity target from rest.
    assert v[:, 0].max() <= 1.0 + 1e-9


def test_reset_continues_from_the_given_state() -> None:
    """A mode hands its state over: after reset(v, a) the first setpoint is within one tick of the given state."""
    shaper = VelocityShaper(PARAMS)
    v0 = np.array([1.5, -0.5, 0.2])
    a0 = np.array([2.0, 0.0, -1.0])
    shaper.reset(v0, a0)
    out = shaper.step(np.array([-1.0, 1.0, 0.0]))
    assert np.all(np.abs(out.v_ned_m_s - v0) <= A_MAX * PARAMS.dt_s)
    assert np.all(np.abs(out.a_ned_m_s2 - a0) <= J_MAX * PARAMS.dt_s + TOL)
    # Acceleration beyond the limits and NaN state are made safe, not passed to Ruckig.
    shaper.reset(np.array([0.0, 0.0, 0.0]), np.array([50.0, 0.0, 0.0]))
    np.testing.assert_allclose(shaper.a_ned_m_s2, [3.0, 0.0, 0.0])
    shaper.reset(np.array([math.nan, 0.0, 0.0]), None)
    np.testing.assert_array_equal(shaper.v_ned_m_s, 0.0)
    assert not shaper.step(np.zeros(3)).fallback


def test_fallback_then_ruckig_resume_without_jump() -> None:
    shaper = VelocityShaper(PARAMS)
    targets: list[tuple[float, float, float]] = [(2.0, 0.0, 0.0)] * 10 + [(1e12, 0.0, 0.0)] * 5 + [(0.0, 1.0, 0.0)] * 50
    vs, accs = run(shaper, targets)
    check_limits(vs, accs)
    assert shaper.fallbacks == 5
    np.testing.assert_allclose(vs[-1], [0.0, 1.0, 0.0], atol=1e-6)


def test_reset_without_a_state_is_rest_and_takes_any_sequence() -> None:
    """GIVEN a shaper that has been moving, WHEN reset() is called with no state (a fresh start) or with plain
    sequences, THEN it is at rest (or exactly at the given state) and its next step is Ruckig's, not the fallback."""
    shaper = VelocityShaper(PARAMS)
    run(shaper, [(2.0, -1.0, 0.5)] * 20)
    shaper.reset()
    np.testing.assert_array_equal(shaper.v_ned_m_s, 0.0)
    np.testing.assert_array_equal(shaper.a_ned_m_s2, 0.0)
    assert shaper.v_ned_m_s.shape == shaper.a_ned_m_s2.shape == (3,)
    shaper.reset([0.5, 0.25, -0.125], (1.0, -1.0, 0.5))  # type: ignore[arg-type]
    np.testing.assert_array_equal(shaper.v_ned_m_s, [0.5, 0.25, -0.125])
    np.testing.assert_array_equal(shaper.a_ned_m_s2, [1.0, -1.0, 0.5])
    shaper.reset(np.zeros(3), np.array([0.0, math.nan, 0.0]))
    np.testing.assert_array_equal(shaper.a_ned_m_s2, 0.0)
    assert shaper.a_ned_m_s2.shape == (3,)
    shaper.reset(np.array([math.nan, 0.0, 0.0]), np.zeros(3))
    assert shaper.v_ned_m_s.shape == (3,)
    # a column vector is a 3-vector too, integers are floats, and a braking acceleration is clipped as any other
    shaper.reset(np.array([[0.5], [0.0], [0.0]]), np.array([[-50.0], [0.0], [0.0]]))
    assert shaper.v_ned_m_s.shape == shaper.a_ned_m_s2.shape == (3,)
    np.testing.assert_array_equal(shaper.a_ned_m_s2, [-3.0, 0.0, 0.0])
    shaper.reset([1, 0, 0], [0, 1, 0])  # type: ignore[arg-type]
    assert shaper.v_ned_m_s.dtype == shaper.a_ned_m_s2.dtype == np.float64
    assert not shaper.step(np.array([0.1, 0.0, 0.0])).fallback


def test_when_ruckig_fails_on_a_finite_target_the_fallback_still_heads_for_it() -> None:
    """GIVEN a target Ruckig cannot take (finite but absurd, 1e12 m/s), WHEN the shaper falls back, THEN it accelerates
    towards that target within its limits (it does not brake to zero as it does for a NaN target)."""
    shaper = VelocityShaper(PARAMS)
    vs, accs = run(shaper, [(1e12, -1e12, 0.0)] * 30)
    check_limits(vs, accs)
    assert shaper.fallbacks == 30
    assert vs[-1][0] > 1.0 and vs[-1][1] < -1.0 and vs[-1][2] == 0.0
    assert np.all(np.diff(vs[:, 0]) >= 0.0) and np.all(np.diff(vs[:, 1]) <= 0.0)


def test_the_fallback_brakes_to_zero_in_jerk_limited_time() -> None:
    """GIVEN the vehicle's velocity (1, -1, 0.5) m/s, WHEN only NaN targets come (the fallback brakes to zero), THEN
    each axis closes on zero monotonically until it lands exactly on it, within the jerk-limited minimum time
    a/j + v/a (2 sqrt(v/j) when a_max is not reached) plus two ticks, and the limits hold throughout. (After
    landing, the acceleration left over ramps down at j_max and the velocity rings around zero by a few cm/s: the
    fallback's documented behaviour, bounded here.)"""
    shaper = VelocityShaper(PARAMS)
    v0 = np.array([1.0, -1.0, 0.5])
    shaper.reset(v0, np.zeros(3))
    vs, accs = run(shaper, [(math.nan, math.nan, math.nan)] * 60)
    check_limits(vs, accs)
    for i in range(3):
        x = vs[:, i] * np.sign(v0[i])
        first = int(np.argmax(x == 0.0))
        assert x[first] == 0.0, i  # it lands exactly on the target
        assert np.all(np.diff(x[: first + 1]) <= 1e-12) and np.all(x[: first + 1] >= 0.0)  # never past it before
        t_min = A_MAX[i] / J_MAX[i] + abs(v0[i]) / A_MAX[i]
        if abs(v0[i]) < A_MAX[i] ** 2 / J_MAX[i]:
            t_min = 2.0 * math.sqrt(abs(v0[i]) / J_MAX[i])
        assert first * PARAMS.dt_s <= t_min + 2 * PARAMS.dt_s, (i, first, t_min)
        assert np.max(np.abs(x[first:])) <= 0.05


@pytest.mark.parametrize("failure", ["raise", "error"])
def test_a_failed_synchronisation_is_planned_again_unsynchronised(failure: str) -> None:
    """GIVEN a Ruckig whose time-synchronised plan fails on one tick (raising, or returning an error)
    WHEN the shaper steps
    THEN that tick is Ruckig's unsynchronised plan, not the shaper's own fallback, and the next tick is synchronised
    again."""
    from ruckig import Result, Synchronization

    shaper = VelocityShaper(PARAMS)
    real = shaper._otg
    seen: list[Synchronization] = []

    class Flaky:
        def update(self, inp, out):  # type: ignore[no-untyped-def]
            seen.append(inp.synchronization)
            if inp.synchronization == Synchronization.Time and len(seen) == 1:
                if failure == "raise":
                    raise RuntimeError("[ruckig] error in step 2 in dof: 1 for t sync")
                return Result.ErrorSynchronizationCalculation
            return real.update(inp, out)

    shaper._otg = Flaky()  # type: ignore[assignment]
    first = shaper.step(np.array([1.0, -1.0, 0.5]))
    second = shaper.step(np.array([1.0, -1.0, 0.5]))
    assert not first.fallback and not second.fallback and shaper.fallbacks == 0
    assert seen == [Synchronization.Time, Synchronization.No, Synchronization.Time]
    assert np.allclose(first.a_ned_m_s2, [15.0 * 0.02, -15.0 * 0.02, 10.0 * 0.02])  # jerk-limited first tick


def test_the_own_fallback_comes_only_when_the_unsynchronised_plan_fails_too() -> None:
    """GIVEN a Ruckig that fails every plan, synchronised or not
    WHEN the shaper steps
    THEN it takes its own limited step and counts it."""
    from ruckig import Result

    shaper = VelocityShaper(PARAMS)

    class Broken:
        def update(self, inp, out):  # type: ignore[no-untyped-def]
            return Result.ErrorSynchronizationCalculation

    shaper._otg = Broken()  # type: ignore[assignment]
    assert shaper.step(np.array([1.0, 0.0, 0.0])).fallback and shaper.fallbacks == 1
