"""SVT+ turns the camera towards the target (companion/core/svt_plus.py `heading_towards`): within
+-tracker.yaw_max_deg of the engaged heading in VISUAL, PREDICT and HOLD; the engaged heading in RECOVERY, under a
safety hold, and always for the paper's SVT and Baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scene import CAM, MARKER, looking_north

from companion.core.envelope import envelope_from_params
from companion.core.params import Geofence, TargetModelParams, TrackerParams
from companion.core.pipeline import FrameInput, Pipeline, PipelineParams
from companion.core.svt_plus import SvtPlusParams, SvtPlusTracker, decide_recovery, heading_towards
from companion.core.tracker import Tracker
from companion.core.types import Detection, Mode, PursuerState, TargetEstimate
from svt_sim.lockstep import SimConfig, run_flight

P0 = np.array([0.5, 0.0, -1.5])
AT_REST = PursuerState(0.0, P0, np.zeros(3), 0.0, 0.0, 0.0)
R30 = math.radians(30.0)
FENCE = Geofence()


def est(p, v=(0.0, 0.0, 0.0), t: float = 0.0) -> TargetEstimate:
    return TargetEstimate(t, np.array(p, float), np.array(v, float), np.eye(6) * 1e-4, t, np.zeros(3), np.eye(3) * 1e-4)


@pytest.mark.parametrize(
    ("to", "engaged", "want_deg"),
    [
        ((1.0, 0.0), 0.0, 0.0),  # straight ahead
        ((1.0, 0.5), 0.0, math.degrees(math.atan2(0.5, 1.0))),  # 26.6 deg right, inside the limit
        ((1.0, 2.0), 0.0, 30.0),  # 63 deg right: clamped
        ((1.0, -2.0), 0.0, -30.0),  # and left
        ((-1.0, 0.1), math.pi, 180.0 - math.degrees(math.atan2(0.1, 1.0))),  # across +-180: the short way round
        ((-1.0, -0.1), math.pi, 180.0 + math.degrees(math.atan2(0.1, 1.0))),
        ((0.05, 0.05), 0.3, math.degrees(0.3)),  # on top of each other: no bearing, the engaged heading
    ],
)
def test_heading_towards_points_at_the_target_within_the_limit(to, engaged, want_deg):
    yaw = heading_towards(np.zeros(3), np.array([*to, 0.0]), engaged, R30)
    assert math.degrees(yaw) == pytest.approx(want_deg, abs=1e-9)
    assert heading_towards(np.zeros(3), np.array([*to, 0.0]), engaged, 0.0) == engaged  # 0: the heading is held


@pytest.mark.parametrize("bad", [-1.0, 91.0, math.nan, math.inf])
def test_a_yaw_limit_outside_0_to_90_degrees_is_refused(bad):
    with pytest.raises(ValueError, match="yaw_max_deg"):
        TrackerParams(kind="svt-plus", yaw_max_deg=bad)


def test_svt_plus_turns_towards_a_target_off_the_axis_and_the_paper_trackers_do_not():
    """GIVEN a target seen 1 m ahead and 0.5 m right WHEN SVT+, SVT and the Baseline update THEN SVT+ commands the
    heading that centres it (26.6 deg), SVT and the Baseline the engaged one (None)."""
    e = est([1.5, 0.5, -1.5])
    plus = SvtPlusTracker(TrackerParams(kind="svt-plus"), TargetModelParams(), CAM, FENCE)
    out = _see(plus, e)
    assert out.mode is Mode.VISUAL and out.yaw_rad == pytest.approx(math.atan2(0.5, 1.0))
    for kind in ("svt", "baseline"):
        assert _see(Tracker(TrackerParams(kind=kind), TargetModelParams(), CAM, FENCE), e).yaw_rad is None
    held = TrackerParams(kind="svt-plus", yaw_max_deg=0.0)
    off = SvtPlusTracker(held, TargetModelParams(), CAM, FENCE)
    assert _see(off, e).yaw_rad == 0.0  # yaw_max_deg 0: the engaged heading


def test_in_recovery_svt_plus_turns_back_to_the_engaged_heading():
    """GIVEN SVT+ that recovers from a loss (its pose is planned for the engaged heading) WHEN it updates THEN it
    commands the engaged heading, though the estimate lies off the axis."""
    tr = SvtPlusTracker(TrackerParams(kind="svt-plus"), TargetModelParams(), CAM, FENCE, yaw_rad=0.2)
    _see(tr, est([1.5, 0.0, -1.5]))
    e = est([0.9, 1.5, -1.5], v=[0.0, 3.0, 0.0], t=0.06)  # near, far off to the right, running on: none comes back
    for t in (0.02, 0.06):
        tr.notify_frame(t, False)
        out = tr.update(t, AT_REST, e)
    assert out.mode is Mode.RECOVERY and out.yaw_rad is None


def _see(tr: Tracker, e: TargetEstimate):
    tr.notify_frame(e.t_s, True)
    return tr.update(e.t_s, AT_REST, e)


# --- the pipeline: what is commanded -----------------------------------------------------------------------------


def _pipeline_tracking(p_target: np.ndarray) -> Pipeline:
    pl = Pipeline(PipelineParams(tracker=TrackerParams(kind="svt-plus")), CAM)
    p_pursuer = (0.0, 0.0, -1.5)
    for k in range(50):
        t = k * 0.01
        p_cam = CAM.ned_to_cam(p_target, looking_north(p_pursuer))
        pl.frame(FrameInput(t, looking_north(p_pursuer), Detection(MARKER.marker_id, np.zeros((4, 2)), p_cam, 0.1)))
        if k % 2 == 0:
            pl.tick(t, PursuerState(t, np.array(p_pursuer), np.zeros(3), 0.0, 0.0, 0.0), engaged=True)
    return pl


def test_the_pipeline_commands_the_trackers_heading_unless_the_safety_filter_holds():
    """GIVEN SVT+ tracking a target 0.4 m right of the axis WHEN the pipeline ticks THEN it commands SVT+'s heading;
    with a NaN pursuer state (the safety filter holds) the engaged heading; disengaged, the engaged heading."""
    pl = _pipeline_tracking(np.array([1.5, 0.4, -1.5]))
    t = 0.5
    ok = pl.tick(t, PursuerState(t, np.array([0.0, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0), engaged=True)
    assert ok.record.mode is Mode.VISUAL and ok.yaw_rad == pytest.approx(math.atan2(0.4, 1.5), abs=0.02)
    bad = PursuerState(t + 0.02, np.array([math.nan, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
    held = pl.tick(t + 0.02, bad, engaged=True)
    assert held.safety_reasons and held.yaw_rad == 0.0
    later = PursuerState(t + 0.04, np.array([0.0, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
    assert pl.tick(t + 0.04, later, engaged=False).yaw_rad == 0.0


# --- closed loop --------------------------------------------------------------------------------------------------


def test_in_flight_svt_plus_turns_within_its_limit_and_svt_holds_its_heading():
    """GIVEN a stressed flight (SLem-1.0 x3, geometric camera) WHEN SVT+ and SVT fly it THEN SVT+'s vehicle turns
    (beyond 10 deg) and never beyond +-30 deg of the engaged heading; SVT's keeps its heading."""
    yaws = {}
    for kind in ("svt-plus", "svt"):
        cfg = SimConfig(
            scenario="slem",
            speed_scale=3.0,
            tracker=TrackerParams(kind=kind, visual_law="lead"),
            camera_mode="geometric",
            duration_s=10.0,
        )
        yaws[kind] = np.array([tk.rpy_pursuer_rad[2] for tk in run_flight(cfg).ticks if tk.rpy_pursuer_rad is not None])
    assert np.max(np.abs(yaws["svt-plus"])) > math.radians(10.0)
    assert np.max(np.abs(yaws["svt-plus"])) <= R30 + 1e-9
    assert np.all(yaws["svt"] == 0.0)


def _hold_time(yaw_max_deg: float, pursuer: PursuerState = AT_REST, **plus: float) -> float:
    """t_hold of the decision at a loss of a target at rest 38.7 deg right of the engaged camera axis (its image
    ends at 34.6 deg): a held camera never sees it again, a camera turned by 4-5 deg does."""
    params = TrackerParams(kind="svt-plus", yaw_max_deg=yaw_max_deg)
    tm = TargetModelParams(a_max_m_s2=(0.5, 0.5, 0.5))  # a narrow prediction: the target stays where it is
    d = decide_recovery(est([1.5, 0.8, -1.5]), pursuer, params, tm, CAM, FENCE, 0.0, SvtPlusParams(**plus))
    return d.t_hold_s


def test_the_hold_model_counts_the_camera_turning_towards_the_prediction():
    """GIVEN a target at rest just outside the engaged camera's view, sideways
    WHEN SVT+ predicts a hold
    THEN with the heading held it never sees it again within t_R; turning (within 30 deg), it does, as soon as PX4's
    heading loop (MC_YAW_P, from the heading flown now) has turned the camera the 4-5 deg that are missing, and
    later with a slower heading loop."""
    assert math.isinf(_hold_time(0.0))
    t = _hold_time(30.0)
    assert 0.0 < t <= 0.15  # 30 (1 - e^(-2.8 t)) >= ~4.7 deg at t >= 0.06 s, on a 0.05 s grid
    slow = _hold_time(30.0, yaw_p_1_s=1.0)
    assert t < slow < math.inf


def test_the_hold_model_turns_no_faster_than_the_vehicles_yaw_rate_cap():
    """GIVEN the same loss WHEN the vehicle caps its yaw rate at 20 deg/s (MC_YAWRATE_MAX) THEN the hold sees the
    target only once the capped turn has covered the 5-6 deg then missing (~0.3 s, the predicted box widening), not
    after 0.1 s as at PX4's default cap (200 deg/s, never reached by a 30 deg turn at MC_YAW_P 2.8)."""
    assert _hold_time(30.0) <= 0.15
    assert 0.25 <= _hold_time(30.0, yaw_rate_max_rad_s=math.radians(20.0)) <= 0.35


def test_the_pipeline_gives_svt_plus_the_vehicles_heading_loop():
    """GIVEN a pipeline flying SVT+ WHEN the service sets the limits read from a vehicle with a slow heading loop
    THEN SVT+'s decision models that loop, and a later change of limits without an envelope keeps it."""
    pl = Pipeline(PipelineParams(tracker=TrackerParams(kind="svt-plus")), CAM)
    slow = envelope_from_params({"MC_YAW_P": 1.5, "MC_YAWRATE_MAX": 60.0})
    pl.set_limits(pl.params.shaper, pl.params.safety, slow)
    assert isinstance(pl.tracker, SvtPlusTracker)
    assert pl.tracker.plus.yaw_p_1_s == 1.5
    assert pl.tracker.plus.yaw_rate_max_rad_s == pytest.approx(math.radians(60.0))
    pl.set_limits(pl.params.shaper, pl.params.safety)
    assert isinstance(pl.tracker, SvtPlusTracker) and pl.tracker.plus.yaw_p_1_s == 1.5


def test_the_hold_model_starts_from_the_heading_flown_at_the_loss():
    """GIVEN the same loss by a pursuer whose camera is already turned 20 deg towards the target
    THEN the hold sees it at the first step of the prediction."""
    turned = PursuerState(0.0, P0, np.zeros(3), 0.0, 0.0, math.radians(20.0))
    assert _hold_time(30.0, turned) == pytest.approx(0.05)
