"""The reference camera and marker of the perception tests, and how they place a pursuer and a target."""

from __future__ import annotations

import numpy as np

from companion.core.geometry import Pose, default_camera
from companion.core.params import MarkerParams

CAM = default_camera()
MARKER = MarkerParams()


def looking_north(p_ned: tuple[float, float, float], roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose.from_euler(np.array(p_ned), roll, pitch, yaw)


def target_at_pixel(pose: Pose, u: float, v: float, depth_m: float) -> np.ndarray:
    """The NED point that the reference camera sees at pixel (u, v), depth_m along its optical axis."""
    ray = np.array([(u - CAM.cx_px) / CAM.fx_px, (v - CAM.cy_px) / CAM.fy_px, 1.0])
    return CAM.cam_to_ned(ray * depth_m, pose)
