"""The BUDGETED search policy on rendered, cluttered frames: ROI first, the cheap full-frame search when it misses,
the full detector on the whole frame only as the budget allows; always the corners a full-frame search gives."""

from __future__ import annotations

import numpy as np
import pytest
from scene import CAM, MARKER, looking_north, target_at_pixel

from companion.core.geometry import Pose
from companion.core.observer import ROI_SIGMAS, FullFrameSearch, MarkerObserver, Roi, roi_from_prediction
from svt_world.camera import CameraSimParams, RenderedCamera

BUDGETED = FullFrameSearch.BUDGETED


@pytest.fixture(scope="module")
def rendered() -> RenderedCamera:
    return RenderedCamera(CAM, MARKER, CameraSimParams(), np.random.default_rng(21))


def full_frame(img: np.ndarray) -> np.ndarray | None:
    return MarkerObserver(CAM, MARKER, use_roi=False).find_corners(img, None)


def away(pose: Pose) -> np.ndarray:
    """A target position well outside the view: the frame shows only the cluttered wall."""
    return target_at_pixel(pose, 320.0, 240.0, 1.5) + np.array([0.0, 6.0, 0.0])


@pytest.mark.parametrize(
    ("u", "v", "depth_m"),
    [
        (320.0, 240.0, 1.2),  # centre, near: the two-scale ROI detector
        (30.0, 240.0, 1.5),  # left border: the ROI is clipped by the image
        (612.0, 240.0, 2.0),  # right border
        (320.0, 22.0, 2.6),  # top border, far: the full detector in the ROI
        (320.0, 452.0, 1.8),  # bottom border
        (610.0, 455.0, 2.2),  # bottom-right corner
        (250.0, 200.0, 0.45),  # very close: decimated search, corners refined at full resolution
    ],
)
def test_roi_finds_the_marker_where_the_full_frame_does(
    rendered: RenderedCamera, u: float, v: float, depth_m: float
) -> None:
    # GIVEN a frame with the marker at (u, v) that the full-frame detector finds, and a prediction 3 cm off with a
    # 2 cm sigma. The frame's noise comes from the module's camera, whose state depends on the tests that ran
    # before in this worker; at 0.45 m the full frame misses ~7 % of noise draws, so a few frames are allowed.
    pose = looking_north((-1.0, 0.1, -1.4), 0.04, -0.03, 0.08)
    p_t = target_at_pixel(pose, u, v, depth_m)
    for _ in range(5):
        img = rendered.render(pose, p_t)
        ref = full_frame(img)
        if ref is not None:
            break
    assert ref is not None
    obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED)
    roi = obs.roi_from_prediction(p_t + np.array([0.0, 0.02, -0.02]), 0.02, pose)
    assert roi is not None
    # WHEN the budgeted observer looks
    got = obs.find_corners(img, roi)
    # THEN it finds the marker in the ROI, at the full frame's corners (within 1 px), with no full-frame search
    assert got is not None
    assert np.max(np.abs(got - ref)) < 1.0
    assert obs.stats.roi_hits == 1 and obs.stats.fast_searches == 0 and obs.stats.full_frame_searches == 0


def test_after_a_jump_the_cheap_search_finds_it_with_the_full_frames_corners(rendered: RenderedCamera) -> None:
    # GIVEN the marker on the right but a stale prediction on the left (the target jumped)
    pose = looking_north((-1.0, 0.0, -1.5))
    p_t = target_at_pixel(pose, 520.0, 300.0, 2.4)
    img = rendered.render(pose, p_t)
    ref = full_frame(img)
    obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED)
    stale = obs.roi_from_prediction(target_at_pixel(pose, 120.0, 150.0, 2.4), 0.02, pose)
    # WHEN the observer searches
    got = obs.find_corners(img, stale)
    # THEN the ROI misses, the one-scale search of the frame finds it, and the full detector re-run on a crop gives
    # the full frame's corners (not merely close ones)
    assert ref is not None and got is not None
    assert np.max(np.abs(got - ref)) < 0.05
    s = obs.stats
    assert (s.roi_misses, s.fast_searches, s.fast_hits, s.full_frame_searches) == (1, 1, 1, 0)
    # AND with a fresh prediction the next frame is found in the ROI again
    assert obs.find_corners(img, obs.roi_from_prediction(p_t, 0.02, pose)) is not None
    assert obs.stats.roi_hits == 1


def test_no_prediction_searches_the_whole_frame_cheaply(rendered: RenderedCamera) -> None:
    pose = looking_north((-1.2, 0.0, -1.5))
    img = rendered.render(pose, target_at_pixel(pose, 100.0, 400.0, 1.9))
    ref = full_frame(img)
    obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED)
    got = obs.find_corners(img, None)
    assert ref is not None and got is not None
    assert np.max(np.abs(got - ref)) < 0.05
    assert obs.stats.fast_searches == 1 and obs.stats.full_frame_searches == 0


def test_target_gone_costs_no_full_search_until_the_budget_allows_one(rendered: RenderedCamera) -> None:
    # GIVEN frames without the marker and a wrong prediction (the window lies on empty wall)
    pose = looking_north((-1.0, 0.0, -1.5))
    empty = rendered.render(pose, away(pose))
    obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED, full_search_interval=10)
    wrong = Roi(320.0, 240.0, 60.0, 60.0, 40.0)
    # WHEN 25 frames pass
    results = [obs.find_corners(empty, wrong) for _ in range(25)]
    # THEN nothing is found, every frame got one cheap search and the full detector ran on frames 10 and 20 only
    assert all(r is None for r in results)
    s = obs.stats
    assert s.fast_searches == 25 and s.full_frame_searches == 2 and s.full_searches_skipped == 23
    # AND the ROI was searched only while the marker was not yet lost (3 frames) or the window was small (here)
    assert s.roi_misses == 25


def test_a_wide_stale_window_is_not_searched_once_the_marker_is_lost(rendered: RenderedCamera) -> None:
    pose = looking_north((-1.0, 0.0, -1.5))
    empty = rendered.render(pose, away(pose))
    obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED)
    wide = Roi(320.0, 240.0, 90.0, 90.0, 40.0)  # 180 x 180 px: 10 % of the frame
    for _ in range(6):
        assert obs.find_corners(empty, wide) is None
    assert obs.stats.roi_misses == 3  # the first three frames, then it counts as lost


def test_a_reappearing_marker_is_found_within_two_frames(rendered: RenderedCamera) -> None:
    # GIVEN the marker lost for a while (the lost frames search the top and bottom band alternately)
    pose = looking_north((-1.0, 0.0, -1.5))
    empty = rendered.render(pose, away(pose))
    back_bottom = rendered.render(pose, target_at_pixel(pose, 450.0, 445.0, 2.2))
    back_top = rendered.render(pose, target_at_pixel(pose, 200.0, 30.0, 2.2))
    for back in (back_bottom, back_top):
        for phase in (0, 1):
            obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED)
            for _ in range(8 + phase):
                assert obs.find_corners(empty, None) is None
            # WHEN it comes back at the image border (as a target does that re-enters the view)
            found_at = next((k for k in range(2) if obs.find_corners(back, None) is not None), None)
            # THEN one of the next two frames finds it, with no full-frame search
            assert found_at is not None
            assert obs.stats.full_frame_searches == 0


def test_budgeted_full_search_finds_a_marker_only_the_full_detector_sees_within_the_interval() -> None:
    # GIVEN a marker ~16 px a side (4.6 m): the one-scale search misses it, the full detector finds it
    cam = RenderedCamera(CAM, MARKER, CameraSimParams(), np.random.default_rng(7))
    pose = looking_north((-2.5, 0.0, -1.5))
    small = cam.render(pose, target_at_pixel(pose, 330.0, 240.0, 4.6))
    assert full_frame(small) is not None
    assert (
        MarkerObserver(CAM, MARKER, full_frame=BUDGETED, full_search_interval=10**6).find_corners(small, None) is None
    )
    empty = cam.render(pose, away(pose))
    for lost_before in (0, 3, 9, 25):
        obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED, full_search_interval=10)
        for _ in range(lost_before):
            obs.find_corners(empty, None)
        # WHEN it appears and stays
        found = [obs.find_corners(small, None) is not None for _ in range(10)]
        # THEN the full search finds it within the stated interval of 10 frames, and only once
        assert any(found), lost_before
        assert obs.stats.full_frame_searches == (lost_before + found.index(True) + 1) // 10


def test_use_roi_false_and_full_policy_are_unchanged(rendered: RenderedCamera) -> None:
    pose = looking_north((-1.0, 0.0, -1.5))
    img = rendered.render(pose, target_at_pixel(pose, 320.0, 240.0, 1.5))
    obs = MarkerObserver(CAM, MARKER)  # the default FULL policy
    assert obs.find_corners(img, None) is not None
    assert obs.stats.full_frame_searches == 1 and obs.stats.fast_searches == 0


def test_roi_spans_n_sigma_of_the_prediction() -> None:
    pose = looking_north((-1.0, 0.0, -1.5))
    p_t = target_at_pixel(pose, 320.0, 240.0, 2.0)
    obs = MarkerObserver(CAM, MARKER)
    assert obs.roi_from_prediction(p_t, 0.05, pose) == roi_from_prediction(CAM, MARKER, p_t, ROI_SIGMAS * 0.05, pose)
    one = obs.roi_from_prediction(p_t, 0.05, pose, n_sigma=1.0)
    assert one is not None and one == roi_from_prediction(CAM, MARKER, p_t, 0.05, pose)


def test_full_search_interval_is_validated() -> None:
    with pytest.raises(ValueError, match="full_search_interval"):
        MarkerObserver(CAM, MARKER, full_frame=BUDGETED, full_search_interval=0)


def test_the_policy_is_deterministic(rendered: RenderedCamera) -> None:
    # GIVEN a sequence that tracks, loses and regains the marker
    pose = looking_north((-1.0, 0.0, -1.5))
    frames = [rendered.render(pose, target_at_pixel(pose, 200.0 + 20 * k, 240.0, 2.0)) for k in range(4)]
    frames += [rendered.render(pose, away(pose))] * 5 + frames[:2]

    def run() -> tuple[list[np.ndarray | None], tuple[int, ...]]:
        obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED, full_search_interval=4)
        out, roi = [], None
        for img in frames:
            c = obs.find_corners(img, roi)
            out.append(c)
            roi = None if c is None else Roi(float(c[:, 0].mean()), float(c[:, 1].mean()), 60.0, 60.0, 30.0)
        s = obs.stats
        return out, (s.roi_hits, s.roi_misses, s.fast_searches, s.fast_hits, s.full_frame_searches)

    a, sa = run()
    b, sb = run()
    # THEN two runs give the same corners bit for bit and the same counts
    assert sa == sb
    assert [x is None for x in a] == [x is None for x in b]
    assert all(x is None or (y is not None and np.array_equal(x, y)) for x, y in zip(a, b, strict=True))
    assert sa[0] >= 4 and sa[4] >= 1


def test_a_lagging_prediction_is_caught_around_the_last_sighting(rendered: RenderedCamera) -> None:
    # GIVEN the marker found at (300, 240), then 30 px further on while the prediction lags 90 px behind
    pose = looking_north((-1.0, 0.0, -1.5))
    first = rendered.render(pose, target_at_pixel(pose, 300.0, 240.0, 2.6))
    moved_p = target_at_pixel(pose, 330.0, 250.0, 2.6)
    moved = rendered.render(pose, moved_p)
    obs = MarkerObserver(CAM, MARKER, full_frame=BUDGETED)
    assert obs.find_corners(first, None) is not None
    lagging = obs.roi_from_prediction(target_at_pixel(pose, 240.0, 240.0, 2.6), 0.01, pose)
    # WHEN the next frame is searched with the lagging ROI
    got = obs.find_corners(moved, lagging)
    ref = full_frame(moved)
    # THEN the window around the last sighting finds it, at the full frame's corners, without a frame-wide search
    assert got is not None and ref is not None
    assert np.max(np.abs(got - ref)) < 1.0
    s = obs.stats
    assert (s.roi_misses, s.track_hits, s.fast_searches) == (1, 1, 1)  # the one fast search was the first frame's
