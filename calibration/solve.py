"""Detect ChArUco corners in calibration images and solve for the camera (plumb-bob or fisheye).

Every way a field calibration commonly goes wrong ends in a CalibrationError with one line that names the problem:
unreadable images, images of different sizes, a board specification whose legacy-pattern setting differs from the
print (every marker found, not one corner), no board at all, too few usable views, a solver that does not converge.
Views whose reprojection error is far above the others (a blurred frame, a bent board, a wrong detection) are
rejected one at a time and the camera is solved again.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.board import BoardSpec
from companion.core.geometry import CameraModel, DistortionModel

__all__ = [
    "Calibration",
    "CalibrationError",
    "SolveParams",
    "ViewDetection",
    "ViewResult",
    "calibrate",
    "detect_view",
    "detect_views",
    "load_images",
]

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]


class CalibrationError(ValueError):
    """A calibration that cannot go on; the message is one line for the user."""


@dataclass(frozen=True)
class SolveParams:
    """How to solve. Defaults follow ROS's camera_calibration (two radial coefficients) and OpenCV's advice."""

    model: DistortionModel = DistortionModel.PLUMB_BOB
    k_coefficients: int = 2  # plumb_bob radial terms: 2 (k3 fixed at 0, robust with few views) or 3 (wide lenses)
    min_views: int = 10
    min_corners: int = 8  # a view with fewer ChArUco corners is not used
    outlier_factor: float = 3.0  # a view whose RMS error exceeds this many times the median ...
    outlier_floor_px: float = 0.5  # ... and this many pixels is rejected
    max_rejected_fraction: float = 0.3
    # a view whose shared corners lie within this RMS distance of an earlier view's is the same view again (the same
    # file twice, or a camera that did not move): it adds no constraint but would count towards min_views
    duplicate_px: float = 2.0

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "model", DistortionModel(self.model))
        except ValueError:
            choices = " or ".join(m.value for m in DistortionModel)
            raise ValueError(f"camera model must be {choices}, got {self.model!r}") from None
        if self.k_coefficients not in (2, 3):
            raise ValueError(f"k coefficients must be 2 or 3, got {self.k_coefficients}")
        if self.min_views < 3:
            raise ValueError(f"at least 3 views are needed, got min_views={self.min_views}")
        if self.min_corners < 6:
            raise ValueError(f"at least 6 corners per view are needed, got {self.min_corners}")
        if not (math.isfinite(self.duplicate_px) and self.duplicate_px >= 0):
            raise ValueError(f"the duplicate-view distance must be >= 0 px, got {self.duplicate_px}")
        if not (self.outlier_factor > 1 and self.outlier_floor_px >= 0):
            raise ValueError("outlier factor must be > 1 and the floor >= 0 px")


@dataclass(frozen=True)
class ViewDetection:
    """What one image showed: the markers found and the ChArUco corners (ids, pixels, board points)."""

    name: str
    n_markers: int
    ids: NDArray[np.int32]
    corners_px: F64  # (N, 2)
    obj_m: F64  # (N, 3), board frame

    @property
    def n_corners(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class ViewResult:
    name: str
    n_corners: int
    rms_px: float
    rejected: bool = False


@dataclass(frozen=True)
class Calibration:
    camera: CameraModel
    rms_px: float  # over every corner of the views used
    views: tuple[ViewResult, ...]  # used and rejected views, in input order
    skipped: tuple[tuple[str, str], ...] = field(default=())  # (view, why) not used at all
    # Standard deviations of fx, fy, cx, cy (px) from the solver's covariance; None for the fisheye model.
    intrinsics_std_px: tuple[float, float, float, float] | None = None

    @property
    def used(self) -> tuple[ViewResult, ...]:
        return tuple(v for v in self.views if not v.rejected)

    @property
    def rejected(self) -> tuple[ViewResult, ...]:
        return tuple(v for v in self.views if v.rejected)


def load_images(paths: Sequence[str | os.PathLike[str]]) -> list[tuple[str, U8]]:
    """Read images as grey; every image must decode and all must have the same size."""
    if not paths:
        raise CalibrationError("no images given")
    out: list[tuple[str, U8]] = []
    size: tuple[int, int] | None = None
    first = ""
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise CalibrationError(f"image {path} does not exist")
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None or img.size == 0:
            raise CalibrationError(f"cannot read image {path} (not an image, or damaged)")
        s = (img.shape[1], img.shape[0])
        if size is None:
            size, first = s, str(path)
        elif s != size:
            raise CalibrationError(
                f"image {path} is {s[0]}x{s[1]} but {first} is {size[0]}x{size[1]}: calibrate one resolution at a time"
            )
        out.append((str(path), np.asarray(img, dtype=np.uint8)))
    return out


def make_detector(spec: BoardSpec) -> cv2.aruco.CharucoDetector:
    return cv2.aruco.CharucoDetector(spec.board())


def detect_view(
    detector: cv2.aruco.CharucoDetector, board: cv2.aruco.CharucoBoard, image: U8, name: str = ""
) -> ViewDetection:
    """ChArUco corners of one grey image (OpenCV refines them to sub-pixel)."""
    cc, ci, _mc, mi = detector.detectBoard(image)
    n_markers = 0 if mi is None else len(mi)
    if ci is None or len(ci) == 0:
        return ViewDetection(name, n_markers, np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros((0, 3)))
    obj, img = board.matchImagePoints(cc, ci)  # type: ignore[call-overload]
    return ViewDetection(
        name,
        n_markers,
        np.asarray(ci, dtype=np.int32).reshape(-1),
        np.asarray(img, dtype=float).reshape(-1, 2),
        np.asarray(obj, dtype=float).reshape(-1, 3),
    )


def detect_views(spec: BoardSpec, images: Sequence[tuple[str, U8]]) -> list[ViewDetection]:
    """Detect the board in every image. If markers are found but never a corner, say why (legacy pattern)."""
    detector = make_detector(spec)
    board = spec.board()
    views = [detect_view(detector, board, img, name) for name, img in images]
    if any(v.n_corners for v in views):
        return views
    n_markers = sum(v.n_markers for v in views)
    if n_markers == 0:
        raise CalibrationError(
            f"no {spec.dictionary} marker found in any of {len(views)} images: "
            "check --dict and that the board is in view"
        )
    # The legacy-pattern trap: OpenCV finds every marker but interpolates no corner, silently.
    other = spec.with_legacy(not spec.legacy)
    d_other, b_other = make_detector(other), other.board()
    if any(detect_view(d_other, b_other, img).n_corners for _name, img in images[:10]):
        flag = "with --legacy" if other.legacy else "without --legacy"
        raise CalibrationError(
            f"found {n_markers} markers but no ChArUco corners: the print uses the "
            f"{'legacy' if other.legacy else 'new'} pattern, run again {flag}"
        )
    raise CalibrationError(
        f"found {n_markers} markers but no ChArUco corners: check --board-squares (across x down) and the sizes"
    )


def _per_view_rms(
    model: DistortionModel, obj: list[F64], img: list[F64], K: F64, D: F64, rvecs: Sequence[F64], tvecs: Sequence[F64]
) -> list[float]:
    out = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        if model is DistortionModel.FISHEYE:
            proj, _ = cv2.fisheye.projectPoints(o.reshape(-1, 1, 3), r, t, K, D)
        else:
            proj, _ = cv2.projectPoints(o, r, t, K, D)
        e = proj.reshape(-1, 2) - i.reshape(-1, 2)
        out.append(float(np.sqrt(np.mean(np.sum(e * e, axis=1)))))
    return out


def _solve(
    params: SolveParams, obj: list[F64], img: list[F64], size: tuple[int, int]
) -> tuple[float, F64, F64, list[float], F64 | None]:
    std: F64 | None = None
    try:
        if params.model is DistortionModel.FISHEYE:
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
            o32 = [o.reshape(-1, 1, 3).astype(np.float64) for o in obj]
            i32 = [i.reshape(-1, 1, 2).astype(np.float64) for i in img]
            rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                o32, i32, size, np.eye(3), np.zeros((4, 1)), flags=flags, criteria=crit
            )
        else:
            flags = cv2.CALIB_FIX_K3 if params.k_coefficients == 2 else 0
            of = [o.astype(np.float32) for o in obj]
            imf = [i.astype(np.float32) for i in img]
            # Without CALIB_USE_INTRINSIC_GUESS the matrices passed in are outputs only.
            rms, K, D, rvecs, tvecs, std_i, _std_e, _per = cv2.calibrateCameraExtended(
                of, imf, size, np.eye(3), np.zeros(5), flags=flags
            )
            std = np.asarray(std_i, dtype=np.float64).reshape(-1)[:4]  # fx, fy, cx, cy
    except cv2.error as exc:
        last = str(exc).strip().splitlines()[-1] if str(exc).strip() else "cv2.error"
        raise CalibrationError(f"the {params.model} solver failed ({last}): capture more varied views") from None
    K64: F64 = np.asarray(K, dtype=np.float64)
    D64: F64 = np.asarray(D, dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(K64)) and np.all(np.isfinite(D64)) and math.isfinite(rms)):
        raise CalibrationError(f"the {params.model} solver diverged: capture more varied views")
    rv = [np.asarray(r, dtype=np.float64) for r in rvecs]
    tv = [np.asarray(t, dtype=np.float64) for t in tvecs]
    per_view = _per_view_rms(params.model, obj, img, K64, D64, rv, tv)
    return float(rms), K64, D64, per_view, std


def calibrate(
    views: Sequence[ViewDetection],
    image_size: tuple[int, int],
    params: SolveParams | None = None,
) -> Calibration:
    """Solve for the camera from detected views; reject outlier views; CalibrationError if it cannot."""
    params = params or SolveParams()
    board_skip: list[tuple[str, str]] = []
    usable: list[ViewDetection] = []
    for v in views:
        if v.n_corners < params.min_corners:
            board_skip.append((v.name, f"{v.n_corners} corners (< {params.min_corners})"))
        elif _collinear(v.obj_m):
            board_skip.append((v.name, "corners on one line"))
        elif (twin := next((u for u in usable if _same_view(u, v, params.duplicate_px)), None)) is not None:
            board_skip.append((v.name, f"the same view as {twin.name} (the board did not move)"))
        else:
            usable.append(v)
    if len(usable) < params.min_views:
        raise CalibrationError(
            f"only {len(usable)} usable views (board seen with >= {params.min_corners} corners) of {len(views)}, "
            f"need {params.min_views}: capture more views"
        )
    active = list(range(len(usable)))
    rejected: dict[int, float] = {}
    max_reject = int(params.max_rejected_fraction * len(usable))
    while True:
        obj = [usable[k].obj_m for k in active]
        img = [usable[k].corners_px for k in active]
        rms, K, D, per_view, std = _solve(params, obj, img, image_size)
        median = float(np.median(per_view))
        worst = int(np.argmax(per_view))
        limit = max(params.outlier_factor * median, params.outlier_floor_px)
        if per_view[worst] <= limit or len(rejected) >= max_reject or len(active) - 1 < params.min_views:
            break
        rejected[active[worst]] = per_view[worst]
        del active[worst]
    errs = dict(zip(active, per_view, strict=True))
    results = tuple(
        ViewResult(v.name, v.n_corners, errs.get(k, rejected.get(k, math.nan)), k in rejected)
        for k, v in enumerate(usable)
    )
    camera = _camera_model(params.model, K, D, image_size)
    std_t = None if std is None else (float(std[0]), float(std[1]), float(std[2]), float(std[3]))
    return Calibration(camera, rms, results, tuple(board_skip), std_t)


def _same_view(a: ViewDetection, b: ViewDetection, tol_px: float) -> bool:
    """The two views' shared corners (by id) lie within tol_px RMS of each other, and they share most corners."""
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 0.5 * min(len(a.ids), len(b.ids)) or len(common) < 4:
        return False
    d = a.corners_px[ia] - b.corners_px[ib]
    return bool(math.sqrt(float(np.mean(np.sum(d * d, axis=1)))) <= tol_px)


def _collinear(obj_m: F64) -> bool:
    """All points on one line: a homography (and so the view) is undetermined."""
    c = obj_m[:, :2] - obj_m[:, :2].mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(len(s) < 2 or s[1] < 1e-6 * max(s[0], 1e-12))


def _camera_model(model: DistortionModel, K: F64, D: F64, size: tuple[int, int]) -> CameraModel:
    if model is DistortionModel.FISHEYE:
        dist = tuple(float(v) for v in D[:4])
    else:
        d = [float(v) for v in D[:5]] + [0.0] * max(0, 5 - len(D))
        dist = tuple(d[:5])
    return CameraModel(
        width_px=size[0],
        height_px=size[1],
        fx_px=float(K[0, 0]),
        fy_px=float(K[1, 1]),
        cx_px=float(K[0, 2]),
        cy_px=float(K[1, 2]),
        dist=dist,
        distortion_model=model,
    )
