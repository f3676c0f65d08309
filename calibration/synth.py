"""Rendered camera views of a flat printed sheet (ChArUco board or marker), for tests and dry runs.

How the rendering models a real lens and sensor:
- geometry: every output pixel is split into S x S sub-pixels; each sub-pixel centre is cast back through the lens
  (OpenCV's plumb-bob or fisheye model, inverted with `undistortPoints` iterated to 1e-12) into a ray, the ray is
  intersected with the sheet's plane, and the sheet is sampled there (bilinear, from a texture finer than the
  sub-pixels). So distortion, perspective and the position of every edge are exact, not approximated by warping;
- pixel area: the S x S sub-pixels are averaged (box filter), as a sensor pixel integrates light over its area;
- optics: a Gaussian point-spread function (defocus and lens softness), optional linear motion blur;
- light: paper white and ink black are not 255 / 0; illumination falls off across the sheet and towards the image
  corners (vignetting, cos^4 law);
- sensor: shot noise (variance proportional to the signal) plus read noise, then 8-bit quantisation;
- the scene: behind the sheet a cluttered background of random shapes, text-like strokes and gradients.
Not modelled: rolling shutter, chromatic aberration, a sheet that is not flat, depth-dependent defocus, JPEG.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.board import BoardSpec, board_texture, marker_cells
from companion.core.geometry import CameraModel, DistortionModel, rot_x, rot_y, rot_z

__all__ = [
    "LensRenderer",
    "PlanePose",
    "SensorModel",
    "board_view_poses",
    "clutter_background",
    "marker_texture",
    "render_board_views",
]

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


@dataclass(frozen=True)
class PlanePose:
    """A sheet's pose in the camera frame: camera point = R @ (x, y, 0) + t, sheet x right, y down, metres."""

    R: F64
    t: F64


@dataclass(frozen=True)
class SensorModel:
    """Optics, light and sensor noise applied after the geometric rendering (grey levels 0..255)."""

    blur_sigma_px: float = 0.5  # Gaussian PSF: a sharp M12 lens spreads an edge over ~1-2 px
    motion_blur_px: float = 0.0  # length of a horizontal motion streak
    white: float = 215.0  # paper under the scene's light
    black: float = 30.0  # printed ink
    light_falloff: float = 0.2  # fraction of brightness lost across the sheet, in a random direction
    vignetting: bool = True
    shot_noise: float = 0.05  # variance per grey level of signal (~20 e-/DN: a small sensor at moderate gain)
    read_noise: float = 1.5  # standard deviation, grey levels


class LensRenderer:
    """Casts rays through one camera's lens once, then renders any number of sheet poses cheaply."""

    def __init__(self, camera: CameraModel, supersample: int = 3) -> None:
        if supersample < 1:
            raise ValueError("supersample must be >= 1")
        self.camera = camera
        self.s = supersample
        w, h, s = camera.width_px, camera.height_px, supersample
        # Sub-pixel centres of output pixel (u, v), OpenCV's convention: pixel centres at integers.
        offs = (np.arange(s) + 0.5) / s - 0.5
        us = (np.arange(w)[:, None] + offs[None, :]).ravel()
        vs = (np.arange(h)[:, None] + offs[None, :]).ravel()
        uu, vv = np.meshgrid(us, vs)
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)
        if camera.distortion_model is DistortionModel.FISHEYE:
            xy = cv2.fisheye.undistortPoints(pts, camera.K, camera.dist_coeffs.reshape(4, 1), criteria=crit)
        else:
            xy = cv2.undistortPoints(pts, camera.K, camera.dist_coeffs, criteria=crit)
        xy = xy.reshape(h * s, w * s, 2)
        self.rays = np.dstack([xy, np.ones((h * s, w * s))])  # (H*S, W*S, 3) unnormalised ray directions
        # Vignetting: cos^4 of the ray's angle to the optical axis.
        cos2 = 1.0 / np.sum(self.rays**2, axis=2)
        self.vignette = cv2.resize((cos2 * cos2).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)

    def max_inversion_error_px(self) -> float:
        """How far the inverted lens model is from OpenCV's forward projection (should be ~1e-6 px)."""
        step = max(1, self.rays.shape[0] // 40)
        r: F64 = np.asarray(self.rays[::step, ::step].reshape(-1, 3), dtype=np.float64)
        uv, _ = self.camera.project_cam(r)
        s = self.s
        ys, xs = np.mgrid[0 : self.rays.shape[0] : step, 0 : self.rays.shape[1] : step]
        want = np.stack([(xs.ravel() + 0.5) / s - 0.5, (ys.ravel() + 0.5) / s - 0.5], axis=1)
        return float(np.max(np.linalg.norm(uv - want, axis=1)))

    def plane_coords(self, pose: PlanePose) -> tuple[F32, F32]:
        """For every sub-pixel, the sheet point (x, y) metres its ray hits (NaN where it misses or hits the back)."""
        H = np.column_stack([pose.R[:, 0], pose.R[:, 1], pose.t])
        q = self.rays @ np.linalg.inv(H).T  # (.., 3): q ~ (x, y, 1) on the plane
        with np.errstate(divide="ignore", invalid="ignore"):
            x = q[..., 0] / q[..., 2]
            y = q[..., 1] / q[..., 2]
        bad = q[..., 2] <= 0
        # The sheet's front faces the camera when its normal (R's third column) points away from it.
        if float(pose.t @ pose.R[:, 2]) <= 0:
            bad[:] = True
        x[bad] = np.nan
        y[bad] = np.nan
        return x.astype(np.float32), y.astype(np.float32)

    def render(
        self,
        texture: U8,
        px_per_m: float,
        origin_px: tuple[float, float],
        pose: PlanePose,
        background: U8,
        rng: np.random.Generator,
        sensor: SensorModel | None = None,
    ) -> U8:
        """The sheet (texture: 255 paper, 0 ink; sheet point (0, 0) at texture pixel origin_px) over background."""
        sensor = sensor or SensorModel()
        cam = self.camera
        x, y = self.plane_coords(pose)
        map_x = x * np.float32(px_per_m) + np.float32(origin_px[0] - 0.5)
        map_y = y * np.float32(px_per_m) + np.float32(origin_px[1] - 0.5)
        inside = np.isfinite(map_x) & np.isfinite(map_y)
        inside &= (map_x >= 0) & (map_y >= 0) & (map_x <= texture.shape[1] - 1) & (map_y <= texture.shape[0] - 1)
        map_x[~inside] = -10.0
        map_y[~inside] = -10.0
        # Reflectance: sheet where the ray hits it, background elsewhere (both 0..1).
        sheet = cv2.remap(texture.astype(np.float32) / 255.0, map_x, map_y, cv2.INTER_LINEAR, borderValue=0.0)
        light = self._sheet_light(x, y, sensor, rng)
        bg = cv2.resize(background.astype(np.float32) / 255.0, (sheet.shape[1], sheet.shape[0]))
        sheet_level = sensor.black + (sensor.white - sensor.black) * sheet
        img_hi = np.where(inside, sheet_level * light, 20.0 + 200.0 * bg).astype(np.float32)
        img = np.asarray(cv2.resize(img_hi, (cam.width_px, cam.height_px), interpolation=cv2.INTER_AREA), np.float32)
        return self._sensor(img, sensor, rng)

    @staticmethod
    def _sheet_light(x: F32, y: F32, sensor: SensorModel, rng: np.random.Generator) -> F32:
        ang = rng.uniform(0, 2 * math.pi)
        d = np.nan_to_num(math.cos(ang) * x + math.sin(ang) * y, nan=0.0)
        span = max(float(np.nanmax(np.abs(d))), 1e-6)
        return (1.0 - sensor.light_falloff * 0.5 * (1.0 + d / span)).astype(np.float32)

    def _sensor(self, img: F32, sensor: SensorModel, rng: np.random.Generator) -> U8:
        if sensor.vignetting:
            img = img * self.vignette
        if sensor.motion_blur_px > 1:
            n = round(sensor.motion_blur_px)
            img = np.asarray(cv2.filter2D(img, -1, np.full((1, n), 1.0 / n, np.float32)), np.float32)
        if sensor.blur_sigma_px > 0:
            img = np.asarray(cv2.GaussianBlur(img, (0, 0), sensor.blur_sigma_px), np.float32)
        var = sensor.shot_noise * np.maximum(img, 0.0) + sensor.read_noise**2
        noisy = img + rng.standard_normal(img.shape).astype(np.float32) * np.sqrt(var).astype(np.float32)
        return np.clip(np.round(noisy), 0, 255).astype(np.uint8)


def clutter_background(rng: np.random.Generator, width_px: int, height_px: int) -> U8:
    """A busy indoor-like scene: gradients, rectangles, blobs, lines and strokes at many contrasts and sizes."""
    yy, xx = np.mgrid[0:height_px, 0:width_px].astype(np.float32)
    gx, gy = rng.uniform(-1, 1, 2)
    img = np.clip(110 + 50 * (gx * xx / width_px + gy * yy / height_px), 0, 255).astype(np.uint8)
    scale = max(width_px, height_px)
    for _ in range(40):
        c = int(rng.integers(20, 236))
        kind = rng.integers(0, 4)
        p = (int(rng.integers(0, width_px)), int(rng.integers(0, height_px)))
        if kind == 0:
            q = (p[0] + int(rng.integers(-scale // 4, scale // 4)), p[1] + int(rng.integers(-scale // 4, scale // 4)))
            cv2.rectangle(img, p, q, c, -1)
        elif kind == 1:
            cv2.circle(img, p, int(rng.integers(3, scale // 10)), c, -1)
        elif kind == 2:
            q = (int(rng.integers(0, width_px)), int(rng.integers(0, height_px)))
            cv2.line(img, p, q, c, int(rng.integers(1, 6)))
        else:
            text = "".join(chr(int(rng.integers(65, 91))) for _ in range(int(rng.integers(3, 9))))
            cv2.putText(img, text, p, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.4, 2.0)), c, 2)
    return np.asarray(cv2.GaussianBlur(img, (0, 0), 0.8), dtype=np.uint8)


def marker_texture(dictionary: str, marker_id: int, size_m: float, quiet_m: float, px_per_m: float) -> U8:
    """A printed marker with its white quiet zone; the marker's centre is the texture's centre."""
    cells = marker_cells(dictionary, marker_id)
    side = round((size_m + 2 * quiet_m) * px_per_m)
    inner = round(size_m * px_per_m)
    img = np.full((side, side), 255, np.uint8)
    m = (side - inner) // 2
    img[m : m + inner, m : m + inner] = cv2.resize(cells, (inner, inner), interpolation=cv2.INTER_NEAREST)
    return img


def board_view_poses(
    camera: CameraModel, spec: BoardSpec, rng: np.random.Generator, n: int, *, fill: tuple[float, float] = (0.35, 0.7)
) -> list[PlanePose]:
    """Board poses that cover the image: centres spread over a grid, tilts up to ~40 deg, the board wholly in view.

    `fill` is the range of the board's width as a fraction of the image width (sets the distance).
    """
    bw, bh = spec.size_m
    centre_local = np.array([bw / 2, bh / 2, 0.0])
    corners_local = np.array([[0, 0, 0], [bw, 0, 0], [bw, bh, 0], [0, bh, 0]], dtype=float)
    grid = [(gx, gy) for gy in (0.22, 0.5, 0.78) for gx in (0.2, 0.5, 0.8)]
    poses: list[PlanePose] = []
    tries = 0
    while len(poses) < n:
        tries += 1
        if tries > 200 * n:
            raise RuntimeError("could not place the board in view; is the board too large for the camera?")
        gx, gy = grid[len(poses) % len(grid)]
        u = camera.width_px * (gx + rng.uniform(-0.08, 0.08))
        v = camera.height_px * (gy + rng.uniform(-0.08, 0.08))
        f = rng.uniform(*fill)
        z = camera.fx_px * bw / (f * camera.width_px)
        tilt = math.radians(rng.uniform(10, 42))
        axis_ang = rng.uniform(0, 2 * math.pi)
        R = rot_z(rng.uniform(-0.35, 0.35)) @ rot_x(tilt * math.sin(axis_ang)) @ rot_y(tilt * math.cos(axis_ang))
        x, y = (u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px
        t = np.array([x * z, y * z, z]) - R @ centre_local
        uv, front = camera.project_cam((corners_local @ R.T) + t)
        if front.all() and camera.in_image(uv, margin_px=6.0).all():
            poses.append(PlanePose(R, t))
    return poses


def render_board_views(
    camera: CameraModel,
    spec: BoardSpec,
    rng: np.random.Generator,
    n: int,
    *,
    sensor: SensorModel | None = None,
    supersample: int = 3,
    renderer: LensRenderer | None = None,
) -> tuple[list[U8], list[PlanePose]]:
    """n views of the printed board (with 15 mm of white paper around it) over clutter."""
    renderer = renderer or LensRenderer(camera, supersample)
    px_per_m = 6000.0
    margin_m = 0.015
    tex = board_texture(spec, px_per_m, margin_m)
    poses = board_view_poses(camera, spec, rng, n)
    images = []
    for pose in poses:
        bg = clutter_background(rng, camera.width_px, camera.height_px)
        # Sheet coordinates here are board coordinates: the paper margin lies at negative x, y.
        images.append(renderer.render(tex, px_per_m, (margin_m * px_per_m, margin_m * px_per_m), pose, bg, rng, sensor))
    return images, poses
