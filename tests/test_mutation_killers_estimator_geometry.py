"""Planted bugs in the target estimator and the camera geometry that the older tests let through (docs/testing.md):
GIVEN / WHEN / THEN tests that pin the behaviour each bug would break."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.estimator import TargetEstimator, UpdateResult
from companion.core.geometry import DistortionModel, Pose, default_camera, floats3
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


# --- geometry: the reference camera and the defaults ---------------------------------------------------------------
def test_the_reference_camera_is_640x480_with_a_70_degree_view_and_a_centred_principal_point() -> None:
    """GIVEN no arguments WHEN the reference camera is made THEN it is 640 x 480 px, fx = fy = 320 / tan(35 deg)
    (about 457 px, a 70 deg horizontal view) and the principal point is the image centre."""
    cam = default_camera()
    f = 320.0 / math.tan(math.radians(35.0))
    assert (cam.width_px, cam.height_px) == (640, 480)
    assert cam.fx_px == pytest.approx(f, rel=1e-12) and cam.fy_px == pytest.approx(f, rel=1e-12)
    assert round(cam.fx_px) == 457
    assert (cam.cx_px, cam.cy_px) == (320.0, 240.0)
    assert cam.hfov_rad == pytest.approx(math.radians(70.0), rel=1e-12)


def test_without_a_margin_the_bounds_and_the_edge_test_take_the_whole_image() -> None:
    """GIVEN the reference camera WHEN the image rectangle and the edge test are used without a margin
    THEN the rectangle runs from pixel 0 to the last pixel, and the four corner pixels are in the image."""
    cam = default_camera()
    assert cam.normalized_bounds() == cam.normalized_bounds(0.0)
    x0, x1, y0, y1 = cam.normalized_bounds()
    assert x0 == pytest.approx(-320.0 / cam.fx_px) and x1 == pytest.approx(319.0 / cam.fx_px)
    assert y0 == pytest.approx(-240.0 / cam.fy_px) and y1 == pytest.approx(239.0 / cam.fy_px)
    corners = np.array([[0.0, 0.0], [639.0, 0.0], [0.0, 479.0], [639.0, 479.0]])
    assert cam.in_image(corners).tolist() == [True] * 4


# --- geometry: what a 3-vector and a pose are made of ----------------------------------------------------------
def test_floats3_gives_floats_for_an_integer_array() -> None:
    """GIVEN a 3-vector as an integer array WHEN it is taken as three floats THEN they are floats (as for a list of
    integers), not NumPy's integers turned into Python ints."""
    v = floats3(np.array([1, 2, 3]))
    assert v == [1.0, 2.0, 3.0] and all(type(x) is float for x in v)


@pytest.mark.parametrize("v", [[1.0, 2.0], (1.0, 2.0, 3.0, 4.0), [1.0, 2.0, 3.0, 4.0]])
def test_floats3_refuses_a_list_or_tuple_that_is_not_three_long(v: list[float] | tuple[float, ...]) -> None:
    """GIVEN a list or tuple of two or four numbers WHEN it is taken as a 3-vector THEN it is refused (ValueError),
    as an array of the wrong size is, rather than passed on with the wrong length."""
    with pytest.raises(ValueError):
        floats3(v)


def test_a_pose_from_euler_angles_holds_its_position_as_float64() -> None:
    """GIVEN a position as integers or as float32 WHEN a pose is made from Euler angles THEN its position is a
    float64 array with the same values (the pose's type), so arithmetic on it keeps double precision."""
    for p in ([1, 2, -3], np.array([1.5, 2.25, -3.0], dtype=np.float32)):
        pose = Pose.from_euler(p, 0.0, 0.0, 0.0)  # type: ignore[arg-type]
        assert pose.p_ned_m.dtype == np.float64
        np.testing.assert_array_equal(pose.p_ned_m, np.asarray(p, dtype=np.float64))


def test_float32_camera_points_project_in_double_precision() -> None:
    """GIVEN camera-frame points as float32 (as OpenCV often hands them over) WHEN they are projected
    THEN the pixels are float64 and the same as for the points' float64 copies, distorted or not."""
    pts = np.array([[0.31, -0.17, 1.3], [-0.8, 0.45, 2.7], [0.0, 0.0, 0.9]], dtype=np.float32)
    for cam in (default_camera(), replace(default_camera(), dist=(-0.28, 0.09, 0.001, -0.0007, -0.015))):
        uv32, _ = cam.project_cam(pts)  # type: ignore[arg-type]  # float32 on purpose
        uv64, _ = cam.project_cam(pts.astype(np.float64))
        assert uv32.dtype == np.float64
        np.testing.assert_array_equal(uv32, uv64)


def test_only_points_more_than_a_micrometre_ahead_are_in_front() -> None:
    """GIVEN points 1 um and 2 um ahead of the optical centre WHEN they are projected THEN only the second counts
    as in front: at 1 um and less the pixel would be meaningless."""
    _, front = default_camera().project_cam(np.array([[0.0, 0.0, 1e-6], [0.0, 0.0, 2e-6]]))
    assert front.tolist() == [False, True]


# --- geometry: the lens models at their edges -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("model", "dist"),
    [(DistortionModel.PLUMB_BOB, (-0.28, 0.09, 0.001, -0.0007)), (DistortionModel.FISHEYE, (0.05, -0.01))],
)
def test_a_lens_given_fewer_coefficients_projects_as_opencv_with_those(
    model: DistortionModel, dist: tuple[float, ...]
) -> None:
    """GIVEN a plumb_bob lens with four coefficients (no k3) or a fisheye lens with two (no k3, k4)
    WHEN points over the image are projected
    THEN the pixels are OpenCV's for the same coefficients: the missing ones are zero."""
    import cv2

    cam = replace(default_camera(), dist=dist, distortion_model=model)
    pts = np.array([[x, y, 1.0] for x in (-0.7, -0.2, 0.4, 0.75) for y in (-0.5, 0.1, 0.55)]) * 1.5
    uv, _ = cam.project_cam(pts)
    if model is DistortionModel.FISHEYE:
        d4 = np.asarray(dist + (0.0,) * (4 - len(dist)))
        ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, d4)
    else:
        ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.asarray(dist))
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)


def test_a_fisheye_lens_projects_points_next_to_the_axis_as_opencv() -> None:
    """GIVEN a fisheye lens WHEN points 1e-13 to 1e-9 off the optical axis (normalised) are projected, and one on it
    THEN their offsets from the principal point are OpenCV's fisheye.projectPoints' (which leaves rays that close
    to the axis undistorted): tiny, but never zero or doubled."""
    import cv2

    cam = replace(default_camera(), dist=(0.05, -0.01, 0.003, -0.0008), distortion_model=DistortionModel.FISHEYE)
    pts = np.array([[1e-13, 0.0, 1.0], [1e-12, 0.0, 1.0], [0.0, 1e-12, 1.0], [1e-9, -1e-9, 1.0], [0.0, 0.0, 1.0]])
    uv, _ = cam.project_cam(pts)
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    c = np.array([cam.cx_px, cam.cy_px])
    np.testing.assert_allclose((uv - c) / cam.fx_px, (ref.reshape(-1, 2) - c) / cam.fx_px, rtol=1e-3, atol=1e-16)


@pytest.mark.parametrize("kw", [{"width_px": 1}, {"fx_px": 1.0}, {"fy_px": 1.0}, {"fx_px": 0.5, "fy_px": 0.5}])
def test_a_camera_model_takes_any_positive_size_and_focal_length(kw: dict[str, float]) -> None:
    """GIVEN a 1 px wide image, or a focal length of 1 px or less (but above zero) WHEN the camera model is made
    THEN it is accepted: the checks refuse only what is zero or negative."""
    cam = replace(default_camera(), **kw)  # type: ignore[arg-type]
    assert all(getattr(cam, k) == v for k, v in kw.items())
