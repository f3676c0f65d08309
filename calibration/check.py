"""Check a calibration in the field: the distance to the target's marker at a measured range, and an undistorted image.

The distance comes from the companion's own observer (companion.core.observer.MarkerObserver) with the calibration
file read the way the service reads it, so the check measures what the pursuer will fly with.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.adapters.camera_info import load_camera_info
from companion.adapters.frames import FrameSource
from companion.core.geometry import CameraModel
from companion.core.observer import MarkerObserver
from companion.core.params import MarkerParams
from companion.core.types import Detection

__all__ = ["CheckResult", "Sighting", "reference_accuracy_m", "run_check", "undistort"]

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]

# Range error of the observer (SUBPIX corners) with the reference camera (457 px) and marker (0.16 m),
# from shared/reference/vision-and-libs.md: ~3 mm at 1 m, ~14 mm at 2 m, ~54 mm at 3 m.
_REF_RANGE_M = (0.0, 1.0, 2.0, 3.0)
_REF_ERR_M = (0.0, 0.003, 0.014, 0.054)
_REF_FX_PX = 457.0
_REF_MARKER_M = 0.16


def reference_accuracy_m(range_m: float, fx_px: float = _REF_FX_PX, marker_m: float = _REF_MARKER_M) -> float:
    """The range error to expect: the reference figures, scaled for another focal length and marker size.

    The error grows as the marker's image shrinks, so it scales with (457 px / fx) x (0.16 m / marker size).
    Beyond 3 m the reference's growth (~range^3) is extrapolated.
    """
    if range_m <= _REF_RANGE_M[-1]:
        base = float(np.interp(range_m, _REF_RANGE_M, _REF_ERR_M))
    else:
        base = _REF_ERR_M[-1] * (range_m / _REF_RANGE_M[-1]) ** 3
    return base * (_REF_FX_PX / fx_px) * (_REF_MARKER_M / marker_m)


@dataclass(frozen=True)
class Sighting:
    seq: int
    name: str
    range_m: float
    p_cam_m: F64
    reproj_err_px: float


@dataclass(frozen=True)
class CheckResult:
    frames: int
    sightings: tuple[Sighting, ...]
    undistorted: Path | None

    @property
    def median_range_m(self) -> float:
        return float(np.median([s.range_m for s in self.sightings])) if self.sightings else math.nan

    @property
    def spread_m(self) -> float:
        """Standard deviation of the range over the frames (noise of the measurement)."""
        return float(np.std([s.range_m for s in self.sightings])) if len(self.sightings) > 1 else math.nan


def undistort(image: U8, camera: CameraModel, projection: F64) -> U8:
    """The image as a distortion-free camera with the file's projection matrix would see it."""
    k_new = np.asarray(projection, dtype=float)[:, :3]
    if camera.distortion_model == "fisheye":
        out = cv2.fisheye.undistortImage(image, camera.K, camera.dist_coeffs.reshape(4, 1), Knew=k_new)
    else:
        out = cv2.undistort(image, camera.K, camera.dist_coeffs, newCameraMatrix=k_new)
    return np.asarray(out, dtype=np.uint8)


def _annotate(und: U8, det: Detection | None, camera: CameraModel, projection: F64, label: str) -> NDArray[np.uint8]:
    """Undistorted image in colour, the marker outline drawn where the observer found it (straight lines = good)."""
    img = cv2.cvtColor(und, cv2.COLOR_GRAY2BGR)
    if det is not None:
        k_new = np.asarray(projection, dtype=float)[:, :3]
        pts = det.corners_px.reshape(-1, 1, 2)
        if camera.distortion_model == "fisheye":
            u = cv2.fisheye.undistortPoints(pts, camera.K, camera.dist_coeffs.reshape(4, 1), P=k_new)
        else:
            u = cv2.undistortPoints(pts, camera.K, camera.dist_coeffs, P=k_new)
        cv2.polylines(img, [np.round(u.reshape(-1, 2)).astype(np.int32)], True, (0, 200, 0), 1, cv2.LINE_AA)
    cv2.putText(img, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1, cv2.LINE_AA)
    return np.asarray(img, dtype=np.uint8)


def run_check(
    calibration: str | os.PathLike[str],
    source: FrameSource,
    marker: MarkerParams,
    *,
    names: list[str] | None = None,
    max_frames: int = 30,
    undistorted_out: Path | None = None,
    read_timeout_s: float = 5.0,
    say: Callable[[str], None] = print,
) -> CheckResult:
    """Observe the marker in up to max_frames frames of a started source; write one undistorted image.

    The undistorted image is of the first frame with the marker (or the first frame if none has it).
    """
    info = load_camera_info(calibration)
    camera = info.camera
    observer = MarkerObserver(camera, marker)
    sightings: list[Sighting] = []
    first: tuple[U8, Detection | None] | None = None
    frames = 0
    while frames < max_frames:
        frame = source.read(read_timeout_s)
        if frame is None:
            if source.stats().ended:
                break
            raise TimeoutError(f"the camera delivered no frame for {read_timeout_s:.0f} s")
        frames += 1
        name = names[frame.seq] if names is not None and 0 <= frame.seq < len(names) else f"frame {frame.seq}"
        if (frame.image.shape[1], frame.image.shape[0]) != (camera.width_px, camera.height_px):
            raise ValueError(
                f"{name} is {frame.image.shape[1]}x{frame.image.shape[0]} but the calibration is for "
                f"{camera.width_px}x{camera.height_px}"
            )
        det = observer.detect(frame.image)
        if first is None or (first[1] is None and det is not None):
            first = (frame.image, det)
        if det is None:
            say(f"{name}: marker {marker.marker_id} ({marker.dictionary}) not found")
            continue
        rng = float(np.linalg.norm(det.p_cam_m))
        x, y, z = (float(v) for v in det.p_cam_m)
        sightings.append(Sighting(frame.seq, name, rng, det.p_cam_m, det.reproj_err_px))
        say(
            f"{name}: marker {marker.marker_id} at {rng:.3f} m (camera x {x:+.3f} y {y:+.3f} z {z:.3f} m), "
            f"reprojection {det.reproj_err_px:.2f} px"
        )
    written: Path | None = None
    if undistorted_out is not None and first is not None:
        image, det = first
        label = f"{np.linalg.norm(det.p_cam_m):.3f} m" if det is not None else "marker not found"
        out = _annotate(undistort(image, camera, info.projection), det, camera, info.projection, label)
        if not cv2.imwrite(str(undistorted_out), out):
            raise OSError(f"cannot write {undistorted_out}")
        written = undistorted_out
    return CheckResult(frames, tuple(sightings), written)
