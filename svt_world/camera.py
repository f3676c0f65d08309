"""The pursuer's simulated camera: rendered frames for the real observer, or a fast geometric model fitted to them.

World side: this module knows the truth (where the target is) and may import companion.core; the core never imports
it. Two modes with one contract -- "what would the observer report for this frame":

- `RenderedCamera.render(...)` draws a 640x480 grey frame: a cluttered room wall mapped by a homography (so it moves
  with the camera; sampled nearest-neighbour, see `RenderedCamera._background`), the target's back (dark body, white
  quiet zone, the ArUco marker) warped bilinearly by its own homography, lens blur, motion blur over the exposure
  along the marker's image motion, and sensor noise. The caller runs the real `MarkerObserver` on it.
- `GeometricCamera.measure(...)` projects the marker's corners, decides visibility, draws a dropout from a detection
  probability and perturbs the corners and the position with a noise model, all FITTED to what RenderedCamera +
  MarkerObserver show (`python -m svt_world.fit_camera_model`, docs/camera-model.md). It returns the
  Detection the observer would have produced, at a few tens of microseconds a frame.

Both are seeded by the numpy Generator passed in: a run is reproducible.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.aruco import aruco_dictionary_id
from companion.core.geometry import CameraModel, Pose, floats3
from companion.core.observer import marker_object_points
from companion.core.params import MarkerParams
from companion.core.types import Detection
from svt_world.textures import TargetTexture, WallTexture, make_target_texture, make_wall_texture

__all__ = [
    "CameraMode",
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


class CameraMode(str, enum.Enum):
    """Which simulated camera a flight uses; the values are the CLIs' spellings (--camera)."""

    RENDERED = "rendered"  # RenderedCamera: rendered frames through the real observer
    GEOMETRIC = "geometric"  # GeometricCamera: the fitted model, no image

    def __str__(self) -> str:
        return self.value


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


def _cross(a: F64, b: F64) -> F64:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _marker_axes(normal_ned: Vec3, up_ned: Vec3) -> tuple[F64, F64, F64]:
    """Unit normal (out of the face), up and right (as a viewer facing the marker sees it)."""
    n = np.asarray(normal_ned, dtype=float)
    n = n / np.linalg.norm(n)
    u = np.asarray(up_ned, dtype=float)
    u = u - n * float(u @ n)
    nu = float(np.linalg.norm(u))
    if nu < 1e-6:  # normal along "up": pick any perpendicular
        u = _cross(n, EAST if abs(n[1]) < 0.9 else NORTH)
        nu = float(np.linalg.norm(u))
    u = u / nu
    return n, u, _cross(u, n)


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


def _image_velocity_px_s(
    camera: CameraModel,
    R_ned_cam: F64 | list[list[float]],
    p_rel_ned_m: Vec3 | F64,
    motion: ExposureMotion,
) -> tuple[float, float] | None:
    """d(u, v)/dt of a point at p_rel (from the camera, NED) for the given motion; None if behind the camera.

    First order is exact enough over a few ms of exposure. The camera's lever arm on the body rates is ignored
    (a few cm at a few rad/s: well under a pixel of blur). Plain floats: the geometric camera calls this per frame.
    """
    R = R_ned_cam.tolist() if isinstance(R_ned_cam, np.ndarray) else R_ned_cam
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = R  # rows; the columns are the camera axes in NED
    rx, ry, rz = floats3(p_rel_ned_m)
    Z = a2 * rx + b2 * ry + c2 * rz
    if Z <= 1e-6:
        return None
    X, Y = a0 * rx + b0 * ry + c0 * rz, a1 * rx + b1 * ry + c1 * rz
    (m0, m1, m2), (n0, n1, n2), (o0, o1, o2) = camera.R_body_cam_rows
    w0, w1, w2 = floats3(motion.omega_body_rad_s)
    wx, wy, wz = m0 * w0 + n0 * w1 + o0 * w2, m1 * w0 + n1 * w1 + o1 * w2, m2 * w0 + n2 * w1 + o2 * w2
    vt, vp = floats3(motion.v_target_ned_m_s), floats3(motion.v_pursuer_ned_m_s)
    dx, dy, dz = vt[0] - vp[0], vt[1] - vp[1], vt[2] - vp[2]
    # Velocity of the point in the (rotating) camera frame: v_rel - w x p.
    vx = a0 * dx + b0 * dy + c0 * dz - (wy * Z - wz * Y)
    vy = a1 * dx + b1 * dy + c1 * dz - (wz * X - wx * Z)
    vz = a2 * dx + b2 * dy + c2 * dz - (wx * Y - wy * X)
    return camera.fx_px * (vx * Z - X * vz) / (Z * Z), camera.fy_px * (vy * Z - Y * vz) / (Z * Z)


def blur_vector_px(
    camera: CameraModel, pose: Pose, p_target_ned_m: F64, motion: ExposureMotion | None, exposure_s: float
) -> F64:
    """The marker centre's image displacement over the exposure (pose is mid-exposure), pixels (du, dv)."""
    if motion is None or exposure_s <= 0:
        return np.zeros(2)
    R = camera.R_ned_cam(pose)
    vel = _image_velocity_px_s(
        camera, R, np.asarray(p_target_ned_m, dtype=float) - camera.camera_position_ned(pose), motion
    )
    if vel is None:
        return np.zeros(2)
    return np.array([vel[0] * exposure_s, vel[1] * exposure_s])


def _motion_kernel(d_px: F64) -> NDArray[np.float32] | None:
    """A line kernel along d_px (sampled densely, bilinear), normalised; None below a third of a pixel."""
    length = float(np.hypot(d_px[0], d_px[1]))
    if length < 0.3:
        return None
    r = math.ceil(length / 2.0) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), dtype=np.float32)
    n = max(2, math.ceil(length * 3) + 1)
    ts = np.linspace(-0.5, 0.5, n)
    xs, ys = r + ts * d_px[0], r + ts * d_px[1]
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = (xs - x0).astype(np.float32), (ys - y0).astype(np.float32)
    # The four bilinear taps of every sample, accumulated in one call (in the same order as four calls would).
    rows = np.concatenate([y0, y0, y0 + 1, y0 + 1])
    cols = np.concatenate([x0, x0 + 1, x0, x0 + 1])
    np.add.at(k, (rows, cols), np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]))
    k /= k.sum()
    return k


_BODY_SIGNS = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])  # (right, up) of TL, TR, BR, BL


def _check_pinhole(camera: CameraModel) -> None:
    if any(camera.dist):
        raise ValueError("the simulated camera renders a pinhole image: use a camera model without distortion")


def _blur_px(
    camera: CameraModel, params: CameraSimParams, pose: Pose, p_target_ned_m: F64, motion: ExposureMotion | None
) -> F64:
    """The marker's blur vector over the exposure, or none when the camera models no motion blur."""
    if not params.motion_blur:
        return np.zeros(2)
    return blur_vector_px(camera, pose, p_target_ned_m, motion, params.exposure_s)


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
        dict_id = aruco_dictionary_id(marker.dictionary)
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
        """The wall as the camera sees it, sampled nearest-neighbour from the mip level nearest the image's resolution.

        The wall is clutter for the detector, not a measurement: what matters is that a full-frame search on it costs
        and rejects about what a real room does. Nearest-neighbour warps it in half the time of bilinear (the warp was
        the renderer's largest cost), and on the same flight's frames the full detector took within 7 % of its time
        on the bilinear wall and found about as many decoy markers (docs/camera-model.md, "The wall's sampling").
        Warping at half resolution and upsampling, about as cheap, smoothed the clutter so that the detector rejected
        ~45 % fewer candidates. The target is drawn over it with bilinear sampling, unchanged."""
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
        k = min(math.floor(math.log2(max(1.0, wall.px_per_m / density)) + 0.5), len(wall.levels) - 1)
        s = (2**k) / wall.px_per_m
        A = np.array([[s, 0.0, wall.east0_m], [0.0, s, wall.down0_m], [0.0, 0.0, 1.0]])
        M = np.column_stack([R_cn @ EAST, R_cn @ DOWN, R_cn @ (self.params.wall_north_m * NORTH - c)])
        Hm = self._K @ M @ A
        out = cv2.warpPerspective(
            wall.levels[k], Hm, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=110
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
        body = p_t + _BODY_SIGNS[:, :1] * half_w * r + _BODY_SIGNS[:, 1:] * half_h * u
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
        k = min(math.floor(math.log2(max(1.0, side_tex0 / max(side_img, 1e-3)))), len(tex.levels) - 1)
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
        # Motion blur (a line kernel), then the lens PSF (separable, so cheaper than folding it into the kernel).
        kernel = _motion_kernel(blur_px)
        if kernel is not None:
            patch = np.asarray(cv2.filter2D(patch, -1, kernel, borderType=cv2.BORDER_REPLICATE), dtype=np.uint8)
        if self.params.psf_sigma_px >= 0.2:
            patch = np.asarray(
                cv2.GaussianBlur(patch, (0, 0), self.params.psf_sigma_px, borderType=cv2.BORDER_REPLICATE),
                dtype=np.uint8,
            )
        img[y0:y1, x0:x1] = patch

    # --- the step ----------------------------------------------------------------------------------------------
    def blur_px(self, pose: Pose, p_target_ned_m: F64, motion: ExposureMotion | None) -> F64:
        return _blur_px(self.camera, self.params, pose, p_target_ned_m, motion)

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
    """The geometric camera's fitted model (coefficients from `python -m svt_world.fit_camera_model`).

    With side = the marker's mean side in pixels and blur = its motion blur length in pixels, m = side / 6 the module
    size and bm = blur / m the blur in modules:
    - detection probability: p = sigmoid(b0 + b1 ln(side) + b2 bm + b3 bm^2), and 0 below `min_side_px`;
    - corner bias: each corner moves outwards (negative: inwards, as ArUco's SUBPIX refinement does on a blurred
      edge) by r0 + r1 / m + r2 blur pixels;
    - corner noise: isotropic Gaussian of sigma = s0 + s1 blur + s2 / m pixels on each corner;
    - position: PnP's error is mostly a scale error along the line of sight: the marker's apparent side shrinks by
      sqrt(2) bias, so p_cam = p_true (1 + e) with e = -kb sqrt(2) bias / side + kn sigma / side N(0, 1), plus a
      lateral error of sigma / 2 pixels (the mean of four corners) at the marker's depth. kb and kn (~1 in theory)
      are fitted, so the range error the geometric camera reports matches the observer's (a PnP solve per frame
      would cost ~20 us more).
    """

    b0: float = 0.0
    b1: float = 0.0
    b2: float = 0.0
    b3: float = 0.0
    r0_px: float = 0.0
    r1_px2: float = 0.0
    r2: float = 0.0
    s0_px: float = 0.05
    s1: float = 0.0
    s2_px2: float = 0.0
    kb: float = 1.0
    kn: float = 1.0
    min_side_px: float = 10.0

    def p_detect(self, side_px: float, blur_px: float) -> float:
        if side_px < self.min_side_px:
            return 0.0
        bm = blur_px / (side_px / 6.0)
        x = self.b0 + self.b1 * math.log(side_px) + self.b2 * bm + self.b3 * bm * bm
        return 1.0 / (1.0 + math.exp(-x)) if x > -50 else 0.0

    def corner_bias_px(self, side_px: float, blur_px: float) -> float:
        return self.r0_px + self.r1_px2 / max(side_px / 6.0, 0.5) + self.r2 * blur_px

    def corner_sigma_px(self, side_px: float, blur_px: float) -> float:
        # Floor: ArUco's SUBPIX corners scatter by a few hundredths of a pixel even on a sharp, large marker.
        return max(0.05, self.s0_px + self.s1 * blur_px + self.s2_px2 / max(side_px / 6.0, 0.5))


# Fitted by `python -m svt_world.fit_camera_model --frames 2000 --seed 1` (docs/camera-model.md gives the run
# and its check against the rendered camera). Re-run after changing the renderer or the observer and paste the
# printed constructor here.
FITTED_MODEL = DetectionModel(
    b0=-10.65,
    b1=4.063,
    b2=0.1885,
    b3=-4.323,
    r0_px=-0.06616,
    r1_px2=-0.7203,
    r2=-0.01873,
    s0_px=0.04105,
    s1=0.03468,
    s2_px2=0.04087,
    kb=0.9708,
    kn=0.8969,
    min_side_px=13.9,
)


_PREV = np.array([3, 0, 1, 2])
_SQRT2 = math.sqrt(2.0)


class GeometricCamera:
    """The fast camera: what the observer would report, from geometry and the fitted model.

    The per-frame arithmetic is plain Python floats: on four corners that is several times cheaper than small numpy
    operations, which cost ~1 us each.
    """

    def __init__(
        self,
        camera: CameraModel,
        marker: MarkerParams,
        params: CameraSimParams,
        rng: np.random.Generator,
        *,
        model: DetectionModel = FITTED_MODEL,
    ) -> None:
        _check_pinhole(camera)
        self.camera = camera
        self.marker = marker
        self.params = params
        self.model = model
        self._rng = rng
        self._h = marker.size_m / 2.0
        self._axes_key: tuple[float, ...] = ()
        self._axes: tuple[list[float], list[float], list[float]] = ([], [], [])
        self._axes_src: tuple[object, object] = (None, None)
        self._draw_buf: list[float] = []
        self._draw_pos = 0
        self._no_lever = not np.any(camera.t_body_cam_m)
        m = params.border_margin_px
        self._lim = (m, camera.width_px - 1 - m, m, camera.height_px - 1 - m)
        self._R_bc = camera.R_body_cam
        self._t_bc = camera.t_body_cam_m
        self._exposure_s = params.exposure_s if params.motion_blur else 0.0

    def _draws12(self) -> list[float]:
        """The next 12 standard normals. Drawn 64 frames at a time (one generator call instead of 64: the stream
        is the same as drawing 12 per frame when the generator is not shared)."""
        if self._draw_pos >= len(self._draw_buf):
            self._draw_buf = self._rng.standard_normal(12 * 64).tolist()
            self._draw_pos = 0
        k = self._draw_pos
        self._draw_pos = k + 12
        return self._draw_buf[k : k + 12]

    def _marker_axes_cached(self, normal: Vec3, up: Vec3) -> tuple[list[float], list[float], list[float]]:
        """The marker's normal, up and right as float lists (the geometry below is plain float arithmetic)."""
        if normal is self._axes_src[0] and up is self._axes_src[1] and type(normal) is tuple and type(up) is tuple:
            return self._axes  # the same immutable objects as last frame (the defaults): no key to rebuild
        self._axes_src = (normal, up)
        key = (*(float(x) for x in normal), *(float(x) for x in up))
        if key != self._axes_key:
            self._axes_key = key
            n, u, r = _marker_axes(np.asarray(normal, dtype=float), np.asarray(up, dtype=float))
            self._axes = (n.tolist(), u.tolist(), r.tolist())
        return self._axes

    def _geometry(
        self, pose: Pose, p_target_ned_m: F64, normal: Vec3, up: Vec3, motion: ExposureMotion | None
    ) -> tuple[list[float], float, float, tuple[float, float, float]] | None:
        """Corner pixels [u0, v0, ..., u3, v3], mean side px, blur px and the true marker centre in the camera frame;
        None if the marker faces away, is behind the camera or is not wholly inside the image (with the detector's
        border margin)."""
        cam = self.camera
        n, u, r = self._marker_axes_cached(normal, up)
        R = (pose.R_ned_body @ self._R_bc).tolist()  # NED <- camera
        c = pose.p_ned_m.tolist() if self._no_lever else (pose.p_ned_m + pose.R_ned_body @ self._t_bc).tolist()
        p = p_target_ned_m.tolist() if isinstance(p_target_ned_m, np.ndarray) else list(p_target_ned_m)
        rx, ry, rz = p[0] - c[0], p[1] - c[1], p[2] - c[2]
        if n[0] * rx + n[1] * ry + n[2] * rz >= 0.0:  # the face points away from the camera
            return None
        # Into the camera frame: v_cam = R^T v_ned; the marker's half-size right and up vectors too.
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = R
        X, Y, Z = a0 * rx + b0 * ry + c0 * rz, a1 * rx + b1 * ry + c1 * rz, a2 * rx + b2 * ry + c2 * rz
        h = self._h
        RX = (a0 * r[0] + b0 * r[1] + c0 * r[2]) * h
        RY = (a1 * r[0] + b1 * r[1] + c1 * r[2]) * h
        RZ = (a2 * r[0] + b2 * r[1] + c2 * r[2]) * h
        UX = (a0 * u[0] + b0 * u[1] + c0 * u[2]) * h
        UY = (a1 * u[0] + b1 * u[1] + c1 * u[2]) * h
        UZ = (a2 * u[0] + b2 * u[1] + c2 * u[2]) * h
        # Corners TL, TR, BR, BL = centre + (sx right + sy up) with (sx, sy) = (-1, 1), (1, 1), (1, -1), (-1, -1).
        zs = (Z - RZ + UZ, Z + RZ + UZ, Z + RZ - UZ, Z - RZ - UZ)
        if min(zs) <= 1e-6:
            return None
        fx, fy, cx, cy = cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px
        x_lo, x_hi, y_lo, y_hi = self._lim
        z0, z1, z2, z3 = zs
        us = (
            fx * (X - RX + UX) / z0 + cx,
            fx * (X + RX + UX) / z1 + cx,
            fx * (X + RX - UX) / z2 + cx,
            fx * (X - RX - UX) / z3 + cx,
        )
        if not (x_lo <= min(us) and max(us) <= x_hi):
            return None
        vs = (
            fy * (Y - RY + UY) / z0 + cy,
            fy * (Y + RY + UY) / z1 + cy,
            fy * (Y + RY - UY) / z2 + cy,
            fy * (Y - RY - UY) / z3 + cy,
        )
        if not (y_lo <= min(vs) and max(vs) <= y_hi):
            return None
        u0, u1, u2, u3 = us
        v0, v1, v2, v3 = vs
        px = [u0, v0, u1, v1, u2, v2, u3, v3]
        hyp = math.hypot
        side = 0.25 * (hyp(u1 - u0, v1 - v0) + hyp(u2 - u1, v2 - v1) + hyp(u3 - u2, v3 - v2) + hyp(u0 - u3, v0 - v3))
        blur = 0.0
        if motion is not None and self._exposure_s > 0.0:
            vel = _image_velocity_px_s(cam, R, (rx, ry, rz), motion)
            if vel is not None:
                blur = math.hypot(vel[0], vel[1]) * self._exposure_s
        return px, side, blur, (X, Y, Z)

    def visible_corners(
        self,
        pose: Pose,
        p_target_ned_m: F64,
        marker_normal_ned: Vec3 = MARKER_NORMAL_DEFAULT,
        marker_up_ned: Vec3 = MARKER_UP_DEFAULT,
    ) -> F64 | None:
        """True corner pixels (4, 2) if the marker faces the camera, is in front and wholly inside the image (with
        the detector's border margin); else None."""
        g = self._geometry(pose, np.asarray(p_target_ned_m, dtype=float), marker_normal_ned, marker_up_ned, None)
        return None if g is None else np.array(g[0]).reshape(4, 2)

    def blur_px(self, pose: Pose, p_target_ned_m: F64, motion: ExposureMotion | None) -> F64:
        return _blur_px(self.camera, self.params, pose, p_target_ned_m, motion)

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
        g = self._geometry(pose, p_target_ned_m, marker_normal_ned, marker_up_ned, motion)
        if g is None:
            return None
        px, side, blur, (X, Y, Z) = g
        # The same draws for every visible frame: the random stream does not depend on the model's outcome.
        draws = self._draws12()
        m = self.model
        # A normal draw through its CDF is a uniform one: one call to the generator per frame.
        if 0.5 * math.erfc(-draws[11] / _SQRT2) >= m.p_detect(side, blur):
            return None
        bias = m.corner_bias_px(side, blur)
        sigma = m.corner_sigma_px(side, blur)
        mu = 0.25 * (px[0] + px[2] + px[4] + px[6])
        mv = 0.25 * (px[1] + px[3] + px[5] + px[7])
        out: list[list[float]] = []
        hyp = math.hypot
        for k in (0, 2, 4, 6):  # each corner moves by the bias along its direction from the centre, plus noise
            u, v = px[k], px[k + 1]
            du, dv = u - mu, v - mv
            b = bias / max(hyp(du, dv), 1e-9)
            out.append([u + b * du + sigma * draws[k], v + b * dv + sigma * draws[k + 1]])
        e = (-m.kb * _SQRT2 * bias + m.kn * sigma * draws[8]) / side
        lat = 0.5 * sigma * Z
        p_cam = np.array(
            [
                X * (1.0 + e) + lat * draws[9] / self.camera.fx_px,
                Y * (1.0 + e) + lat * draws[10] / self.camera.fy_px,
                Z * (1.0 + e),
            ]
        )
        return Detection(self.marker.marker_id, np.array(out), p_cam, sigma)
