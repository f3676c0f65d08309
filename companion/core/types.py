"""Records passed between the pieces of the pure core. Units and frames are in the names."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Detection",
    "Mode",
    "PursuerState",
    "SwitchReason",
    "TargetEstimate",
    "TargetObservation",
    "TickRecord",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PursuerState:
    """What telemetry tells about the pursuer at time t_s (monotonic seconds)."""

    t_s: float
    p_ned_m: F64
    v_ned_m_s: F64
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class Detection:
    """One marker seen in one image: corners in pixels (TL, TR, BR, BL) and its pose in the camera frame."""

    marker_id: int
    corners_px: F64  # (4, 2)
    p_cam_m: F64  # marker centre in the camera optical frame
    reproj_err_px: float


@dataclass(frozen=True, slots=True)
class TargetObservation:
    """A detection turned into a target position in NED with the pursuer's pose at the frame's capture time."""

    t_capture_s: float
    p_ned_m: F64
    range_m: float
    detection: Detection


@dataclass(frozen=True, slots=True)
class TargetEstimate:
    """The filter's belief at t_s: position, velocity and their 6x6 covariance (NED); the acceleration where the
    filter estimates it (companion/core/estimator_ca.py), else None."""

    t_s: float
    p_ned_m: F64
    v_ned_m_s: F64
    P: F64  # covariance over [p, v]
    t_last_update_s: float  # capture time of the last fused detection (-inf if none)
    a_ned_m_s2: F64 | None = None
    P_a: F64 | None = None  # 3x3 covariance of the acceleration, with a_ned_m_s2

    @property
    def age_s(self) -> float:
        return self.t_s - self.t_last_update_s

    def is_finite(self) -> bool:
        # Floats, not np.isfinite: this runs every control tick, and numpy's per-call cost dominates on 3-vectors.
        return all(map(math.isfinite, self.p_ned_m.tolist())) and all(map(math.isfinite, self.v_ned_m_s.tolist()))


class Mode(enum.Enum):
    """The tracker's mode; the same names appear in logs and on MQTT."""

    IDLE = "idle"  # no target ever seen: hold
    VISUAL = "visual"  # tracking the target in view
    RECOVERY = "recovery"  # flying to the recovery pose
    SEARCH = "search"  # recovery timed out: widen from the still-growing reach set
    LOST = "lost"  # search timed out: hold and report the target lost
    HOLD = "hold"  # Baseline's "not visible": hold position
    PREDICT = "predict"  # SVT+: lost, but flying on the prediction, which comes back into view by itself


class SwitchReason(enum.Enum):
    FIRST_DETECTION = "first_detection"
    REACQUIRED = "reacquired"
    TARGET_LEFT_VIEW = "target_left_view"  # prediction leaves the image and no detection confirms it
    REACH_LEFT_VIEW = "reach_left_view"  # undetected, and where it can have gone since no longer fits the image
    DETECTION_TIMEOUT = "detection_timeout"  # no detection for too long although predicted in view
    RECOVERY_TIMEOUT = "recovery_timeout"
    SEARCH_TIMEOUT = "search_timeout"
    ESTIMATE_INVALID = "estimate_invalid"
    PREDICTION_EXPIRED = "prediction_expired"  # SVT+: the target did not come back when predicted: decide again


@dataclass(frozen=True, slots=True)
class TickRecord:
    """One control tick of a flight, the unit of flight logs and of the metrics.

    Ground truth (`p_target_true_ned_m`, `visible_true`) is only known in simulation; elsewhere NaN / None.
    """

    t_s: float
    mode: Mode
    detected: bool  # a detection was fused since the previous tick
    p_pursuer_ned_m: F64
    v_pursuer_ned_m_s: F64
    p_target_est_ned_m: F64  # NaN when unknown
    v_target_est_ned_m_s: F64
    v_cmd_ned_m_s: F64
    p_target_true_ned_m: F64  # NaN outside simulation
    offset_ned_m: F64  # the wanted target - pursuer displacement
    frames: int  # frames processed since the previous tick
    frames_detected: int  # of which the marker was detected
    switch_reason: SwitchReason | None = None
    recovery_pose_ned_m: F64 | None = None
    recoverable: bool | None = None
    # For recordings (companion/recording): what a viewer draws besides the columns of the flight log.
    rpy_pursuer_rad: F64 | None = None  # roll, pitch, yaw of the pursuer at t_s
    p_target_cov_ned_m2: F64 | None = None  # (3, 3) covariance of the estimated target position
    reach_lo_ned_m: F64 | None = None  # the reach box of the recovery being flown (RECOVERY / SEARCH)
    reach_hi_ned_m: F64 | None = None
