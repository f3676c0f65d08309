"""The target's reachable set, the recovery pose that brings all of it into view, and the recoverability check.

Reach box: for a double integrator with |a_i| <= a_max_i per axis, the positions reachable at time t from (p0, v0)
form the interval p0 + v0 t +- a_max t^2 / 2 on each axis (every value in between is reached by some admissible
input). Over the whole horizon [0, T] the lower bound p0 + v0 t - a t^2/2 is concave in t and the upper bound convex,
so their extremes sit at t = 0 or t = T: the union over [0, T] is the hull of p0 and the box at T. Uncertainty in
(p0, v0) widens the box by n_sigma standard deviations (p0 +- k s_p, v0 +- k s_v).

Recovery pose: with the camera level at hover and yaw held, a box corner x_k is inside the image iff its camera-frame
coordinates q = R^T (x_k - c) satisfy x_min <= q_x / q_z <= x_max, y_min <= q_y / q_z <= y_max and q_z >= z_min.
In the camera-aligned coordinates u = R^T c of the camera centre these are linear, so the nearest standoff (the
largest u_z) has a closed form over pairs of corners; the remaining lateral freedom is spent on moving as little as
possible. The pose is then clamped into the geofence, and a clamped pose reports how far it falls short.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import CameraModel, Pose, rot_z
from .params import Geofence

__all__ = ["ReachBox", "RecoveryPlan", "min_time_to_reach_s", "plan_recovery", "reach_box"]

F64 = NDArray[np.float64]

Z_MIN_M = 0.3  # the nearest a box corner may be in front of the camera


@dataclass(frozen=True)
class ReachBox:
    lo_ned_m: F64
    hi_ned_m: F64
    horizon_s: float

    def clipped(self, lo_ned_m: F64, hi_ned_m: F64) -> ReachBox:
        """The part of the box inside [lo, hi] (a box that misses it entirely collapses onto its nearest face)."""
        lo = np.clip(self.lo_ned_m, lo_ned_m, hi_ned_m)
        hi = np.clip(self.hi_ned_m, lo_ned_m, hi_ned_m)
        return ReachBox(lo, np.maximum(lo, hi), self.horizon_s)

    def corners(self) -> F64:
        lo, hi = self.lo_ned_m, self.hi_ned_m
        return np.array(
            [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        )

    def contains(self, p_ned_m: F64, tol_m: float = 1e-9) -> bool:
        p = np.asarray(p_ned_m, dtype=float)
        return bool(np.all(p >= self.lo_ned_m - tol_m) and np.all(p <= self.hi_ned_m + tol_m))

    @property
    def centre_ned_m(self) -> F64:
        return 0.5 * (self.lo_ned_m + self.hi_ned_m)

    @property
    def size_m(self) -> F64:
        return self.hi_ned_m - self.lo_ned_m


def reach_box(
    p0_ned_m: F64,
    v0_ned_m_s: F64,
    a_max_m_s2: F64 | tuple[float, float, float],
    horizon_s: float,
    *,
    sigma_p_m: F64 | None = None,
    sigma_v_m_s: F64 | None = None,
    n_sigma: float = 0.0,
) -> ReachBox:
    """Positions the target can occupy over [0, horizon_s] (see the module docstring)."""
    if not (math.isfinite(horizon_s) and horizon_s >= 0):
        raise ValueError(f"reach horizon must be >= 0 s, got {horizon_s}")
    p0 = np.asarray(p0_ned_m, dtype=float)
    v0 = np.asarray(v0_ned_m_s, dtype=float)
    a = np.asarray(a_max_m_s2, dtype=float)
    sp = np.zeros(3) if sigma_p_m is None else n_sigma * np.asarray(sigma_p_m, dtype=float)
    sv = np.zeros(3) if sigma_v_m_s is None else n_sigma * np.asarray(sigma_v_m_s, dtype=float)
    T = horizon_s
    spread = 0.5 * a * T * T
    lo = np.minimum(p0 - sp, p0 - sp + (v0 - sv) * T - spread)
    hi = np.maximum(p0 + sp, p0 + sp + (v0 + sv) * T + spread)
    return ReachBox(lo, hi, T)


def min_time_to_reach_s(d_m: float, v0_m_s: float, v_max_m_s: float, a_max_m_s2: float) -> float:
    """Shortest time to cover d_m along one axis, starting at v0, ending at rest, |v| <= v_max, |a| <= a_max."""
    if d_m < 0:
        d_m, v0_m_s = -d_m, -v0_m_s
    v0 = max(-v_max_m_s, min(v_max_m_s, v0_m_s))
    a = a_max_m_s2
    # stopping from v0 > 0 already covers v0^2 / 2a; overshoot means stop, come back from rest
    if v0 > 0 and v0 * v0 / (2 * a) > d_m:
        t_stop = v0 / a
        back = v0 * v0 / (2 * a) - d_m
        return t_stop + min_time_to_reach_s(back, 0.0, v_max_m_s, a)
    # accelerate to v_peak, then brake to rest: d = (v_peak^2 - v0^2)/2a + v_peak^2/2a
    v_peak = math.sqrt(max(0.0, a * d_m + 0.5 * v0 * v0))
    if v_peak <= v_max_m_s:
        return (v_peak - v0) / a + v_peak / a
    d_ramps = (v_max_m_s**2 - v0 * v0) / (2 * a) + v_max_m_s**2 / (2 * a)
    return (v_max_m_s - v0) / a + v_max_m_s / a + (d_m - d_ramps) / v_max_m_s


@dataclass(frozen=True)
class RecoveryPlan:
    pose_ned_m: F64  # where to fly (clamped into the geofence)
    unclamped_pose_ned_m: F64  # where the whole box would be in view
    box: ReachBox
    clamped: bool
    shortfall_m: float  # distance between the pose that sees the whole box and the one flown to
    corners_in_view: int  # of the box's 8 corners, seen from pose_ned_m
    time_to_reach_s: float  # Definition 1 (2): the pursuer's shortest time to get there
    recoverable: bool  # reachable within t_R and the whole box in view


def _hover_frame(camera: CameraModel, yaw_rad: float) -> tuple[F64, F64]:
    """R_ned_cam and R_ned_body at hover (level) with the given yaw."""
    R_nb = rot_z(yaw_rad)
    return R_nb @ camera.R_body_cam, R_nb


def plan_recovery(
    box: ReachBox,
    camera: CameraModel,
    yaw_rad: float,
    geofence: Geofence,
    p_pursuer_ned_m: F64,
    v_pursuer_ned_m_s: F64,
    *,
    t_recovery_s: float,
    margin_px: float,
    fence_margin_m: float,
    v_max_m_s: float,
    a_max_m_s2: float,
) -> RecoveryPlan:
    R_nc, R_nb = _hover_frame(camera, yaw_rad)
    x0, x1, y0, y1 = camera.normalized_bounds(margin_px)
    q = box.corners() @ R_nc  # corners in camera-aligned coordinates (rows)
    p_now = np.asarray(p_pursuer_ned_m, dtype=float)
    u_now = (p_now + R_nb @ camera.t_body_cam_m) @ R_nc

    # largest u_z with a feasible u_x (resp. u_y): for all pairs j, k:
    #   u_z (hi - lo) <= q_k,a - q_j,a - lo q_k,z + hi q_j,z
    def uz_bound(axis: int, lo: float, hi: float) -> float:
        a, z = q[:, axis], q[:, 2]
        pair = a[None, :] - a[:, None] - lo * z[None, :] + hi * z[:, None]
        return float(pair.min() / (hi - lo))

    uz = min(uz_bound(0, x0, x1), uz_bound(1, y0, y1), float(q[:, 2].min()) - Z_MIN_M)
    d = q[:, 2] - uz

    def lateral(axis: int, lo: float, hi: float) -> float:
        a = q[:, axis]
        lo_u = float(np.max(a - hi * d))
        hi_u = float(np.min(a - lo * d))
        return min(max(u_now[axis], lo_u), hi_u) if lo_u <= hi_u else 0.5 * (lo_u + hi_u)

    u = np.array([lateral(0, x0, x1), lateral(1, y0, y1), uz])
    p_want = R_nc @ u - R_nb @ camera.t_body_cam_m

    lo_f = np.array(geofence.lo_ned_m) + fence_margin_m
    hi_f = np.array(geofence.hi_ned_m) - fence_margin_m
    p_fly = np.clip(p_want, lo_f, hi_f)
    shortfall = float(np.linalg.norm(p_want - p_fly))

    pose = Pose(p_fly, R_nb)
    uv, front = camera.project_ned(box.corners(), pose)
    seen = int(np.count_nonzero(front & camera.in_image(uv)))

    dp = p_fly - p_now
    v0 = np.asarray(v_pursuer_ned_m_s, dtype=float)
    t_reach = max(min_time_to_reach_s(float(dp[i]), float(v0[i]), v_max_m_s, a_max_m_s2) for i in range(3))
    return RecoveryPlan(
        pose_ned_m=p_fly,
        unclamped_pose_ned_m=p_want,
        box=box,
        clamped=shortfall > 1e-9,
        shortfall_m=shortfall,
        corners_in_view=seen,
        time_to_reach_s=t_reach,
        recoverable=bool(t_reach <= t_recovery_s and seen == 8),
    )
