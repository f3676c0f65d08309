"""Which tracker and which target filter a `TrackerParams` asks for: one place for the service and the simulators.

svt and baseline are the paper's (tracker.py); svt-plus is SVT+ (svt_plus.py). The lead law needs the target's
acceleration, so it gets the Singer filter (estimator_ca.py); the paper's law keeps the constant-velocity filter.
"""

from __future__ import annotations

from .estimator import TargetEstimator
from .estimator_ca import SingerParams, SingerTargetEstimator
from .geometry import CameraModel
from .params import EstimatorParams, Geofence, TargetModelParams, TrackerKind, TrackerParams, VisualLaw
from .svt_plus import SvtPlusParams, SvtPlusTracker
from .tracker import Tracker

__all__ = ["make_estimator", "make_tracker"]


def make_tracker(
    params: TrackerParams,
    target_model: TargetModelParams,
    camera: CameraModel,
    geofence: Geofence,
    *,
    yaw_rad: float = 0.0,
    marker_size_m: float = 0.16,
    plus: SvtPlusParams | None = None,
) -> Tracker:
    if params.kind is TrackerKind.SVT_PLUS:
        return SvtPlusTracker(
            params, target_model, camera, geofence, yaw_rad=yaw_rad, marker_size_m=marker_size_m, plus=plus
        )
    return Tracker(params, target_model, camera, geofence, yaw_rad=yaw_rad, marker_size_m=marker_size_m)


def make_estimator(
    params: EstimatorParams, tracker: TrackerParams, plus: SvtPlusParams | None = None
) -> TargetEstimator:
    if tracker.law is not VisualLaw.LEAD:
        return TargetEstimator(params)
    p = plus or SvtPlusParams()
    return SingerTargetEstimator(params, SingerParams((p.target_a_max_m_s2,) * 3, p.maneuver_tau_s))
