"""Reach box, recovery pose and the recoverability check (paper section 2.2, Definition 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.geometry import CameraModel, Pose, default_camera, rot_y, rot_z
from companion.core.params import Geofence
from companion.core.reach import min_time_to_reach_s, plan_recovery, reach_box

vec = st.tuples(*[st.floats(-3, 3, allow_nan=False)] * 3).map(np.array)
acc = st.tuples(*[st.floats(0.0, 3.0, allow_nan=False)] * 3).map(np.array)
NO_FENCE = Geofence(-1e3, 1e3, -1e3, 1e3, -1e3, 1e3)


@settings(max_examples=200, deadline=None)
@given(p0=vec, v0=vec, a_max=acc, horizon=st.floats(0.05, 3.0), seed=st.integers(0, 2**31))
def test_reach_box_holds_every_sampled_bang_bang_trajectory(p0, v0, a_max, horizon, seed):
    """GIVEN a double integrator with |a_i| <= a_max_i, WHEN it flies random bang-bang inputs (random switch times,
    random signs, per axis) THEN every position over [0, T] lies in the reach box."""
    box = reach_box(p0, v0, a_max, horizon)
    rng = np.random.default_rng(seed)
    dt = horizon / 400
    for _ in range(5):
        n_sw = rng.integers(0, 5)
        switches = np.sort(rng.uniform(0, horizon, size=(3, n_sw)), axis=1)
        signs = rng.choice([-1.0, 1.0], size=(3, n_sw + 1))
        p, v = p0.astype(float).copy(), v0.astype(float).copy()
        for i in range(400):
            t = i * dt
            k = (switches <= t).sum(axis=1)
            a = a_max * signs[np.arange(3), k]
            p = p + v * dt + 0.5 * a * dt * dt  # exact for piecewise-constant a
            v = v + a * dt
            assert box.contains(p, tol_m=1e-7), (p, box)


def test_reach_box_extremes_are_attained():
    """The box is tight: full acceleration one way for the whole horizon lands on its face."""
    p0, v0, a = np.array([1.0, 0.0, -1.5]), np.array([0.0, 0.8, 0.0]), np.array([2.0, 2.0, 2.0])
    box = reach_box(p0, v0, a, 1.5)
    assert box.hi_ned_m[1] == pytest.approx(0.8 * 1.5 + 0.5 * 2 * 1.5**2)
    assert box.lo_ned_m[1] == pytest.approx(min(0.0, 0.8 * 1.5 - 0.5 * 2 * 1.5**2))


def test_uncertainty_widens_the_box():
    p0, v0, a = np.zeros(3), np.zeros(3), np.ones(3)
    plain = reach_box(p0, v0, a, 1.0)
    wide = reach_box(p0, v0, a, 1.0, sigma_p_m=np.full(3, 0.1), sigma_v_m_s=np.full(3, 0.2), n_sigma=2.0)
    assert np.allclose(wide.hi_ned_m - plain.hi_ned_m, 2 * (0.1 + 0.2 * 1.0))
    assert np.allclose(plain.lo_ned_m - wide.lo_ned_m, 2 * (0.1 + 0.2 * 1.0))


def _cameras() -> list[CameraModel]:
    base = default_camera()
    off_centre = CameraModel(640, 480, 500.0, 480.0, 300.0, 260.0)
    pitched = CameraModel(
        640,
        480,
        457.0,
        457.0,
        320.0,
        240.0,
        R_body_cam=rot_y(math.radians(-15)) @ base.R_body_cam,
        t_body_cam_m=np.array([0.1, 0.0, 0.05]),
    )
    return [base, off_centre, pitched]


@settings(max_examples=150, deadline=None)
@given(
    p0=vec,
    v0=vec,
    a_max=acc,
    horizon=st.floats(0.1, 2.0),
    yaw=st.floats(-math.pi, math.pi),
    cam_i=st.integers(0, 2),
    pursuer=vec,
)
def test_every_corner_projects_inside_the_image_from_an_unclamped_recovery_pose(
    p0, v0, a_max, horizon, yaw, cam_i, pursuer
):
    cam = _cameras()[cam_i]
    box = reach_box(p0, v0, a_max, horizon)
    plan = plan_recovery(
        box,
        cam,
        yaw,
        NO_FENCE,
        pursuer,
        np.zeros(3),
        t_recovery_s=horizon,
        margin_px=10,
        fence_margin_m=0.0,
        v_max_m_s=3.0,
        a_max_m_s2=3.0,
    )
    assert not plan.clamped and plan.shortfall_m == 0.0
    uv, front = cam.project_ned(box.corners(), Pose(plan.pose_ned_m, rot_z(yaw)))
    assert front.all()
    assert cam.in_image(uv, margin_px=10 - 1e-6).all(), uv
    assert plan.corners_in_view == 8


def test_recovery_pose_is_the_nearest_standoff():
    """Backing off any less loses a corner: the pose is not further away than it needs to be."""
    cam = default_camera()
    box = reach_box(np.array([1.5, 0.3, -1.5]), np.array([0.0, 0.8, 0.0]), (0.5, 0.5, 0.5), 1.0)
    plan = plan_recovery(
        box,
        cam,
        0.0,
        NO_FENCE,
        np.array([0.5, 0.0, -1.5]),
        np.zeros(3),
        t_recovery_s=1.5,
        margin_px=10,
        fence_margin_m=0.0,
        v_max_m_s=3.0,
        a_max_m_s2=3.0,
    )
    closer = plan.pose_ned_m + np.array([0.05, 0.0, 0.0])
    uv, front = cam.project_ned(box.corners(), Pose(closer, rot_z(0.0)))
    assert not (front & cam.in_image(uv, 10 - 1e-6)).all()


def test_a_clamped_pose_reports_its_shortfall():
    """The paper's t_R = 1.5 s, 2 m/s^2 box does not fit into the room: the pose stops at the fence and says so."""
    cam = default_camera()
    fence = Geofence()
    box = reach_box(np.array([1.5, 0.3, -1.5]), np.array([0.0, 0.8, 0.0]), (2.0, 2.0, 2.0), 1.5)
    plan = plan_recovery(
        box,
        cam,
        0.0,
        fence,
        np.array([0.5, 0.0, -1.5]),
        np.zeros(3),
        t_recovery_s=1.5,
        margin_px=10,
        fence_margin_m=0.2,
        v_max_m_s=3.0,
        a_max_m_s2=3.0,
    )
    assert plan.clamped
    assert fence.contains(plan.pose_ned_m)
    assert plan.shortfall_m == pytest.approx(float(np.linalg.norm(plan.unclamped_pose_ned_m - plan.pose_ned_m)))
    assert plan.shortfall_m > 1.0
    assert plan.corners_in_view < 8 and not plan.recoverable


@pytest.mark.parametrize(
    ("d", "v0", "expected"),
    [
        (0.0, 0.0, 0.0),
        (1.0, 0.0, 2 * math.sqrt(1.0 / 3.0)),  # triangle: accelerate half-way, brake half-way
        (10.0, 0.0, 3.0 / 3.0 + 3.0 / 3.0 + (10.0 - 3.0) / 3.0),  # trapezoid at v_max 3
        (-1.0, 0.0, 2 * math.sqrt(1.0 / 3.0)),
    ],
)
def test_min_time_to_reach(d, v0, expected):
    assert min_time_to_reach_s(d, v0, 3.0, 3.0) == pytest.approx(expected)


def test_min_time_with_overshoot_comes_back():
    # moving away from the goal at 2 m/s: stop first (2/3 s), then cover the lost ground and more
    t = min_time_to_reach_s(1.0, -2.0, 3.0, 3.0)
    assert t == pytest.approx(2.0 / 3.0 + min_time_to_reach_s(1.0 + 4.0 / 6.0, 0.0, 3.0, 3.0))


@pytest.mark.parametrize(
    ("lo", "hi", "want_lo", "want_hi"),
    [
        ((3.0, -0.5, -2.0), (4.0, 0.5, -1.0), (2.5, -0.5, -2.0), (2.5, 0.5, -1.0)),  # past the north wall
        ((-4.0, -0.5, -2.0), (-3.0, 0.5, -1.0), (-2.5, -0.5, -2.0), (-2.5, 0.5, -1.0)),  # past the south wall
        ((-1.0, -3.0, -2.0), (1.0, 3.0, -1.0), (-1.0, -2.4, -2.0), (1.0, 2.4, -1.0)),  # wider than the room
    ],
)
def test_a_reach_box_outside_the_fence_is_clipped_onto_its_nearest_face(lo, hi, want_lo, want_hi) -> None:
    """GIVEN a reach box that misses the fence on one side, or overhangs it on both, WHEN it is clipped to the
    fence, THEN what is left lies inside the fence: a box beyond a wall collapses onto that wall."""
    from companion.core.reach import ReachBox

    fence = Geofence()
    box = ReachBox(np.array(lo), np.array(hi), 1.0).clipped(np.array(fence.lo_ned_m), np.array(fence.hi_ned_m))
    np.testing.assert_array_equal(box.lo_ned_m, want_lo)
    np.testing.assert_array_equal(box.hi_ned_m, want_hi)


def test_the_recovery_pose_is_planned_for_where_the_camera_is_not_the_body() -> None:
    """GIVEN a camera mounted 0.1 m forward, 0.08 m right and 0.05 m below the body's centre, pitched 15 deg up,
    WHEN the recovery pose is planned, THEN it is the pose planned for a camera at the body's centre that stands
    where this camera stands, moved back by the lever arm; and sideways, where the box leaves room, the camera keeps
    its place (the vertical axis is the one the box fills, so the stand-off is set by it)."""
    pitched = _cameras()[2]
    cam = CameraModel(
        640, 480, 457.0, 457.0, 320.0, 240.0, R_body_cam=pitched.R_body_cam, t_body_cam_m=np.array([0.1, 0.08, 0.05])
    )
    centred = CameraModel(640, 480, 457.0, 457.0, 320.0, 240.0, R_body_cam=cam.R_body_cam)
    box = reach_box(np.array([1.5, 0.0, -1.6]), np.zeros(3), (0.2, 0.2, 0.2), 0.5)
    p_body = np.array([-1.0, 0.05, -1.5])
    lever = rot_z(0.0) @ cam.t_body_cam_m

    def plan(camera: CameraModel, p: np.ndarray):
        return plan_recovery(
            box, camera, 0.0, NO_FENCE, p, np.zeros(3), t_recovery_s=1.5, margin_px=10, fence_margin_m=0.0,
            v_max_m_s=3.0, a_max_m_s2=3.0,
        )  # fmt: skip

    mine, ref = plan(cam, p_body), plan(centred, p_body + lever)
    np.testing.assert_allclose(mine.pose_ned_m + lever, ref.pose_ned_m, atol=1e-9)
    R_nc = cam.R_ned_cam(Pose(p_body, rot_z(0.0)))
    x_now = (cam.camera_position_ned(Pose(p_body, rot_z(0.0))) @ R_nc)[0]
    x_plan = (cam.camera_position_ned(Pose(mine.pose_ned_m, rot_z(0.0))) @ R_nc)[0]
    assert x_plan == pytest.approx(x_now, abs=1e-9)
    assert mine.corners_in_view == 8
