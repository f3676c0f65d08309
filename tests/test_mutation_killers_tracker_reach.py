"""Planted bugs in the tracker's mode machine and in the reach / recovery planning that the older tests let through
(docs/testing.md "Mutation testing"): GIVEN / WHEN / THEN tests that pin the behaviour each bug would break."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.geometry import default_camera
from companion.core.params import Geofence, TargetModelParams, TrackerParams
from companion.core.reach import min_time_to_reach_s, reach_box
from companion.core.tracker import Tracker, TrackerOutput
from companion.core.types import Mode, PursuerState, SwitchReason, TargetEstimate

PURSUER = PursuerState(0.0, np.array([0.5, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
AHEAD = np.array([1.5, 0.0, -1.5])  # 1 m straight ahead of PURSUER: at the wanted offset
AT_ORIGIN = PursuerState(0.0, np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0)  # camera frame = (east, down, north)
MARKER_M = 0.16


def tracker(tm: TargetModelParams | None = None, **kw: float) -> Tracker:
    return Tracker(TrackerParams(**kw), tm or TargetModelParams(), default_camera(), Geofence(), marker_size_m=MARKER_M)


def estimate(
    t: float, p: np.ndarray, v: np.ndarray | None = None, t_upd: float | None = None, P: np.ndarray | None = None
) -> TargetEstimate:
    cov = np.eye(6) * 1e-4 if P is None else P
    return TargetEstimate(t, p, np.zeros(3) if v is None else v, cov, t if t_upd is None else t_upd)


def lose_sideways(tr: Tracker, est_at_loss: TargetEstimate) -> TrackerOutput:
    """Detected at t = 0, then predicted out of view and undetected at t = 0.1: a TARGET_LEFT_VIEW."""
    tr.notify_frame(0.0, True)
    tr.update(0.0, PURSUER, estimate(0.0, AHEAD))
    tr.notify_frame(0.1, False)
    out = tr.update(0.1, PURSUER, est_at_loss)
    assert out.switch is SwitchReason.TARGET_LEFT_VIEW
    return out


RIGHT = np.array([0.0, 1.5, 0.0])  # from AHEAD: 56 deg to the right of the camera axis, out of view


# --- set_params: new parameters take effect, a new target model only when given ---------------------------------
def test_new_tracker_params_move_the_image_margin() -> None:
    """GIVEN a target predicted 30 px inside the image's right edge, in view with the 4 px default margin
    WHEN the parameters are replaced by ones with a 100 px margin
    THEN the next tick predicts it out of view: the margin in force is the new one."""
    cam = default_camera()
    x1 = cam.normalized_bounds(30.0)[1]
    target = PURSUER.p_ned_m + np.array([1.0, x1, 0.0])  # 1 m ahead, 30 px from the right edge
    tr = tracker()
    tr.notify_frame(0.0, True)
    assert tr.update(0.0, PURSUER, estimate(0.0, target)).predicted_in_view is True
    tr.set_params(TrackerParams(image_margin_px=100.0))
    tr.notify_frame(0.01, True)
    assert tr.update(0.01, PURSUER, estimate(0.01, target)).predicted_in_view is False


def test_a_new_target_model_is_used_only_when_one_is_given() -> None:
    """GIVEN a tracker with the default t_R of 1.5 s
    WHEN set_params is given a target model with t_R = 0.5 s, and later new tracker params alone
    THEN the recovery after a loss plans over 0.5 s both times: params alone keep the target model in force."""
    tr = tracker()
    tr.set_params(TrackerParams(), TargetModelParams(t_recovery_s=0.5))
    tr.set_params(TrackerParams(loss_confirm_s=0.04))
    out = lose_sideways(tr, estimate(0.1, AHEAD + RIGHT, t_upd=0.0))
    assert out.mode is Mode.RECOVERY and out.recovery is not None and out.recovery.box.horizon_s == 0.5


# --- the recovery's reach box: the estimate at the loss, widened by its uncertainty, clipped to where targets go ---
SIG_P, SIG_V = 0.1, 0.2  # standard deviations of the estimate at the loss
P_LOSS = np.diag([SIG_P**2] * 3 + [SIG_V**2] * 3)


def widening_m(tm: TargetModelParams, horizon_s: float) -> float:
    """How far the reach box reaches past the position of a target estimated at rest (module doc of reach.py)."""
    n = tm.sigma_widen
    return n * SIG_P + n * SIG_V * horizon_s + 0.5 * tm.a_max_m_s2[0] * horizon_s**2


def test_the_recovery_box_is_the_reach_of_the_estimate_widened_by_its_uncertainty() -> None:
    """GIVEN an estimate at the loss with position and velocity standard deviations of 0.1 m and 0.2 m/s, t_R 0.5 s
    WHEN the target leaves the view and the recovery is planned
    THEN the box reaches n_sigma (2) deviations of each, plus a_max t_R^2 / 2, past the position on every side."""
    tm = TargetModelParams(t_recovery_s=0.5)
    p = AHEAD + RIGHT
    out = lose_sideways(tracker(tm), estimate(0.1, p, t_upd=0.0, P=P_LOSS))
    assert out.recovery is not None
    w = widening_m(tm, 0.5)
    np.testing.assert_allclose(out.recovery.box.lo_ned_m, p - w, atol=1e-12)
    np.testing.assert_allclose(out.recovery.box.hi_ned_m, p + w, atol=1e-12)


@pytest.mark.parametrize("arena", ["room", None])
def test_the_recovery_box_is_clipped_to_the_arena_or_outdoors_to_the_ground(arena: str | None) -> None:
    """GIVEN a target lost 0.3 m above the ground near the room's north-east corner, t_R 1.5 s
    WHEN the recovery is planned
    THEN its box ends at the room's walls and floor (the target cannot pass them); with no arena (outdoors) only
    the ground bounds it."""
    tm = TargetModelParams() if arena == "room" else TargetModelParams(arena=None)
    p = np.array([1.5, 1.5, -0.3])
    out = lose_sideways(tracker(tm), estimate(0.1, p, t_upd=0.0, P=P_LOSS))
    assert out.recovery is not None
    w = widening_m(tm, 1.5)
    want_hi = [2.8, 2.7, 0.0] if arena == "room" else [p[0] + w, p[1] + w, 0.0]
    np.testing.assert_allclose(out.recovery.box.hi_ned_m, want_hi, atol=1e-12)
    np.testing.assert_allclose(out.recovery.box.lo_ned_m[:2], p[:2] - w, atol=1e-12)


def test_the_recovery_box_stops_at_the_rooms_low_walls_and_ceiling() -> None:
    """GIVEN a target lost 2.7 m up near the room's south-west corner, t_R 1.5 s
    WHEN the recovery is planned
    THEN its box ends at the south and west walls and at the 3 m ceiling."""
    p = np.array([-1.5, -1.5, -2.7])
    out = lose_sideways(tracker(), estimate(0.1, p, t_upd=0.0, P=P_LOSS))
    assert out.recovery is not None
    np.testing.assert_allclose(out.recovery.box.lo_ned_m, [-2.8, -2.7, -3.0], atol=1e-12)
    w = widening_m(TargetModelParams(), 1.5)
    np.testing.assert_allclose(out.recovery.box.hi_ned_m[:2], p[:2] + w, atol=1e-12)


def test_a_variance_rounded_below_zero_still_gives_a_finite_recovery() -> None:
    """GIVEN an estimate whose covariance has a variance of -1e-12 (a filter's rounding)
    WHEN the target is lost and the recovery planned
    THEN the plan is finite and the box that of a zero deviation there: no NaN reaches the pose."""
    P = P_LOSS.copy()
    P[0, 0] = -1e-12
    out = lose_sideways(tracker(), estimate(0.1, AHEAD + RIGHT, t_upd=0.0, P=P))
    assert out.mode is Mode.RECOVERY and out.recovery is not None
    assert np.all(np.isfinite(out.recovery.pose_ned_m)) and np.all(np.isfinite(out.v_cmd_ned_m_s))
    assert np.all(np.isfinite(out.recovery.box.lo_ned_m)) and np.all(np.isfinite(out.recovery.box.hi_ned_m))


# --- the visibility criterion: does everywhere the target can have gone since its last detection fit the image? --
def fits(tr: Tracker, p: np.ndarray, *, t: float = 0.0, t_upd: float = 0.0, v=None, P=None) -> bool:
    """The tracker's reach-in-view check for an estimate at p (seen from a level camera at the origin, facing north:
    camera x, y, z = east, down, north)."""
    return tr._reach_in_view(t, estimate(t, p, v=v, t_upd=t_upd, P=np.zeros((6, 6)) if P is None else P), AT_ORIGIN)


def test_the_reach_grows_with_the_time_since_the_last_update_not_since_time_zero() -> None:
    """GIVEN a target at rest 1 m straight ahead, last updated at t = 100 s
    WHEN the reach is checked 0.1 s later, and 3 s later
    THEN after 0.1 s it fits the image (it cannot have gone far), after 3 s it does not (a_max t^2 / 2 = 9 m)."""
    tr = tracker()
    assert fits(tr, np.array([1.0, 0.0, 0.0]), t=100.1, t_upd=100.0)
    assert not fits(tr, np.array([1.0, 0.0, 0.0]), t=103.0, t_upd=100.0)


def test_a_variance_rounded_below_zero_does_not_make_the_reach_leave_the_image() -> None:
    """GIVEN a target 1 m ahead with a variance of -1e-12 (rounding), WHEN the reach is checked right after its update,
    THEN it fits: the variance counts as zero, not as NaN (which would fail every comparison)."""
    P = np.zeros((6, 6))
    P[1, 1] = -1e-12
    assert fits(tracker(), np.array([1.0, 0.0, 0.0]), P=P)


def test_velocity_uncertainty_alone_can_take_the_reach_out_of_the_image() -> None:
    """GIVEN a target 1 m ahead, known in position, last updated 0.1 s ago
    WHEN its velocity is well known, or uncertain by 3 m/s (n_sigma 2: 0.6 m in 0.1 s)
    THEN the reach fits in the first case and not in the second."""
    tr = tracker()
    p = np.array([1.0, 0.0, 0.0])
    assert fits(tr, p, t=0.1)
    assert not fits(tr, p, t=0.1, P=np.diag([0.0, 0.0, 0.0, 9.0, 9.0, 9.0]))


def test_a_reach_that_extends_behind_the_camera_is_not_in_view() -> None:
    """GIVEN a target 1 m ahead whose range is uncertain by 1 m (n_sigma 2: from 1 m behind to 3 m ahead), right on
    the camera axis, WHEN the reach is checked, THEN it is not in view: part of it is behind the camera."""
    assert not fits(tracker(), np.array([1.0, 0.0, 0.0]), P=np.diag([1.0, 0, 0, 0, 0, 0]))


EDGES = [(0, -1), (0, 1), (1, -1), (1, 1)]  # (camera axis x / y, low / high edge)
EDGE_IDS = ["left", "right", "top", "bottom"]


def at_image_point(axis: int, coord: float, depth_m: float) -> np.ndarray:
    """The NED point at depth_m ahead of the origin camera whose normalised image coordinate on axis is coord."""
    q = np.array([0.0, 0.0, depth_m])
    q[axis] = coord * depth_m
    return np.array([q[2], q[0], q[1]])


@pytest.mark.parametrize(("axis", "side"), EDGES, ids=EDGE_IDS)
def test_the_whole_marker_must_fit_inside_each_edge_of_the_image(axis: int, side: int) -> None:
    """GIVEN a 0.16 m marker 2 m ahead (half size 0.04 in normalised image coordinates), known exactly, near one edge
    WHEN its centre is 0.06 inside that edge, or 0.02 inside it (the marker straddles the edge)
    THEN the first fits the image and the second does not, whichever edge it is."""
    tr = tracker()
    edge = default_camera().normalized_bounds(TrackerParams().image_margin_px)[2 * axis + (side > 0)]
    assert fits(tr, at_image_point(axis, edge - side * 0.06, 2.0))
    assert not fits(tr, at_image_point(axis, edge - side * 0.02, 2.0))


@pytest.mark.parametrize(("axis", "side"), EDGES, ids=EDGE_IDS)
def test_a_marker_touching_an_edge_of_the_image_margin_is_in_view(axis: int, side: int) -> None:
    """GIVEN a marker 1 m ahead, known exactly, whose edge lies exactly on an edge of the margin-shrunk image
    WHEN the reach is checked, THEN it is in view: the margin is inclusive, as in the per-tick view check."""
    edge = default_camera().normalized_bounds(TrackerParams().image_margin_px)[2 * axis + (side > 0)]
    half = 0.5 * MARKER_M / 1.0
    c = edge - side * half
    for _ in range(4):  # the float nearest the exact touch: step by one ulp until it lands on the edge
        if c + side * half == edge:
            break
        c = math.nextafter(c, math.inf if c + side * half < edge else -math.inf)
    assert c + side * half == edge
    assert fits(tracker(), at_image_point(axis, c, 1.0))


# --- the mode machine: what counts as a detection, a reacquisition, a stall and a confirmed loss ------------------
def test_an_estimate_without_any_detection_keeps_the_tracker_idle() -> None:
    """GIVEN a fresh tracker that has processed only frames without a detection
    WHEN it gets a finite estimate (a filter predicting from nothing)
    THEN it stays IDLE, commands nothing and predicts nothing: tracking starts at a first detection."""
    tr = tracker()
    tr.notify_frame(0.0, False)
    out = tr.update(0.0, PURSUER, estimate(0.0, AHEAD))
    assert out.mode is Mode.IDLE and out.switch is None and out.predicted_in_view is None
    np.testing.assert_array_equal(out.v_cmd_ned_m_s, 0.0)
    assert tr.recoveries == 0


def test_the_tracker_counts_its_recoveries_and_drops_the_plan_on_reacquiring() -> None:
    """GIVEN a fresh tracker
    WHEN it loses the target, reacquires it, and loses it again
    THEN it has counted one recovery after the first loss and two after the second (none before); and while it
    tracks in between, its output carries no recovery plan."""
    tr = tracker()
    assert tr.recoveries == 0
    lose_sideways(tr, estimate(0.1, AHEAD + RIGHT, t_upd=0.0))
    assert tr.recoveries == 1
    tr.notify_frame(0.2, True)
    out = tr.update(0.2, PURSUER, estimate(0.2, AHEAD))
    assert out.mode is Mode.VISUAL and out.recovery is None
    tr.notify_frame(0.3, False)
    assert tr.update(0.3, PURSUER, estimate(0.3, AHEAD + RIGHT, t_upd=0.2)).mode is Mode.RECOVERY
    assert tr.recoveries == 2


def test_a_frame_with_the_newest_capture_time_still_counts() -> None:
    """GIVEN an undetected frame captured at t = 0.2 in RECOVERY
    WHEN a detection with the same capture time is reported (the same instant, another report of it)
    THEN it counts as the newest frame and the target is reacquired; an older one would not count."""
    tr = tracker()
    lose_sideways(tr, estimate(0.1, AHEAD + RIGHT, t_upd=0.0))
    tr.notify_frame(0.2, False)
    tr.notify_frame(0.2, True)
    out = tr.update(0.2, PURSUER, estimate(0.2, AHEAD))
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.REACQUIRED


def test_a_detection_followed_by_a_newer_undetected_frame_does_not_reacquire() -> None:
    """GIVEN a recovery under way
    WHEN a frame detects the target and a newer frame, before the next tick, does not
    THEN the tracker stays in RECOVERY: the newest frame says the target is not in view (again)."""
    tr = tracker()
    lose_sideways(tr, estimate(0.1, AHEAD + RIGHT, t_upd=0.0))
    tr.notify_frame(0.12, True)
    tr.notify_frame(0.13, False)
    out = tr.update(0.14, PURSUER, estimate(0.14, AHEAD, t_upd=0.12))
    assert out.mode is Mode.RECOVERY and out.switch is None


def test_a_detection_captured_at_the_instant_of_the_loss_reacquires() -> None:
    """GIVEN the target lost at the tick of t = 0.1
    WHEN a frame captured at t = 0.1 turns out to hold a detection (processed after that tick)
    THEN the next tick reacquires: the detection is not older than the loss."""
    tr = tracker()
    lose_sideways(tr, estimate(0.1, AHEAD + RIGHT, t_upd=0.0))
    tr.notify_frame(0.1, True)
    out = tr.update(0.11, PURSUER, estimate(0.11, AHEAD, t_upd=0.1))
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.REACQUIRED


def test_the_last_detection_before_a_camera_stall_does_not_reacquire() -> None:
    """GIVEN a camera that stopped after its last detection at t = 0, so that the tracker lost the target at 0.35 s
    WHEN later ticks come with a valid estimate and still no frame
    THEN the tracker stays in RECOVERY: the detection it lost the target after does not bring it back."""
    tr = tracker(detection_timeout_s=0.3, frame_timeout_s=0.25)
    tr.notify_frame(0.0, True)
    tr.update(0.0, PURSUER, estimate(0.0, AHEAD))
    out = tr.update(0.35, PURSUER, estimate(0.35, AHEAD, t_upd=0.0))
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.DETECTION_TIMEOUT
    for t in (0.4, 0.6, 1.0):
        out = tr.update(t, PURSUER, estimate(t, AHEAD, t_upd=0.0))
        assert out.mode is Mode.RECOVERY and out.switch is None


def test_outside_visual_mode_nothing_is_predicted_in_view() -> None:
    """GIVEN a tracker recovering, WHEN it ticks, THEN its output predicts nothing (None), neither in nor out."""
    tr = tracker()
    lose_sideways(tr, estimate(0.1, AHEAD + RIGHT, t_upd=0.0))
    assert tr.update(0.12, PURSUER, estimate(0.12, AHEAD + RIGHT, t_upd=0.0)).predicted_in_view is None


def test_after_an_invalid_estimate_the_next_detection_reacquires() -> None:
    """GIVEN a tracker that went LOST on a NaN estimate at t = 0.01
    WHEN the target is detected again with a valid estimate
    THEN it is reacquired."""
    tr = tracker()
    tr.notify_frame(0.0, True)
    tr.update(0.0, PURSUER, estimate(0.0, AHEAD))
    tr.notify_frame(0.01, True)
    assert tr.update(0.01, PURSUER, estimate(0.01, np.array([math.nan, 0.0, -1.5]))).mode is Mode.LOST
    tr.notify_frame(0.02, True)
    out = tr.update(0.02, PURSUER, estimate(0.02, AHEAD))
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.REACQUIRED


T0 = 100.0  # clock values far from zero: a sum of two times instead of a difference shows


def test_a_pause_between_frames_counts_as_undetected_only_past_the_frame_timeout() -> None:
    """GIVEN a detection at T0, then no frame at all, frame timeout 0.25 s, detection timeout 0.15 s
    WHEN ticks come 0.2 s and exactly 0.25 s later, and then 0.3 s later
    THEN the first two stay VISUAL (the camera may just be slow: the frame timeout is not passed), the last is a
    DETECTION_TIMEOUT (the 0.3 s since the detection count as undetected)."""
    tr = tracker(detection_timeout_s=0.15, frame_timeout_s=0.25)
    tr.notify_frame(T0, True)
    tr.update(T0, PURSUER, estimate(T0, AHEAD))
    for dt in (0.2, 0.25):
        out = tr.update(T0 + dt, PURSUER, estimate(T0 + dt, AHEAD, t_upd=T0))
        assert out.mode is Mode.VISUAL and out.switch is None
    out = tr.update(T0 + 0.3, PURSUER, estimate(T0 + 0.3, AHEAD, t_upd=T0))
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.DETECTION_TIMEOUT


def test_a_stall_counts_the_time_since_the_last_detection() -> None:
    """GIVEN a detection at T0, then no frame, frame timeout 0.1 s, detection timeout 0.3 s
    WHEN a tick comes 0.2 s later (a stall, within the detection timeout) and one 0.31 s later
    THEN the first coasts in VISUAL and the second is a DETECTION_TIMEOUT."""
    tr = tracker(detection_timeout_s=0.3, frame_timeout_s=0.1)
    tr.notify_frame(T0, True)
    tr.update(T0, PURSUER, estimate(T0, AHEAD))
    out = tr.update(T0 + 0.2, PURSUER, estimate(T0 + 0.2, AHEAD, t_upd=T0))
    assert out.mode is Mode.VISUAL and out.switch is None
    out = tr.update(T0 + 0.31, PURSUER, estimate(T0 + 0.31, AHEAD, t_upd=T0))
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.DETECTION_TIMEOUT


WIDE = np.eye(6) * 1.0  # 1 m, 1 m/s standard deviations: the target may be anywhere


@pytest.mark.parametrize(
    ("p", "P", "reason"),
    [(AHEAD + RIGHT, None, SwitchReason.TARGET_LEFT_VIEW), (AHEAD, WIDE, SwitchReason.REACH_LEFT_VIEW)],
    ids=["left-view", "reach-left-view"],
)
def test_a_loss_is_confirmed_after_exactly_loss_confirm_s(p: np.ndarray, P: np.ndarray | None, reason) -> None:
    """GIVEN loss_confirm_s = 0.25 and a target predicted out of view (or whose reach no longer fits the image)
    WHEN the undetected time reaches exactly 0.25 s (a frame at 0.25 s after the detection at 0)
    THEN the loss is confirmed at that frame; the recovery times out into SEARCH only once more than
    1.5 t_R = 2.25 s have passed since it (not at 2.25 s exactly), and the search into LOST only after more than
    search_timeout_s = 6 s; the search's box grows with the time since the loss, t_R + 2.5 s at 2.75 s, up to
    search_horizon_max_s (5 s)."""
    tr = tracker(loss_confirm_s=0.25, search_horizon_max_s=5.0)
    tr.notify_frame(0.0, True)
    tr.update(0.0, PURSUER, estimate(0.0, AHEAD))
    tr.notify_frame(0.25, False)
    out = tr.update(0.25, PURSUER, estimate(0.25, p, t_upd=0.0, P=P))
    assert out.mode is Mode.RECOVERY and out.switch is reason
    expect_modes(tr, [(2.4, Mode.RECOVERY), (2.5, Mode.RECOVERY)])
    out = tr.update(2.75, PURSUER, None)
    assert out.mode is Mode.SEARCH and out.recovery is not None and out.recovery.box.horizon_s == 1.5 + 2.5
    out = tr.update(8.75, PURSUER, None)
    assert out.mode is Mode.SEARCH and out.recovery is not None and out.recovery.box.horizon_s == 5.0
    out = tr.update(8.76, PURSUER, None)
    assert out.mode is Mode.LOST and out.switch is SwitchReason.SEARCH_TIMEOUT and out.recovery is None


def expect_modes(tr: Tracker, ticks: list[tuple[float, Mode]]) -> None:
    for t, mode in ticks:
        assert tr.update(t, PURSUER, None).mode is mode, t


def test_no_detection_for_exactly_the_detection_timeout_is_a_loss() -> None:
    """GIVEN detection timeout 0.5 s and a target at rest straight ahead, known well enough to stay in view
    WHEN the undetected time reaches exactly 0.5 s
    THEN it is a DETECTION_TIMEOUT at that tick, and the recovery lasts 1.5 t_R from it."""
    tr = tracker(detection_timeout_s=0.5)
    tr.notify_frame(0.0, True)
    tr.update(0.0, PURSUER, estimate(0.0, AHEAD))
    tr.notify_frame(0.5, False)
    out = tr.update(0.5, PURSUER, estimate(0.5, AHEAD, t_upd=0.0))
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.DETECTION_TIMEOUT
    expect_modes(tr, [(2.74, Mode.RECOVERY), (2.76, Mode.SEARCH)])


# --- the per-tick view check of the prediction -------------------------------------------------------------------
def predicted_in_view(p: np.ndarray) -> bool:
    """The VISUAL tick's in-view prediction for a target estimated at p, from the level camera at the origin."""
    tr = tracker()
    tr.notify_frame(0.0, True)
    out = tr.update(0.0, AT_ORIGIN, estimate(0.0, p))
    assert out.predicted_in_view is not None
    return out.predicted_in_view


@pytest.mark.parametrize(("axis", "side"), EDGES, ids=EDGE_IDS)
def test_a_prediction_exactly_on_an_edge_of_the_margin_is_in_view(axis: int, side: int) -> None:
    """GIVEN a target predicted 1 m ahead exactly on an edge of the margin-shrunk image, WHEN the VISUAL tick checks
    the view, THEN it is in view (the edges are inclusive); one step of 0.01 beyond it is not."""
    edge = default_camera().normalized_bounds(TrackerParams().image_margin_px)[2 * axis + (side > 0)]
    assert predicted_in_view(at_image_point(axis, edge, 1.0))
    assert not predicted_in_view(at_image_point(axis, edge + side * 0.01, 1.0))


def test_a_target_at_the_lens_is_not_in_view() -> None:
    """GIVEN a target predicted on the camera axis 1 micrometre in front of the lens (or at it)
    WHEN the VISUAL tick checks the view, THEN it is not in view: nothing that close is imaged."""
    assert not predicted_in_view(np.array([1e-6, 0.0, 0.0]))
    assert not predicted_in_view(np.zeros(3))
    assert predicted_in_view(np.array([0.5, 0.0, 0.0]))


# --- the visual law's feed-forward: the paper's velocity, or the lead law's velocity and acceleration ------------
@pytest.mark.parametrize("law", ["paper", "lead"])
def test_the_visual_law_feeds_forward_the_acceleration_only_when_it_leads(law: str) -> None:
    """GIVEN a target at the wanted offset, moving at (0, 0.5, 0) m/s and accelerating at (0, 2, -1) m/s^2
    WHEN the visual command is computed with the paper's law, or with the lead law (tau 0.65 s, jerk 20 m/s^3)
    THEN the paper's law feeds forward the velocity alone, the lead law v + tau a + a |a| / (2 j) (lead.py)."""
    tr = tracker(visual_law=law)
    v_t, a_t = np.array([0.0, 0.5, 0.0]), np.array([0.0, 2.0, -1.0])
    est = TargetEstimate(0.0, AHEAD, v_t, np.eye(6) * 1e-4, 0.0, a_ned_m_s2=a_t, P_a=np.eye(3) * 1e-4)
    tr.notify_frame(0.0, True)
    v = tr.update(0.0, PURSUER, est).v_cmd_ned_m_s
    want = v_t if law == "paper" else v_t + 0.65 * a_t + a_t * np.abs(a_t) / (2 * 20.0)
    np.testing.assert_allclose(v, want, atol=1e-12)


# --- the recovery's flight to its pose ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("dist_m", "speed_m_s"),
    [
        (10.0, 3.0),  # far: the pursuer's speed limit
        (1.0, math.sqrt(3.0 * 1.0)),  # braking distance: sqrt(2 (a/2) d), a = 3 m/s^2
        (0.1, 2 * 1.5 * 0.1),  # close: the position gain, 2 k d
        (1e-6, 2 * 1.5 * 1e-6),  # a micrometre away: still approached
    ],
)
def test_the_recovery_flies_straight_at_its_pose_slowing_to_stop_there(dist_m: float, speed_m_s: float) -> None:
    """GIVEN a pursuer away from the origin and a recovery pose dist_m from it along a slanted direction
    WHEN the command towards the pose is computed
    THEN it points straight at the pose, at the least of the speed limit (3 m/s), sqrt(2 (a/2) d) and 2 k d."""
    tr = tracker()
    u = np.array([2.0, -1.0, 2.0]) / 3.0
    p0 = np.array([1.0, 0.5, -1.5])
    pursuer = PursuerState(0.0, p0, np.zeros(3), 0.0, 0.0, 0.0)
    v = tr._goto_command(pursuer, p0 + dist_m * u)
    np.testing.assert_allclose(v, speed_m_s * u, rtol=1e-6)


def test_at_its_pose_the_recovery_holds() -> None:
    """GIVEN a pursuer at the recovery pose, or less than a micrometre from it, WHEN the command is computed, THEN it
    is zero; exactly a micrometre away it is not (the pose is still approached, at 2 k d)."""
    tr = tracker()
    pursuer = PursuerState(0.0, np.array([1.0, 0.5, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(tr._goto_command(pursuer, pursuer.p_ned_m), 0.0)
    np.testing.assert_array_equal(tr._goto_command(pursuer, pursuer.p_ned_m + np.array([5e-7, 0.0, 0.0])), 0.0)
    np.testing.assert_allclose(tr._goto_command(AT_ORIGIN, np.array([1e-6, 0.0, 0.0])), [3e-6, 0.0, 0.0], rtol=1e-9)


# --- capture times that differ by clock rounding (within a nanosecond) are one instant ----------------------------
def test_a_detection_a_nanosecond_before_the_newest_frame_counts_as_new() -> None:
    """GIVEN a recovery under way
    WHEN a detection is captured 1 ns before an undetected frame (one instant, up to the clock's rounding)
    THEN the detection counts as the newest frame's, and the target is reacquired."""
    tr = tracker()
    lose_sideways(tr, estimate(0.1, AHEAD + RIGHT, t_upd=0.0))
    t_frame = 0.2
    tr.notify_frame(t_frame - 1e-9, True)
    tr.notify_frame(t_frame, False)
    out = tr.update(t_frame, PURSUER, estimate(t_frame, AHEAD))
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.REACQUIRED


def test_a_detection_a_nanosecond_before_the_loss_reacquires() -> None:
    """GIVEN a camera that stalled after a detection at 0, so that the tracker lost the target at the 0.35 s tick
    WHEN a frame arrives, captured 1 ns before that tick (the same instant, up to rounding), with a detection
    THEN the next tick reacquires: it is not older than the loss."""
    tr = tracker(detection_timeout_s=0.3, frame_timeout_s=0.25)
    tr.notify_frame(0.0, True)
    tr.update(0.0, PURSUER, estimate(0.0, AHEAD))
    t_loss = 0.35
    assert tr.update(t_loss, PURSUER, estimate(t_loss, AHEAD, t_upd=0.0)).mode is Mode.RECOVERY
    tr.notify_frame(t_loss - 1e-9, True)
    out = tr.update(0.36, PURSUER, estimate(0.36, AHEAD))
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.REACQUIRED


# --- the reach box itself ----------------------------------------------------------------------------------------
BOX_LO, BOX_HI = np.array([1.0, -0.5, -2.0]), np.array([2.0, 0.5, -1.0])


def test_a_box_has_every_combination_of_its_bounds_as_corners() -> None:
    """GIVEN a box, WHEN its corners are listed, THEN they are the 8 distinct points whose every coordinate is the
    box's low or high bound on that axis."""
    from itertools import product

    from companion.core.reach import ReachBox

    corners = ReachBox(BOX_LO, BOX_HI, 1.0).corners()
    want = set(product([1.0, 2.0], [-0.5, 0.5], [-2.0, -1.0]))
    assert corners.shape == (8, 3) and {tuple(c) for c in corners.tolist()} == want


@pytest.mark.parametrize(
    ("p", "inside"),
    [
        ([1.5, 0.0, -1.5], True),  # the centre
        ([1.0, -0.5, -2.0], True),  # the low corner
        ([2.0, 0.5, -1.0], True),  # the high corner
        ([2.0 + 5e-10, 0.0, -1.5], True),  # beyond a face by less than the 1e-9 m tolerance
        (list(BOX_LO - 1e-9), True),  # beyond the low corner by the tolerance exactly
        (list(BOX_HI + 1e-9), True),  # beyond the high corner by the tolerance exactly
        ([2.0 + 1e-6, 0.0, -1.5], False),  # beyond the north face
        ([1.0 - 1e-6, 0.0, -1.5], False),  # beyond the south face
        ([1.5, 0.5 + 1e-6, -1.5], False),  # beyond the east face only
        ([1.5, 0.0, -2.0 - 1e-6], False),  # above the box only
        ([3, 0, -1], False),  # integers, outside
        ([1, 0, -2], True),  # integers, on the faces
    ],
)
def test_a_box_contains_its_points_and_its_faces_only(p: list[float], inside: bool) -> None:
    """GIVEN a box, WHEN a point inside, on a face (within 1e-9 m) or just outside on one axis is tested,
    THEN only the first two are contained."""
    from companion.core.reach import ReachBox

    assert ReachBox(BOX_LO, BOX_HI, 1.0).contains(p) is inside


@pytest.mark.parametrize("horizon", [-1.0, math.inf, math.nan])
def test_a_negative_or_non_finite_horizon_is_refused_by_name(horizon: float) -> None:
    """GIVEN a reach horizon below zero, infinite or NaN, WHEN a reach box is asked for, THEN a ValueError says what
    is wrong and with which value (no box that would silently hold everything, or nothing)."""
    with pytest.raises(ValueError, match=rf"^reach horizon must be >= 0 s, got {horizon}$"):
        reach_box(np.zeros(3), np.zeros(3), (1.0, 1.0, 1.0), horizon)


def test_a_zero_horizon_is_the_point_itself() -> None:
    """GIVEN a horizon of zero, WHEN the box is asked for, THEN it is the start position alone."""
    box = reach_box(np.array([1.0, 2.0, -1.0]), np.array([3.0, 0.0, 0.0]), (2.0, 2.0, 2.0), 0.0)
    np.testing.assert_array_equal(box.lo_ned_m, [1.0, 2.0, -1.0])
    np.testing.assert_array_equal(box.hi_ned_m, [1.0, 2.0, -1.0])


def test_deviations_widen_the_box_only_by_the_number_of_them_asked_for() -> None:
    """GIVEN position and velocity deviations, WHEN a reach box is asked for without n_sigma, THEN it is the box
    without them (n_sigma defaults to 0); with n_sigma = 1 it grows by one of each."""
    p0, v0, a = np.zeros(3), np.zeros(3), (1.0, 1.0, 1.0)
    plain = reach_box(p0, v0, a, 1.0)
    given = reach_box(p0, v0, a, 1.0, sigma_p_m=np.full(3, 0.1), sigma_v_m_s=np.full(3, 0.2))
    one = reach_box(p0, v0, a, 1.0, sigma_p_m=np.full(3, 0.1), sigma_v_m_s=np.full(3, 0.2), n_sigma=1.0)
    np.testing.assert_array_equal(given.hi_ned_m, plain.hi_ned_m)
    np.testing.assert_array_equal(given.lo_ned_m, plain.lo_ned_m)
    np.testing.assert_allclose(one.hi_ned_m - plain.hi_ned_m, 0.1 + 0.2 * 1.0)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_fast_uncertain_target_may_still_be_where_it_was_seen(sign: float) -> None:
    """GIVEN a target at the origin moving at 2 m/s (north, or south), known to 0.1 m, n_sigma 2, a_max 1, T = 1 s
    WHEN its reach box is computed
    THEN behind it the box reaches back to where it was minus its position uncertainty (0.2 m: at t = 0 it is
    there), and ahead to 2 m + 0.5 m + 0.2 m."""
    box = reach_box(np.zeros(3), np.array([sign * 2.0, 0.0, 0.0]), (1.0, 1.0, 1.0), 1.0,
                    sigma_p_m=np.full(3, 0.1), sigma_v_m_s=np.zeros(3), n_sigma=2.0)  # fmt: skip
    behind, ahead = (box.lo_ned_m[0], box.hi_ned_m[0]) if sign > 0 else (-box.hi_ned_m[0], -box.lo_ned_m[0])
    assert behind == pytest.approx(-0.2) and ahead == pytest.approx(2.7)


# --- the pursuer's shortest time to a pose along one axis (Definition 1) ------------------------------------------
@pytest.mark.parametrize(
    ("d_m", "v0_m_s", "expected_s"),
    [
        # towards the goal too fast to stop in time: stop (2/3 s), then come back the 4/6 - 0.5 m overshot
        (0.5, 2.0, 2 / 3 + 2 * math.sqrt((4 / 6 - 0.5) / 3)),
        # at the goal, moving: stop, and come back the 4/6 m
        (0.0, 2.0, 2 / 3 + 2 * math.sqrt((4 / 6) / 3)),
        # slowly past it: 0.8 m/s stops in 0.64/6 m, beyond the 0.05 m left
        (0.05, 0.8, 0.8 / 3 + 2 * math.sqrt((0.64 / 6 - 0.05) / 3)),
        # from rest, a short way: accelerate half-way, brake half-way
        (0.1, 0.0, 2 * math.sqrt(0.1 / 3)),
        # faster than the pursuer may fly: counted from its speed limit, 3 m/s, already cruising
        (10.0, 5.0, 3 / 3 + (10.0 - 1.5) / 3),
        (10.0, -5.0, 6 / 3 + 3 / 3 + (10.0 - 1.5) / 3),
        # from 1 m/s towards: ramp up to 3 m/s (4/3 m), cruise, brake (1.5 m)
        (10.0, 1.0, 2 / 3 + 3 / 3 + (10.0 - 4 / 3 - 1.5) / 3),
        # short: accelerate from 1 m/s to the peak sqrt(a d + v0^2 / 2), brake from it
        (1.0, 1.0, (2 * math.sqrt(3.5) - 1) / 3),
        # behind, moving away from it: the same as ahead, moving away
        (-1.0, 1.0, (2 * math.sqrt(3.5) + 1) / 3),
        (-1.0, -2.0, (2 * math.sqrt(5.0) - 2) / 3),
    ],
)
def test_the_shortest_time_to_a_pose_from_a_moving_start(d_m: float, v0_m_s: float, expected_s: float) -> None:
    """GIVEN a distance along an axis and a start speed, v_max = a_max = 3
    WHEN the shortest time to arrive there at rest is computed
    THEN it is the bang-bang (or bang-cruise-bang) profile's, overshoot and speed limit included."""
    assert min_time_to_reach_s(d_m, v0_m_s, 3.0, 3.0) == pytest.approx(expected_s, rel=1e-12)


# --- the recovery pose and its recoverability check --------------------------------------------------------------
NO_FENCE = Geofence(-1e3, 1e3, -1e3, 1e3, -1e3, 1e3)
POINT = np.array([1.5, 0.0, -1.5])  # a target known exactly: its reach box is this point


def plan(box, p_pursuer, v_pursuer=None, fence=NO_FENCE, fence_margin_m=0.0, t_r=1.5, v_max=3.0, a_max=2.0):
    from companion.core.reach import plan_recovery

    v = np.zeros(3) if v_pursuer is None else np.asarray(v_pursuer, dtype=float)
    return plan_recovery(
        box, default_camera(), 0.0, fence, np.asarray(p_pursuer, dtype=float), v, t_recovery_s=t_r, margin_px=10,
        fence_margin_m=fence_margin_m, v_max_m_s=v_max, a_max_m_s2=a_max,
    )  # fmt: skip


def pixel_of(p_ned: np.ndarray, pose_ned: np.ndarray) -> np.ndarray:
    from companion.core.geometry import Pose, rot_z

    uv, front = default_camera().project_ned(np.atleast_2d(p_ned), Pose(pose_ned, rot_z(0.0)))
    assert front.all()
    return uv[0]


@pytest.mark.parametrize(
    ("p_pursuer", "pixel"),
    [
        ([0.0, 0.0, -1.5], [320.0, 240.0]),  # straight behind: no need to move sideways
        ([0.0, 1.0, -1.5], [10.0, 240.0]),  # 1 m to the east: moves west only until the point is at the margin
        ([0.0, -1.0, -1.5], [629.0, 240.0]),  # to the west: the point ends at the right margin (639 - 10)
        ([0.0, 0.0, -3.0], [320.0, 469.0]),  # above: the point ends at the bottom margin (479 - 10)
    ],
)
def test_a_point_target_is_viewed_from_the_nearest_standoff_moving_as_little_as_possible(p_pursuer, pixel) -> None:
    """GIVEN a target known exactly (a point reach box) 1.5 m north, and the pursuer somewhere behind it
    WHEN the recovery pose is planned (camera facing north, 10 px margin)
    THEN the pose is 0.3 m short of the point (the nearest a corner may be), and sideways it moves only as far as
    brings the point inside the margin: the point is seen at the image centre or on the margin's edge."""
    box = reach_box(POINT, np.zeros(3), (0.0, 0.0, 0.0), 0.0)
    p = plan(box, p_pursuer)
    assert p.pose_ned_m[0] == pytest.approx(POINT[0] - 0.3, abs=1e-12)
    np.testing.assert_allclose(pixel_of(POINT, p.pose_ned_m), pixel, atol=1e-6)
    assert p.corners_in_view == 8 and not p.clamped and p.shortfall_m == 0.0


def test_the_time_to_reach_is_the_slowest_axis_from_the_pursuers_own_velocity() -> None:
    """GIVEN a pursuer 2 m behind and 1 m west of where it should be, flying at 1 m/s east, v_max 3 m/s, a_max 2
    WHEN the recovery is planned
    THEN its time to reach the pose is the largest of the per-axis shortest times from that velocity (north here),
    and it is recoverable when that time is within t_R (exactly at it too), not when t_R is shorter."""
    box = reach_box(POINT, np.zeros(3), (0.0, 0.0, 0.0), 0.0)
    p_pursuer, v_pursuer = np.array([-0.8, -1.0, -1.5]), np.array([0.0, 1.0, 0.0])
    first = plan(box, p_pursuer, v_pursuer)
    dp = first.pose_ned_m - p_pursuer
    per_axis = [min_time_to_reach_s(float(dp[i]), float(v_pursuer[i]), 3.0, 2.0) for i in range(3)]
    assert per_axis[0] > per_axis[1] > per_axis[2] == 0.0
    assert first.time_to_reach_s == per_axis[0]
    assert plan(box, p_pursuer, v_pursuer, t_r=per_axis[0]).recoverable
    assert not plan(box, p_pursuer, v_pursuer, t_r=per_axis[0] * 0.999).recoverable


def test_a_pose_clamped_by_a_few_centimetres_says_so() -> None:
    """GIVEN a point target at north 1.45 m, viewed from 0.3 m short of it (north 1.15 m), and a fence whose south
    wall is at 1.0 m with a 0.2 m margin (the pose may not go below north 1.2 m)
    WHEN the recovery is planned, THEN the pose stops at wall + margin and reports the 0.05 m shortfall."""
    fence = Geofence(1.0, 2.8, -2.7, 2.7, 0.0, 3.0)
    box = reach_box(POINT - np.array([0.05, 0.0, 0.0]), np.zeros(3), (0.0, 0.0, 0.0), 0.0)
    p = plan(box, [1.5, 0.0, -1.5], fence=fence, fence_margin_m=0.2)
    assert p.pose_ned_m[0] == pytest.approx(1.2) and p.unclamped_pose_ned_m[0] == pytest.approx(1.15)
    assert p.clamped and p.shortfall_m == pytest.approx(0.05)
    assert p.corners_in_view == 8  # 0.25 m from the point: still in view


@pytest.mark.parametrize(
    ("p0", "v0", "a_max", "horizon_s", "p_pursuer"),
    [
        ([0.25, -1.34, -2.04], [2.82, 0.1, -2.3], [1.9, 2.3, 1.8], 1.8, [-2.8, 0.2, -0.2]),  # fills it vertically
        ([-1.31, -1.71, 0.84], [1.83, 2.78, -2.1], [1.4, 2.7, 1.3], 1.2, [-2.9, 1.0, 2.5]),  # fills it sideways
        ([1.5, 0.3, -1.5], [0.0, 0.8, 0.0], [0.5, 0.5, 0.5], 1.0, [0.5, 0.0, -1.5]),  # sideways, north of the origin
    ],
)
def test_a_box_that_fills_the_image_on_one_axis_is_seen_whole(p0, v0, a_max, horizon_s, p_pursuer) -> None:
    """GIVEN a reach box whose stand-off is set by one image axis, so that on that axis a single camera position
    sees it all (a range that rounding can leave empty by a hair)
    WHEN the recovery pose is planned, THEN every corner of the box is in the image from it."""
    box = reach_box(np.array(p0), np.array(v0), np.array(a_max), horizon_s)
    p = plan(box, p_pursuer, v_max=3.0, a_max=3.0)
    from companion.core.geometry import Pose, rot_z

    uv, front = default_camera().project_ned(box.corners(), Pose(p.pose_ned_m, rot_z(0.0)))
    assert front.all() and default_camera().in_image(uv, margin_px=10 - 1e-6).all(), uv
    assert p.corners_in_view == 8


def test_a_pose_beyond_a_high_wall_stops_at_its_margin() -> None:
    """GIVEN a point target 2.6 m east, the default fence (east wall at 2.4 m) with a 0.2 m margin, the pursuer at
    east 0 (the pose would move east only until the point is at the image's left margin, about 2.4 m)
    WHEN the recovery is planned, THEN the pose stops at east 2.2 m and says it is clamped, by the difference."""
    target = np.array([1.5, 2.6, -1.5])
    box = reach_box(target, np.zeros(3), (0.0, 0.0, 0.0), 0.0)
    p = plan(box, [0.0, 0.0, -1.5], fence=Geofence(), fence_margin_m=0.2)
    want_east = 2.6 - 0.3 * default_camera().normalized_bounds(10)[1]
    assert p.unclamped_pose_ned_m[1] == pytest.approx(want_east)
    assert p.pose_ned_m[1] == pytest.approx(2.2) and p.clamped
    assert p.shortfall_m == pytest.approx(want_east - 2.2)


def test_a_pose_short_of_the_fence_by_a_nanometre_is_not_clamped() -> None:
    """GIVEN a point target 0.3 m north of the origin, viewed from the origin, and a fence whose south wall is 1e-9 m
    north of the origin (a rounding's worth)
    WHEN the recovery is planned, THEN the pose is reported as not clamped: a shortfall within 1e-9 m is none."""
    box = reach_box(np.array([0.3, 0.0, -1.5]), np.zeros(3), (0.0, 0.0, 0.0), 0.0)
    assert plan(box, [-0.5, 0.0, -1.5]).pose_ned_m[0] == 0.0
    p = plan(box, [-0.5, 0.0, -1.5], fence=Geofence(1e-9, 1e3, -1e3, 1e3, -1e3, 1e3))
    assert p.pose_ned_m[0] == 1e-9 and p.shortfall_m == 1e-9 and not p.clamped
