"""The simulated cameras: rendering, blur, visibility, determinism, and the geometric model against the rendered one."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.core.geometry import CameraModel, Pose, default_camera
from companion.core.observer import MarkerObserver
from companion.core.params import MarkerParams
from svt_world.camera import (
    FITTED_MODEL,
    CameraSimParams,
    DetectionModel,
    ExposureMotion,
    GeometricCamera,
    RenderedCamera,
    blur_vector_px,
    project_marker_corners,
)
from svt_world.fit_camera_model import compare, sample_frames

CAM = default_camera()
MARKER = MarkerParams()
PARAMS = CameraSimParams()


@pytest.fixture(scope="module")
def rendered() -> RenderedCamera:
    return RenderedCamera(CAM, MARKER, PARAMS, np.random.default_rng(5))


def pose_north(n: float = -1.0, e: float = 0.0, d: float = -1.5, roll: float = 0.0, pitch: float = 0.0) -> Pose:
    return Pose.from_euler(np.array([n, e, d]), roll, pitch, 0.0)


def test_render_gives_a_grey_frame_with_the_marker_where_it_projects(rendered: RenderedCamera) -> None:
    pose = pose_north()
    p_t = np.array([0.5, 0.2, -1.6])
    img = rendered.render(pose, p_t)
    assert img.shape == (480, 640) and img.dtype == np.uint8
    det = MarkerObserver(CAM, MARKER).detect(img, None)
    assert det is not None
    uv, _ = project_marker_corners(CAM, pose, p_t, MARKER.size_m)
    assert np.max(np.abs(det.corners_px - uv)) < 0.7  # ArUco's SUBPIX corners sit a fraction of a pixel inside


def test_the_background_moves_with_the_camera(rendered: RenderedCamera) -> None:
    # A sideways step of the pursuer shifts the wall in the image: the background is a plane in the world.
    a = rendered.render(pose_north(e=0.0), np.array([5.0, 0.0, -1.5])).astype(float)  # target behind the wall
    b = rendered.render(pose_north(e=0.05), np.array([5.0, 0.0, -1.5])).astype(float)
    assert np.mean(np.abs(a - b)) > 5.0
    # Clutter: the wall is far from flat (a flat image would make detection timings meaningless).
    assert np.std(a) > 25.0


def test_rendering_is_reproducible_with_a_seed() -> None:
    pose, p_t = pose_north(), np.array([0.6, -0.1, -1.4])
    mo = ExposureMotion(v_target_ned_m_s=np.array([0.0, 1.0, 0.0]))
    imgs = [
        RenderedCamera(CAM, MARKER, PARAMS, np.random.default_rng(s)).render(pose, p_t, motion=mo) for s in (1, 1, 2)
    ]
    assert np.array_equal(imgs[0], imgs[1])
    assert not np.array_equal(imgs[0], imgs[2])


def test_geometric_camera_is_reproducible_with_a_seed() -> None:
    def run(seed: int) -> list[tuple[float, ...] | None]:
        geo = GeometricCamera(CAM, MARKER, PARAMS, np.random.default_rng(seed))
        out: list[tuple[float, ...] | None] = []
        for k in range(200):
            p_t = np.array([1.5 + 0.01 * k, 0.3 * math.sin(k / 10), -1.5])  # 2.5 .. 4.5 m: some drop out
            d = geo.measure(pose_north(), p_t)
            out.append(None if d is None else tuple(d.p_cam_m))
        return out

    a, b, c = run(3), run(3), run(4)
    assert a == b and a != c
    assert any(x is None for x in a) and any(x is not None for x in a)


def test_blur_vector_follows_the_relative_motion() -> None:
    pose, p_t = pose_north(), np.array([0.5, 0.0, -1.5])  # 1.5 m ahead
    # Target moving east at 1 m/s: image motion to the right at fx / z px/s.
    b = blur_vector_px(CAM, pose, p_t, ExposureMotion(v_target_ned_m_s=np.array([0.0, 1.0, 0.0])), 0.004)
    assert b == pytest.approx([CAM.fx_px / 1.5 * 0.004, 0.0], abs=1e-6)
    # The pursuer moving with it: no blur.
    same = ExposureMotion(np.array([0.0, 1.0, 0.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    assert blur_vector_px(CAM, pose, p_t, same, 0.004) == pytest.approx([0.0, 0.0], abs=1e-9)
    # Yawing right (positive body z rate) moves the scene left in the image.
    yaw = ExposureMotion(omega_body_rad_s=np.array([0.0, 0.0, 1.0]))
    assert blur_vector_px(CAM, pose, p_t, yaw, 0.004)[0] == pytest.approx(-CAM.fx_px * 0.004, rel=1e-6)
    # Pitching up (positive body y rate) moves the scene down in the image.
    pitch = ExposureMotion(omega_body_rad_s=np.array([0.0, 1.0, 0.0]))
    assert blur_vector_px(CAM, pose, p_t, pitch, 0.004)[1] == pytest.approx(CAM.fy_px * 0.004, rel=1e-6)


def test_motion_blur_defeats_detection_at_range(rendered: RenderedCamera) -> None:
    # At 3 m a module is ~4 px: 12 px of blur smears the bits; without blur the marker is found.
    pose = pose_north()
    p_t = np.array([2.0, 0.0, -1.5])
    v = 12.0 * 3.0 / (CAM.fx_px * PARAMS.exposure_s)  # m/s for 12 px over the exposure
    obs = MarkerObserver(CAM, MARKER)
    sharp = sum(
        obs.detect(rendered.render(pose, p_t + np.array([0.0, 0.01 * k, 0.0])), None) is not None for k in range(6)
    )
    mo = ExposureMotion(v_target_ned_m_s=np.array([0.0, v, 0.0]))
    smeared = sum(
        obs.detect(rendered.render(pose, p_t + np.array([0.0, 0.01 * k, 0.0]), motion=mo), None) is not None
        for k in range(6)
    )
    assert sharp >= 5 and smeared <= 2
    # With blur switched off in the parameters the same motion leaves the marker sharp.
    no_blur = RenderedCamera(CAM, MARKER, CameraSimParams(motion_blur=False), np.random.default_rng(5))
    assert obs.detect(no_blur.render(pose, p_t, motion=mo), None) is not None


@pytest.mark.parametrize(
    ("p_t", "normal", "why"),
    [
        ((0.5, 0.0, -1.5), (-1.0, 0.0, 0.0), "visible"),
        ((0.5, 1.15, -1.5), (-1.0, 0.0, 0.0), "partly outside the image"),
        ((-2.0, 0.0, -1.5), (-1.0, 0.0, 0.0), "behind the camera"),
        ((0.5, 0.0, -1.5), (1.0, 0.0, 0.0), "facing away"),
        ((12.0, 0.0, -1.5), (-1.0, 0.0, 0.0), "too far: too small to detect"),
    ],
)
def test_geometric_visibility(p_t: tuple[float, ...], normal: tuple[float, ...], why: str) -> None:
    sure = DetectionModel(b0=50.0, min_side_px=10.0)  # always detected when visible and big enough
    geo = GeometricCamera(CAM, MARKER, PARAMS, np.random.default_rng(0), model=sure)
    d = geo.measure(pose_north(), np.array(p_t), marker_normal_ned=np.array(normal))
    assert (d is not None) == (why == "visible"), why


def test_geometric_detection_is_what_the_observer_would_report() -> None:
    geo = GeometricCamera(CAM, MARKER, PARAMS, np.random.default_rng(1))
    pose = Pose.from_euler(np.array([-1.0, 0.1, -1.4]), 0.05, -0.03, 0.1)
    p_t = np.array([0.4, 0.3, -1.6])
    truth = CAM.ned_to_cam(p_t, pose)
    dets = [geo.measure(pose, p_t) for _ in range(200)]
    got = [d for d in dets if d is not None]
    assert len(got) > 190  # 1.5 m, sharp: practically always detected
    uv, _ = project_marker_corners(CAM, pose, p_t, MARKER.size_m)
    for d in got[:20]:
        assert d.marker_id == MARKER.marker_id
        assert np.max(np.abs(d.corners_px - uv)) < 1.0
    p = np.array([d.p_cam_m for d in got])
    err = np.linalg.norm(p, axis=1) - np.linalg.norm(truth)
    # Range slightly over-estimated (corners inside) by millimetres, with millimetres of scatter, as rendered.
    assert 0.0 < float(np.mean(err)) < 0.02
    assert 0.0005 < float(np.std(err)) < 0.02
    assert np.max(np.linalg.norm(p - truth, axis=1)) < 0.06


def test_fitted_model_is_sane() -> None:
    m = FITTED_MODEL
    # Detection falls with range and with blur.
    sides = [CAM.fx_px * MARKER.size_m / z for z in (1.0, 2.0, 3.0, 4.0)]
    p = [m.p_detect(s, 0.0) for s in sides]
    assert p[0] > 0.99 and all(a >= b for a, b in itertools.pairwise(p))
    assert m.p_detect(sides[1], 8.0) < m.p_detect(sides[1], 0.0)
    assert m.p_detect(m.min_side_px * 0.9, 0.0) == 0.0
    assert m.corner_bias_px(sides[0], 0.0) < 0.0  # inwards


def test_params_validation() -> None:
    with pytest.raises(ValueError, match="fps"):
        CameraSimParams(fps=0.0)
    with pytest.raises(ValueError, match="exposure"):
        CameraSimParams(exposure_s=0.02)  # longer than the 10 ms frame period
    with pytest.raises(ValueError, match="latency"):
        CameraSimParams(latency_s=-1.0)
    distorted = CameraModel(640, 480, 457.0, 457.0, 320.0, 240.0, dist=(0.1, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="pinhole"):
        RenderedCamera(distorted, MARKER, PARAMS, np.random.default_rng(0))


@pytest.mark.slow
def test_geometric_agrees_with_rendered_plus_observer() -> None:
    # GIVEN frames over ranges 0.5-4.5 m, positions across the image, tilts and blur (not the fit's frames)
    s = sample_frames(300, np.random.default_rng(12345), CAM, MARKER, PARAMS)
    rows = compare(FITTED_MODEL, s, np.random.default_rng(1), CAM, MARKER, PARAMS, "range")
    coarse = {r.label: r for r in rows}
    assert sum(r.n for r in rows) > 150
    # THEN per range bin the detection rate agrees within 0.2 (bins of a few dozen frames are noisy) ...
    for r in rows:
        if r.n >= 20:
            assert abs(r.rate_rendered - r.rate_model) < 0.2, r
    # ... overall within 0.06 ...
    n = sum(r.n for r in rows)
    rate_r = sum(r.rate_rendered * r.n for r in rows) / n
    rate_m = sum(r.rate_model * r.n for r in rows) / n
    assert abs(rate_r - rate_m) < 0.06
    # ... and the median range error within a factor of two where it is well measured (to 3 m)
    for label in ("1-1.5", "1.5-2", "2-2.5", "2.5-3"):
        r = coarse[label]
        assert 0.5 < r.range_err_model_m / r.range_err_rendered_m < 2.0, r
