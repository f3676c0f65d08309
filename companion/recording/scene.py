"""Foxglove's well-known messages built from the pipeline's records: transforms, the 3D scene, image annotations.

Frames (docs/frames.md): `world` is local NED, `body` FRD, `camera` the OpenCV optical frame. Foxglove's 3D panel
draws z up, so a root frame `map` (ENU: x east, y north, z up) holds `world`; choose `map` as the display frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    CameraCalibration,
    CircleAnnotation,
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    ImageAnnotations,
    LinePrimitive,
    LinePrimitiveLineType,
    Point2,
    Point3,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextAnnotation,
    Timestamp,
    Vector3,
)
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from companion.core.geometry import CameraModel, rot_ned_from_body
from companion.core.observer import Roi
from companion.core.params import Geofence
from companion.core.types import Detection, Mode, TickRecord

__all__ = [
    "FRAME_BODY",
    "FRAME_CAMERA",
    "FRAME_MAP",
    "FRAME_WORLD",
    "N_SIGMA",
    "calibration",
    "fence_scene",
    "frame_annotations",
    "timestamp",
    "tracker_scene",
    "transforms",
]

F64 = NDArray[np.float64]
FRAME_MAP, FRAME_WORLD, FRAME_BODY, FRAME_CAMERA = "map", "world", "body", "camera"
N_SIGMA = 2.0  # the estimate's ellipsoid spans this many standard deviations
# NED vectors -> ENU: x = east, y = north, z = up
_R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_Q_ENU_NED = Rotation.from_matrix(_R_ENU_NED).as_quat()  # x, y, z, w

MODE_COLOURS: dict[Mode, tuple[float, float, float]] = {
    Mode.IDLE: (0.6, 0.6, 0.6),
    Mode.VISUAL: (0.1, 0.8, 0.2),
    Mode.RECOVERY: (1.0, 0.6, 0.0),
    Mode.SEARCH: (1.0, 0.3, 0.0),
    Mode.LOST: (0.9, 0.1, 0.1),
    Mode.HOLD: (0.3, 0.5, 1.0),
}


def timestamp(t_ns: int) -> Timestamp:
    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _colour(rgb: Sequence[float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _quat(R: F64 | None = None, q: Sequence[float] | None = None) -> Quaternion:
    """A rotation matrix (or an x, y, z, w quaternion) as Foxglove's Quaternion; the identity when neither."""
    if q is None:
        q = Rotation.from_matrix(R).as_quat().tolist() if R is not None else (0.0, 0.0, 0.0, 1.0)
    return Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _vec(p: Sequence[float] | F64) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _finite(v: F64 | None) -> bool:
    return v is not None and bool(np.all(np.isfinite(v)))


def transforms(t_ns: int, rec: TickRecord, camera: CameraModel) -> FrameTransforms | None:
    """map -> world (fixed), world -> body (the pursuer at the tick), body -> camera (the mounting)."""
    if not _finite(rec.p_pursuer_ned_m):
        return None
    ts = timestamp(t_ns)
    rpy = rec.rpy_pursuer_rad if _finite(rec.rpy_pursuer_rad) else np.zeros(3)
    assert rpy is not None
    R_nb = rot_ned_from_body(float(rpy[0]), float(rpy[1]), float(rpy[2]))
    return FrameTransforms(
        transforms=[
            FrameTransform(
                timestamp=ts,
                parent_frame_id=FRAME_MAP,
                child_frame_id=FRAME_WORLD,
                translation=Vector3(),
                rotation=_quat(q=_Q_ENU_NED),
            ),
            FrameTransform(
                timestamp=ts,
                parent_frame_id=FRAME_WORLD,
                child_frame_id=FRAME_BODY,
                translation=_vec(rec.p_pursuer_ned_m),
                rotation=_quat(R_nb),
            ),
            FrameTransform(
                timestamp=ts,
                parent_frame_id=FRAME_BODY,
                child_frame_id=FRAME_CAMERA,
                translation=_vec(camera.t_body_cam_m),
                rotation=_quat(camera.R_body_cam),
            ),
        ]
    )


def _ellipsoid(p: F64, cov: F64 | None, rgb: Sequence[float]) -> SpherePrimitive:
    """The N_SIGMA ellipsoid of a 3x3 covariance (a 5 cm ball when there is none)."""
    if cov is not None and np.all(np.isfinite(cov)):
        w, V = np.linalg.eigh(0.5 * (cov + cov.T))
        if np.linalg.det(V) < 0:
            V[:, 2] = -V[:, 2]
        size = 2.0 * N_SIGMA * np.sqrt(np.clip(w, 0.0, None))
        size = np.maximum(size, 0.02)
        return SpherePrimitive(
            pose=Pose(position=_vec(p), orientation=_quat(V)), size=_vec(size), color=_colour(rgb, 0.35)
        )
    return SpherePrimitive(
        pose=Pose(position=_vec(p), orientation=_quat()), size=_vec((0.05, 0.05, 0.05)), color=_colour(rgb, 0.8)
    )


def _sphere(p: F64, d_m: float, rgb: Sequence[float], a: float = 1.0) -> SpherePrimitive:
    return SpherePrimitive(
        pose=Pose(position=_vec(p), orientation=_quat()), size=_vec((d_m, d_m, d_m)), color=_colour(rgb, a)
    )


def _box_lines(lo: F64, hi: F64, rgb: Sequence[float]) -> LinePrimitive:
    c = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    edges = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
    return LinePrimitive(
        type=LinePrimitiveLineType.LineList,
        pose=Pose(position=Vector3(), orientation=_quat()),
        thickness=2.0,
        scale_invariant=True,
        points=[Point3(x=float(c[i][0]), y=float(c[i][1]), z=float(c[i][2])) for e in edges for i in e],
        color=_colour(rgb),
    )


def tracker_scene(t_ns: int, rec: TickRecord) -> SceneUpdate:
    """The target estimate and its covariance, the true target (simulation), the setpoint, the reach box and the
    recovery pose: everything on this topic is replaced each tick (a deletion of all, then the entities)."""
    ts = timestamp(t_ns)
    ents: list[SceneEntity] = []
    mode_rgb = MODE_COLOURS.get(rec.mode, (1.0, 1.0, 1.0))
    if _finite(rec.p_target_est_ned_m):
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME_WORLD,
                id="target_estimate",
                spheres=[_ellipsoid(rec.p_target_est_ned_m, rec.p_target_cov_ned_m2, mode_rgb)],
            )
        )
    if _finite(rec.p_target_true_ned_m):
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME_WORLD,
                id="target_true",
                spheres=[_sphere(rec.p_target_true_ned_m, 0.08, (1.0, 1.0, 1.0))],
            )
        )
    if _finite(rec.p_pursuer_ned_m):
        ents.append(
            SceneEntity(
                timestamp=ts, frame_id=FRAME_WORLD, id="pursuer", spheres=[_sphere(rec.p_pursuer_ned_m, 0.15, mode_rgb)]
            )
        )
        v = rec.v_cmd_ned_m_s
        speed = float(np.linalg.norm(v)) if _finite(v) else 0.0
        if speed > 1e-3:
            # the arrow's +x axis along the commanded velocity, length = speed (m/s -> m)
            R = Rotation.align_vectors([v / speed], [[1.0, 0.0, 0.0]])[0].as_matrix()
            ents.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id=FRAME_WORLD,
                    id="setpoint",
                    arrows=[
                        ArrowPrimitive(
                            pose=Pose(position=_vec(rec.p_pursuer_ned_m), orientation=_quat(R)),
                            shaft_length=0.8 * speed,
                            shaft_diameter=0.03,
                            head_length=0.2 * speed,
                            head_diameter=0.08,
                            color=_colour((0.2, 0.6, 1.0)),
                        )
                    ],
                )
            )
    if _finite(rec.reach_lo_ned_m) and _finite(rec.reach_hi_ned_m):
        lo, hi = rec.reach_lo_ned_m, rec.reach_hi_ned_m
        assert lo is not None and hi is not None
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME_WORLD,
                id="reach_box",
                cubes=[
                    CubePrimitive(
                        pose=Pose(position=_vec(0.5 * (lo + hi)), orientation=_quat()),
                        size=_vec(np.maximum(hi - lo, 0.01)),
                        color=_colour((1.0, 0.6, 0.0), 0.15),
                    )
                ],
                lines=[_box_lines(lo, hi, (1.0, 0.6, 0.0))],
            )
        )
    if _finite(rec.recovery_pose_ned_m):
        assert rec.recovery_pose_ned_m is not None
        ok = rec.recoverable is not False
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME_WORLD,
                id="recovery_pose",
                spheres=[_sphere(rec.recovery_pose_ned_m, 0.12, (1.0, 0.8, 0.0) if ok else (1.0, 0.1, 0.1), 0.9)],
            )
        )
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)], entities=ents)


def fence_scene(t_ns: int, fence: Geofence) -> SceneUpdate:
    lo = np.array([fence.north_min_m, fence.east_min_m, -fence.alt_max_m])
    hi = np.array([fence.north_max_m, fence.east_max_m, -fence.alt_min_m])
    ts = timestamp(t_ns)
    return SceneUpdate(
        entities=[
            SceneEntity(timestamp=ts, frame_id=FRAME_WORLD, id="geofence", lines=[_box_lines(lo, hi, (0.9, 0.1, 0.1))])
        ]
    )


def calibration(t_ns: int, camera: CameraModel) -> CameraCalibration:
    K = camera.K
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(
        timestamp=timestamp(t_ns),
        frame_id=FRAME_CAMERA,
        width=camera.width_px,
        height=camera.height_px,
        distortion_model="rational_polynomial" if len(camera.dist) > 5 else camera.distortion_model,
        D=[float(d) for d in camera.dist],
        K=[float(x) for x in K.reshape(-1)],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[float(x) for x in P.reshape(-1)],
    )


def _pt(u: float, v: float) -> Point2:
    return Point2(x=float(u), y=float(v))


def frame_annotations(
    t_ns: int,
    detection: Detection | None,
    roi: Roi | None,
    predicted_px: tuple[float, float] | None,
    label: str,
) -> ImageAnnotations:
    """The detected marker's corners, the ROI searched, the predicted target and a line of text (mode, setpoint)."""
    ts = timestamp(t_ns)
    points: list[PointsAnnotation] = []
    if detection is not None:
        points.append(
            PointsAnnotation(
                timestamp=ts,
                type=PointsAnnotationType.LineLoop,
                points=[_pt(u, v) for u, v in np.asarray(detection.corners_px).tolist()],
                outline_color=_colour((0.1, 1.0, 0.2)),
                thickness=2.0,
            )
        )
    if roi is not None:
        u0, u1 = roi.u_px - roi.half_w_px, roi.u_px + roi.half_w_px
        v0, v1 = roi.v_px - roi.half_h_px, roi.v_px + roi.half_h_px
        points.append(
            PointsAnnotation(
                timestamp=ts,
                type=PointsAnnotationType.LineLoop,
                points=[_pt(u0, v0), _pt(u1, v0), _pt(u1, v1), _pt(u0, v1)],
                outline_color=_colour((1.0, 0.9, 0.0)),
                thickness=1.0,
            )
        )
    circles = []
    if predicted_px is not None and all(map(math.isfinite, predicted_px)):
        circles.append(
            CircleAnnotation(
                timestamp=ts,
                position=_pt(*predicted_px),
                diameter=12.0,
                thickness=2.0,
                outline_color=_colour((1.0, 0.2, 1.0)),
                fill_color=_colour((0.0, 0.0, 0.0), 0.0),
            )
        )
    texts = [
        TextAnnotation(
            timestamp=ts,
            position=_pt(8.0, 20.0),
            text=label,
            font_size=14.0,
            text_color=_colour((1.0, 1.0, 1.0)),
            background_color=_colour((0.0, 0.0, 0.0), 0.6),
        )
    ]
    return ImageAnnotations(timestamp=ts, circles=circles, points=points, texts=texts)
