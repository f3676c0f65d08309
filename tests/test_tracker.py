"""The SVT mode machine and the Baseline: GIVEN a situation, WHEN a tick runs, THEN the mode and reason are right."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.geometry import default_camera
from companion.core.params import Geofence, TargetModelParams, TrackerParams
from companion.core.tracker import Tracker
from companion.core.types import Mode, PursuerState, SwitchReason, TargetEstimate

PURSUER = PursuerState(0.0, np.array([0.5, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
IN_VIEW = np.array([1.5, 0.0, -1.5])  # straight ahead, 1 m
OUT_OF_VIEW = np.array([1.5, 1.5, -1.5])  # 56 deg to the right: outside the 35 deg half-angle


def est(t: float, p: np.ndarray, v: np.ndarray | None = None, t_upd: float | None = None) -> TargetEstimate:
    return TargetEstimate(t, p, np.zeros(3) if v is None else v, np.eye(6) * 1e-4, t if t_upd is None else t_upd)


def make(kind: str = "svt", **kw: float) -> Tracker:
    return Tracker(TrackerParams(kind=kind, **kw), TargetModelParams(), default_camera(), Geofence())


def see(tr: Tracker, t: float, p: np.ndarray = IN_VIEW):
    tr.notify_frame(t, True)
    return tr.update(t, PURSUER, est(t, p))


def test_idle_holds_until_the_first_detection():
    tr = make()
    out = tr.update(0.0, PURSUER, None)
    assert out.mode is Mode.IDLE and np.all(out.v_cmd_ned_m_s == 0)
    out = see(tr, 0.01)
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.FIRST_DETECTION


def test_a_short_gap_in_view_is_not_a_loss():
    tr = make()
    see(tr, 0.0)
    for i in range(1, 10):  # 90 ms without a detection, target predicted in view: below detection_timeout 0.3 s
        tr.notify_frame(0.01 * i, False)
        out = tr.update(0.01 * i, PURSUER, est(0.01 * i, IN_VIEW, t_upd=0.0))
        assert out.mode is Mode.VISUAL and out.switch is None


def test_leaving_the_view_starts_a_recovery_once_confirmed():
    tr = make(loss_confirm_s=0.05)
    see(tr, 0.0)
    tr.notify_frame(0.02, False)
    out = tr.update(0.02, PURSUER, est(0.02, OUT_OF_VIEW, t_upd=0.0))
    assert out.mode is Mode.VISUAL  # 20 ms: not yet confirmed
    tr.notify_frame(0.06, False)
    out = tr.update(0.06, PURSUER, est(0.06, OUT_OF_VIEW, t_upd=0.0))
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.TARGET_LEFT_VIEW
    assert out.recovery is not None and Geofence().contains(out.recovery.pose_ned_m)
    # the command heads for the recovery pose
    d = out.recovery.pose_ned_m - PURSUER.p_ned_m
    assert float(out.v_cmd_ned_m_s @ d) > 0


def test_no_detection_for_too_long_in_view_starts_a_recovery():
    tr = make(detection_timeout_s=0.3)
    see(tr, 0.0)
    tr.notify_frame(0.31, False)
    out = tr.update(0.31, PURSUER, est(0.31, IN_VIEW, t_upd=0.0))
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.DETECTION_TIMEOUT


def lose(tr: Tracker, t: float = 0.1) -> None:
    see(tr, 0.0)
    tr.notify_frame(t, False)
    tr.update(t, PURSUER, est(t, OUT_OF_VIEW, t_upd=0.0))


def test_a_detection_during_recovery_reacquires():
    tr = make()
    lose(tr)
    assert tr.mode is Mode.RECOVERY
    out = see(tr, 0.2)
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.REACQUIRED


def test_a_detection_captured_before_the_loss_does_not_reacquire():
    """Latency: a frame exposed before the switch but processed after it says nothing new."""
    tr = make()
    lose(tr, t=0.1)
    tr.notify_frame(0.09, True)  # older than the newest frame: ignored
    out = tr.update(0.12, PURSUER, est(0.12, OUT_OF_VIEW, t_upd=0.0))
    assert out.mode is Mode.RECOVERY


def test_recovery_times_out_into_search_then_lost():
    tr = make(recovery_timeout_factor=1.0, search_timeout_s=2.0)
    lose(tr)
    t_r = TargetModelParams().t_recovery_s
    out = tr.update(0.1 + t_r + 0.01, PURSUER, est(0.1 + t_r + 0.01, OUT_OF_VIEW, t_upd=0.0))
    assert out.mode is Mode.SEARCH and out.switch is SwitchReason.RECOVERY_TIMEOUT
    box_first = out.recovery.box  # type: ignore[union-attr]
    out = tr.update(0.1 + t_r + 1.0, PURSUER, est(0.1 + t_r + 1.0, OUT_OF_VIEW, t_upd=0.0))
    assert out.mode is Mode.SEARCH
    assert out.recovery is not None and out.recovery.box.horizon_s > box_first.horizon_s  # the search widens
    out = tr.update(0.1 + t_r + 2.1, PURSUER, est(0.1 + t_r + 2.1, OUT_OF_VIEW, t_upd=0.0))
    assert out.mode is Mode.LOST and out.switch is SwitchReason.SEARCH_TIMEOUT
    assert np.all(out.v_cmd_ned_m_s == 0)
    assert see(tr, 10.0).switch is SwitchReason.REACQUIRED


def test_baseline_holds_instead_of_recovering():
    tr = make("baseline")
    lose(tr)
    out = tr.update(0.2, PURSUER, est(0.2, OUT_OF_VIEW, t_upd=0.0))
    assert out.mode is Mode.HOLD and out.recovery is None and np.all(out.v_cmd_ned_m_s == 0)
    assert see(tr, 0.3).mode is Mode.VISUAL


@pytest.mark.parametrize("bad", [np.array([np.nan, 0.0, -1.5]), np.array([np.inf, 0.0, 0.0])])
def test_an_invalid_estimate_never_reaches_the_command(bad):
    tr = make()
    see(tr, 0.0)
    tr.notify_frame(0.01, True)
    out = tr.update(0.01, PURSUER, est(0.01, bad))
    assert out.switch is SwitchReason.ESTIMATE_INVALID and out.mode is Mode.LOST
    assert np.all(np.isfinite(out.v_cmd_ned_m_s)) and np.all(out.v_cmd_ned_m_s == 0)


def test_vmax_limits_only_the_camera_axis_in_visual_mode():
    tr = make(vmax_axis_m_s=0.1, gain_1_s=2.0)
    far = np.array([2.5, 1.0, -1.5])  # 1 m too far ahead and 1 m to the right
    tr.notify_frame(0.0, True)
    out = tr.update(0.0, PURSUER, est(0.0, far))
    assert out.v_cmd_ned_m_s[0] == pytest.approx(0.1)
    assert out.v_cmd_ned_m_s[1] == pytest.approx(2.0)


def test_visual_mode_feeds_the_target_velocity_forward():
    tr = make()
    tr.notify_frame(0.0, True)
    v_t = np.array([0.0, 0.8, -0.2])
    out = tr.update(0.0, PURSUER, est(0.0, IN_VIEW, v=v_t))  # at the offset already: only feed-forward remains
    assert np.allclose(out.v_cmd_ned_m_s, v_t)


def test_yawed_camera_axis_sets_the_offset_direction():
    yaw = math.radians(90)
    tr = Tracker(TrackerParams(offset_m=1.5), TargetModelParams(), default_camera(), Geofence(), yaw_rad=yaw)
    assert np.allclose(tr.offset_ned_m, [0.0, 1.5, 0.0], atol=1e-12)


def test_a_stalled_camera_counts_as_not_seeing_the_target():
    """No frames at all (camera stopped): the target is not 'still visible' just because no frame said otherwise."""
    tr = make(detection_timeout_s=0.3, frame_timeout_s=0.25)
    see(tr, 0.0)
    out = tr.update(0.2, PURSUER, est(0.2, IN_VIEW, t_upd=0.0))  # no frame for 0.2 s: within the timeouts
    assert out.mode is Mode.VISUAL
    out = tr.update(0.35, PURSUER, est(0.35, IN_VIEW, t_upd=0.0))  # 0.35 s without a frame
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.DETECTION_TIMEOUT


def test_undetected_frames_are_coasted_through_while_the_reach_fits_the_image():
    """Blur or range can make the detector miss a target that is in view: no recovery for that alone."""
    tr = make()
    see(tr, 0.0)
    for i in range(1, 30):  # 0.29 s of frames without a detection, target straight ahead, small uncertainty
        tr.notify_frame(0.01 * i, False)
        out = tr.update(0.01 * i, PURSUER, est(0.01 * i, IN_VIEW, t_upd=0.0))
        assert out.mode is Mode.VISUAL and out.switch is None


def test_a_recovery_starts_once_the_target_can_have_left_the_image():
    """The same gap, but an estimate so uncertain that the target may be anywhere: it may have left the view."""
    tr = make()
    see(tr, 0.0)
    tr.notify_frame(0.1, False)
    wide = TargetEstimate(0.1, IN_VIEW, np.zeros(3), np.eye(6) * 1.0, 0.0)  # 1 m standard deviation
    out = tr.update(0.1, PURSUER, wide)
    assert out.mode is Mode.RECOVERY and out.switch is SwitchReason.REACH_LEFT_VIEW


def test_the_baseline_coasts_and_loses_by_the_same_rule():
    tr = make("baseline")
    see(tr, 0.0)
    tr.notify_frame(0.1, False)
    assert tr.update(0.1, PURSUER, est(0.1, IN_VIEW, t_upd=0.0)).mode is Mode.VISUAL
    wide = TargetEstimate(0.2, IN_VIEW, np.zeros(3), np.eye(6) * 1.0, 0.0)
    tr.notify_frame(0.2, False)
    out = tr.update(0.2, PURSUER, wide)
    assert out.mode is Mode.HOLD and out.switch is SwitchReason.REACH_LEFT_VIEW


def test_predicted_in_view_agrees_with_the_camera_model_for_a_tilted_offset_camera() -> None:
    """The per-tick view check (float arithmetic) against CameraModel.ned_to_cam, for a camera pitched down 20 deg
    with a lever arm, from tilted and yawed poses: same in-view answer wherever the point is clearly in or out."""
    from dataclasses import replace

    from companion.core.geometry import R_BODY_FROM_CAM_FORWARD, Pose, rot_ned_from_body, rot_y

    cam = replace(
        default_camera(),
        R_body_cam=rot_y(math.radians(-20.0)) @ R_BODY_FROM_CAM_FORWARD,
        t_body_cam_m=np.array([0.08, 0.01, 0.03]),
    )
    tr = Tracker(TrackerParams(), TargetModelParams(), cam, Geofence())
    x0, x1, y0, y1 = cam.normalized_bounds(TrackerParams().image_margin_px)
    rng = np.random.default_rng(4)
    agree = checked = inside = 0
    for _ in range(400):
        roll, pitch, yaw = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi)
        st = PursuerState(0.0, rng.uniform(-2, 2, 3), np.zeros(3), roll, pitch, yaw)
        p_t = st.p_ned_m + rng.uniform(-3, 3, 3)
        q = cam.ned_to_cam(p_t, Pose(st.p_ned_m, rot_ned_from_body(roll, pitch, yaw)))
        if q[2] > 1e-6:
            x, y = q[0] / q[2], q[1] / q[2]
            margin = min(abs(x - x0), abs(x - x1), abs(y - y0), abs(y - y1))
            if margin < 1e-9:
                continue  # on the border: either answer is right
            want = bool(x0 <= x <= x1 and y0 <= y <= y1)
        else:
            want = False
        got = tr._predicted_in_view(est(0.0, p_t), st)
        checked += 1
        agree += got == want
        inside += want
    assert agree == checked and inside >= 20 and checked - inside >= 20
