"""The target estimator: convergence, consistency, gating, stale / old / NaN input, pure queries."""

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


def test_no_estimate_before_first_detection() -> None:
    est = TargetEstimator(EstimatorParams())
    assert est.estimate(1.0) is None
    assert est.update(obs(1.0, [1.5, 0.0, -1.5])) is UpdateResult.INITIALISED
    e = est.estimate(1.0)
    assert e is not None
    np.testing.assert_allclose(e.p_ned_m, [1.5, 0.0, -1.5])
    assert e.age_s == 0.0


def test_measurement_sigma_grows_with_range_squared() -> None:
    est = TargetEstimator(EstimatorParams(meas_sigma_m=0.01, meas_sigma_min_m=0.005))
    assert est.meas_sigma_m(0.1) == 0.005
    assert est.meas_sigma_m(2.0) == pytest.approx(0.04)


def test_converges_on_constant_velocity_target() -> None:
    """GIVEN a target at constant velocity seen at 100 fps with range-dependent noise
    THEN position and velocity converge, and false gate rejections stay at the gate's 0.1 % level."""
    rng = np.random.default_rng(1)
    gated = 0
    for _run in range(10):
        est = TargetEstimator(EstimatorParams())
        p0 = rng.uniform(-1, 1, 3)
        v = rng.uniform(-1, 1, 3)
        sigma = est.meas_sigma_m(1.5)
        for k in range(300):
            t = 0.01 * k
            r = est.update(obs(t, p0 + v * t + rng.normal(0, sigma, 3), 1.5))
            assert r is not UpdateResult.REJECTED_INVALID and r is not UpdateResult.REJECTED_OLD
        e = est.estimate(3.0)
        assert e is not None
        assert np.linalg.norm(e.p_ned_m - (p0 + v * 3.0)) < 0.02
        assert np.linalg.norm(e.v_ned_m_s - v) < 0.2
        gated += est.counters.rejected_gate
    assert gated <= 12


def test_is_consistent_when_the_target_follows_the_filter_model() -> None:
    """GIVEN a target driven by white acceleration of the assumed strength THEN the normalised estimation error
    squared averages dim(x) = 6 (chi-square), i.e. the reported covariance is honest."""
    rng = np.random.default_rng(2)
    params = EstimatorParams(accel_noise_m_s2=2.0, gate_chi2=1000.0)  # the widest gate: practically none
    dt = 0.01
    nees: list[float] = []
    for _run in range(40):
        est = TargetEstimator(params)
        x = np.concatenate([rng.uniform(-1, 1, 3), rng.normal(0, params.init_vel_sigma_m_s, 3)])
        sigma = est.meas_sigma_m(2.0)
        for k in range(200):
            if k:
                a = rng.normal(0, params.accel_noise_m_s2, 3)
                x = np.concatenate([x[:3] + x[3:] * dt + 0.5 * a * dt * dt, x[3:] + a * dt])
            est.update(obs(k * dt, x[:3] + rng.normal(0, sigma, 3), 2.0))
        e = est.estimate(199 * dt)
        assert e is not None
        err = np.concatenate([e.p_ned_m, e.v_ned_m_s]) - x
        nees.append(float(err @ np.linalg.solve(e.P, err)))
    # Mean of 40 chi2(6) draws: standard deviation sqrt(12/40) = 0.55, so [4.5, 7.5] is beyond 2.7 sigma.
    assert 4.5 < float(np.mean(nees)) < 7.5


def test_prediction_between_detections_follows_velocity_without_mutating() -> None:
    est = TargetEstimator(EstimatorParams())
    for k in range(200):
        t = 0.01 * k
        est.update(obs(t, [1.0 * t, 0.0, -1.5]))
    e1 = est.estimate(2.5)
    e2 = est.estimate(2.5)
    assert e1 is not None and e2 is not None
    np.testing.assert_array_equal(e1.p_ned_m, e2.p_ned_m)
    np.testing.assert_array_equal(e1.P, e2.P)
    assert e1.p_ned_m[0] == pytest.approx(2.5, abs=0.05)
    assert e1.age_s == pytest.approx(0.51, abs=1e-9)
    # Uncertainty grows with the prediction horizon.
    e_near = est.estimate(1.99)
    assert e_near is not None and np.trace(e1.P) > np.trace(e_near.P)
    # The queries changed nothing: the next detection at 2.0 is fused as if they never happened.
    assert est.update(obs(2.0, [2.0, 0.0, -1.5])) is UpdateResult.FUSED


def test_outlier_is_gated_and_counted_not_fused() -> None:
    est = TargetEstimator(EstimatorParams())
    for k in range(100):
        est.update(obs(0.01 * k, [1.5, 0.0, -1.5]))
    before = est.estimate(1.0)
    assert est.update(obs(1.0, [1.5, 1.0, -1.5])) is UpdateResult.REJECTED_GATE
    after = est.estimate(1.0)
    assert before is not None and after is not None
    np.testing.assert_allclose(after.p_ned_m, before.p_ned_m, atol=1e-12)
    assert est.counters.rejected_gate == 1
    # A good detection resets the streak.
    assert est.update(obs(1.01, [1.5, 0.0, -1.5])) is UpdateResult.FUSED


def test_repeated_gate_rejections_reinitialise_on_the_detection() -> None:
    p = EstimatorParams(max_gate_rejections=5)
    est = TargetEstimator(p)
    for k in range(100):
        est.update(obs(0.01 * k, [1.5, 0.0, -1.5]))
    jumped = [1.5, 1.0, -1.5]
    results = [est.update(obs(1.0 + 0.01 * i, jumped)) for i in range(6)]
    assert results[:5] == [UpdateResult.REJECTED_GATE] * 5
    assert results[5] is UpdateResult.INITIALISED
    e = est.estimate(1.05)
    assert e is not None
    np.testing.assert_allclose(e.p_ned_m, jumped)
    c = est.counters
    assert (c.rejected_gate, c.resets) == (5, 1)


def test_old_and_invalid_observations_are_rejected_and_counted() -> None:
    est = TargetEstimator(EstimatorParams())
    est.update(obs(1.0, [1.5, 0.0, -1.5]))
    assert est.update(obs(0.99, [1.5, 0.0, -1.5])) is UpdateResult.REJECTED_OLD
    assert est.update(obs(1.01, [math.nan, 0.0, -1.5])) is UpdateResult.REJECTED_INVALID
    assert est.update(obs(1.01, [1.5, math.inf, -1.5])) is UpdateResult.REJECTED_INVALID
    assert est.update(obs(1.01, [1.5, 0.0, -1.5], range_m=math.nan)) is UpdateResult.REJECTED_INVALID
    assert est.update(obs(math.nan, [1.5, 0.0, -1.5])) is UpdateResult.REJECTED_INVALID
    c = est.counters
    assert (c.rejected_old, c.rejected_invalid, c.fused) == (1, 4, 0)
    # NaN never reaches the state.
    e = est.estimate(1.02)
    assert e is not None and e.is_finite()


def test_stale_estimate_is_reinitialised() -> None:
    est = TargetEstimator(EstimatorParams(reset_after_s=5.0))
    for k in range(50):
        est.update(obs(0.01 * k, [0.01 * k, 0.0, -1.5]))
    assert est.update(obs(10.0, [-1.0, 2.0, -1.0])) is UpdateResult.INITIALISED
    e = est.estimate(10.0)
    assert e is not None
    np.testing.assert_allclose(e.p_ned_m, [-1.0, 2.0, -1.0])
    np.testing.assert_allclose(e.v_ned_m_s, 0.0)
    assert est.counters.resets == 1


def test_reset_forgets_the_target_but_keeps_counters() -> None:
    est = TargetEstimator(EstimatorParams())
    est.update(obs(0.0, [1.0, 0.0, -1.0]))
    est.update(obs(0.01, [1.0, 0.0, -1.0]))
    est.reset()
    assert est.estimate(0.02) is None
    assert est.counters.fused == 1
    # After a reset an earlier capture time is acceptable again.
    assert est.update(obs(0.0, [2.0, 0.0, -1.0])) is UpdateResult.INITIALISED


def test_fast_query_matches_filterpy_predict() -> None:
    """The structured prediction in `estimate` equals filterpy's own predict with F and Q (two implementations)."""
    import copy

    from filterpy.common import Q_discrete_white_noise

    p = EstimatorParams(accel_noise_m_s2=1.7)
    est = TargetEstimator(p)
    rng = np.random.default_rng(3)
    for k in range(30):
        est.update(obs(0.02 * k, rng.normal(0, 0.01, 3) + np.array([0.02 * k, 0, -1]), range_m=1.2))
    dt = 0.137
    e = est.estimate(0.58 + dt)
    assert e is not None
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P = copy.deepcopy(est._kf.x), copy.deepcopy(est._kf.P)
    F = np.eye(6)
    F[:3, 3:] = np.eye(3) * dt
    Q = Q_discrete_white_noise(dim=2, dt=dt, var=p.accel_noise_m_s2**2, block_size=3, order_by_dim=False)
    kf.predict(F=F, Q=Q)
    np.testing.assert_allclose(e.P, kf.P, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(e.p_ned_m, kf.x[:3, 0], rtol=1e-12)


def test_the_service_does_not_import_scipy_stats() -> None:
    """filterpy.kalman imports scipy.stats, which took most of the service's start-up (about 3 s of a restart on a
    loaded machine, against the 10 s in which a killed service must be back); the estimator does not need it."""
    import subprocess
    import sys

    code = "import sys, companion.service; print('scipy.stats' in sys.modules, 'filterpy' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split() == ["False", "False"], r.stderr


def test_update_matches_filterpy_update() -> None:
    """The H = [I 0] update equals filterpy's generic KalmanFilter.update (Joseph form) over a whole run, with
    anisotropic covariance from unequal steps, gate rejections and a range-dependent R."""
    from filterpy.kalman import KalmanFilter

    p = EstimatorParams()
    est = TargetEstimator(p)
    ref = KalmanFilter(dim_x=6, dim_z=3)
    ref.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    rng = np.random.default_rng(11)
    t, t_ref = 0.0, 0.0
    fused = 0
    for k in range(200):
        t += float(rng.choice([0.01, 0.02, 0.05]))
        rng_m = float(rng.uniform(0.8, 3.0))
        z = np.array([0.3 * t, np.sin(t), -1.5]) + rng.normal(0.0, 0.01, 3)
        if k % 37 == 36:
            z = z + 5.0  # an outlier: gated, not fused, by both
        res = est.update(obs(t, z, range_m=rng_m))
        if k == 0:
            assert res is UpdateResult.INITIALISED
            ref.x, ref.P, t_ref = est._kf.x.copy(), est._kf.P.copy(), t
            continue
        F, Q = est._fq(t - t_ref)
        ref.predict(F=F, Q=Q)  # the estimator predicts to the capture time before it gates
        t_ref = t
        if res is not UpdateResult.FUSED:
            assert res is UpdateResult.REJECTED_GATE
            continue
        sigma = est.meas_sigma_m(rng_m)
        ref.update(z.reshape(3, 1), R=np.eye(3) * sigma**2)
        fused += 1
        np.testing.assert_allclose(est._kf.x, ref.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(est._kf.P, ref.P, rtol=1e-8, atol=1e-15)
    assert fused > 150
    assert est.counters.rejected_gate >= 5
