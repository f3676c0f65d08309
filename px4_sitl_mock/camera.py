"""The pursuer's simulated camera: rendered frames for the real observer, or a fast geometric model fitted to them.

World side: this module knows the truth (where the target is) and may import companion.core; the core never imports
it. Two modes with one contract -- "what would the observer report for this frame":

- `RenderedCamera.render(...)` draws a 640x480 grey frame: a cluttered room wall mapped by a homography (so it moves
  with the camera), the target's back (dark body, white quiet zone, the ArUco marker) warped by its own homography,
  lens blur, motion blur over the exposure along the marker's image motion, and sensor noise. The caller runs the
  real `MarkerObserver` on it.
- `GeometricCamera.measure(...)` projects the marker's corners, decides visibility, draws a dropout from a detection
  probability and perturbs the corners with a noise model, both FITTED to what RenderedCamera + MarkerObserver show
  (`python -m px4_sitl_mock.fit_camera_model`, docs/camera-model.md), then runs the same IPPE_SQUARE pose as the
  observer. It returns the Detection the observer would have produced, at ~30 us a frame.

Both are seeded by the numpy Generator passed in: a run is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import CameraModel, Pose
from companion.core.observer import MarkerObserver, marker_object_points
from companion.core.params import MarkerParams
from companion.core.types import Detection
from px4_sitl_mock.textures import TargetTexture, WallTexture, make_target_texture, make_wall_texture

__all__ = [
    "CameraSimParams",
    "DetectionModel",
    "ExposureMotion",
    "GeometricCamera",
    "RenderedCamera",
    "blur_vector_px",
    "marker_corners_ned",
    "project_marker_corners",
]

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]
Vec3 = F64 | tuple[float, float, float]

NORTH = np.array([1.0, 0.0, 0.0])
EAST = np.array([0.0, 1.0, 0.0])
DOWN = np.array([0.0, 0.0, 1.0])
MARKER_NORMAL_DEFAULT = (-1.0, 0.0, 0.0)  # the marker on the target's back faces the pursuer, who looks north
MARKER_UP_DEFAULT = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class CameraSimParams:
    """How the simulated camera behaves. Sources in the comments; docs/camera-model.md has the reasoning."""

    fps: float = 100.0  # paper section 4: Arducam B0385, 640x480 at 100 fps
    exposure_s: float = 0.004  # global shutter, lit indoor lab: a few ms of the 10 ms frame period (auto-exposure)
    noise_sigma_dn: float = 2.0  # read + shot noise of a small global-shutter sensor at moderate gain, 8-bit DN
    psf_sigma_px: float = 0.6  # lens + pixel integration: a sharp M12 lens at f/2 spreads an edge over ~1-2 px
    motion_blur: bool = True
    latency_s: float = 0.040  # exposure -> estimate on a Jetson-class computer; the simulator applies it
    wall_north_m: float = 2.8  # the room's far wall (design.md: north in [-2.8, 2.8]), the background plane
    clutter_per_m2: float = 5.0  # wall clutter density: makes full-frame detectMarkers cost ~5-6 ms as on a real scene
    noise_bank_size: int = 8  # precomputed noise frames (random offsets multiply the variety)
    border_margin_px: float = 3.0  # detectMarkers' minDistanceToBorder default: closer markers are rejected

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"camera fps must be > 0, got {self.fps}")
        if not (math.isfinite(self.exposure_s) and 0 <= self.exposure_s <= 1.0 / self.fps):
            raise ValueError(f"exposure must be within [0, 1/fps] s, got {self.exposure_s}")
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"camera latency must be >= 0 s, got {self.latency_s}")
        if not (self.noise_sigma_dn >= 0 and self.psf_sigma_px >= 0):
            raise ValueError("camera noise and PSF sigma must be >= 0")
        if self.noise_bank_size < 1:
            raise ValueError("noise bank needs at least one frame")

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.fps


@dataclass(frozen=True, slots=True)
class ExposureMotion:
    """What moves during the exposure: the pursuer (velocity NED, body rates FRD) and the target (velocity NED)."""

    v_pursuer_ned_m_s: F64 = field(default_factory=lambda: np.zeros(3))
    omega_body_rad_s: F64 = field(default_factory=lambda: np.zeros(3))
    v_target_ned_m_s: F64 = field(default_factory=lambda: np.zeros(3))


def _rodrigues(w: F64) -> F64:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def _marker_axes(normal_ned: Vec3, up_ned: Vec3) -> tuple[F64, F64, F64]:
    """Unit normal (out of the face), up and right (as a viewer facing the marker sees it)."""
    n = np.asarray(normal_ned, dtype=float)
    n = n / np.linalg.norm(n)
    u = np.asarray(up_ned, dtype=float)
    u = u - n * float(u @ n)
    nu = float(np.linalg.norm(u))
    if nu < 1e-6:  # normal along "up": pick any perpendicular
        u = np.cross(n, EAST if abs(n[1]) < 0.9 else NORTH)
        nu = float(np.linalg.norm(u))
    u = u / nu
    return n, u, np.cross(u, n)


def marker_corners_ned(
    p_target_ned_m: F64, size_m: float, normal_ned: Vec3 = MARKER_NORMAL_DEFAULT, up_ned: Vec3 = MARKER_UP_DEFAULT
) -> F64:
    """The marker's corners TL, TR, BR, BL in NED (4, 3), in the order and sense of `marker_object_points`."""
    _, u, r = _marker_axes(np.asarray(normal_ned, dtype=float), np.asarray(up_ned, dtype=float))
    obj = marker_object_points(size_m)
    return np.asarray(p_target_ned_m, dtype=float) + obj[:, :1] * r + obj[:, 1:2] * u


def project_marker_corners(
    camera: CameraModel,
    pose: Pose,
    p_target_ned_m: F64,
    size_m: float,
    normal_ned: Vec3 = MARKER_NORMAL_DEFAULT,
    up_ned: Vec3 = MARKER_UP_DEFAULT,
) -> tuple[F64, bool]:
    """True corner pixels (4, 2) and whether all four are in front of the camera."""
    uv, front = camera.project_ned(marker_corners_ned(p_target_ned_m, size_m, normal_ned, up_ned), pose)
    return uv, bool(np.all(front))


def _pose_at(pose: Pose, motion: ExposureMotion, dt_s: float) -> Pose:
    R = pose.R_ned_body @ _rodrigues(np.asarray(motion.omega_body_rad_s, dtype=float) * dt_s)
    return Pose(pose.p_ned_m + np.asarray(motion.v_pursuer_ned_m_s, dtype=float) * dt_s, R)


def blur_vector_px(
    camera: CameraModel, pose: Pose, p_target_ned_m: F64, motion: ExposureMotion | None, exposure_s: float
) -> F64:
    """The marker centre's image displacement over the exposure (pose is mid-exposure), pixels (du, dv)."""
    if motion is None or exposure_s <= 0:
        return np.zeros(2)
    h = exposure_s / 2.0
    p_t = np.asarray(p_target_ned_m, dtype=float)
    v_t = np.asarray(motion.v_target_ned_m_s, dtype=float)
    pts = []
    for s in (-h, h):
        uv, front = camera.project_ned(p_t + v_t * s, _pose_at(pose, motion, s))
        if not front[0]:
            return np.zeros(2)
        pts.append(uv[0])
    return np.asarray(pts[1] - pts[0], dtype=float)


def _motion_kernel(d_px: F64, psf_sigma_px: float) -> NDArray[np.float32] | None:
    """A line kernel along d_px (sampled densely, bilinear), convolved with the PSF Gaussian; None if trivial."""
    length = float(np.hypot(d_px[0], d_px[1]))
    if length < 0.3 and psf_sigma_px < 0.2:
        return None
    r = math.ceil(length / 2.0 + 3.0 * psf_sigma_px) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), dtype=np.float32)
    n = max(2, math.ceil(length * 3) + 1)
    ts = np.linspace(-0.5, 0.5, n)
    xs, ys = r + ts * d_px[0], r + ts * d_px[1]
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = (xs - x0).astype(np.float32), (ys - y0).astype(np.float32)
    np.add.at(k, (y0, x0), (1 - fx) * (1 - fy))
    np.add.at(k, (y0, x0 + 1), fx * (1 - fy))
    np.add.at(k, (y0 + 1, x0), (1 - fx) * fy)
    np.add.at(k, (y0 + 1, x0 + 1), fx * fy)
    if psf_sigma_px >= 0.2:
        k = np.asarray(cv2.GaussianBlur(k, (0, 0), psf_sigma_px), dtype=np.float32)
    k /= k.sum()
    return k


def _check_pinhole(camera: CameraModel) -> None:
    if any(camera.dist):
        raise ValueError("the simulated camera renders a pinhole image: use a camera model without distortion")


class RenderedCamera:
    """Renders the pursuer's camera frame of the target in the room. See the module docstring."""

    def __init__(
        self,
        camera: CameraModel,
        marker: MarkerParams,
        params: CameraSimParams,
        rng: np.random.Generator,
        *,
        wall: WallTexture | None = None,
    ) -> None:
        _check_pinhole(camera)
        self.camera = camera
        self.marker = marker
        self.params = params
        self._rng = rng
        dict_id = int(getattr(cv2.aruco, marker.dictionary))
        self.wall = (
            wall
            if wall is not None
            else make_wall_texture(
                rng, marker_dictionary_id=dict_id, marker_id=marker.marker_id, clutter_per_m2=params.clutter_per_m2
            )
        )
        self.target: TargetTexture = make_target_texture(dict_id, marker.marker_id)
        H, W = camera.height_px, camera.width_px
        self._pad = 16
        # Noise as separate positive and negative uint8 parts: two saturating uint8 adds are ~4x cheaper than one
        # mixed int16 add, and saturation at 0 / 255 is what a sensor does anyway.
        self._noise: list[tuple[U8, U8]] = []
        for _ in range(params.noise_bank_size if params.noise_sigma_dn > 0 else 0):
            n = np.round(rng.normal(0.0, params.noise_sigma_dn, (H + self._pad, W + self._pad)))
            n = np.clip(n, -255, 255)
            self._noise.append((np.maximum(n, 0).astype(np.uint8), np.maximum(-n, 0).astype(np.uint8)))
        self._K = camera.K

    # --- pieces ------------------------------------------------------------------------------------------------
    def _background(self, pose: Pose) -> U8:
        cam = self.camera
        W, H = cam.width_px, cam.height_px
        R_cn = self.camera.R_ned_cam(pose).T  # NED -> camera
        c = self.camera.camera_position_ned(pose)
        z_axis_ned = R_cn[2]
        dist_m = self.params.wall_north_m - c[0]
        if z_axis_ned[0] < 0.2 or dist_m < 0.2:  # not looking at the wall: a plain, dim room
            return np.full((H, W), 110, dtype=np.uint8)
        wall = self.wall
        density = cam.fx_px * z_axis_ned[0] / dist_m  # image px per wall metre near the image centre
        k = int(np.clip(math.floor(math.log2(max(1.0, wall.px_per_m / density)) + 0.5), 0, len(wall.levels) - 1))
        s = (2**k) / wall.px_per_m
        A = np.array([[s, 0.0, wall.east0_m], [0.0, s, wall.down0_m], [0.0, 0.0, 1.0]])
        M = np.column_stack([R_cn @ EAST, R_cn @ DOWN, R_cn @ (self.params.wall_north_m * NORTH - c)])
        Hm = self._K @ M @ A
        out = cv2.warpPerspective(
            wall.levels[k], Hm, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=110
        )
        return np.asarray(out, dtype=np.uint8)

    def _draw_target(self, img: U8, pose: Pose, p_t: F64, normal: F64, up: F64, blur_px: F64) -> None:
        cam = self.camera
        n, u, r = _marker_axes(normal, up)
        c = cam.camera_position_ned(pose)
        if float(n @ (c - p_t)) <= 0.0:  # seen from behind: the marker faces away
            return
        tex = self.target
        L = self.marker.size_m
        ppm0 = tex.module_px * tex.marker_modules / L  # level-0 texture px per metre on the target
        h0, w0 = tex.levels[0].shape
        cx0, cy0 = (w0 - 1) / 2.0, (h0 - 1) / 2.0
        # Body corners (texture edges) in NED, to bound the patch.
        half_w, half_h = (w0 / 2.0) / ppm0, (h0 / 2.0) / ppm0
        body = np.array([p_t + sx * half_w * r + sy * half_h * u for sx, sy in ((-1, 1), (1, 1), (1, -1), (-1, -1))])
        p_cam = cam.ned_to_cam(body, pose)
        if np.any(p_cam[:, 2] < 0.05):
            return
        uv, _ = cam.project_cam(p_cam)
        margin = math.ceil(float(np.hypot(*blur_px)) / 2.0 + 3.0 * self.params.psf_sigma_px) + 2
        x0 = max(0, math.floor(uv[:, 0].min()) - margin)
        y0 = max(0, math.floor(uv[:, 1].min()) - margin)
        x1 = min(cam.width_px, math.ceil(uv[:, 0].max()) + margin + 1)
        y1 = min(cam.height_px, math.ceil(uv[:, 1].max()) + margin + 1)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        # Mip level: the finest level whose marker is no more than 2x the marker's image size.
        z = float(np.mean(p_cam[:, 2]))
        side_img = cam.fx_px * L / z
        side_tex0 = tex.module_px * tex.marker_modules
        k = int(np.clip(math.floor(math.log2(max(1.0, side_tex0 / max(side_img, 1e-3)))), 0, len(tex.levels) - 1))
        s = (2**k) / ppm0
        # Level-k pixel (i, j) sits on level-0 pixel 2^k (i, j) (pyrDown); metres from the marker centre, y up.
        A = np.array([[s, 0.0, -cx0 / ppm0], [0.0, -s, cy0 / ppm0], [0.0, 0.0, 1.0]])
        R_cn = cam.R_ned_cam(pose).T
        M = np.column_stack([R_cn @ r, R_cn @ u, R_cn @ (p_t - c)])
        T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        Hm = T @ self._K @ M @ A
        patch = np.ascontiguousarray(img[y0:y1, x0:x1])
        cv2.warpPerspective(
            tex.levels[k], Hm, (x1 - x0, y1 - y0), dst=patch, flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )  # fmt: skip
        kernel = _motion_kernel(blur_px, self.params.psf_sigma_px)
        if kernel is not None:
            patch = np.asarray(cv2.filter2D(patch, -1, kernel, borderType=cv2.BORDER_REPLICATE), dtype=np.uint8)
        img[y0:y1, x0:x1] = patch

    # --- the step ----------------------------------------------------------------------------------------------
    def blur_px(self, pose: Pose, p_target_ned_m: F64, motion: ExposureMotion | None) -> F64:
        if not self.params.motion_blur:
            return np.zeros(2)
        return blur_vector_px(self.camera, pose, p_target_ned_m, motion, self.params.exposure_s)

    def render(
        self,
        pose: Pose,
        p_target_ned_m: F64,
        *,
        marker_normal_ned: Vec3 = MARKER_NORMAL_DEFAULT,
        marker_up_ned: Vec3 = MARKER_UP_DEFAULT,
        motion: ExposureMotion | None = None,
    ) -> U8:
        """One grey frame (H, W) uint8. `pose` and `p_target_ned_m` are at mid-exposure; `motion` gives the blur."""
        p_t = np.asarray(p_target_ned_m, dtype=float)
        img = self._background(pose)
        blur = self.blur_px(pose, p_t, motion)
        self._draw_target(
            img, pose, p_t, np.asarray(marker_normal_ned, dtype=float), np.asarray(marker_up_ned, dtype=float), blur
        )
        if self._noise:
            H, W = img.shape
            i = int(self._rng.integers(0, len(self._noise)))
            oy, ox = (int(v) for v in self._rng.integers(0, self._pad + 1, 2))
            pos, neg = self._noise[i]
            noisy = cv2.subtract(cv2.add(img, pos[oy : oy + H, ox : ox + W]), neg[oy : oy + H, ox : ox + W])
            img = np.asarray(noisy, dtype=np.uint8)
        return img


@dataclass(frozen=True)
class DetectionModel:
    """The geometric camera's fitted model (coefficients from `python -m px4_sitl_mock.fit_camera_model`).

    Detection probability: logistic in the marker's mean side in pixels and the motion blur in marker modules
    (blur_px / (side_px / 6)): p = sigmoid(b0 + b1 * ln(side_px) + b2 * blur_modules + b3 * blur_modules^2).
    Corner noise: each corner gets isotropic Gaussian noise of sigma = s0 + s1 * blur_px + s2 / side_px pixels;
    the pose then comes from the same IPPE_SQUARE solve as the observer's, so range-dependent depth noise follows.
    """

    b0: float = 0.0
    b1: float = 0.0
    b2: float = 0.0
    b3: float = 0.0
    s0_px: float = 0.05
    s1: float = 0.0
    s2_px2: float = 0.0
    min_side_px: float = 10.0  # below this, never detected (smallest side the fit saw detected)

    def p_detect(self, side_px: float, blur_px: float) -> float:
        if side_px < self.min_side_px:
            return 0.0
        bm = blur_px / (side_px / 6.0)
        x = self.b0 + self.b1 * math.log(side_px) + self.b2 * bm + self.b3 * bm * bm
        return 1.0 / (1.0 + math.exp(-x)) if x > -50 else 0.0

    def corner_sigma_px(self, side_px: float, blur_px: float) -> float:
        return max(0.0, self.s0_px + self.s1 * blur_px + self.s2_px2 / max(side_px, 1.0))


# Fitted by `python -m px4_sitl_mock.fit_camera_model` (docs/camera-model.md gives the run). Re-run after changing
# the renderer or the observer and paste the printed constructor here.
FITTED_MODEL = DetectionModel()


class GeometricCamera:
    """The fast camera: what the observer would report, from geometry and the fitted model. ~30 us a frame."""

    def __init__(
        self,
        camera: CameraModel,
        marker: MarkerParams,
        params: CameraSimParams,
        rng: np.random.Generator,
        *,
        model: DetectionModel = FITTED_MODEL,
    ) -> None:
        self.camera = camera
        self.marker = marker
        self.params = params
        self.model = model
        self._rng = rng
        self._pose_solver = MarkerObserver(camera, marker, use_roi=False)
        self._obj = marker_object_points(marker.size_m)

    def blur_px(self, pose: Pose, p_target_ned_m: F64, motion: ExposureMotion | None) -> F64:
        if not self.params.motion_blur:
            return np.zeros(2)
        return blur_vector_px(self.camera, pose, p_target_ned_m, motion, self.params.exposure_s)

    def visible_corners(
        self,
        pose: Pose,
        p_target_ned_m: F64,
        marker_normal_ned: Vec3 = MARKER_NORMAL_DEFAULT,
        marker_up_ned: Vec3 = MARKER_UP_DEFAULT,
    ) -> F64 | None:
        """True corner pixels if the marker faces the camera, is in front and wholly inside the image (with the
        detector's border margin); else None."""
        cam = self.camera
        p_t = np.asarray(p_target_ned_m, dtype=float)
        n, _, _ = _marker_axes(np.asarray(marker_normal_ned, dtype=float), np.asarray(marker_up_ned, dtype=float))
        if float(n @ (cam.camera_position_ned(pose) - p_t)) <= 0.0:
            return None
        uv, front = project_marker_corners(cam, pose, p_t, self.marker.size_m, marker_normal_ned, marker_up_ned)
        if not front or not bool(np.all(cam.in_image(uv, self.params.border_margin_px))):
            return None
        return uv

    def measure(
        self,
        pose: Pose,
        p_target_ned_m: F64,
        *,
        marker_normal_ned: Vec3 = MARKER_NORMAL_DEFAULT,
        marker_up_ned: Vec3 = MARKER_UP_DEFAULT,
        motion: ExposureMotion | None = None,
    ) -> Detection | None:
        """The Detection the observer would produce for this frame, or None (out of view, too small, dropped)."""
        uv = self.visible_corners(pose, p_target_ned_m, marker_normal_ned, marker_up_ned)
        if uv is None:
            return None
        d = np.diff(np.vstack([uv, uv[:1]]), axis=0)
        side = float(np.mean(np.hypot(d[:, 0], d[:, 1])))
        blur = float(np.hypot(*self.blur_px(pose, p_target_ned_m, motion)))
        # One uniform draw per visible frame, always: the random stream does not depend on the model's outcome.
        u, noise = self._rng.random(), self._rng.standard_normal((4, 2))
        if u >= self.model.p_detect(side, blur):
            return None
        return self._pose_solver.pose_from_corners(uv + noise * self.model.corner_sigma_px(side, blur))
