"""The one pipeline from frame to setpoint: where a frame becomes a setpoint.

    processed frame (capture time, pursuer pose at capture, detection or none)
        -> `Pipeline.frame`: marker -> NED with the pose at capture -> estimator update; tracker told of the frame
    control tick (time, pursuer state, engaged?)
        -> `Pipeline.tick`: estimate at t -> tracker (mode machine, command) -> safety -> shaper -> setpoint (held to
           the safety filter's braking curves once more, since the shaper lags),
           plus the tick's record (the flight-log row) and its events; it also publishes the prediction from which
           `Pipeline.roi` places the next frame's region of interest.

This is the only place that orders estimator, tracker, safety and shaper, the only place that computes the ROI for
the next frame and the only place that checks the geofence each tick. The service on the drone, the lockstep
simulator and the latency bench all step this object; they do I/O, threads and scheduling around it and nothing
else. Policy (what to do when the target stays lost, or the vehicle is outside the fence) is the supervisor's: the
tick reports what it saw (`TickOutput.lost_for_s`, `TickOutput.outside_geofence`).

Pure: time comes in as an argument; one thread steps it. `roi` may be called from another thread: it only reads the
immutable prediction the last tick published.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from .envelope import VehicleEnvelope
from .estimator import UpdateResult
from .events import Event, EventKind
from .geometry import CameraModel, Pose
from .observer import ROI_SIGMAS, Roi, observation, roi_from_prediction
from .params import EstimatorParams, MarkerParams, SafetyParams, ShaperParams, TargetModelParams, TrackerParams
from .reach import RecoveryPlan
from .safety import HOLD_REASONS, SafetyFilter, SafetyReason
from .shaper import VelocityShaper
from .svt_plus import SvtPlusParams
from .tracker import Tracker
from .trackers import make_estimator, make_tracker
from .types import Detection, Mode, PursuerState, SwitchReason, TargetEstimate, TickRecord

__all__ = ["FrameInput", "Pipeline", "PipelineCounters", "PipelineParams", "TickOutput"]

F64 = NDArray[np.float64]
_NAN3 = np.full(3, np.nan)
_NAN3.setflags(write=False)
# How fast the ROI grows with the age of the prediction it is placed from (m per s of age): the prediction is up to a
# control period old when a frame is processed, and a target that turned since is still inside the window.
ROI_SIGMA_GROWTH_M_S = 0.5
ROI_MARGIN_PX = 12.0


@dataclass(frozen=True)
class PipelineParams:
    tracker: TrackerParams = field(default_factory=TrackerParams)
    target_model: TargetModelParams = field(default_factory=TargetModelParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    shaper: ShaperParams = field(default_factory=ShaperParams)
    marker: MarkerParams = field(default_factory=MarkerParams)
    svt_plus: SvtPlusParams = field(default_factory=SvtPlusParams)  # SVT+'s own (tracker kind svt-plus)
    stale_frame_s: float = 0.5  # no new frame for this long -> the camera is reported stalled

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stale_frame_s) and self.stale_frame_s > 0):
            raise ValueError(f"stale_frame_s must be > 0 s, got {self.stale_frame_s}")


@dataclass(frozen=True, slots=True)
class FrameInput:
    """One processed camera frame. `pose` is None when telemetry had no pursuer pose for the capture time (the frame
    then counts as seen but cannot be placed); `detection` is None when the marker was not found."""

    t_capture_s: float
    pose: Pose | None
    detection: Detection | None


@dataclass(frozen=True, slots=True)
class TickOutput:
    setpoint_ned_m_s: F64  # what to send to the autopilot (zero while not engaged)
    record: TickRecord  # the tick's flight-log row
    events: tuple[Event, ...]
    lost_for_s: float | None  # how long the tracker has been in LOST (None: not LOST)
    outside_geofence: bool  # the pursuer's reported position is outside the geofence
    safety_reasons: frozenset[SafetyReason]  # what the safety filter changed or why it held (engaged ticks)
    recovery: RecoveryPlan | None  # the recovery plan being flown (RECOVERY / SEARCH)
    yaw_rad: float  # the heading to command: the engaged one unless the tracker turns the camera (SVT+)


@dataclass
class PipelineCounters:
    frames: int = 0
    frames_no_pose: int = 0
    detections: int = 0
    fused: int = 0
    gate_rejections: int = 0
    safety_interventions: int = 0


def with_flight_limits(tracker: TrackerParams, shaper: ShaperParams, safety: SafetyParams) -> TrackerParams:
    """The tracker counting on the shaper and the safety filter it flies through: the lead law's ramp lag from the
    shaper's jerk limit, the recoverability check's acceleration from its acceleration limit, and its speed (and the
    recovery flight's) at most the safety filter's horizontal limit (so no caller can set them apart)."""
    return replace(
        tracker,
        lead_jerk_m_s3=min(shaper.j_max_m_s3),
        pursuer_a_max_m_s2=min(shaper.a_max_m_s2),
        pursuer_v_max_m_s=min(tracker.pursuer_v_max_m_s, safety.v_max_h_m_s),
    )


def heading_loop_of(plus: SvtPlusParams, envelope: VehicleEnvelope) -> SvtPlusParams:
    """SVT+'s camera model turning as the vehicle's heading loop does (MC_YAW_P, MC_YAWRATE_MAX)."""
    return replace(plus, yaw_p_1_s=envelope.yaw_p_1_s, yaw_rate_max_rad_s=envelope.yaw_rate_max_rad_s)


class Pipeline:
    def __init__(self, params: PipelineParams, camera: CameraModel, *, yaw_rad: float = 0.0) -> None:
        self.camera = camera
        self._set_limits(params, params.shaper, params.safety)
        self.estimator = make_estimator(self.params.estimator, self.params.tracker, self._plus)
        self.tracker = self._make_tracker(self.params.tracker, self.params.target_model, yaw_rad)
        self.counters = PipelineCounters()
        self._hint: TargetEstimate | None = None  # the prediction the last tick published, for the next ROI
        self._frames_since = 0
        self._fused_since = 0
        self._last_mode = Mode.IDLE
        self._t_lost_s = math.inf
        self._t_last_frame_s: float | None = None  # capture time of the newest frame (None: none since start)
        self._t_first_tick_s: float | None = None
        self._camera_stalled = False
        self._safety_holding = False  # the last engaged tick's safety filter held for bad input
        self.t_newest_fused_s = -math.inf  # capture time of the newest fused detection

    def _set_limits(self, params: PipelineParams, shaper: ShaperParams, safety: SafetyParams) -> None:
        self.params = replace(
            params, shaper=shaper, safety=safety, tracker=with_flight_limits(params.tracker, shaper, safety)
        )
        # SVT+ predicts the pursuer under the safety filter's speed limits
        self._plus = replace(
            params.svt_plus,
            v_max_h_m_s=safety.v_max_h_m_s,
            v_max_up_m_s=safety.v_max_up_m_s,
            v_max_down_m_s=safety.v_max_down_m_s,
        )
        self.safety = SafetyFilter(safety)
        self.shaper = VelocityShaper(shaper)

    def set_limits(self, shaper: ShaperParams, safety: SafetyParams, envelope: VehicleEnvelope | None = None) -> None:
        """Fly other shaper and safety limits (the service: the vehicle's envelope, read once connected); SVT+'s
        camera model turns as `envelope`'s heading loop does (None: as before). The tracker keeps its parameters (a
        `set` command's too) and counts on the new shaper; it, the safety filter and the shaper start over, as
        `engage` does: call it before engaging. The target estimate is kept."""
        params = replace(self.params, tracker=self.tracker.p, target_model=self.tracker.tm)
        if envelope is not None:
            params = replace(params, svt_plus=heading_loop_of(params.svt_plus, envelope))
        self._set_limits(params, shaper, safety)
        self.tracker = self._make_tracker(self.params.tracker, self.params.target_model, self.tracker.yaw_rad)

    def _make_tracker(self, tracker: TrackerParams, target_model: TargetModelParams, yaw_rad: float) -> Tracker:
        return make_tracker(
            tracker,
            target_model,
            self.camera,
            self.params.safety.geofence,
            yaw_rad=yaw_rad,
            marker_size_m=self.params.marker.size_m,
            plus=self._plus,
        )

    @property
    def yaw_rad(self) -> float:
        return self.tracker.yaw_rad

    def engage(self, yaw_rad: float) -> None:
        """Start (or restart) tracking, camera along `yaw_rad`: the mode machine starts over from IDLE and the shaper
        from rest, as when OFFBOARD starts with a zero setpoint."""
        self.tracker = self._make_tracker(self.tracker.p, self.tracker.tm, yaw_rad)
        self._last_mode = Mode.IDLE
        self._t_lost_s = math.inf
        self.shaper.reset(np.zeros(3), np.zeros(3))

    def set_tracker_params(self, tracker: TrackerParams, target_model: TargetModelParams | None = None) -> None:
        self.tracker.set_params(with_flight_limits(tracker, self.params.shaper, self.params.safety), target_model)

    # --- frames ----------------------------------------------------------------------------------------------------
    def roi(self, t_capture_s: float, pose: Pose) -> Roi | None:
        """Where to look for the marker in a frame captured at `t_capture_s` from `pose`: the last tick's prediction
        carried to the capture time, its window widened with the prediction's age. None: search the whole frame."""
        hint = self._hint
        if hint is None or not hint.is_finite():
            return None
        dt = t_capture_s - hint.t_s
        p = hint.p_ned_m + hint.v_ned_m_s * dt
        sigma = math.sqrt(max(0.0, float(np.trace(hint.P[:3, :3])))) + ROI_SIGMA_GROWTH_M_S * abs(dt)
        return roi_from_prediction(
            self.camera, self.params.marker, p, ROI_SIGMAS * sigma, pose, margin_px=ROI_MARGIN_PX
        )

    def frame(self, f: FrameInput) -> UpdateResult | None:
        """Fuse one processed frame. Returns the estimator's verdict, None when there was nothing to fuse."""
        c = self.counters
        c.frames += 1
        self._frames_since += 1
        if self._t_last_frame_s is None or f.t_capture_s > self._t_last_frame_s:
            self._t_last_frame_s = f.t_capture_s
        if f.pose is None:
            c.frames_no_pose += 1
            self.tracker.notify_frame(f.t_capture_s, False)
            return None
        res = None
        if f.detection is not None:
            c.detections += 1
            res = self.estimator.update(observation(self.camera, f.t_capture_s, f.detection, f.pose))
            c.gate_rejections += res is UpdateResult.REJECTED_GATE
        fused = res is UpdateResult.FUSED or res is UpdateResult.INITIALISED
        if fused:
            c.fused += 1
            self._fused_since += 1
            self.t_newest_fused_s = max(self.t_newest_fused_s, f.t_capture_s)
        self.tracker.notify_frame(f.t_capture_s, fused)
        return res

    # --- the control tick ------------------------------------------------------------------------------------------
    def tick(
        self, t_s: float, pursuer: PursuerState | None, *, engaged: bool, p_target_true_ned_m: F64 | None = None
    ) -> TickOutput:
        """One control tick at `t_s`. `engaged`: the setpoint will be flown (OFFBOARD, commanded by us); otherwise
        the mode machine still runs, but safety and shaper rest and the setpoint is zero. `p_target_true_ned_m` is
        the ground truth, known only in simulation, recorded as it is."""
        events: list[Event] = []
        est = self.estimator.estimate(t_s)
        self._hint = est
        if self._t_first_tick_s is None:
            self._t_first_tick_s = t_s
        self._check_camera(t_s, events)

        mode = self.tracker.mode
        switch = None
        recovery = None
        setpoint = np.zeros(3)
        yaw = self.tracker.yaw_rad
        reasons: frozenset[SafetyReason] = frozenset()
        outside = False
        if pursuer is not None:
            out = self.tracker.update(t_s, pursuer, est)
            mode, switch, recovery = out.mode, out.switch, out.recovery
            if switch is not None:
                events.append(self._switch_event(t_s, out.mode, switch, recovery))
            if mode is Mode.LOST and self._last_mode is not Mode.LOST:
                self._t_lost_s = t_s
            self._last_mode = mode
            outside = not self.params.safety.geofence.contains(pursuer.p_ned_m)
            if engaged:
                safe = self.safety.apply(t_s, out.v_cmd_ned_m_s, pursuer)
                reasons = safe.reasons
                if safe.hold:
                    # bad input, nothing to steer by: brake from the setpoint flown now; an acceleration that would
                    # still push the speed on (the jerk limit ramps it down) is dropped
                    v, a = self.shaper.v_ned_m_s, self.shaper.a_ned_m_s2
                    self.shaper.reset(v, np.where(a * v > 0.0, 0.0, a))
                shaped = self.shaper.step(safe.v_ned_m_s)
                held = safe.bound(shaped.v_ned_m_s)
                if held is None:
                    setpoint = shaped.v_ned_m_s
                else:  # the shaper lagged behind a falling braking curve: the curve wins, the shaper goes on from it
                    # keep the shaper's braking, drop only an acceleration that would push on past the curve
                    a = shaped.a_ned_m_s2
                    a = np.where(held < shaped.v_ned_m_s, np.minimum(a, 0.0), a)
                    a = np.where(held > shaped.v_ned_m_s, np.maximum(a, 0.0), a)
                    self.shaper.reset(held, a)
                    setpoint = held
                    reasons |= {SafetyReason.GEOFENCE_BRAKE}
                self.counters.safety_interventions += bool(reasons)
                self._check_hold(t_s, reasons, events)
                # the tracker's heading unless the safety filter holds (bad input: nothing to turn towards)
                if out.yaw_rad is not None and math.isfinite(out.yaw_rad) and not safe.hold:
                    yaw = out.yaw_rad
        elif engaged:
            self.shaper.reset()  # the zero flown now is where the next shaped setpoint starts from
        if not engaged:
            self._safety_holding = False
        lost_for = t_s - self._t_lost_s if mode is Mode.LOST else None

        rec = TickRecord(
            t_s=t_s,
            mode=mode,
            detected=self._fused_since > 0,
            p_pursuer_ned_m=pursuer.p_ned_m if pursuer is not None else _NAN3,
            v_pursuer_ned_m_s=pursuer.v_ned_m_s if pursuer is not None else _NAN3,
            p_target_est_ned_m=est.p_ned_m if est is not None else _NAN3,
            v_target_est_ned_m_s=est.v_ned_m_s if est is not None else _NAN3,
            v_cmd_ned_m_s=setpoint,
            p_target_true_ned_m=p_target_true_ned_m if p_target_true_ned_m is not None else _NAN3,
            offset_ned_m=self.tracker.offset_ned_m,
            frames=self._frames_since,
            frames_detected=self._fused_since,
            switch_reason=switch,
            recovery_pose_ned_m=recovery.pose_ned_m if recovery is not None else None,
            recoverable=recovery.recoverable if recovery is not None else None,
            rpy_pursuer_rad=(
                np.array((pursuer.roll_rad, pursuer.pitch_rad, pursuer.yaw_rad)) if pursuer is not None else None
            ),
            p_target_cov_ned_m2=est.P[:3, :3] if est is not None else None,
            reach_lo_ned_m=recovery.box.lo_ned_m if recovery is not None else None,
            reach_hi_ned_m=recovery.box.hi_ned_m if recovery is not None else None,
        )
        self._frames_since = self._fused_since = 0
        return TickOutput(setpoint, rec, tuple(events), lost_for, outside, reasons, recovery, yaw)

    def _switch_event(self, t_s: float, mode: Mode, switch: SwitchReason, recovery: RecoveryPlan | None) -> Event:
        extra: dict[str, float | bool | int] = {}
        if recovery is not None and mode is Mode.RECOVERY:
            # the paper's Definition 1, reported with every recovery
            extra = {
                "recoverable": recovery.recoverable,
                "time_to_reach_s": round(recovery.time_to_reach_s, 3),
                "clamped": recovery.clamped,
                "shortfall_m": round(recovery.shortfall_m, 3),
                "corners_in_view": recovery.corners_in_view,
            }
        msg = f"{self._last_mode.value} -> {mode.value}"
        return Event.make(t_s, EventKind.MODE_SWITCH, msg, reason=switch, **extra)

    def camera_live(self, t_s: float) -> bool:
        """A frame was captured within stale_frame_s of t_s (the camera is delivering)."""
        t = self._t_last_frame_s
        return t is not None and t_s - t <= self.params.stale_frame_s

    def _check_camera(self, t_s: float, events: list[Event]) -> None:
        since = self._t_last_frame_s if self._t_last_frame_s is not None else self._t_first_tick_s
        assert since is not None
        stalled = t_s - since > self.params.stale_frame_s
        if stalled and not self._camera_stalled:
            what = "no camera frame yet" if self._t_last_frame_s is None else "no new camera frame"
            events.append(
                Event.make(t_s, EventKind.WARNING, f"camera stalled: {what} for {t_s - since:.1f} s", camera="stalled")
            )
        elif not stalled and self._camera_stalled:
            events.append(Event.make(t_s, EventKind.INFO, "camera frames again", camera="ok"))
        self._camera_stalled = stalled

    def _check_hold(self, t_s: float, reasons: frozenset[SafetyReason], events: list[Event]) -> None:
        """Say when the safety filter starts and stops holding the vehicle for bad input: the ground sees why it
        stopped (a link that delays telemetry holds it for as long as the delay lasts)."""
        why = sorted(r.value for r in reasons & HOLD_REASONS)
        if why and not self._safety_holding:
            msg = f"safety hold: {', '.join(why)}"
            events.append(Event.make(t_s, EventKind.WARNING, msg, safety="hold", reasons=",".join(why)))
        elif not why and self._safety_holding:
            events.append(Event.make(t_s, EventKind.INFO, "safety hold ended", safety="ok"))
        self._safety_holding = bool(why)

    @property
    def camera_stalled(self) -> bool:
        return self._camera_stalled
