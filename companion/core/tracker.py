"""The Switched Visual Tracker's mode machine, and the Baseline it is compared with (paper section 2).

VISUAL: fly to target - offset along the camera axis, feeding the estimated target velocity forward; the speed
along the camera axis is limited to vmax (the paper's tracking-rate parameter). Frames without a detection are not
a loss by themselves: the filter's prediction carries the pursuer through them. The target counts as lost, after
`loss_confirm_s` without a detection, when its prediction leaves the image, or when the reach box of everywhere it
can have gone since its last detection no longer fits the image (the paper's visibility criterion applied to what
is known); and in any case after `detection_timeout_s` without a detection.

RECOVERY (SVT): from the estimate at the loss, the target's reach box over t_R; fly to the pose from which the whole
box is in view (clamped to the geofence), at the pursuer's own speed limit. A detection switches back to VISUAL.
SEARCH: recovery ran past its time without reacquiring, so the box keeps growing with the time since the loss
(up to a cap) and the pose follows it. LOST: the search timed out: hold and report the target lost.

Baseline: the same loss logic, but HOLD (zero velocity) instead of recovering.

The visual law is the paper's unless `TrackerParams.law` is "lead" (companion/core/lead.py); SVT+ (svt_plus.py)
subclasses this machine and replaces only what happens on a loss.

Pure: time, pursuer state and the estimate are passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import CameraModel, Pose, rot_ned_from_body
from .lead import feedforward_velocity
from .params import Geofence, TargetModelParams, TrackerKind, TrackerParams, VisualLaw
from .reach import ReachBox, RecoveryPlan, plan_recovery, reach_box
from .types import Mode, PursuerState, SwitchReason, TargetEstimate

__all__ = ["Tracker", "TrackerOutput", "plan_for_box", "svt_recovery_plan", "within_arena"]

F64 = NDArray[np.float64]
_ZERO = np.zeros(3)
FENCE_MARGIN_M = 0.2  # recovery poses keep this far inside the geofence


@dataclass(frozen=True)
class TrackerOutput:
    v_cmd_ned_m_s: F64
    mode: Mode
    switch: SwitchReason | None  # set on the tick the mode changed
    recovery: RecoveryPlan | None  # the plan being flown (RECOVERY / SEARCH)
    predicted_in_view: bool | None
    yaw_rad: float | None = None  # the heading to command; None: the engaged one (SVT and the Baseline hold it)


def svt_recovery_plan(
    est: TargetEstimate,
    horizon_s: float,
    pursuer: PursuerState,
    params: TrackerParams,
    target_model: TargetModelParams,
    camera: CameraModel,
    geofence: Geofence,
    yaw_rad: float,
) -> RecoveryPlan:
    """SVT's recovery pose: the one from which the whole reach box of the estimate over `horizon_s` (the target
    model's a_max, widened by the estimate's uncertainty) is in view, kept inside the fence (Definition 1)."""
    sig = np.sqrt(np.clip(np.diag(est.P), 0.0, None))
    box = reach_box(
        est.p_ned_m,
        est.v_ned_m_s,
        target_model.a_max_m_s2,
        horizon_s,
        sigma_p_m=sig[:3],
        sigma_v_m_s=sig[3:],
        n_sigma=target_model.sigma_widen,
    )
    return plan_for_box(within_arena(box, target_model), pursuer, params, target_model, camera, geofence, yaw_rad)


def within_arena(box: ReachBox, target_model: TargetModelParams) -> ReachBox:
    """The box clipped to where the target can be: its arena, or above the ground where it has none."""
    if target_model.arena is not None:
        return box.clipped(np.array(target_model.arena.lo_ned_m), np.array(target_model.arena.hi_ned_m))
    return box.clipped(np.full(3, -np.inf), np.array([np.inf, np.inf, 0.0]))


def plan_for_box(
    box: ReachBox,
    pursuer: PursuerState,
    params: TrackerParams,
    target_model: TargetModelParams,
    camera: CameraModel,
    geofence: Geofence,
    yaw_rad: float,
) -> RecoveryPlan:
    """The recovery pose that sees `box`, with the tracker's margins and the pursuer's limits (reach.plan_recovery)."""
    return plan_recovery(
        box,
        camera,
        yaw_rad,
        geofence,
        pursuer.p_ned_m,
        pursuer.v_ned_m_s,
        t_recovery_s=target_model.t_recovery_s,
        margin_px=params.recovery_margin_px,
        fence_margin_m=FENCE_MARGIN_M,
        v_max_m_s=params.pursuer_v_max_m_s,
        a_max_m_s2=params.pursuer_a_max_m_s2,
    )


class Tracker:
    """One `update` per control tick. Call `notify_frame` for every processed frame (detected or not)."""

    def __init__(
        self,
        params: TrackerParams,
        target_model: TargetModelParams,
        camera: CameraModel,
        geofence: Geofence,
        yaw_rad: float = 0.0,
        marker_size_m: float = 0.16,
    ) -> None:
        self.p = params
        self.tm = target_model
        self.camera = camera
        self.geofence = geofence
        self.yaw_rad = yaw_rad
        self.marker_size_m = marker_size_m
        self.axis_ned = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])  # horizontal camera axis
        self.mode = Mode.IDLE
        self._t_mode_s = -math.inf
        self._t_last_frame_s = -math.inf  # capture time of the newest processed frame
        self._t_last_det_s = -math.inf  # capture time of the newest detection
        self._t_undetected_since_s = -math.inf
        self._loss_estimate: TargetEstimate | None = None
        self._plan: RecoveryPlan | None = None
        self._t_loss_s = -math.inf
        self.recoveries = 0
        self._bounds = camera.normalized_bounds(params.image_margin_px)

    @property
    def offset_ned_m(self) -> F64:
        """The wanted target - pursuer displacement."""
        return self.p.offset_m * self.axis_ned

    def notify_frame(self, t_capture_s: float, detected: bool) -> None:
        if t_capture_s < self._t_last_frame_s:
            return  # out of order: the newest frame wins
        self._t_last_frame_s = t_capture_s
        if detected:
            self._t_last_det_s = t_capture_s

    def set_params(self, params: TrackerParams, target_model: TargetModelParams | None = None) -> None:
        self.p = params
        self._bounds = self.camera.normalized_bounds(params.image_margin_px)
        if target_model is not None:
            self.tm = target_model

    # ---------------------------------------------------------------------------------------------------------
    def update(self, t_s: float, pursuer: PursuerState, estimate: TargetEstimate | None) -> TrackerOutput:
        switch: SwitchReason | None = None
        valid = estimate is not None and estimate.is_finite()
        seen_recently = self._t_last_det_s > -math.inf and self._t_last_det_s >= self._t_mode_s - 1e-9
        new_detection = self._t_last_det_s >= self._t_last_frame_s - 1e-9 and self._t_last_det_s > -math.inf

        if self.mode is not Mode.VISUAL and valid and new_detection and seen_recently:
            switch = SwitchReason.FIRST_DETECTION if self.mode is Mode.IDLE else SwitchReason.REACQUIRED
            self._enter(Mode.VISUAL, t_s)

        in_view: bool | None = None
        if self.mode is Mode.VISUAL:
            if not valid:
                switch = SwitchReason.ESTIMATE_INVALID
                self._lose(t_s, pursuer, None)
            else:
                assert estimate is not None
                in_view = self._predicted_in_view(estimate, pursuer)
                gap = self._t_last_frame_s - self._t_last_det_s
                if t_s - self._t_last_frame_s > self.p.frame_timeout_s:  # a stalled camera sees nothing
                    gap = max(gap, t_s - self._t_last_det_s)
                if not in_view and gap >= self.p.loss_confirm_s:
                    switch = SwitchReason.TARGET_LEFT_VIEW
                    self._lose(t_s, pursuer, estimate)
                elif gap >= self.p.loss_confirm_s and not self._reach_in_view(t_s, estimate, pursuer):
                    # Undetected frames alone (blur, range) are no reason to back away while everywhere the
                    # target can have gone since its last detection is still in the image; once it is not, it is.
                    switch = SwitchReason.REACH_LEFT_VIEW
                    self._lose(t_s, pursuer, estimate)
                elif gap >= self.p.detection_timeout_s:
                    switch = SwitchReason.DETECTION_TIMEOUT
                    self._lose(t_s, pursuer, estimate)
        elif (
            self.mode is Mode.RECOVERY and t_s - self._t_mode_s > self.p.recovery_timeout_factor * self.tm.t_recovery_s
        ):
            switch = SwitchReason.RECOVERY_TIMEOUT
            self._enter(Mode.SEARCH, t_s)
        elif self.mode is Mode.SEARCH and t_s - self._t_mode_s > self.p.search_timeout_s:
            switch = SwitchReason.SEARCH_TIMEOUT
            self._enter(Mode.LOST, t_s)
            self._plan = None

        if self.mode is Mode.VISUAL:
            assert estimate is not None
            v = self._visual_command(t_s, pursuer, estimate)
        elif self.mode in (Mode.RECOVERY, Mode.SEARCH) and self._loss_estimate is not None:
            if self.mode is Mode.SEARCH:
                horizon = min(self.tm.t_recovery_s + (t_s - self._t_loss_s), self.p.search_horizon_max_s)
                self._plan = self._make_plan(self._loss_estimate, horizon, pursuer)
            assert self._plan is not None
            v = self._goto_command(pursuer, self._plan.pose_ned_m)
        else:
            v = _ZERO.copy()
        return TrackerOutput(
            v, self.mode, switch, self._plan if self.mode in (Mode.RECOVERY, Mode.SEARCH) else None, in_view
        )

    # ---------------------------------------------------------------------------------------------------------
    def _enter(self, mode: Mode, t_s: float) -> None:
        self.mode = mode
        self._t_mode_s = t_s

    def _lose(self, t_s: float, pursuer: PursuerState, estimate: TargetEstimate | None) -> None:
        baseline = self.p.kind is TrackerKind.BASELINE
        if baseline or estimate is None:
            self._enter(Mode.HOLD if baseline else Mode.LOST, t_s)
            self._plan = None
            return
        self._t_loss_s = t_s
        self._loss_estimate = estimate
        self._plan = self._make_plan(estimate, self.tm.t_recovery_s, pursuer)
        self.recoveries += 1
        self._enter(Mode.RECOVERY, t_s)

    def _make_plan(self, est: TargetEstimate, horizon_s: float, pursuer: PursuerState) -> RecoveryPlan:
        return svt_recovery_plan(est, horizon_s, pursuer, self.p, self.tm, self.camera, self.geofence, self.yaw_rad)

    def _predicted_in_view(self, est: TargetEstimate, pursuer: PursuerState) -> bool:
        pose = Pose(pursuer.p_ned_m, rot_ned_from_body(pursuer.roll_rad, pursuer.pitch_rad, pursuer.yaw_rad))
        qx, qy, qz = self.camera.ned_to_cam(est.p_ned_m, pose).tolist()
        if qz <= 1e-6:
            return False
        x0, x1, y0, y1 = self._bounds
        # compare in normalized coordinates: distortion is small at the margin this test uses
        return x0 <= qx / qz <= x1 and y0 <= qy / qz <= y1

    def _reach_in_view(self, t_s: float, est: TargetEstimate, pursuer: PursuerState) -> bool:
        """Does the box of positions the target can have reached since its last detection lie inside the image?"""
        dt = max(0.0, t_s - est.t_last_update_s)
        sig = np.sqrt(np.clip(np.diag(est.P), 0.0, None))
        box = reach_box(
            est.p_ned_m - est.v_ned_m_s * dt,
            est.v_ned_m_s,
            self.tm.a_max_m_s2,
            dt,
            sigma_p_m=sig[:3],
            sigma_v_m_s=sig[3:],
            n_sigma=self.tm.sigma_widen,
        )
        pose = Pose(pursuer.p_ned_m, rot_ned_from_body(pursuer.roll_rad, pursuer.pitch_rad, pursuer.yaw_rad))
        q = self.camera.ned_to_cam(box.corners(), pose)
        if np.any(q[:, 2] <= 1e-6):
            return False
        x0, x1, y0, y1 = self._bounds
        # the whole marker must fit: shrink the image by the marker's half size at each corner's depth
        hx = 0.5 * self.marker_size_m / q[:, 2]
        x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        return bool(np.all((x - hx >= x0) & (x + hx <= x1) & (y - hx >= y0) & (y + hx <= y1)))

    def _visual_command(self, t_s: float, pursuer: PursuerState, est: TargetEstimate) -> F64:
        """v = ff v_target + k (p_target - offset - p_pursuer), its speed along the camera axis limited to vmax
        (either way: towards the target and backing off)."""
        axis = self.axis_ned
        vt = est.v_ned_m_s
        if self.p.law is VisualLaw.LEAD:
            vt = np.array(feedforward_velocity(est, True, self.p.lead_tau_s, self.p.lead_jerk_m_s3))
        v = self.p.feedforward * vt + self.p.gain_1_s * (est.p_ned_m - self.offset_ned_m - pursuer.p_ned_m)
        along = float(v @ axis)
        lim = self.p.vmax_axis_m_s
        if abs(along) > lim:
            v = v - (along - math.copysign(lim, along)) * axis
        return np.asarray(v, dtype=np.float64)

    def _goto_command(self, pursuer: PursuerState, p_goal: F64) -> F64:
        """Straight at the goal, as fast as the pursuer may, slowing so as to stop there (sqrt(2 a d) profile)."""
        d = p_goal - pursuer.p_ned_m
        dist = float(np.linalg.norm(d))
        if dist < 1e-6:
            return _ZERO.copy()
        speed = min(
            self.p.pursuer_v_max_m_s,
            math.sqrt(2.0 * 0.5 * self.p.pursuer_a_max_m_s2 * dist),
            self.p.gain_1_s * 2.0 * dist,
        )
        return d / dist * speed
