"""SVT+: the Switched Visual Tracker with a recovery decision that is never worse than holding.

The visual mode and the loss detection are SVT's (tracker.py), flown with the lead law (lead.py) on an
acceleration-estimating filter (estimator_ca.py). What changes is what a loss leads to. At the loss, three ways of
getting the target back into view are predicted, each as the time until the target's predicted position is back in
the image (margin `image_margin_px`), over the horizon t_R:

- PREDICT, fly on the prediction: the visual law keeps following the filter's prediction (its acceleration decaying
  as the Singer model says); the pursuer is modelled as the same first-order velocity loop the lead law assumes.
- HOLD: stop (the Baseline's choice); the target may come back by itself (a turn at the edge of view). The pursuer
  brakes as the same first-order loop. In PREDICT and HOLD the camera turns towards the prediction as SVT+ turns it
  (within tracker.yaw_max_deg of the engaged heading), from the heading flown at the loss, at the rate of PX4's
  heading loop (`yaw_p_1_s`, MC_YAW_P, capped at `yaw_rate_max_rad_s`, MC_YAWRATE_MAX: the vehicle's own, read
  with its envelope).
- RECOVER: fly to the pose from which the *likely* part of the reach set is in view: the predicted path over
  [0, t_R] widened by `likely_sigma` standard deviations of the propagated covariance, instead of the whole
  worst-case box (which in a room is wider than the room and puts every pose on the fence). Its time is the
  pursuer's shortest time to the pose (Definition 1 (2)); a pose that does not bring that whole box into view or
  cannot be reached within t_R is not counted as recovering (time infinite) and is reported (`unrecoverable`).

A return by itself (HOLD, PREDICT) counts only once the predicted position's `return_sigma` box (its propagated
standard deviation, per axis) is wholly in the image, not just its mean: the camera has just lost the target, so a
mean at the image's edge is no promise.

The rule: take the smallest predicted time; on ties prefer HOLD, then PREDICT. RECOVER and PREDICT are chosen only
when strictly sooner than holding: never worse than holding on the prediction. When no option brings the target
back within t_R, recover at once to SVT's own pose (`svt_recovery_plan`: the likely box is then the room's, and its
pose says nothing of where the target went), and report the pose as unrecoverable when it is one
(`RecoveryDecision.unrecoverable`, the record's `recoverable` field and the `unrecoverable_recoveries` counter): it
is never flown silently. Where SVT+ predicts nothing sooner, it does what SVT does.
A PREDICT or HOLD that runs past its predicted time by `grace_s` without a detection decides again on the newer
prediction, without the option that failed and without PREDICT (a prediction that failed once is not trusted again
in this loss), so a loss ends in RECOVERY / SEARCH / LOST as SVT's does. A detection returns to VISUAL as in SVT.
The visual law's speed limit along the camera axis is at least `approach_v_max_m_s` (by default SVT's own 1 m/s:
docs/svt-plus.md says why).

Pure: time, pursuer state and the estimate are passed in.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from .envelope import PX4_DEFAULTS
from .geometry import CameraModel, Pose, floats3, rot_z, wrap_angle
from .lead import ESTIMATE_LAG_S, feedforward_velocity
from .params import Geofence, TargetModelParams, TrackerParams, VisualLaw
from .reach import ReachBox, RecoveryPlan
from .tracker import FENCE_MARGIN_M, Tracker, TrackerOutput, plan_for_box, svt_recovery_plan, within_arena
from .types import Mode, PursuerState, SwitchReason, TargetEstimate

__all__ = [
    "Action",
    "RecoveryDecision",
    "SvtPlusParams",
    "SvtPlusTracker",
    "decide_recovery",
    "heading_error_after",
    "heading_towards",
]

F64 = NDArray[np.float64]


class Action(enum.Enum):
    PREDICT = "predict"
    HOLD = "hold"
    RECOVER = "recover"


@dataclass(frozen=True)
class SvtPlusParams:
    likely_sigma: float = 2.0  # the likely reach set: the predicted path +- this many standard deviations
    return_sigma: float = 1.0  # a return by itself counts once the prediction +- this many sigma is in view
    maneuver_tau_s: float = 1.0  # the Singer model's acceleration correlation time (as the filter's)
    # The target's maximum acceleration as SVT+ models it (the filter's process noise, the loss test's and the reach
    # sets' bound): the reference trajectories reach 3.9-4.3 m/s^2 at x3, beyond the paper's bound of 2 m/s^2.
    target_a_max_m_s2: float = 4.0
    # Which options the decision may take (for ablations): all three by default
    options: frozenset[Action] = frozenset({Action.PREDICT, Action.HOLD, Action.RECOVER})
    # The speed limits the pursuer flies under (the safety filter's), for the PREDICT option's forward simulation
    v_max_h_m_s: float = 3.0
    v_max_up_m_s: float = 1.5
    v_max_down_m_s: float = 1.0
    step_s: float = 0.05  # time step of the predictions
    # The heading loop the HOLD / PREDICT models turn the camera with: the vehicle's MC_YAW_P and MC_YAWRATE_MAX (the
    # pipeline sets them from the envelope; PX4's defaults until then; docs/svt-plus.md section 3a)
    yaw_p_1_s: float = PX4_DEFAULTS["MC_YAW_P"]
    yaw_rate_max_rad_s: float = math.radians(PX4_DEFAULTS["MC_YAWRATE_MAX"])
    grace_s: float = 0.3  # a PREDICT / HOLD this long past its predicted time without a detection decides again
    # The visual law's least speed limit along the camera axis (the paper's vmax). Raised to 3 m/s, the approach back
    # after a loss no longer ratchets backwards, but under the geofence's blackout budget it lost more than it gained
    # (docs/svt-plus.md); the safety filter's limits apply either way.
    approach_v_max_m_s: float = 1.0

    def __post_init__(self) -> None:
        names = (
            "likely_sigma",
            "return_sigma",
            "maneuver_tau_s",
            "step_s",
            "grace_s",
            "approach_v_max_m_s",
            "yaw_p_1_s",
            "yaw_rate_max_rad_s",
        )
        for name in (*names, "target_a_max_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0 and (v > 0 or name in ("likely_sigma", "return_sigma", "grace_s"))):
                raise ValueError(f"svt-plus {name} must be a number > 0, got {v}")


@dataclass(frozen=True)
class RecoveryDecision:
    action: Action
    t_predict_s: float  # predicted time until back in view: flying on the prediction (inf: not within t_R)
    t_hold_s: float  # ... holding
    t_recover_s: float  # ... recovering (inf unless the pose brings the likely box into view within t_R)
    plan: RecoveryPlan  # the recovery pose flown for RECOVER: the likely box's, or SVT's when that one cannot recover
    unrecoverable: bool  # RECOVER chosen with a pose that cannot recover the target within t_R


def _target_path(est: TargetEstimate, tau_m: float, times: F64) -> F64:
    """The filter's mean prediction at `times` after the estimate: Singer's decaying acceleration."""
    a0 = np.zeros(3) if est.a_ned_m_s2 is None else np.asarray(est.a_ned_m_s2, dtype=float)
    t = times[:, None]
    decay = np.exp(-t / tau_m)
    return est.p_ned_m + est.v_ned_m_s * t + a0 * tau_m * (t - tau_m * (1.0 - decay))


def _in_view(
    camera: CameraModel,
    bounds: tuple[float, float, float, float],
    R_ned_body: F64,
    p_target: Sequence[float],
    p_pursuer: Sequence[float],
) -> bool:
    pose = Pose(np.asarray(p_pursuer, dtype=np.float64), R_ned_body)
    qx, qy, qz = camera.ned_to_cam(np.asarray(p_target, dtype=np.float64), pose).tolist()
    if qz <= 1e-6:
        return False
    x0, x1, y0, y1 = bounds
    return x0 <= qx / qz <= x1 and y0 <= qy / qz <= y1


def _sigma(est: TargetEstimate, target: TargetModelParams, times: F64) -> F64:
    """One standard deviation of the predicted position at `times` after the estimate, per axis: the covariance at
    the estimate plus the Singer acceleration's spread, a_max / sqrt(3) per axis, integrated twice."""
    sig_p = np.sqrt(np.clip(np.diag(est.P)[:3], 0.0, None))
    sig_v = np.sqrt(np.clip(np.diag(est.P)[3:6], 0.0, None))
    sig_a = np.asarray(target.a_max_m_s2, dtype=float) / math.sqrt(3.0)
    if est.P_a is not None:
        sig_a = np.maximum(sig_a, np.sqrt(np.clip(np.diag(est.P_a), 0.0, None)))
    t = times[:, None]
    return np.asarray(sig_p + sig_v * t + 0.5 * sig_a * t * t, dtype=np.float64)


_CORNERS = np.array([(sx, sy, sz) for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)])


def _box_in_view(
    camera: CameraModel,
    bounds: tuple[float, float, float, float],
    R_ned_body: F64,
    centre: F64,
    half: F64,
    p_pursuer: Sequence[float],
) -> bool:
    """All eight corners of the box centre +- half are in the image (a box in front of the camera is in view if its
    corners are: the view is convex)."""
    return all(_in_view(camera, bounds, R_ned_body, q.tolist(), p_pursuer) for q in centre + half * _CORNERS)


def likely_box(est: TargetEstimate, target: TargetModelParams, tau_m: float, n_sigma: float, step_s: float) -> ReachBox:
    """The hull of the predicted path over [0, t_R], widened by n_sigma of the position's propagated uncertainty
    (`_sigma`), clipped to where the target can be."""
    T = target.t_recovery_s
    times = np.arange(0.0, T + 1e-9, step_s)
    path = _target_path(est, tau_m, times)
    spread = n_sigma * _sigma(est, target, times)
    lo, hi = (path - spread).min(axis=0), (path + spread).max(axis=0)
    return within_arena(ReachBox(lo, hi, T), target)


def heading_towards(p_from: F64, p_to: F64, engaged_yaw_rad: float, max_rad: float) -> float:
    """The heading that points the camera at `p_to` from `p_from`, kept within +-max_rad of the engaged heading; the
    engaged heading itself when the two are (horizontally) on top of each other, where a bearing means nothing."""
    dn, de = float(p_to[0] - p_from[0]), float(p_to[1] - p_from[1])
    if math.hypot(dn, de) < 0.1 or max_rad <= 0.0:
        return engaged_yaw_rad
    off = wrap_angle(math.atan2(de, dn) - engaged_yaw_rad)
    return engaged_yaw_rad + min(max(off, -max_rad), max_rad)


def heading_error_after(err0_rad: float, t_s: float, p_1_s: float, rate_max_rad_s: float) -> float:
    """The heading error t_s after a heading step of err0 under PX4's heading loop: the rate p x error, capped at
    rate_max (a linear turn at the cap until the error is rate_max / p, then exponential)."""
    e = abs(err0_rad)
    knee = rate_max_rad_s / p_1_s
    t_cap = max(0.0, (e - knee) / rate_max_rad_s)
    if t_s <= t_cap:
        return math.copysign(e - rate_max_rad_s * t_s, err0_rad)
    return math.copysign(min(e, knee) * math.exp(-p_1_s * (t_s - t_cap)), err0_rad)


def decide_recovery(
    est: TargetEstimate,
    pursuer: PursuerState,
    params: TrackerParams,
    target: TargetModelParams,
    camera: CameraModel,
    geofence: Geofence,
    yaw_rad: float,
    plus: SvtPlusParams,
    *,
    allow: frozenset[Action] = frozenset(Action),
) -> RecoveryDecision:
    """The decision at a loss (see the module docstring). Pure."""
    T = target.t_recovery_s
    dt = plus.step_s
    n = max(1, math.ceil(T / dt))
    times = np.arange(1, n + 1, dtype=np.float64) * dt
    path = _target_path(est, plus.maneuver_tau_s, times)
    path[:, 2] = np.minimum(path[:, 2], 0.0)  # not below the ground
    if target.arena is not None:
        path = np.clip(path, np.array(target.arena.lo_ned_m), np.array(target.arena.hi_ned_m))
    bounds = camera.normalized_bounds(params.image_margin_px)
    axis = [math.cos(yaw_rad), math.sin(yaw_rad), 0.0]
    lo_f = np.array(geofence.lo_ned_m) + FENCE_MARGIN_M
    hi_f = np.array(geofence.hi_ned_m) - FENCE_MARGIN_M
    half = plus.return_sigma * _sigma(est, target, times)  # a return by itself: this box wholly in view

    tau = max(params.lead_tau_s - ESTIMATE_LAG_S, dt)  # the vehicle's own velocity response
    p0, v0 = np.asarray(pursuer.p_ned_m, dtype=float), np.asarray(pursuer.v_ned_m_s, dtype=float)
    yaw_max = math.radians(params.yaw_max_deg)

    def body(p_from: Sequence[float] | F64, p_to: F64, t_s: float) -> F64:
        """The level body attitude t_s into a HOLD or PREDICT: SVT+ points the camera at the prediction (within
        yaw_max of the engaged heading), and the heading gets there as the vehicle's heading loop does, from the
        heading flown now. Held at the engaged heading when SVT+ does not turn (yaw_max 0)."""
        if yaw_max <= 0.0:
            return rot_z(yaw_rad)
        cmd = heading_towards(np.asarray(p_from, dtype=float), p_to, yaw_rad, yaw_max)
        err = wrap_angle(pursuer.yaw_rad - cmd)
        return rot_z(cmd + heading_error_after(err, t_s, plus.yaw_p_1_s, plus.yaw_rate_max_rad_s))

    # HOLD: the vehicle brakes from its velocity as a first-order loop: at time t it has gone v tau (1 - e^(-t/tau))
    t_hold = math.inf
    for i in range(n):
        p_hold = np.clip(p0 + v0 * tau * (1.0 - math.exp(-float(times[i]) / tau)), lo_f, hi_f)
        if _box_in_view(camera, bounds, body(p_hold, path[i], float(times[i])), path[i], half[i], floats3(p_hold)):
            t_hold = float(times[i])
            break

    # PREDICT: the visual law on the prediction, the pursuer as the lead law's first-order loop
    t_pred = math.inf
    p = floats3(p0)
    v = floats3(v0)
    k, off, vmax = params.gain_1_s, params.offset_m, params.vmax_axis_m_s
    a_est = np.zeros(3) if est.a_ned_m_s2 is None else np.asarray(est.a_ned_m_s2, dtype=float)
    for i in range(n):
        ti = float(times[i])
        decay = math.exp(-ti / plus.maneuver_tau_s)
        est_i = replace(
            est,
            p_ned_m=path[i],
            v_ned_m_s=est.v_ned_m_s + a_est * plus.maneuver_tau_s * (1.0 - decay),
            a_ned_m_s2=a_est * decay,
        )
        vt = feedforward_velocity(est_i, params.law is VisualLaw.LEAD, params.lead_tau_s, params.lead_jerk_m_s3)
        pt = path[i].tolist()
        u = [vt[j] + k * (pt[j] - off * axis[j] - p[j]) for j in range(3)]
        along = sum(u[j] * axis[j] for j in range(3))
        if abs(along) > vmax:
            ex = along - math.copysign(vmax, along)
            u = [u[j] - ex * axis[j] for j in range(3)]
        h = math.hypot(u[0], u[1])
        if h > plus.v_max_h_m_s:
            u[0], u[1] = u[0] * plus.v_max_h_m_s / h, u[1] * plus.v_max_h_m_s / h
        u[2] = min(max(u[2], -plus.v_max_up_m_s), plus.v_max_down_m_s)
        v = [v[j] + (u[j] - v[j]) * dt / tau for j in range(3)]
        p = [min(max(p[j] + v[j] * dt, float(lo_f[j])), float(hi_f[j])) for j in range(3)]
        if _box_in_view(camera, bounds, body(p, path[i], ti), path[i], half[i], p):
            t_pred = ti
            break

    # RECOVER: to the pose that sees the likely box
    box = likely_box(est, target, plus.maneuver_tau_s, plus.likely_sigma, dt)
    plan = plan_for_box(box, pursuer, params, target, camera, geofence, yaw_rad)
    t_rec = plan.time_to_reach_s if plan.recoverable else math.inf

    options = []
    if Action.PREDICT in allow:
        options.append((t_pred, 1, Action.PREDICT))
    if Action.HOLD in allow:
        options.append((t_hold, 0, Action.HOLD))
    if Action.RECOVER in allow:
        options.append((t_rec, 2, Action.RECOVER))
    finite = [o for o in options if math.isfinite(o[0])]
    if finite:
        action = min(finite)[2]
    elif Action.RECOVER in allow:
        # Nothing is predicted to bring it back within t_R: recover as SVT does, to SVT's own pose. The likely box
        # could not be brought into view, and at these spreads it is the room's, not the estimate's: its pose says
        # nothing of where the target went. SVT's reach box is centred on the estimate's path.
        action = Action.RECOVER
        plan = svt_recovery_plan(est, T, pursuer, params, target, camera, geofence, yaw_rad)
    else:  # recovering not allowed (an ablation): hold
        action = Action.HOLD
    return RecoveryDecision(
        action=action,
        t_predict_s=t_pred,
        t_hold_s=t_hold,
        t_recover_s=t_rec,
        plan=plan,
        unrecoverable=action is Action.RECOVER and not plan.recoverable,
    )


class SvtPlusTracker(Tracker):
    """SVT's mode machine with SVT+'s loss decision. `decisions` lists every decision taken (for logs / tests);
    `unrecoverable` counts recoveries flown to a pose that cannot recover the target within t_R."""

    def __init__(
        self,
        params: TrackerParams,
        target_model: TargetModelParams,
        camera: CameraModel,
        geofence: Geofence,
        yaw_rad: float = 0.0,
        marker_size_m: float = 0.16,
        plus: SvtPlusParams | None = None,
    ) -> None:
        self.plus = plus or SvtPlusParams()
        super().__init__(
            self._raised(params), target_model, camera, geofence, yaw_rad=yaw_rad, marker_size_m=marker_size_m
        )
        self.decision: RecoveryDecision | None = None
        self.decisions: list[RecoveryDecision] = []
        self.unrecoverable = 0
        self._deadline_s = math.inf
        self._allow: frozenset[Action] = self.plus.options

    def _raised(self, params: TrackerParams) -> TrackerParams:
        return replace(params, vmax_axis_m_s=max(params.vmax_axis_m_s, self.plus.approach_v_max_m_s))

    def set_params(self, params: TrackerParams, target_model: TargetModelParams | None = None) -> None:
        """As SVT's, keeping the raised approach speed (a `set` command must not lower it behind SVT+'s back)."""
        super().set_params(self._raised(params), target_model)

    def update(self, t_s: float, pursuer: PursuerState, estimate: TargetEstimate | None) -> TrackerOutput:
        out = self._update(t_s, pursuer, estimate)
        if estimate is None or not estimate.is_finite() or self.mode not in (Mode.VISUAL, Mode.PREDICT, Mode.HOLD):
            return out  # the engaged heading: recovery poses are planned for it
        # The camera turns towards the target (tracker.yaw_max_deg) in VISUAL, PREDICT and HOLD; RECOVERY, SEARCH
        # and LOST keep the engaged heading, for which the recovery poses are planned
        yaw = heading_towards(pursuer.p_ned_m, estimate.p_ned_m, self.yaw_rad, math.radians(self.p.yaw_max_deg))
        return replace(out, yaw_rad=yaw)

    def _update(self, t_s: float, pursuer: PursuerState, estimate: TargetEstimate | None) -> TrackerOutput:
        out = super().update(t_s, pursuer, estimate)
        if self.mode not in (Mode.PREDICT, Mode.HOLD):
            return out
        valid = estimate is not None and estimate.is_finite()
        switch = out.switch
        if valid and t_s > self._deadline_s:
            assert estimate is not None
            switch = SwitchReason.PREDICTION_EXPIRED
            # what failed is not tried again, and a prediction that failed once is not trusted again in this loss
            dropped = Action.PREDICT if self.mode is Mode.PREDICT else Action.HOLD
            self._allow = self._allow - {dropped, Action.PREDICT}
            self._decide(t_s, pursuer, estimate)
        if self.mode is Mode.PREDICT and valid:
            assert estimate is not None
            v = self._visual_command(t_s, pursuer, estimate)
        elif self.mode is Mode.RECOVERY and self._plan is not None:
            v = self._goto_command(pursuer, self._plan.pose_ned_m)
        else:
            v = np.zeros(3)
        plan = self._plan if self.mode is Mode.RECOVERY else None
        return TrackerOutput(v, self.mode, switch, plan, out.predicted_in_view)

    def _lose(self, t_s: float, pursuer: PursuerState, estimate: TargetEstimate | None) -> None:
        if estimate is None:
            super()._lose(t_s, pursuer, None)
            return
        self._t_loss_s = t_s
        self._loss_estimate = estimate
        self._allow = self.plus.options
        self._decide(t_s, pursuer, estimate)

    def _decide(self, t_s: float, pursuer: PursuerState, estimate: TargetEstimate) -> None:
        d = decide_recovery(
            estimate, pursuer, self.p, self.tm, self.camera, self.geofence, self.yaw_rad, self.plus, allow=self._allow
        )
        self.decision = d
        self.decisions.append(d)
        if d.action is Action.RECOVER:
            self._loss_estimate = estimate
            self._plan = d.plan
            self.recoveries += 1
            self.unrecoverable += d.unrecoverable
            self._deadline_s = math.inf
            self._enter(Mode.RECOVERY, t_s)
            return
        self._plan = None
        t_back = d.t_predict_s if d.action is Action.PREDICT else d.t_hold_s
        if not math.isfinite(t_back):  # a hold for want of anything better (RECOVER not allowed) lasts t_R
            t_back = self.tm.t_recovery_s
        self._deadline_s = t_s + t_back + self.plus.grace_s
        self._enter(Mode.PREDICT if d.action is Action.PREDICT else Mode.HOLD, t_s)
