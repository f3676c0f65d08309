"""SVT+'s loss decision (companion/core/svt_plus.py): GIVEN a loss, WHEN SVT+ decides, THEN it flies on the
prediction, holds or recovers as the rule says, and never chooses what it predicts to be worse than holding."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.geometry import default_camera
from companion.core.lead import ESTIMATE_LAG_S
from companion.core.params import Geofence, TargetModelParams, TrackerParams
from companion.core.reach import plan_recovery
from companion.core.svt_plus import Action, SvtPlusParams, SvtPlusTracker, decide_recovery, likely_box
from companion.core.tracker import FENCE_MARGIN_M, Tracker
from companion.core.types import Mode, PursuerState, SwitchReason, TargetEstimate

CAM = default_camera()
FENCE = Geofence()
P_PURSUER = np.array([0.5, 0.0, -1.5])
AT_REST = PursuerState(0.0, P_PURSUER, np.zeros(3), 0.0, 0.0, 0.0)
# The heading held (yaw_max_deg 0): these cases are the decision's rules; the camera it turns is test_svt_plus_yaw.py's
PARAMS = TrackerParams(kind="svt-plus", vmax_axis_m_s=3.0, yaw_max_deg=0.0)
CALM = TargetModelParams(a_max_m_s2=(0.5, 0.5, 0.5))  # a target known to accelerate little: a narrow prediction


def est(p, v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), t: float = 0.0, sigma: float = 0.01) -> TargetEstimate:
    P = np.eye(6) * sigma**2
    return TargetEstimate(t, np.array(p, float), np.array(v, float), P, t, np.array(a, float), np.eye(3) * 1e-4)


def decide(e: TargetEstimate, pursuer: PursuerState = AT_REST, **kw):
    tm = kw.pop("target_model", CALM)
    fence = kw.pop("geofence", FENCE)
    plus = kw.pop("plus", SvtPlusParams())
    return decide_recovery(e, pursuer, PARAMS, tm, CAM, fence, 0.0, plus, **kw)


def test_a_target_leaving_sideways_is_followed_on_the_prediction():
    # GIVEN the target just right of the image, moving on to the right at 1.5 m/s
    d = decide(est([1.5, 0.8, -1.5], v=[0.0, 1.5, 0.0]))
    # THEN holding never sees it again within t_R, following the prediction does: fly on the prediction
    assert math.isinf(d.t_hold_s)
    assert math.isfinite(d.t_predict_s) and d.t_predict_s < 1.5
    assert d.action is Action.PREDICT and not d.unrecoverable


def test_a_return_by_itself_counts_only_once_the_predictions_spread_is_in_view():
    """GIVEN the same exit by a target that may accelerate at 2 m/s^2 (its prediction spreads 1.15 t^2 / 2 per axis)
    WHEN SVT+ decides
    THEN following the prediction would bring its mean back into view, but never its one-sigma box within t_R: no
    return by itself is counted, and it recovers; counting the mean alone (return_sigma 0) it would fly on."""
    e = est([1.5, 0.8, -1.5], v=[0.0, 1.5, 0.0])
    wide = TargetModelParams()
    d = decide(e, target_model=wide)
    assert math.isinf(d.t_predict_s) and math.isinf(d.t_hold_s)
    assert d.action is Action.RECOVER
    mean_only = decide(e, target_model=wide, plus=SvtPlusParams(return_sigma=0.0))
    assert mean_only.action is Action.PREDICT and math.isfinite(mean_only.t_predict_s)


def test_a_target_coming_back_by_itself_is_waited_for():
    # GIVEN the target just above the image and coming back down into it at 1 m/s
    d = decide(est([1.5, 0.0, -2.15], v=[0.0, 0.0, 1.0]))
    # THEN it is back in view soonest if the pursuer stays: hold (the tie goes to holding)
    assert math.isfinite(d.t_hold_s) and d.t_hold_s <= d.t_predict_s
    assert d.action is Action.HOLD


def test_holding_counts_on_the_brake_not_on_a_jump_to_the_stopping_point():
    """GIVEN the target at rest 0.11 m right of the image's edge (1 m ahead) and the pursuer moving right at 1 m/s
    WHEN SVT+ predicts a hold
    THEN the target comes back only once the braking pursuer (a first-order loop, tau = 0.32 s: it goes
    v tau (1 - e^(-t/tau))) has moved those 0.11 m, not at once; a pursuer at rest never sees it again."""
    tau = PARAMS.lead_tau_s - ESTIMATE_LAG_S
    edge = CAM.normalized_bounds(PARAMS.image_margin_px)[1]  # the right edge, at 1 m depth
    gap = 0.80 - edge
    moving = PursuerState(0.0, P_PURSUER, np.array([0.0, 1.0, 0.0]), 0.0, 0.0, 0.0)
    d = decide(est([1.5, 0.80, -1.5]), moving)
    assert math.isfinite(d.t_hold_s)
    assert d.t_hold_s >= -tau * math.log(1.0 - gap / (1.0 * tau))  # 0.14 s
    assert math.isinf(decide(est([1.5, 0.80, -1.5]), AT_REST).t_hold_s)


def test_after_a_failed_prediction_a_target_that_stays_away_is_recovered_from_a_pose_that_sees_it():
    # GIVEN a prediction that already failed (PREDICT no longer allowed), and a target known to accelerate little,
    # standing 1.2 m right of the pursuer at 1 m depth: out of view
    tm = TargetModelParams(a_max_m_s2=(0.1, 0.1, 0.1))
    d = decide(est([1.5, 1.2, -1.5]), target_model=tm, allow=frozenset({Action.HOLD, Action.RECOVER}))
    # THEN holding never brings it back, the recovery pose does within t_R: recover
    assert math.isinf(d.t_hold_s)
    assert d.plan.recoverable and d.t_recover_s <= tm.t_recovery_s
    assert d.action is Action.RECOVER and not d.unrecoverable
    assert d.plan.box.contains(np.array([1.5, 1.2, -1.5]))


def test_with_nothing_predicted_to_work_it_recovers_at_once_and_says_so():
    # GIVEN a target leaving fast where no pose within reach sees the likely box (a fence 0.5 m wide)
    fence = Geofence(0.2, 0.7, -0.25, 0.25, 1.2, 1.8)
    d = decide(est([1.5, 1.5, -1.5], v=[0.0, 2.0, 0.0]), geofence=fence)
    # THEN no option is predicted to recover it: recover (SVT's choice: it sees more of where the target can be),
    # reported as unrecoverable
    assert math.isinf(d.t_hold_s) and math.isinf(d.t_predict_s) and math.isinf(d.t_recover_s)
    assert d.action is Action.RECOVER and d.unrecoverable
    # and where recovering is not allowed (an ablation), it holds
    held = decide(est([1.5, 1.5, -1.5], v=[0.0, 2.0, 0.0]), geofence=fence, allow=frozenset({Action.HOLD}))
    assert held.action is Action.HOLD and not held.unrecoverable


def test_an_unrecoverable_recovery_pose_is_reported_never_flown_silently():
    fence = Geofence(0.2, 0.7, -0.25, 0.25, 1.2, 1.8)
    d = decide(est([1.5, 1.5, -1.5], v=[0.0, 2.0, 0.0]), geofence=fence, allow=frozenset({Action.RECOVER}))
    # WHEN only recovering is left THEN it recovers, and says the pose cannot recover the target within t_R
    assert d.action is Action.RECOVER and d.unrecoverable and not d.plan.recoverable


@pytest.mark.parametrize("seed", range(40))
def test_the_decision_is_never_predicted_worse_than_holding(seed: int):
    rng = np.random.default_rng(seed)
    p = [1.5, rng.uniform(-1.5, 1.5), -rng.uniform(0.5, 2.5)]
    v = rng.uniform(-2.0, 2.0, 3)
    a = rng.uniform(-3.0, 3.0, 3)
    pursuer = PursuerState(0.0, P_PURSUER, rng.uniform(-1.0, 1.0, 3), 0.0, 0.0, 0.0)
    d = decide(est(p, v, a), pursuer)
    chosen = {Action.PREDICT: d.t_predict_s, Action.HOLD: d.t_hold_s, Action.RECOVER: d.t_recover_s}[d.action]
    assert chosen <= d.t_hold_s
    if d.action is Action.PREDICT:
        assert chosen < d.t_hold_s  # only strictly better than holding
    if d.action is Action.RECOVER:  # strictly better, or nothing at all brings it back within t_R
        assert chosen < d.t_hold_s or (math.isinf(d.t_predict_s) and math.isinf(d.t_hold_s))


def test_the_likely_box_is_smaller_than_the_worst_case_box_for_a_well_known_target():
    from companion.core.reach import reach_box

    e = est([1.5, 0.0, -1.5], v=[0.0, 1.0, 0.0])
    tm = TargetModelParams(a_max_m_s2=(0.5, 0.5, 0.5))
    likely = likely_box(e, tm, 1.0, 1.0, 0.05)
    worst = reach_box(e.p_ned_m, e.v_ned_m_s, tm.a_max_m_s2, tm.t_recovery_s)
    assert np.all(likely.size_m <= worst.size_m + 1e-9)
    assert likely.contains(e.p_ned_m + e.v_ned_m_s * tm.t_recovery_s)


# --- the mode machine ---------------------------------------------------------------------------------------------


def _tracker(fence: Geofence = FENCE, plus: SvtPlusParams | None = None) -> SvtPlusTracker:
    return SvtPlusTracker(PARAMS, CALM, CAM, fence, plus=plus)


def _see(tr: SvtPlusTracker, t: float, e: TargetEstimate):
    tr.notify_frame(t, True)
    return tr.update(t, AT_REST, e)


def test_a_loss_flies_on_the_prediction_and_a_detection_returns_to_visual():
    tr = _tracker()
    _see(tr, 0.0, est([1.5, 0.0, -1.5]))
    # GIVEN the target predicted out of view to the right, moving right, undetected
    for t in (0.02, 0.06):
        tr.notify_frame(t, False)
        out = tr.update(t, AT_REST, est([1.5, 0.8, -1.5], v=[0.0, 1.5, 0.0], t=t))
    assert out.mode is Mode.PREDICT and out.switch is SwitchReason.TARGET_LEFT_VIEW
    assert out.v_cmd_ned_m_s[1] > 0.5  # it keeps following the prediction
    assert tr.decision is not None and tr.decision.action is Action.PREDICT
    # WHEN it is detected again THEN visual
    out = _see(tr, 0.2, est([1.5, 0.5, -1.5], v=[0.0, 1.5, 0.0], t=0.2))
    assert out.mode is Mode.VISUAL and out.switch is SwitchReason.REACQUIRED


def test_a_prediction_that_does_not_come_true_is_not_trusted_again():
    tr = _tracker()
    _see(tr, 0.0, est([1.5, 0.0, -1.5]))
    e = est([1.5, 0.8, -1.5], v=[0.0, 1.5, 0.0], t=0.06)
    for t in (0.02, 0.06):
        tr.notify_frame(t, False)
        out = tr.update(t, AT_REST, e)
    assert out.mode is Mode.PREDICT
    assert tr.decision is not None
    deadline = 0.06 + tr.decision.t_predict_s + tr.plus.grace_s
    # WHEN the predicted time and the grace pass without a detection
    t = deadline + 0.02
    tr.notify_frame(t, False)
    out = tr.update(t, AT_REST, est([1.5, 0.8, -1.5], v=[0.0, 1.5, 0.0], t=t))
    # THEN it decides again, without the prediction
    assert out.switch is SwitchReason.PREDICTION_EXPIRED
    assert out.mode in (Mode.HOLD, Mode.RECOVERY)
    assert Action.PREDICT not in tr._allow


def test_with_nothing_better_a_loss_ends_in_a_reported_recovery_at_once():
    """GIVEN a target lost where no option is predicted to bring it back within t_R (a fence 0.5 m wide)
    WHEN the loss is detected
    THEN SVT+ flies to the recovery pose at once, inside the fence, and counts it as unrecoverable (not silent)."""
    fence = Geofence(0.2, 0.7, -0.25, 0.25, 1.2, 1.8)
    tr = _tracker(fence)
    _see(tr, 0.0, est([1.5, 0.0, -1.5]))
    e = est([1.5, 1.5, -1.5], v=[0.0, 2.0, 0.0], t=0.06)
    for t in (0.02, 0.06):
        tr.notify_frame(t, False)
        out = tr.update(t, AT_REST, e)
    assert out.mode is Mode.RECOVERY and out.recovery is not None
    assert out.recovery.recoverable is False and tr.unrecoverable == 1  # reported, not silent
    assert fence.contains(out.recovery.pose_ned_m)


def test_with_nothing_predicted_to_work_it_flies_svts_own_recovery_pose():
    """GIVEN a target lost climbing out of the bottom of the view, sideways, where no option is predicted to bring it
    back within t_R (the reference target model: the likely box is the room's, clamped at the fence)
    WHEN SVT+ and SVT (the same parameters and loss) each decide
    THEN SVT+ flies SVT's own pose, not the likely box's (which is the room's and says nothing of where the target
    went), and reports it unrecoverable."""
    tm = TargetModelParams()
    e = est([1.5, 0.3, -0.9], v=[0.0, 0.5, 1.2], t=0.06)
    poses = []
    for tr in (SvtPlusTracker(PARAMS, tm, CAM, FENCE), Tracker(replace(PARAMS, kind="svt"), tm, CAM, FENCE)):
        tr.notify_frame(0.0, True)
        tr.update(0.0, AT_REST, est([1.5, 0.0, -1.5]))
        for t in (0.02, 0.06):
            tr.notify_frame(t, False)
            out = tr.update(t, AT_REST, e)
        assert out.mode is Mode.RECOVERY and out.recovery is not None
        poses.append(out.recovery.pose_ned_m)
    np.testing.assert_allclose(poses[0], poses[1])
    d = decide(e, target_model=tm)
    assert math.isinf(d.t_hold_s) and math.isinf(d.t_predict_s) and math.isinf(d.t_recover_s) and d.unrecoverable
    likely = plan_recovery(
        likely_box(e, tm, SvtPlusParams().maneuver_tau_s, SvtPlusParams().likely_sigma, SvtPlusParams().step_s),
        CAM,
        0.0,
        FENCE,
        P_PURSUER,
        np.zeros(3),
        t_recovery_s=tm.t_recovery_s,
        margin_px=PARAMS.recovery_margin_px,
        fence_margin_m=FENCE_MARGIN_M,
        v_max_m_s=PARAMS.pursuer_v_max_m_s,
        a_max_m_s2=PARAMS.pursuer_a_max_m_s2,
    )
    assert np.linalg.norm(likely.pose_ned_m - poses[0]) > 0.1  # the two poses differ here: the test can tell them


def test_svt_plus_flies_the_lead_law_and_keeps_its_approach_speed():
    tr = _tracker(plus=SvtPlusParams(approach_v_max_m_s=2.5))
    assert tr.p.law == "lead" and tr.p.vmax_axis_m_s == 3.0  # PARAMS' own is higher
    tr.set_params(replace(PARAMS, vmax_axis_m_s=1.0))  # a `set` command keeps the approach speed
    assert tr.p.vmax_axis_m_s == 2.5
    assert _tracker().plus.approach_v_max_m_s == 1.0  # by default SVT's own vmax (docs/svt-plus.md)
