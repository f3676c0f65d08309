"""Frames, rotations and the pinhole camera model.

Frames (see docs/frames.md):
- world: local NED (north, east, down), metres;
- body: FRD (forward, right, down), rotated from NED by ZYX Euler angles (yaw, pitch, roll);
- camera: OpenCV optical frame (x right, y down, z forward). For a forward camera with no mounting rotation,
  body x = camera z, body y = camera x, body z = camera y.

Pure: numpy only, no I/O.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "R_BODY_FROM_CAM_FORWARD",
    "CameraModel",
    "DistortionModel",
    "Pose",
    "default_camera",
    "floats3",
    "rot_ned_from_body",
    "rot_x",
    "rot_y",
    "rot_z",
    "wrap_angle",
]

F64 = NDArray[np.float64]

# Columns are the camera axes expressed in body FRD: cam x -> body y, cam y -> body z, cam z -> body x.
R_BODY_FROM_CAM_FORWARD: F64 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def floats3(v: F64 | Sequence[float]) -> list[float]:
    """A 3-vector as three floats, for per-tick arithmetic where numpy's per-call cost on 3-vectors dominates.
    Anything else a 3-vector can be made of goes through numpy (and fails there if it is not one)."""
    if type(v) is np.ndarray and v.shape == (3,) and v.dtype == np.float64:
        return v.tolist()  # type: ignore[no-any-return]
    if type(v) in (tuple, list) and len(v) == 3:
        return [float(x) for x in v]
    return np.asarray(v, dtype=np.float64).reshape(3).tolist()  # type: ignore[no-any-return]


def rot_x(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def wrap_angle(a: float) -> float:
    """The angle a in [-pi, pi): the short way round for a difference of headings."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def rot_z(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_ned_from_body(roll_rad: float, pitch_rad: float, yaw_rad: float) -> F64:
    """R such that v_ned = R @ v_body (aerospace ZYX convention, as PX4 and MAVSDK report attitude)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass(frozen=True, slots=True)
class Pose:
    """The pursuer's pose: body origin in NED and the body-to-NED rotation."""

    p_ned_m: F64
    R_ned_body: F64

    @staticmethod
    def from_euler(p_ned_m: F64, roll_rad: float, pitch_rad: float, yaw_rad: float) -> Pose:
        return Pose(np.asarray(p_ned_m, dtype=float), rot_ned_from_body(roll_rad, pitch_rad, yaw_rad))


class DistortionModel(str, enum.Enum):
    """OpenCV's lens models; the values are the CLIs' and CameraModel's spellings (camera_info files use ROS's names,
    companion/adapters/camera_info.py)."""

    PLUMB_BOB = "plumb_bob"  # k1, k2, p1, p2, k3
    FISHEYE = "fisheye"  # k1..k4, ROS's "equidistant"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion and mounting of the pursuer's camera.

    `R_body_cam` maps camera-frame vectors into the body frame; `t_body_cam_m` is the camera's optical centre in
    the body frame. Distortion follows OpenCV: plumb_bob (k1, k2, p1, p2, k3) or fisheye (k1..k4).
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    distortion_model: DistortionModel = DistortionModel.PLUMB_BOB
    R_body_cam: F64 = field(default_factory=lambda: R_BODY_FROM_CAM_FORWARD.copy())
    t_body_cam_m: F64 = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"camera resolution must be positive, got {self.width_px}x{self.height_px}")
        if not (self.fx_px > 0 and self.fy_px > 0):
            raise ValueError(f"camera focal lengths must be positive, got fx={self.fx_px} fy={self.fy_px}")
        try:
            object.__setattr__(self, "distortion_model", DistortionModel(self.distortion_model))
        except ValueError:
            choices = " or ".join(m.value for m in DistortionModel)
            raise ValueError(f"unknown distortion model {self.distortion_model!r} ({choices})") from None

    @property
    def K(self) -> F64:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> F64:
        return np.asarray(self.dist, dtype=float)

    @property
    def hfov_rad(self) -> float:
        return math.atan(self.cx_px / self.fx_px) + math.atan((self.width_px - self.cx_px) / self.fx_px)

    def normalized_bounds(self, margin_px: float = 0.0) -> tuple[float, float, float, float]:
        """Image rectangle (shrunk by margin_px) in normalized coordinates: x_min, x_max, y_min, y_max.

        Ignores distortion: for the small distortion of the cameras this project targets the rectangle moves by a
        pixel or two at the corners; the recovery pose's margin covers that.
        """
        return (
            (margin_px - self.cx_px) / self.fx_px,
            (self.width_px - 1 - margin_px - self.cx_px) / self.fx_px,
            (margin_px - self.cy_px) / self.fy_px,
            (self.height_px - 1 - margin_px - self.cy_px) / self.fy_px,
        )

    # --- frame conversions -------------------------------------------------------------------------------------
    def R_ned_cam(self, pose: Pose) -> F64:
        return pose.R_ned_body @ self.R_body_cam

    def camera_position_ned(self, pose: Pose) -> F64:
        return pose.p_ned_m + pose.R_ned_body @ self.t_body_cam_m

    def cam_to_ned(self, p_cam_m: F64, pose: Pose) -> F64:
        """A point in the camera frame -> NED, with the pursuer's pose at the frame's capture time."""
        # p + R_nb (t_bc + R_bc p_cam): the same as camera_position_ned + R_ned_cam @ p_cam in fewer small products
        return pose.p_ned_m + pose.R_ned_body @ (self.t_body_cam_m + self.R_body_cam @ np.asarray(p_cam_m, dtype=float))

    @cached_property
    def R_body_cam_rows(self) -> list[list[float]]:
        """`R_body_cam` as float rows, for the geometric camera's per-frame blur in floats (the model is immutable)."""
        return self.R_body_cam.tolist()  # type: ignore[no-any-return]

    def ned_to_cam(self, p_ned_m: F64, pose: Pose) -> F64:
        """NED point(s) (shape (3,) or (N, 3)) -> camera frame."""
        p = np.asarray(p_ned_m, dtype=float)
        # Row-vector form of R_bc^T (R_nb^T (p - p_body) - t_bc), which equals R_ned_cam^T (p - camera position)
        # because R_nb is a rotation; fewer small numpy products than forming both first.
        return ((p - pose.p_ned_m) @ pose.R_ned_body - self.t_body_cam_m) @ self.R_body_cam

    def project_cam(self, p_cam_m: F64) -> tuple[F64, NDArray[np.bool_]]:
        """Camera-frame points (N, 3) -> pixels (N, 2) with OpenCV's distortion, and an in-front mask."""
        p = np.atleast_2d(np.asarray(p_cam_m, dtype=float))
        front = p[:, 2] > 1e-6
        z = np.where(front, p[:, 2], 1.0)
        x, y = p[:, 0] / z, p[:, 1] / z
        if any(self.dist):
            x, y = self._distort(x, y)
        uv = np.stack([self.fx_px * x + self.cx_px, self.fy_px * y + self.cy_px], axis=1)
        return uv, front

    def project_ned(self, p_ned_m: F64, pose: Pose) -> tuple[F64, NDArray[np.bool_]]:
        return self.project_cam(self.ned_to_cam(np.atleast_2d(p_ned_m), pose))

    def in_image(self, uv: F64, margin_px: float = 0.0) -> NDArray[np.bool_]:
        uv = np.atleast_2d(uv)
        return (
            (uv[:, 0] >= margin_px)
            & (uv[:, 0] <= self.width_px - 1 - margin_px)
            & (uv[:, 1] >= margin_px)
            & (uv[:, 1] <= self.height_px - 1 - margin_px)
        )

    def _distort(self, x: F64, y: F64) -> tuple[F64, F64]:
        d = list(self.dist) + [0.0] * 8
        if self.distortion_model is DistortionModel.FISHEYE:
            r = np.sqrt(x * x + y * y)
            th = np.arctan(r)
            k1, k2, k3, k4 = d[:4]
            thd = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
            scale = np.where(r > 1e-12, thd / np.where(r > 1e-12, r, 1.0), 1.0)
            return x * scale, y * scale
        k1, k2, p1, p2, k3 = d[:5]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd


def default_camera(width_px: int = 640, height_px: int = 480, hfov_deg: float = 70.0) -> CameraModel:
    """The reference camera: 640x480, 70 deg horizontal field of view (fx = fy = 457 px), forward-looking."""
    fx = (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return CameraModel(width_px, height_px, fx, fx, width_px / 2.0, height_px / 2.0)
