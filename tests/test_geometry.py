"""Frame conversions of the camera model against their definitions (docs/frames.md)."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from companion.core.geometry import (
    R_BODY_FROM_CAM_FORWARD,
    DistortionModel,
    Pose,
    default_camera,
    floats3,
    rot_ned_from_body,
    rot_x,
    rot_y,
)

TILTED = replace(
    default_camera(),
    R_body_cam=rot_y(math.radians(-25.0)) @ R_BODY_FROM_CAM_FORWARD,
    t_body_cam_m=np.array([0.1, -0.02, 0.04]),
)


def random_pose(rng: np.random.Generator) -> Pose:
    return Pose(rng.uniform(-5, 5, 3), rot_ned_from_body(*rng.uniform(-0.5, 0.5, 2), rng.uniform(-math.pi, math.pi)))


def test_ned_to_cam_is_the_inverse_rigid_transform_of_the_mounted_camera() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        pose = random_pose(rng)
        pts = rng.uniform(-10, 10, (7, 3))
        # The definition: p_cam = R_ned_cam^T (p - camera position), camera position = p_body + R_nb t_bc.
        want = (pts - TILTED.camera_position_ned(pose)) @ TILTED.R_ned_cam(pose)
        np.testing.assert_allclose(TILTED.ned_to_cam(pts, pose), want, atol=1e-12)
        np.testing.assert_allclose(TILTED.ned_to_cam(pts[2], pose), want[2], atol=1e-12)
        back = np.array([TILTED.cam_to_ned(q, pose) for q in want])
        np.testing.assert_allclose(back, pts, atol=1e-12)


def test_forward_camera_axes() -> None:
    """Level, facing north: a point 2 m ahead is on the optical axis; east is +x (right), down is +y."""
    cam = default_camera()
    pose = Pose(np.array([1.0, 2.0, -1.5]), rot_ned_from_body(0.0, 0.0, 0.0))
    np.testing.assert_allclose(cam.ned_to_cam(np.array([3.0, 2.0, -1.5]), pose), [0.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(cam.ned_to_cam(np.array([3.0, 2.5, -1.0]), pose), [0.5, 0.5, 2.0], atol=1e-12)
    # Yawed 90 deg (facing east): ahead is east.
    pose_e = Pose(pose.p_ned_m, rot_ned_from_body(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(cam.ned_to_cam(np.array([1.0, 4.0, -1.5]), pose_e), [0.0, 0.0, 2.0], atol=1e-12)


def test_floats3_takes_3_vectors_and_refuses_anything_else() -> None:
    assert floats3(np.array([1.0, 2.0, 3.0])) == [1.0, 2.0, 3.0]
    assert floats3((1, 2, 3)) == [1.0, 2.0, 3.0]
    assert floats3(np.array([[1.0], [2.0], [3.0]])) == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError):
        floats3(np.zeros(4))


# Points spread over the image and beyond its corners, in front of the camera (camera frame: z forward).
_RAYS = np.array([[x, y, 1.0] for x in (-0.9, -0.4, 0.0, 0.3, 0.8) for y in (-0.7, -0.2, 0.0, 0.5)]) * 2.0


@pytest.mark.parametrize(
    "dist",
    [(-0.28, 0.09, 0.001, -0.0007, -0.015), (0.12, -0.05, 0.0, 0.002, 0.01), (0.0, 0.0, 0.0005, 0.0, 0.0)],
)
def test_plumb_bob_projection_is_opencvs(dist: tuple[float, ...]) -> None:
    """GIVEN a camera with radial and tangential (plumb_bob) distortion
    WHEN points are projected
    THEN the pixels are OpenCV's projectPoints' for the same K and coefficients."""
    import cv2

    cam = replace(default_camera(), dist=dist)
    uv, front = cam.project_cam(_RAYS)
    ref, _ = cv2.projectPoints(_RAYS, np.zeros(3), np.zeros(3), cam.K, np.asarray(dist))
    assert front.all()
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)


def test_fisheye_projection_is_opencvs() -> None:
    """GIVEN a camera with the fisheye (equidistant) model
    WHEN points are projected, the optical axis among them
    THEN the pixels are OpenCV's fisheye.projectPoints' for the same K and k1..k4."""
    import cv2

    dist = (0.05, -0.01, 0.003, -0.0008)
    cam = replace(default_camera(), dist=dist, distortion_model="fisheye")
    uv, _ = cam.project_cam(_RAYS)
    ref, _ = cv2.fisheye.projectPoints(_RAYS.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, np.asarray(dist))
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)


def test_rot_x_is_a_right_handed_roll() -> None:
    """GIVEN a roll of +30 deg WHEN body vectors are rotated THEN y turns towards +z (right-handed, as rot_y and
    rot_z), and the roll alone is what rot_ned_from_body gives for roll only."""
    a = math.radians(30.0)
    np.testing.assert_allclose(rot_x(a) @ [0.0, 1.0, 0.0], [0.0, math.cos(a), math.sin(a)], atol=1e-12)
    np.testing.assert_allclose(rot_x(a) @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rot_ned_from_body(a, 0.0, 0.0), rot_x(a), atol=1e-12)


def test_the_normalized_bounds_are_the_image_rectangle_shrunk_by_the_margin() -> None:
    """GIVEN an off-centre principal point and a 20 px margin
    WHEN the image rectangle is taken in normalized coordinates
    THEN a ray through each bound lands exactly 20 px inside the matching edge."""
    cam = replace(default_camera(), cx_px=300.0, cy_px=250.0)
    x0, x1, y0, y1 = cam.normalized_bounds(20.0)
    uv, _ = cam.project_cam(np.array([[x0, y0, 1.0], [x1, y1, 1.0]]))
    np.testing.assert_allclose(uv, [[20.0, 20.0], [cam.width_px - 1 - 20.0, cam.height_px - 1 - 20.0]], atol=1e-9)


def test_in_image_takes_the_margin_on_every_edge_inclusively() -> None:
    """GIVEN a 10 px margin WHEN pixels exactly on it, and just beyond it, are tested on each of the four edges
    THEN on it is in the image and beyond it is not."""
    cam = default_camera()
    w, h, m, e = cam.width_px - 1, cam.height_px - 1, 10.0, 1e-6
    on = np.array([[m, 200.0], [w - m, 200.0], [300.0, m], [300.0, h - m]])
    beyond = on + np.array([[-e, 0.0], [e, 0.0], [0.0, -e], [0.0, e]])
    assert cam.in_image(on, m).tolist() == [True] * 4
    assert cam.in_image(beyond, m).tolist() == [False] * 4


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"width_px": 0}, "camera resolution must be positive, got 0x480"),
        ({"height_px": 0}, "camera resolution must be positive, got 640x0"),
        ({"height_px": 1}, None),
        ({"fx_px": 0.0}, "camera focal lengths must be positive"),
        ({"fy_px": 0.0}, "camera focal lengths must be positive"),
        ({"distortion_model": "fisheye"}, None),
        ({"distortion_model": "rational"}, "unknown distortion model 'rational' (plumb_bob or fisheye)"),
    ],
)
def test_a_camera_model_refuses_what_cannot_be_a_camera(kw: dict[str, object], message: str | None) -> None:
    """GIVEN one intrinsic changed WHEN the camera model is made THEN a zero size or focal length, or an unknown
    lens model, is refused with a message naming it; a 1 px high image and the fisheye model are accepted."""
    if message is None:
        cam = replace(default_camera(), **kw)  # type: ignore[arg-type]
        assert isinstance(cam.distortion_model, DistortionModel)  # a name given as a string becomes the enum
        return
    with pytest.raises(ValueError, match=re.escape(message)):
        replace(default_camera(), **kw)  # type: ignore[arg-type]
