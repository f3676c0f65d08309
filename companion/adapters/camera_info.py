"""The ROS camera_info YAML file: what `svt-calibrate solve` writes and the service reads.

The layout is the one ROS's camera_calibration_parsers read and write (image_width, image_height, camera_name,
camera_matrix, distortion_model, distortion_coefficients, rectification_matrix, projection_matrix, each matrix as
{rows, cols, data}), so the file also works with ROS tools. ROS calls OpenCV's fisheye model "equidistant"; our
CameraModel calls it "fisheye". The mounting of the camera on the body is not part of camera_info: the caller
passes it (from the service's config).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from companion.core.geometry import R_BODY_FROM_CAM_FORWARD, CameraModel, DistortionModel

__all__ = ["CameraInfo", "load_camera_info", "projection_matrix", "read_camera_info", "write_camera_info"]

F64 = NDArray[np.float64]

_ROS_MODEL = {DistortionModel.PLUMB_BOB: "plumb_bob", DistortionModel.FISHEYE: "equidistant"}
_OUR_MODEL = {
    "plumb_bob": DistortionModel.PLUMB_BOB,
    "equidistant": DistortionModel.FISHEYE,
    "fisheye": DistortionModel.FISHEYE,
}
_N_COEFFS = {DistortionModel.PLUMB_BOB: (4, 5), DistortionModel.FISHEYE: (4,)}
_MAX_SIDE_PX = 65535


@dataclass(frozen=True)
class CameraInfo:
    """Everything in the file: the camera model plus ROS's name, rectification and projection matrices."""

    camera: CameraModel
    camera_name: str
    rectification: F64  # 3x3
    projection: F64  # 3x4


def projection_matrix(camera: CameraModel) -> F64:
    """The 3x4 projection matrix of the undistorted (rectified) image, chosen as ROS's monocular calibrator does.

    plumb_bob: getOptimalNewCameraMatrix with alpha = 0 (every pixel of the undistorted image is valid);
    fisheye: estimateNewCameraMatrixForUndistortRectify with balance = 0.
    """
    size = (camera.width_px, camera.height_px)
    if camera.distortion_model is DistortionModel.FISHEYE:
        k_new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
            camera.K, camera.dist_coeffs.reshape(4, 1), size, np.eye(3), balance=0.0
        )
    elif any(camera.dist):
        k_new, _ = cv2.getOptimalNewCameraMatrix(camera.K, camera.dist_coeffs, size, 0.0, size)
    else:
        k_new = camera.K
    p = np.zeros((3, 4))
    p[:, :3] = np.asarray(k_new, dtype=float)
    return p


def _matrix(rows: int, cols: int, m: F64) -> dict[str, Any]:
    return {"rows": rows, "cols": cols, "data": [float(v) for v in np.asarray(m, dtype=float).ravel()]}


def write_camera_info(
    path: str | os.PathLike[str],
    camera: CameraModel,
    camera_name: str,
    *,
    projection: F64 | None = None,
    comment: str = "",
) -> None:
    """Write `camera` as ROS camera_info YAML, atomically (a reader never sees half a file).

    `comment` lines go at the top as YAML comments (board, RMS error, date), which ROS's parsers ignore.
    """
    dist = list(camera.dist)
    if len(dist) not in _N_COEFFS[camera.distortion_model]:
        raise ValueError(f"{camera.distortion_model} needs {_N_COEFFS[camera.distortion_model]} coefficients")
    p = projection_matrix(camera) if projection is None else np.asarray(projection, dtype=float)
    if p.shape != (3, 4):
        raise ValueError(f"projection matrix must be 3x4, got {p.shape}")
    doc = {
        "image_width": int(camera.width_px),
        "image_height": int(camera.height_px),
        "camera_name": str(camera_name),
        "camera_matrix": _matrix(3, 3, camera.K),
        "distortion_model": _ROS_MODEL[camera.distortion_model],
        "distortion_coefficients": _matrix(1, len(dist), np.asarray(dist)),
        "rectification_matrix": _matrix(3, 3, np.eye(3)),
        "projection_matrix": _matrix(3, 4, p),
    }
    header = "".join(f"# {line}\n" for line in comment.splitlines())
    text = header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=1000)
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent or Path("."))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _get(doc: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in doc:
        raise ValueError(f"{where}: missing key {key!r}")
    return doc[key]


def _read_matrix(doc: Mapping[str, Any], key: str, where: str, shapes: tuple[tuple[int, int], ...]) -> F64:
    m = _get(doc, key, where)
    if not isinstance(m, Mapping):
        raise ValueError(f"{where}: {key} must be a mapping with rows, cols and data")
    rows, cols, data = (_get(m, k, f"{where}: {key}") for k in ("rows", "cols", "data"))
    if not isinstance(rows, int) or not isinstance(cols, int) or not isinstance(data, list):
        raise ValueError(f"{where}: {key} needs integer rows and cols and a list of data")
    if (rows, cols) not in shapes:
        want = " or ".join(f"{r}x{c}" for r, c in shapes)
        raise ValueError(f"{where}: {key} must be {want}, got {rows}x{cols}")
    if len(data) != rows * cols:
        raise ValueError(f"{where}: {key} is {rows}x{cols} but has {len(data)} values")
    try:
        arr = np.array([float(v) for v in data], dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {key} data must be numbers") from None
    except OverflowError:  # an integer beyond any float
        raise ValueError(f"{where}: {key} has non-finite values") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: {key} has non-finite values")
    return arr.reshape(rows, cols)


def load_camera_info(
    path: str | os.PathLike[str],
    *,
    R_body_cam: F64 | None = None,
    t_body_cam_m: F64 | None = None,
) -> CameraInfo:
    """Read and validate a camera_info YAML file. Any problem raises ValueError with one line naming it."""
    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{where}: cannot read camera_info ({exc.strerror or exc})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ValueError(f"{where}: not valid YAML{at}") from None
    except RecursionError:  # PyYAML's parser recurses once per level of nesting
        raise ValueError(f"{where}: not a camera_info file (nested too deeply)") from None
    except ValueError as exc:  # a value PyYAML cannot build, e.g. an integer of more digits than Python reads
        raise ValueError(f"{where}: not valid YAML ({exc})") from None
    if not isinstance(doc, Mapping):
        raise ValueError(f"{where}: not a camera_info file (expected a YAML mapping)")
    width, height = _get(doc, "image_width", where), _get(doc, "image_height", where)
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (width, height)):
        raise ValueError(f"{where}: image_width and image_height must be positive integers, got {width}x{height}")
    if max(width, height) > _MAX_SIDE_PX:  # beyond any camera, and beyond a float for a 400-digit one
        raise ValueError(f"{where}: image_width and image_height must be at most {_MAX_SIDE_PX} px")
    name = str(doc.get("camera_name", "") or "")
    ros_model = _get(doc, "distortion_model", where)
    if not isinstance(ros_model, str) or ros_model not in _OUR_MODEL:  # a list is not even hashable
        raise ValueError(f"{where}: unsupported distortion_model {ros_model!r} (plumb_bob or equidistant)")
    model = _OUR_MODEL[ros_model]
    k = _read_matrix(doc, "camera_matrix", where, ((3, 3),))
    n_ok = _N_COEFFS[model]
    dist = _read_matrix(
        doc, "distortion_coefficients", where, tuple((1, n) for n in n_ok) + tuple((n, 1) for n in n_ok)
    )
    rect = _read_matrix(doc, "rectification_matrix", where, ((3, 3),))
    proj = _read_matrix(doc, "projection_matrix", where, ((3, 4),))
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{where}: camera_matrix focal lengths must be > 0, got fx={fx} fy={fy}")
    if abs(k[0, 1]) > 1e-6 * fx or np.any(np.abs(k[1:, 0]) > 1e-9) or abs(k[2, 1]) > 1e-9 or abs(k[2, 2] - 1) > 1e-9:
        raise ValueError(f"{where}: camera_matrix must be [fx 0 cx; 0 fy cy; 0 0 1] (no skew)")
    coeffs = [float(v) for v in dist.ravel()]
    if model is DistortionModel.PLUMB_BOB and len(coeffs) == 4:
        coeffs.append(0.0)
    camera = CameraModel(
        width_px=width,
        height_px=height,
        fx_px=fx,
        fy_px=fy,
        cx_px=cx,
        cy_px=cy,
        dist=tuple(coeffs),
        distortion_model=model,
        R_body_cam=(R_BODY_FROM_CAM_FORWARD.copy() if R_body_cam is None else _rotation(R_body_cam, where)),
        t_body_cam_m=(np.zeros(3) if t_body_cam_m is None else _vector3(t_body_cam_m, where)),
    )
    return CameraInfo(camera, name, rect, proj)


def read_camera_info(
    path: str | os.PathLike[str],
    *,
    R_body_cam: F64 | None = None,
    t_body_cam_m: F64 | None = None,
) -> CameraModel:
    """The CameraModel in a camera_info file, mounted with R_body_cam / t_body_cam_m (default: forward, at origin)."""
    return load_camera_info(path, R_body_cam=R_body_cam, t_body_cam_m=t_body_cam_m).camera


def _rotation(r: F64, where: str) -> F64:
    m = np.asarray(r, dtype=float)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"{where}: camera mounting rotation must be a finite 3x3 matrix")
    if not np.allclose(m.T @ m, np.eye(3), atol=1e-6) or not math.isclose(float(np.linalg.det(m)), 1.0, abs_tol=1e-6):
        raise ValueError(f"{where}: camera mounting rotation is not a rotation matrix")
    return m


def _vector3(t: F64, where: str) -> F64:
    v = np.asarray(t, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: camera mounting offset must be three finite numbers (m)")
    return v
