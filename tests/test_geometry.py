"""Frame conversions of the camera model against their definitions (docs/frames.md)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.geometry import R_BODY_FROM_CAM_FORWARD, Pose, default_camera, floats3, rot_ned_from_body, rot_y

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
