"""Planted bugs in the target estimator and the camera geometry that the older tests let through (docs/testing.md):
GIVEN / WHEN / THEN tests that pin the behaviour each bug would break."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.estimator import TargetEstimator, UpdateResult
from companion.core.params import EstimatorParams
from companion.core.types import Detection, TargetObservation

_DET = Detection(marker_id=0, corners_px=np.zeros((4, 2)), p_cam_m=np.array([0.0, 0.0, 1.0]), reproj_err_px=0.2)


def obs(t: float, p: np.ndarray | list[float], range_m: float = 1.0) -> TargetObservation:
    return TargetObservation(t_capture_s=t, p_ned_m=np.asarray(p, dtype=float), range_m=range_m, detection=_DET)


# --- estimator: the first detection ------------------------------------------------------------------------------
def test_the_first_detection_starts_at_the_measurement_noise_and_the_velocity_prior() -> None:
    """GIVEN a measurement noise of 0.5 m and a velocity prior of 3 m/s
    WHEN the first detection arrives
    THEN the estimate at its time has the detection's position, zero velocity, and the covariance
    diag(0.5^2 x 3, 3^2 x 3): no more and no less certain than the detection and the prior."""
    est = TargetEstimator(EstimatorParams(meas_sigma_min_m=0.5, init_vel_sigma_m_s=3.0))
    assert est.update(obs(1.0, [1.0, -2.0, -1.5])) is UpdateResult.INITIALISED
    e = est.estimate(1.0)
    assert e is not None
    np.testing.assert_array_equal(e.p_ned_m, [1.0, -2.0, -1.5])
    np.testing.assert_array_equal(e.v_ned_m_s, np.zeros(3))
    np.testing.assert_allclose(e.P, np.diag([0.25] * 3 + [9.0] * 3), rtol=1e-15)


def test_initialised_is_a_bool_that_follows_the_first_detection_and_reset() -> None:
    """GIVEN a new filter THEN `initialised` is False; after a detection True; after `reset` False again (a bool
    each time, as its type says, not merely something falsy)."""
    est = TargetEstimator(EstimatorParams())
    assert est.initialised is False
    est.update(obs(0.0, [1.0, 0.0, -1.0]))
    assert est.initialised is True
    est.reset()
    assert est.initialised is False


def test_a_position_given_as_a_column_is_accepted() -> None:
    """GIVEN a detection whose position is a 3x1 column (the shape of OpenCV's translation vectors)
    WHEN it is the first detection THEN the filter starts on it, as on a flat 3-vector."""
    est = TargetEstimator(EstimatorParams())
    o = TargetObservation(t_capture_s=0.0, p_ned_m=np.array([[1.0], [2.0], [-1.0]]), range_m=1.0, detection=_DET)
    assert est.update(o) is UpdateResult.INITIALISED
    e = est.estimate(0.0)
    assert e is not None
    np.testing.assert_array_equal(e.p_ned_m, [1.0, 2.0, -1.0])


@pytest.mark.parametrize("range_m", [0.0, -0.1])
def test_a_zero_range_is_valid_and_a_negative_one_is_not(range_m: float) -> None:
    """GIVEN a detection at range 0 (at the camera) or -0.1 m WHEN it arrives THEN range 0 starts the filter
    (its noise is the floor), a negative range is rejected as invalid and counted."""
    est = TargetEstimator(EstimatorParams())
    r = est.update(obs(0.0, [0.0, 0.0, -1.0], range_m=range_m))
    if range_m == 0.0:
        assert r is UpdateResult.INITIALISED
    else:
        assert r is UpdateResult.REJECTED_INVALID and est.counters.rejected_invalid == 1


def test_a_detection_the_filter_cannot_weigh_is_gated_not_a_crash() -> None:
    """GIVEN no noise floor and a first detection at range 0 (so the filter is exactly certain of the position)
    WHEN a second detection arrives at the same capture time (its innovation covariance is zero, not invertible)
    THEN it is rejected by the gate and counted; nothing raises, and the estimate stays where it was."""
    est = TargetEstimator(EstimatorParams(meas_sigma_min_m=0.0))
    assert est.update(obs(0.0, [1.0, 0.0, -1.0], range_m=0.0)) is UpdateResult.INITIALISED
    assert est.update(obs(0.0, [1.0, 0.1, -1.0], range_m=0.0)) is UpdateResult.REJECTED_GATE
    assert est.counters.rejected_gate == 1
    e = est.estimate(0.0)
    assert e is not None
    np.testing.assert_array_equal(e.p_ned_m, [1.0, 0.0, -1.0])


# --- estimator: the time rules -----------------------------------------------------------------------------------
def test_a_second_detection_at_the_same_capture_time_is_fused_not_old() -> None:
    """GIVEN a filter at time 1.0 WHEN another detection captured at 1.0 arrives (a second marker of the frame)
    THEN it is fused: only a capture before the filter's time is old."""
    est = TargetEstimator(EstimatorParams())
    est.update(obs(1.0, [1.0, 0.0, -1.0]))
    assert est.update(obs(1.0, [1.001, 0.0, -1.0])) is UpdateResult.FUSED
    assert est.counters.rejected_old == 0


def test_an_estimate_exactly_reset_after_s_old_is_still_fused() -> None:
    """GIVEN reset_after_s = 5 and a detection at 0 WHEN the next comes exactly 5 s later THEN it is fused (only an
    estimate older than reset_after_s is re-initialised); one 5.5 s after that re-initialises."""
    est = TargetEstimator(EstimatorParams(reset_after_s=5.0))
    est.update(obs(0.0, [1.0, 0.0, -1.0]))
    assert est.update(obs(5.0, [1.0, 0.0, -1.0])) is UpdateResult.FUSED
    assert est.update(obs(10.5, [1.0, 0.0, -1.0])) is UpdateResult.INITIALISED
    assert est.counters.resets == 1


def test_a_long_prediction_uses_the_whole_interval() -> None:
    """GIVEN a filter at time 0 WHEN it is queried 2 s later THEN the covariance is F P F^T + Q of the constant
    velocity model over exactly 2 s (filterpy's white-noise Q), to rounding: the interval is not stretched."""
    from filterpy.common import Q_discrete_white_noise

    p = EstimatorParams(accel_noise_m_s2=1.3)
    est = TargetEstimator(p)
    est.update(obs(0.0, [1.0, 0.0, -1.0]))
    e0, e = est.estimate(0.0), est.estimate(2.0)
    assert e0 is not None and e is not None
    F = np.eye(6)
    F[:3, 3:] = np.eye(3) * 2.0
    Q = Q_discrete_white_noise(dim=2, dt=2.0, var=p.accel_noise_m_s2**2, block_size=3, order_by_dim=False)
    np.testing.assert_allclose(e.P, F @ e0.P @ F.T + Q, rtol=1e-12, atol=1e-15)


# --- estimator: the gate -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_the_gate_is_the_same_on_every_axis_and_keeps_its_boundary(axis: int) -> None:
    """GIVEN a filter just started with 0.5 m noise (innovation covariance 0.5 I, so the squared distance of an
    innovation of u metres is exactly 2 u^2) and a gate of 8
    WHEN a detection 2 m away along one axis arrives at the same time (distance exactly 8), then one 3 m away
    THEN the first is fused (only beyond the gate is rejected) and the second rejected, whichever the axis."""

    def fresh() -> TargetEstimator:
        est = TargetEstimator(EstimatorParams(meas_sigma_min_m=0.5, gate_chi2=8.0))
        est.update(obs(0.0, [0.0, 0.0, 0.0]))
        return est

    for offset, want in ((2.0, UpdateResult.FUSED), (3.0, UpdateResult.REJECTED_GATE)):
        z = np.zeros(3)
        z[axis] = offset
        assert fresh().update(obs(0.0, z)) is want


def test_a_fresh_filter_counts_its_gate_streak_from_zero() -> None:
    """GIVEN max_gate_rejections = 5 and a filter that has just started (and later one just re-started by a streak)
    WHEN detections far from it keep coming THEN five are rejected and the sixth re-initialises, each time."""
    est = TargetEstimator(EstimatorParams(max_gate_rejections=5))
    est.update(obs(0.0, [0.0, 0.0, -1.0]))
    t = 0.0
    for jump in ([1.0, 0.0, -1.0], [-1.0, 0.0, -1.0]):
        results = []
        for _ in range(6):
            t += 0.01
            results.append(est.update(obs(t, jump)))
        assert results == [UpdateResult.REJECTED_GATE] * 5 + [UpdateResult.INITIALISED]
    assert (est.counters.rejected_gate, est.counters.resets) == (10, 2)


def test_every_counter_counts_each_event() -> None:
    """GIVEN a filter WHEN two detections are fused, two are old, two stale gaps re-initialise it and a gate streak
    does once THEN the counters say 2 fused (before the last re-initialisation), 2 old and 3 resets."""
    est = TargetEstimator(EstimatorParams(reset_after_s=1.0, max_gate_rejections=1))
    est.update(obs(0.0, [0.0, 0.0, -1.0]))
    assert [est.update(obs(t, [0.0, 0.0, -1.0])) for t in (0.01, 0.02)] == [UpdateResult.FUSED] * 2
    assert [est.update(obs(0.0, [0.0, 0.0, -1.0])) for _ in range(2)] == [UpdateResult.REJECTED_OLD] * 2
    assert [est.update(obs(t, [0.0, 0.0, -1.0])) for t in (2.0, 4.0)] == [UpdateResult.INITIALISED] * 2
    assert est.update(obs(4.01, [1.0, 0.0, -1.0])) is UpdateResult.REJECTED_GATE
    assert est.update(obs(4.02, [1.0, 0.0, -1.0])) is UpdateResult.INITIALISED
    c = est.counters
    assert (c.fused, c.rejected_old, c.resets, c.rejected_gate) == (2, 2, 3, 1)


class _CorrelatedStart(TargetEstimator):
    """A filter whose first covariance couples the axes (a model with cross-axis terms, as a subclass may have: the
    base's update is meant for any state [p, ...] measured through H = [I 0])."""

    P0 = np.array([])

    def _initial_state(self, z: np.ndarray, sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate([z, np.zeros(3)]).reshape(6, 1), self.P0.copy()


def _correlated_p0() -> np.ndarray:
    rng = np.random.default_rng(5)
    L = np.tril(rng.uniform(0.3, 1.0, (6, 6)))
    return L @ L.T * 0.01  # positive definite, every entry non-zero


def test_with_correlated_axes_the_gate_is_the_mahalanobis_distance_and_the_update_is_filterpys() -> None:
    """GIVEN a filter whose position covariance couples all three axes
    WHEN detections at its own time arrive, at distances around the gate
    THEN each is fused exactly when y^T S^-1 y <= gate_chi2 (S = P_pp + R), and a fused one gives filterpy's
    posterior: the off-diagonal terms are neither dropped nor mis-signed."""
    from filterpy.kalman import KalmanFilter

    p = EstimatorParams(meas_sigma_min_m=0.05, gate_chi2=16.27)
    _CorrelatedStart.P0 = _correlated_p0()
    sigma2 = 0.05**2
    S = _CorrelatedStart.P0[:3, :3] + np.eye(3) * sigma2
    z0 = np.array([1.0, 0.5, -1.0])
    rng = np.random.default_rng(6)
    fused = rejected = 0
    for _ in range(60):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        d2_unit = float(u @ np.linalg.solve(S, u))
        scale = math.sqrt(p.gate_chi2 * rng.uniform(0.5, 1.5) / d2_unit)
        y = u * scale
        d2 = float(y @ np.linalg.solve(S, y))
        if abs(d2 - p.gate_chi2) < 1e-6 * p.gate_chi2:
            continue
        est = _CorrelatedStart(p)
        est.update(obs(0.0, z0))
        res = est.update(obs(0.0, z0 + y))
        assert res is (UpdateResult.FUSED if d2 <= p.gate_chi2 else UpdateResult.REJECTED_GATE), (d2, y)
        if res is UpdateResult.FUSED:
            fused += 1
            ref = KalmanFilter(dim_x=6, dim_z=3)
            ref.H = np.hstack([np.eye(3), np.zeros((3, 3))])
            ref.x, ref.P = np.concatenate([z0, np.zeros(3)]).reshape(6, 1), _CorrelatedStart.P0.copy()
            ref.update((z0 + y).reshape(3, 1), R=np.eye(3) * sigma2)
            e = est.estimate(0.0)
            assert e is not None
            np.testing.assert_allclose(np.concatenate([e.p_ned_m, e.v_ned_m_s]), ref.x[:, 0], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(e.P, ref.P, rtol=1e-7, atol=1e-12)
        else:
            rejected += 1
    assert fused >= 10 and rejected >= 10
