"""MarkerObserver on rendered, cluttered frames: accuracy, id filtering, ROI search and its fallback, NED output."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scene import CAM, MARKER, looking_north, target_at_pixel

from companion.core.geometry import Pose
from companion.core.observer import FullFrameSearch, MarkerObserver, Roi, roi_from_prediction
from companion.core.params import MarkerParams
from companion.core.types import Detection
from svt_world.camera import CameraSimParams, RenderedCamera, project_marker_corners
from svt_world.textures import make_wall_texture


@pytest.fixture(scope="module")
def rendered() -> RenderedCamera:
    return RenderedCamera(CAM, MARKER, CameraSimParams(), np.random.default_rng(7))


@pytest.mark.parametrize(("range_m", "max_rms_m"), [(1.0, 0.008), (2.0, 0.030), (3.0, 0.080)])
def test_range_accuracy_on_cluttered_frames(rendered: RenderedCamera, range_m: float, max_rms_m: float) -> None:
    # GIVEN the marker straight ahead at range_m over a cluttered wall, with small pose perturbations
    # (reference, vision-and-libs.md: ~3 mm at 1 m, ~14 mm at 2 m, ~54 mm at 3 m; lens blur here adds a little)
    obs = MarkerObserver(CAM, MARKER)
    rng = np.random.default_rng(11)
    errs, lateral = [], []
    for _ in range(8):
        p_t = np.array([1.5, rng.uniform(-0.3, 0.3), -1.5 + rng.uniform(-0.2, 0.2)])
        pose = looking_north(tuple(p_t - [range_m, rng.uniform(-0.1, 0.1), 0.0]), *rng.normal(0, 0.03, 3))
        # WHEN the observer runs on the rendered frame
        ob = obs.observe(0.0, rendered.render(pose, p_t), pose, None)
        if ob is None:
            continue
        errs.append(ob.range_m - float(np.linalg.norm(CAM.ned_to_cam(p_t, pose))))
        lateral.append(float(np.linalg.norm((ob.p_ned_m - p_t)[1:])))
    # THEN it finds the marker and the range error is within the reference's accuracy (with slack)
    assert len(errs) >= 7
    assert math.sqrt(float(np.mean(np.square(errs)))) < max_rms_m
    assert max(lateral) < 0.01 * range_m + 0.005


def test_other_ids_are_ignored_and_counted() -> None:
    # GIVEN a target carrying id 3 on a wall that has other ids of the dictionary but no id 0
    d = cv2.aruco.DICT_4X4_50
    wall = make_wall_texture(np.random.default_rng(3), marker_dictionary_id=d, marker_id=0)
    cam3 = RenderedCamera(CAM, MarkerParams(marker_id=3), CameraSimParams(), np.random.default_rng(3), wall=wall)
    pose = looking_north((-0.5, 0.0, -1.5))
    img = cam3.render(pose, np.array([1.0, 0.0, -1.5]))
    # WHEN an observer configured for id 0 looks at it
    obs0 = MarkerObserver(CAM, MARKER)
    # THEN nothing is reported, and the target's id 3 and the wall's markers are counted as ignored
    assert obs0.detect(img, None) is None
    assert obs0.stats.other_ids_ignored >= 2
    # AND an observer configured for id 3 finds it
    det = MarkerObserver(CAM, MarkerParams(marker_id=3)).detect(img, None)
    assert det is not None and det.marker_id == 3
    assert det.p_cam_m[2] == pytest.approx(1.5, abs=0.02)


def _full_and_roi(img: np.ndarray, roi: Roi | None) -> tuple[Detection | None, Detection | None, MarkerObserver]:
    full = MarkerObserver(CAM, MARKER, use_roi=False).detect(img, roi)
    obs = MarkerObserver(CAM, MARKER)
    return full, obs.detect(img, roi), obs


@pytest.mark.parametrize(
    ("u", "v", "depth_m"),
    [
        (320.0, 240.0, 1.0),  # centre
        (40.0, 240.0, 1.5),  # left border: the ROI is clipped by the image
        (600.0, 450.0, 2.0),  # bottom-right corner
        (320.0, 20.0, 2.5),  # top border, small marker
        (250.0, 200.0, 0.45),  # very close: decimated search, corners refined at full resolution
    ],
)
def test_roi_finds_the_marker_where_the_full_frame_does(
    rendered: RenderedCamera, u: float, v: float, depth_m: float
) -> None:
    # GIVEN a frame with the marker at (u, v) and a prediction with 5 cm of uncertainty
    pose = looking_north((-1.0, 0.2, -1.4), 0.05, -0.04, 0.1)
    p_t = target_at_pixel(pose, u, v, depth_m)
    img = rendered.render(pose, p_t)
    roi = roi_from_prediction(CAM, MARKER, p_t + np.array([0.0, 0.02, -0.02]), 0.05, pose)
    assert roi is not None
    # WHEN both the full-frame observer and the ROI observer look
    full, in_roi, obs = _full_and_roi(img, roi)
    # THEN both find it, at the same corners (within 1 px; the reference detector is the full-frame one)
    assert full is not None and in_roi is not None
    assert np.max(np.abs(full.corners_px - in_roi.corners_px)) < 1.0
    assert np.linalg.norm(full.p_cam_m - in_roi.p_cam_m) < 0.01 * depth_m
    # AND it was found inside the ROI, without a full-frame search
    assert obs.stats.roi_hits == 1 and obs.stats.full_frame_searches == 0


def test_roi_after_a_jump_falls_back_to_the_full_frame(rendered: RenderedCamera) -> None:
    # GIVEN the marker on the right of the image but a stale prediction on the left (the target jumped)
    pose = looking_north((-1.0, 0.0, -1.5))
    p_t = target_at_pixel(pose, 520.0, 300.0, 1.8)
    img = rendered.render(pose, p_t)
    stale = roi_from_prediction(CAM, MARKER, target_at_pixel(pose, 120.0, 150.0, 1.8), 0.05, pose)
    assert stale is not None
    # WHEN the observer searches the stale ROI
    full, in_roi, obs = _full_and_roi(img, stale)
    # THEN it misses there, falls back to the full frame and finds the marker where the full frame does
    assert in_roi is not None and full is not None
    assert np.max(np.abs(full.corners_px - in_roi.corners_px)) < 1e-9
    assert obs.stats.roi_misses == 1 and obs.stats.full_frame_searches == 1 and obs.stats.roi_hits == 0
    # AND the next frame, with a fresh prediction, is found in the ROI again
    assert obs.detect(img, roi_from_prediction(CAM, MARKER, p_t, 0.05, pose)) is not None
    assert obs.stats.roi_hits == 1


def test_no_roi_searches_the_full_frame_and_an_empty_frame_gives_none(rendered: RenderedCamera) -> None:
    pose = looking_north((-1.0, 0.0, -1.5))
    p_t = target_at_pixel(pose, 320.0, 240.0, 1.2)
    obs = MarkerObserver(CAM, MARKER)
    assert obs.detect(rendered.render(pose, p_t), None) is not None
    assert obs.stats.full_frame_searches == 1 and obs.stats.roi_hits == 0
    # The target out of view: the ROI misses and so does the full frame.
    away = target_at_pixel(pose, 320.0, 240.0, 1.2) + np.array([0.0, 5.0, 0.0])
    roi = Roi(320.0, 240.0, 60.0, 60.0, 60.0)
    assert obs.detect(rendered.render(pose, away), roi) is None
    assert obs.stats.frames == 2 and obs.stats.detections == 1 and obs.stats.roi_misses == 1


def test_use_roi_false_always_searches_the_full_frame(rendered: RenderedCamera) -> None:
    pose = looking_north((-1.0, 0.0, -1.5))
    p_t = target_at_pixel(pose, 320.0, 240.0, 1.2)
    obs = MarkerObserver(CAM, MARKER, use_roi=False)
    assert obs.detect(rendered.render(pose, p_t), roi_from_prediction(CAM, MARKER, p_t, 0.05, pose)) is not None
    assert obs.stats.roi_hits == 0 and obs.stats.full_frame_searches == 1


def test_roi_from_prediction_geometry() -> None:
    pose = looking_north((0.0, 0.0, -1.5))
    p_t = np.array([2.0, 0.0, -1.5])
    roi = roi_from_prediction(CAM, MARKER, p_t, 0.0, pose, margin_px=0.0)
    assert roi is not None
    assert (roi.u_px, roi.v_px) == pytest.approx((CAM.cx_px, CAM.cy_px))
    # Half-size: the marker's half-diagonal at 2 m.
    assert roi.half_w_px == pytest.approx(CAM.fx_px * MARKER.size_m * math.sqrt(0.5) / 2.0)
    assert roi.marker_side_px == pytest.approx(CAM.fx_px * MARKER.size_m / 2.0)
    # More uncertainty, a bigger window.
    bigger = roi_from_prediction(CAM, MARKER, p_t, 0.2, pose)
    assert bigger is not None and bigger.half_w_px > roi.half_w_px
    # Behind the camera, or far outside the image: no ROI (the caller searches the full frame).
    assert roi_from_prediction(CAM, MARKER, np.array([-2.0, 0.0, -1.5]), 0.05, pose) is None
    assert roi_from_prediction(CAM, MARKER, np.array([2.0, 8.0, -1.5]), 0.05, pose) is None
    assert roi_from_prediction(CAM, MARKER, np.array([np.nan, 0.0, -1.5]), 0.05, pose) is None


def test_roi_clip_and_validation() -> None:
    assert Roi(-5.0, 240.0, 50.0, 50.0).clip(640, 480) == (0, 190, 46, 291)
    assert Roi(-100.0, 240.0, 50.0, 50.0).clip(640, 480) is None
    with pytest.raises(ValueError, match="half-sizes"):
        Roi(1.0, 1.0, 0.0, 5.0)
    with pytest.raises(ValueError, match="finite"):
        Roi(math.nan, 1.0, 5.0, 5.0)
    assert Roi(0, 0, 10, 10, marker_side_px=20).decimation == 1
    assert Roi(0, 0, 10, 10, marker_side_px=100).decimation == 3
    assert Roi(0, 0, 10, 10, marker_side_px=1000).decimation == 4


def test_ned_conversion_with_a_tilted_and_yawed_pose(rendered: RenderedCamera) -> None:
    # GIVEN a pursuer rolled, pitched and yawed, with the marker somewhere off-centre in its image
    pose = looking_north((-0.8, -0.4, -1.2), roll=0.12, pitch=-0.15, yaw=0.35)
    p_t = target_at_pixel(pose, 400.0, 180.0, 1.5)
    img = rendered.render(pose, p_t, marker_normal_ned=(-math.cos(0.35), -math.sin(0.35), 0.0))
    # WHEN observed with that pose at capture
    ob = MarkerObserver(CAM, MARKER).observe(12.5, img, pose, None)
    # THEN the target's NED position is right to within a centimetre or two, with the capture time carried through
    assert ob is not None
    assert ob.t_capture_s == 12.5
    assert np.linalg.norm(ob.p_ned_m - p_t) < 0.02
    # AND observing with the wrong (level) pose puts it clearly elsewhere: the pose is really used
    wrong = MarkerObserver(CAM, MARKER).observe(12.5, img, looking_north((-0.8, -0.4, -1.2)), None)
    assert wrong is not None and np.linalg.norm(wrong.p_ned_m - p_t) > 0.3


def test_to_observation_is_cam_to_ned() -> None:
    pose = Pose.from_euler(np.array([1.0, 2.0, -3.0]), 0.1, -0.2, 0.3)
    det = Detection(0, np.zeros((4, 2)), np.array([0.1, -0.2, 2.0]), 0.1)
    ob = MarkerObserver(CAM, MARKER).to_observation(1.0, det, pose)
    # camera z is body x; rotate by the pose and add its position
    expected = pose.p_ned_m + pose.R_ned_body @ np.array([2.0, 0.1, -0.2])
    assert ob.p_ned_m == pytest.approx(expected)
    assert ob.range_m == pytest.approx(float(np.linalg.norm(det.p_cam_m)))


def test_pose_from_true_corners_is_exact() -> None:
    pose = looking_north((0.0, 0.0, -1.5), 0.05, 0.02, -0.1)
    p_t = target_at_pixel(pose, 200.0, 300.0, 2.2)
    uv, front = project_marker_corners(CAM, pose, p_t, MARKER.size_m)
    assert front
    det = MarkerObserver(CAM, MARKER).pose_from_corners(uv)
    assert det is not None
    assert det.p_cam_m == pytest.approx(CAM.ned_to_cam(p_t, pose), abs=1e-6)
    assert det.reproj_err_px < 1e-6


def test_bad_image_is_rejected() -> None:
    obs = MarkerObserver(CAM, MARKER)
    with pytest.raises(ValueError, match="grey image"):
        obs.detect(np.zeros((480, 640, 3), dtype=np.uint8), None)


def test_coarse_full_frame_search_finds_a_near_marker_and_falls_through_when_asked(rendered: RenderedCamera) -> None:
    pose = looking_north((-1.0, 0.0, -1.5))
    near = rendered.render(pose, target_at_pixel(pose, 200.0, 300.0, 1.5))
    full = MarkerObserver(CAM, MARKER).detect(near, None)
    # GIVEN no ROI and the coarse policy: the half-resolution search finds a near marker, refined at full resolution
    coarse = MarkerObserver(CAM, MARKER, full_frame=FullFrameSearch.COARSE)
    det = coarse.detect(near, None)
    assert full is not None and det is not None
    assert np.max(np.abs(full.corners_px - det.corners_px)) < 1.0
    assert coarse.stats.coarse_searches == 1 and coarse.stats.full_frame_searches == 0
    # GIVEN a frame without the marker: COARSE gives up after the coarse search, COARSE_THEN_FULL searches on
    empty = rendered.render(pose, target_at_pixel(pose, 200.0, 300.0, 1.5) + np.array([0.0, 6.0, 0.0]))
    assert coarse.detect(empty, None) is None
    assert coarse.stats.coarse_searches == 2 and coarse.stats.full_frame_searches == 0
    both = MarkerObserver(CAM, MARKER, full_frame=FullFrameSearch.COARSE_THEN_FULL)
    assert both.detect(empty, None) is None
    assert both.stats.coarse_searches == 1 and both.stats.full_frame_searches == 1
    # AND with a ROI that finds the marker, no full-frame search of either kind happens
    roi = roi_from_prediction(CAM, MARKER, target_at_pixel(pose, 200.0, 300.0, 1.5), 0.05, pose)
    assert both.detect(near, roi) is not None
    assert both.stats.coarse_searches == 1 and both.stats.full_frame_searches == 1 and both.stats.roi_hits == 1
