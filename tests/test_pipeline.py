"""The pipeline's own rules: the ROI it places, a stalled camera, what a tick reports to the supervisor, and that a
disengaged tick flies nothing."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from scene import CAM, MARKER, looking_north

from companion.core.events import EventKind
from companion.core.params import Geofence, SafetyParams, ShaperParams, TrackerKind, TrackerParams
from companion.core.pipeline import FrameInput, Pipeline, PipelineParams
from companion.core.reach import ReachBox, min_time_to_reach_s
from companion.core.safety import SafetyReason
from companion.core.tracker import plan_for_box
from companion.core.types import Detection, Mode, PursuerState

P_PURSUER = (0.0, 0.0, -1.5)
P_TARGET = np.array([1.5, 0.0, -1.5])


def pursuer(t: float, p: tuple[float, float, float] = P_PURSUER) -> PursuerState:
    return PursuerState(t, np.array(p), np.zeros(3), 0.0, 0.0, 0.0)


def detection_of(p_target: np.ndarray, p_pursuer: tuple[float, float, float] = P_PURSUER) -> Detection:
    p_cam = CAM.ned_to_cam(p_target, looking_north(p_pursuer))
    return Detection(MARKER.marker_id, np.zeros((4, 2)), p_cam, 0.1)


def tracking_pipeline(t_end: float = 1.0, target: np.ndarray = P_TARGET, **kw: object) -> Pipeline:
    """A pipeline that has seen the target at rest (in front by default) for `t_end` seconds (frames at 100 Hz,
    ticks at 50)."""
    pl = Pipeline(PipelineParams(**kw), CAM)  # type: ignore[arg-type]
    for k in range(int(t_end / 0.01)):
        t = k * 0.01
        pl.frame(FrameInput(t, looking_north(P_PURSUER), detection_of(target)))
        if k % 2 == 0:
            pl.tick(t, pursuer(t), engaged=True)
    return pl


def test_roi_follows_the_prediction_and_widens_with_its_age() -> None:
    """GIVEN a pipeline tracking a target at rest WHEN asked for the ROI of frames captured just after the last tick
    and a second later THEN both are centred on the target's image, and the older prediction's window is wider;
    before any tick there is no ROI (search the whole frame)."""
    assert Pipeline(PipelineParams(), CAM).roi(0.0, looking_north(P_PURSUER)) is None
    pl = tracking_pipeline()
    t_last = 0.98
    fresh = pl.roi(t_last + 0.01, looking_north(P_PURSUER))
    old = pl.roi(t_last + 1.0, looking_north(P_PURSUER))
    assert fresh is not None and old is not None
    assert abs(fresh.u_px - CAM.cx_px) < 2 and abs(fresh.v_px - CAM.cy_px) < 2
    assert old.half_w_px > fresh.half_w_px + 5


def test_a_stalled_camera_is_reported_once_and_the_tracker_loses_the_target() -> None:
    """GIVEN a tracked target WHEN frames stop arriving for longer than stale_frame_s THEN one WARNING event says the
    camera stalled, the tracker's loss handling takes over (it leaves VISUAL), and when frames come back an INFO
    event says so."""
    pl = tracking_pipeline(stale_frame_s=0.3)
    assert pl.tracker.mode is Mode.VISUAL
    events = []
    modes = []
    for k in range(100):  # 2 s of ticks without a frame
        out = pl.tick(1.0 + 0.02 * k, pursuer(1.0 + 0.02 * k), engaged=True)
        events.extend(out.events)
        modes.append(out.record.mode)
    stalls = [e for e in events if e.kind is EventKind.WARNING and "camera stalled" in e.message]
    assert len(stalls) == 1 and 1.25 <= stalls[0].t_s <= 1.35
    assert modes[-1] is not Mode.VISUAL and pl.camera_stalled
    pl.frame(FrameInput(3.0, looking_north(P_PURSUER), detection_of(P_TARGET)))
    out = pl.tick(3.01, pursuer(3.01), engaged=True)
    assert [e.kind for e in out.events if e.kind is not EventKind.MODE_SWITCH] == [EventKind.INFO]
    assert not pl.camera_stalled


def test_the_tick_reports_the_fence_and_how_long_the_target_is_lost() -> None:
    """GIVEN a pursuer outside the geofence THEN the tick says so (the supervisor decides what to do); a pipeline
    whose tracker is LOST reports for how long, None otherwise."""
    pl = Pipeline(PipelineParams(safety=SafetyParams(geofence=Geofence())), CAM)
    assert pl.tick(0.0, pursuer(0.0), engaged=False).outside_geofence is False
    assert pl.tick(0.02, pursuer(0.02, (9.0, 0.0, -1.5)), engaged=False).outside_geofence is True
    assert pl.tick(0.04, pursuer(0.04), engaged=False).lost_for_s is None

    pl = tracking_pipeline(tracker=TrackerParams(search_timeout_s=0.5))
    lost = []
    for k in range(400):  # the target vanishes: recovery, search, then LOST
        t = 1.0 + 0.02 * k
        pl.frame(FrameInput(t, looking_north(P_PURSUER), None))
        out = pl.tick(t, pursuer(t), engaged=True)
        if out.record.mode is Mode.LOST:
            lost.append((t, out.lost_for_s))
    assert lost, "the tracker never reached LOST"
    t0 = lost[0][0]
    assert lost[0][1] == 0.0
    assert all(math.isclose(d, t - t0, abs_tol=1e-9) for t, d in lost if d is not None)


def test_a_disengaged_tick_flies_nothing_and_the_shaper_starts_from_rest_on_engage() -> None:
    """GIVEN a tracked target offset from the standoff WHEN the pipeline is not engaged THEN the setpoint is zero
    though the tracker runs; engaged, it is not zero; after engage() the shaper starts again from rest."""
    pl = tracking_pipeline()
    t = 1.0
    off = pl.tick(t, pursuer(t, (0.0, 0.0, -1.5)), engaged=False)
    assert np.array_equal(off.setpoint_ned_m_s, np.zeros(3)) and off.record.mode is Mode.VISUAL
    far = (-0.8, 0.0, -1.5)  # 2.3 m behind a target wanted at 1.0 m
    on = [pl.tick(t + 0.02 * k, pursuer(t + 0.02 * k, far), engaged=True) for k in range(1, 20)]
    assert on[-1].setpoint_ned_m_s[0] > 0.2
    pl.engage(0.0)
    assert np.array_equal(pl.shaper.v_ned_m_s, np.zeros(3)) and pl.tracker.mode is Mode.IDLE


def test_frames_without_a_pose_count_but_are_not_fused() -> None:
    """GIVEN a frame whose capture time telemetry could not place THEN it counts as a frame, is not fused, and the
    next tick's record counts it among its frames but not among its detections."""
    pl = tracking_pipeline()
    pl.tick(0.995, pursuer(0.995), engaged=True)  # the frames before
    c0 = pl.counters.fused
    assert pl.frame(FrameInput(1.0, None, detection_of(P_TARGET))) is None
    rec = pl.tick(1.0, pursuer(1.0), engaged=True).record
    assert pl.counters.frames_no_pose == 1 and pl.counters.fused == c0
    assert rec.frames == 1 and rec.frames_detected == 0 and not rec.detected


def test_the_tracker_counts_on_the_shaper_it_flies_through_even_after_a_set() -> None:
    # GIVEN a pipeline whose shaper is gentler than the tracker's own figures
    shaper = ShaperParams(a_max_m_s2=(2.0, 2.5, 1.5), j_max_m_s3=(9.0, 8.0, 10.0))
    pl = Pipeline(PipelineParams(shaper=shaper, tracker=TrackerParams(lead_jerk_m_s3=50.0)), CAM)
    # THEN the lead law and the recoverability check take the shaper's, WHEN built and WHEN a `set` changes the rest
    assert (pl.tracker.p.lead_jerk_m_s3, pl.tracker.p.pursuer_a_max_m_s2) == (8.0, 1.5)
    pl.set_tracker_params(TrackerParams(offset_m=1.7, lead_jerk_m_s3=50.0, pursuer_a_max_m_s2=9.0))
    assert (pl.tracker.p.lead_jerk_m_s3, pl.tracker.p.pursuer_a_max_m_s2, pl.tracker.p.offset_m) == (8.0, 1.5, 1.7)


def test_the_recoverability_check_counts_on_no_more_speed_than_the_safety_filter_allows() -> None:
    """GIVEN a safety filter limited to 1.5 m/s horizontally, the tracker's own figure 3 m/s
    WHEN the pipeline is built, WHEN a `set` asks for 5 m/s, and WHEN lower limits are flown (the vehicle's envelope,
    which only ever lowers the configured ones)
    THEN the recoverability check (and the flight to a recovery pose) counts on the safety filter's limit: a pose
    to the side takes as long as the double integrator at 1.2 m/s needs, not 3."""
    slow = SafetyParams(v_max_h_m_s=1.5)
    pl = Pipeline(PipelineParams(safety=slow, tracker=TrackerParams(pursuer_v_max_m_s=3.0)), CAM)
    assert pl.tracker.p.pursuer_v_max_m_s == 1.5
    pl.set_tracker_params(TrackerParams(pursuer_v_max_m_s=5.0))
    assert pl.tracker.p.pursuer_v_max_m_s == 1.5
    slower = SafetyParams(v_max_h_m_s=1.2)
    pl.set_limits(pl.params.shaper, slower)
    assert pl.tracker.p.pursuer_v_max_m_s == 1.2
    # a box 2 m east of the pursuer's view: the pose is straight east of it, at the same depth
    box = ReachBox(np.array([1.4, 1.9, -1.6]), np.array([1.6, 2.1, -1.4]), 1.5)
    p = pl.tracker.p
    plan = plan_for_box(box, pursuer(0.0), p, pl.tracker.tm, CAM, pl.params.safety.geofence, 0.0)
    d_east = float(plan.pose_ned_m[1] - P_PURSUER[1])
    assert d_east > 1.0
    a = p.pursuer_a_max_m_s2
    assert plan.time_to_reach_s == max(
        min_time_to_reach_s(float(plan.pose_ned_m[i] - P_PURSUER[i]), 0.0, 1.2, a) for i in range(3)
    )
    assert plan.time_to_reach_s > max(
        min_time_to_reach_s(float(plan.pose_ned_m[i] - P_PURSUER[i]), 0.0, 3.0, a) for i in range(3)
    )


def test_the_shaped_setpoint_never_outruns_the_braking_curve() -> None:
    """Found by the soak's flight logs: the shaper runs after the safety filter and limits jerk, so while the
    braking curve falls (the vehicle nearing a wall) the shaped setpoint lagged 0.1-0.15 m/s above it. GIVEN a
    command of full speed north from the far side of the fence WHEN the lagged vehicle flies the pipeline's setpoints
    THEN no setpoint is faster towards the north wall than the curve allows at the vehicle's distance from it."""
    pl = tracking_pipeline()
    real_update = pl.tracker.update

    def full_north(t_s: float, p: PursuerState, est: object) -> object:
        return dataclasses.replace(real_update(t_s, p, est), v_cmd_ned_m_s=np.array([3.0, 0.0, 0.0]))

    pl.tracker.update = full_north  # type: ignore[method-assign]
    north_wall = pl.params.safety.geofence.north_max_m
    p, v = np.array([-2.4, 0.0, -1.5]), np.zeros(3)
    dt, tau = 0.02, 0.3
    worst = -math.inf
    for k in range(300):
        t = 1.0 + k * dt
        out = pl.tick(t, PursuerState(t, p.copy(), v.copy(), 0.0, 0.0, 0.0), engaged=True)
        worst = max(worst, out.setpoint_ned_m_s[0] - pl.safety.v_allow_m_s(north_wall - p[0]))
        v = v + (out.setpoint_ned_m_s - v) * (dt / tau)
        p = p + v * dt
    assert p[0] > 1.5, "the vehicle never neared the wall"
    assert worst <= 1e-9


def test_held_to_the_curve_the_shaper_still_brakes_at_its_own_rate() -> None:
    """GIVEN the vehicle and the shaper at 1.5 m/s north, 1.9 m from the north wall (above the curve there)
    WHEN the tracker commands a stop
    THEN the setpoint comes down no slower than it does with no wall in reach: holding it to the curve keeps the
    shaper's braking."""

    def ticks_to_stop(fence: Geofence) -> int:
        pl = tracking_pipeline(safety=SafetyParams(geofence=fence))
        real_update = pl.tracker.update

        def stop(t_s: float, p: PursuerState, est: object) -> object:
            return dataclasses.replace(real_update(t_s, p, est), v_cmd_ned_m_s=np.zeros(3))

        pl.tracker.update = stop  # type: ignore[method-assign]
        pl.shaper.reset(np.array([1.5, 0.0, 0.0]))
        p, v = np.array([0.6, 0.0, -1.5]), np.array([1.5, 0.0, 0.0])
        for k in range(200):
            t = 1.0 + k * 0.02
            sp = pl.tick(t, PursuerState(t, p.copy(), v.copy(), 0.0, 0.0, 0.0), engaged=True).setpoint_ned_m_s
            if sp[0] < 0.05:
                return k
            v = v + (sp - v) * (0.02 / 0.3)
            p = p + v * 0.02
        return 200

    near = ticks_to_stop(Geofence())
    free = ticks_to_stop(Geofence(-50.0, 50.0, -50.0, 50.0, 0.3, 2.7))
    assert free < 50
    assert near <= free


ASIDE = np.array([2.0, 0.5, -1.5])  # 2 m ahead, 0.5 m to the right: SVT+ asks to fly on and to turn


def _svt_plus_tracking_aside() -> Pipeline:
    return tracking_pipeline(target=ASIDE, tracker=TrackerParams(kind=TrackerKind.SVT_PLUS))


def test_stale_telemetry_while_tracking_brings_the_setpoint_to_rest_and_does_not_turn() -> None:
    """GIVEN SVT+ tracking a target ahead and to the side (flying towards it, turning towards it) WHEN the pursuer's
    telemetry stops being fresh (its last sample ages past stale_pursuer_s) while frames still come THEN the safety
    filter holds: the setpoint falls to zero through the shaper without ever growing, and the heading goes back to
    the engaged one instead of the tracker's."""
    pl = _svt_plus_tracking_aside()
    t = 1.0
    moving = pl.tick(t, pursuer(t), engaged=True)
    assert np.linalg.norm(moving.setpoint_ned_m_s) > 0.2 and moving.yaw_rad > math.radians(5)
    frozen = pursuer(t)  # the last sample: it only ages from here
    speeds = []
    for k in range(1, 60):
        tk = t + 0.02 * k
        pl.frame(FrameInput(tk, looking_north(P_PURSUER), detection_of(ASIDE)))
        out = pl.tick(tk, frozen, engaged=True)
        if tk - t > 0.2 + 1e-9:
            assert SafetyReason.STALE_PURSUER_STATE in out.safety_reasons
            assert out.yaw_rad == pytest.approx(pl.tracker.yaw_rad)  # the engaged heading
            speeds.append(float(np.linalg.norm(out.setpoint_ned_m_s)))
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(speeds))  # never grows while held
    assert speeds[-1] < 1e-6 and speeds[0] > 0.05  # brought to rest by the shaper, not cut off


def test_a_safety_hold_is_reported_once_when_it_begins_and_once_when_it_ends() -> None:
    """GIVEN SVT+ tracking WHEN the pursuer's telemetry goes stale for a while, then is fresh again THEN one warning
    event says the safety filter holds and why, and one says when it ended: the ground sees why the vehicle stopped."""
    pl = _svt_plus_tracking_aside()
    t = 1.0
    pl.tick(t, pursuer(t), engaged=True)
    frozen = pursuer(t)
    events = []
    for k in range(1, 40):
        tk = t + 0.02 * k
        pl.frame(FrameInput(tk, looking_north(P_PURSUER), detection_of(ASIDE)))
        events += pl.tick(tk, frozen if k < 30 else pursuer(tk), engaged=True).events
    said = [(e.kind, e.message, dict(e.data)) for e in events if dict(e.data).get("safety")]
    assert said == [
        (EventKind.WARNING, "safety hold: stale_pursuer_state", {"safety": "hold", "reasons": "stale_pursuer_state"}),
        (EventKind.INFO, "safety hold ended", {"safety": "ok"}),
    ]


def test_a_hold_for_stale_telemetry_never_speeds_up_from_an_accelerating_setpoint() -> None:
    """GIVEN the setpoint still accelerating (the shaper ramping towards 3 m/s) WHEN the pursuer's telemetry goes
    stale THEN from the last setpoint flown on fresh telemetry on, the held setpoints only fall to rest. The shaper
    carried its acceleration on into the hold (its jerk limit ramps it down): the setpoint rose from 2.3 to 3.0 m/s
    with no position known."""
    pl = _svt_plus_tracking_aside()
    real = pl.tracker.update
    pl.tracker.update = lambda t, p, e: dataclasses.replace(real(t, p, e), v_cmd_ned_m_s=np.array([3.0, 0.0, 0.0]))
    pl.shaper.reset(np.zeros(3))
    t = 1.0
    for k in range(15):
        t = 1.0 + 0.02 * k
        pl.tick(t, pursuer(t), engaged=True)
    assert pl.shaper.a_ned_m_s2[0] > 2.0  # still speeding up
    frozen = pursuer(t)  # the last sample: it only ages from here
    speeds, held = [], []
    for k in range(1, 80):
        out = pl.tick(t + 0.02 * k, frozen, engaged=True)
        speeds.append(float(np.linalg.norm(out.setpoint_ned_m_s)))
        held.append(SafetyReason.STALE_PURSUER_STATE in out.safety_reasons)
    first = held.index(True)
    assert all(held[first:])
    after = speeds[first - 1 :]  # from the last setpoint flown before the hold
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(after)), after[:8]
    assert after[-1] < 1e-6


def test_a_tick_without_pursuer_state_restarts_the_shaper_from_the_zero_it_flew() -> None:
    """GIVEN a pipeline flying at speed WHEN one engaged tick has no pursuer state (its setpoint is zero) THEN the
    next setpoint is shaped from that zero, not from the speed before it: it jumped back to it, unshaped."""
    pl = _svt_plus_tracking_aside()
    before = pl.tick(1.0, pursuer(1.0), engaged=True)
    assert np.linalg.norm(before.setpoint_ned_m_s) > 0.2
    assert np.array_equal(pl.tick(1.02, None, engaged=True).setpoint_ned_m_s, np.zeros(3))
    after = pl.tick(1.04, pursuer(1.04), engaged=True)
    a_max = np.array(pl.params.shaper.a_max_m_s2)
    assert np.all(np.abs(after.setpoint_ned_m_s) <= a_max * 0.02 + 1e-9), after.setpoint_ned_m_s


def test_an_engaged_tick_without_pursuer_state_commands_nothing() -> None:
    """GIVEN a pipeline flying towards a target WHEN a tick comes with no pursuer state at all (no telemetry yet or
    any more) THEN its setpoint is zero, not the last one flown."""
    pl = _svt_plus_tracking_aside()
    assert np.linalg.norm(pl.tick(1.0, pursuer(1.0), engaged=True).setpoint_ned_m_s) > 0.2
    out = pl.tick(1.02, None, engaged=True)
    assert np.array_equal(out.setpoint_ned_m_s, np.zeros(3))
