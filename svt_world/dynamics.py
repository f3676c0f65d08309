"""The pursuer's simulated dynamics: a double integrator behind a velocity loop, as a multicopter looks from offboard.

What a PX4 multicopter does with a velocity setpoint, reduced to what matters for visual tracking:
- the setpoint reaches the controller after a transport delay (MAVLink + the offboard module: ~20 ms);
- PX4's velocity loop turns the error into an acceleration demand; the vehicle follows with a first-order lag whose
  time constant is a few tenths of a second (a tuned 250-450 mm quad: velocity step rise time 0.5-0.8 s, i.e.
  tau ~ 0.25-0.35 s; we default to 0.3 s);
- the demand is limited by what the tilt and thrust limits allow in offboard velocity control (the lockstep
  simulator sets these from companion/core/envelope.py; PX4's MPC_ACC_* shape only its own flight tasks);
- the attitude loop realises the acceleration with its own short lag (~60 ms), and the body tilts with it: the
  camera, fixed to the body, pitches down when the vehicle accelerates forward.

Pure and deterministic given its inputs; time is passed in.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import Pose, rot_ned_from_body, wrap_angle
from companion.core.types import PursuerState

__all__ = ["GRAVITY_M_S2", "PursuerParams", "PursuerSim", "SetpointKind"]

F64 = NDArray[np.float64]
GRAVITY_M_S2 = 9.80665


class SetpointKind(enum.Enum):
    """What a queued setpoint asks of the simulated vehicle."""

    VELOCITY = "v"  # a velocity for the velocity loop to chase
    POSITION = "p"  # a position for the position loop to hold or go to


@dataclass(frozen=True)
class PursuerParams:
    tau_v_s: float = 0.3  # velocity response time constant
    tau_att_s: float = 0.06  # acceleration (attitude) response time constant
    cmd_delay_s: float = 0.02  # setpoint transport delay
    a_max_h_m_s2: float = 5.0  # horizontal acceleration limit (the lockstep simulator: the envelope's)
    a_max_up_m_s2: float = 4.0
    a_max_down_m_s2: float = 3.0
    # PX4 constrains the velocity setpoint (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP / _DN; companion/core/envelope.py)
    v_max_h_m_s: float = 12.0
    v_max_up_m_s: float = 3.0
    v_max_down_m_s: float = 1.5
    # PX4's heading loop (v1.15 mc_att_control/AttitudeControl/AttitudeControl.cpp, AttitudeControl::update): a yaw
    # rate of MC_YAW_P times the heading error plus the setpoint's yaw-rate feed-forward, capped at MC_YAWRATE_MAX
    # (mc_att_control_params.c: 2.8 1/s and 200 deg/s). Offboard setpoints reach it unsmoothed: no flight task runs
    # in offboard since PX4 PR 16739 (v1.12).
    yaw_p_1_s: float = 2.8
    yaw_rate_max_rad_s: float = math.radians(200.0)
    pos_gain_1_s: float = 1.0  # position hold / goto loop (PX4 MPC_XY_P ~ 0.95)
    pos_v_max_m_s: float = 1.0  # speed of position-controlled moves (hold, takeoff climb)
    max_step_s: float = 0.005  # integration sub-step

    def __post_init__(self) -> None:
        names = ("tau_v_s", "tau_att_s", "a_max_h_m_s2", "a_max_up_m_s2", "a_max_down_m_s2", "max_step_s")
        for name in (*names, "yaw_p_1_s", "yaw_rate_max_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"pursuer {name} must be > 0, got {v}")
        if not (math.isfinite(self.cmd_delay_s) and self.cmd_delay_s >= 0):
            raise ValueError(f"pursuer cmd_delay_s must be >= 0, got {self.cmd_delay_s}")


class PursuerSim:
    """`command_velocity` / `command_position` set what the velocity loop chases; `advance(t)` integrates to t."""

    def __init__(
        self,
        params: PursuerParams,
        p0_ned_m: F64,
        yaw_rad: float = 0.0,
        t0_s: float = 0.0,
        *,
        floor_down_m: float | None = None,
    ) -> None:
        self.params = params
        # the floor's NED down coordinate (None: no floor, as in the lockstep simulator's open room)
        self.floor_down_m = floor_down_m
        self.t_s = t0_s
        self.p = np.asarray(p0_ned_m, dtype=float).copy()
        self.v = np.zeros(3)
        self.a = np.zeros(3)
        self.yaw = float(yaw_rad)
        self._yaw_target = float(yaw_rad)
        self._yaw_rate_ff = 0.0  # the setpoint's yaw-rate feed-forward, rad/s
        # (t_effective, kind, vector as floats), in the order the setpoints take effect
        self._queue: deque[tuple[float, SetpointKind, tuple[float, float, float]]] = deque()
        self._active: tuple[SetpointKind, tuple[float, float, float]] = (SetpointKind.VELOCITY, (0.0, 0.0, 0.0))
        self._k_full = 1.0 - math.exp(-params.max_step_s / params.tau_att_s)  # attitude lag over a full sub-step

    # --- inputs ------------------------------------------------------------------------------------------------
    def command_velocity(
        self, t_s: float, v_ned_m_s: F64, yaw_rad: float | None = None, yaw_rate_ff_rad_s: float = 0.0
    ) -> None:
        x, y, z = np.asarray(v_ned_m_s, dtype=float).reshape(3).tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return  # PX4 ignores non-finite setpoints
        pr = self.params
        h = math.hypot(x, y)
        if h > pr.v_max_h_m_s:
            x, y = x * pr.v_max_h_m_s / h, y * pr.v_max_h_m_s / h
        z = min(max(z, -pr.v_max_up_m_s), pr.v_max_down_m_s)
        self._queue.append((t_s + self.params.cmd_delay_s, SetpointKind.VELOCITY, (x, y, z)))
        self._set_heading(yaw_rad, yaw_rate_ff_rad_s)

    def command_position(
        self, t_s: float, p_ned_m: F64, yaw_rad: float | None = None, yaw_rate_ff_rad_s: float = 0.0
    ) -> None:
        x, y, z = np.asarray(p_ned_m, dtype=float).reshape(3).tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return
        self._queue.append((t_s + self.params.cmd_delay_s, SetpointKind.POSITION, (x, y, z)))
        self._set_heading(yaw_rad, yaw_rate_ff_rad_s)

    def _set_heading(self, yaw_rad: float | None, yaw_rate_ff_rad_s: float) -> None:
        """The heading setpoint (kept when None or NaN) and its yaw-rate feed-forward (0 when not finite)."""
        if yaw_rad is not None and math.isfinite(yaw_rad):
            self._yaw_target = float(yaw_rad)
        self._yaw_rate_ff = float(yaw_rate_ff_rad_s) if math.isfinite(yaw_rate_ff_rad_s) else 0.0

    def freeze(self, t_s: float | None = None) -> None:
        """Zero velocity and acceleration now (landed / disarmed); with `t_s`, the clock moves on to it while the
        vehicle stays where it is."""
        self.v[:] = 0.0
        self.a[:] = 0.0
        self._queue.clear()
        self._active = (SetpointKind.VELOCITY, (0.0, 0.0, 0.0))
        if t_s is not None:
            self.skip_to(t_s)

    def skip_to(self, t_s: float) -> None:
        """Move the clock on to t_s with the state as it is (a world paused by a fault)."""
        self.t_s = max(self.t_s, t_s)

    # --- integration -------------------------------------------------------------------------------------------
    def advance(self, t_s: float, *, on_ground: bool = False) -> None:
        """Integrate to t_s. With a floor, the vehicle cannot go below it, and one that is `on_ground` (or was on the
        floor already) does not slide along it."""
        # Scalar arithmetic on purpose: this runs ~200 times per simulated second and numpy's per-call overhead
        # on 3-vectors would dominate the lockstep simulator's budget.
        pr = self.params
        if self.t_s >= t_s - 1e-12:
            return
        px, py, pz = self.p.tolist()
        px0, py0, pz0 = px, py, pz
        vx, vy, vz = self.v.tolist()
        ax, ay, az = self.a.tolist()
        yaw = self.yaw
        yaw_ff, yaw_rate_max = self._yaw_rate_ff, pr.yaw_rate_max_rad_s
        ah_max, up_max, down_max = pr.a_max_h_m_s2, pr.a_max_up_m_s2, pr.a_max_down_m_s2
        inv_tau = 1.0 / pr.tau_v_s
        k_full = self._k_full
        t = self.t_s
        queue = self._queue
        max_step = pr.max_step_s
        kind, (cx, cy, cz) = self._active
        while t < t_s - 1e-12:
            dt = t_s - t
            if dt > max_step:
                dt = max_step
            if queue and queue[0][0] <= t + 1e-12:
                while queue and queue[0][0] <= t + 1e-12:
                    _, kind, vec = queue.popleft()
                    self._active = (kind, vec)
                cx, cy, cz = vec
            sx, sy, sz = cx, cy, cz
            if kind is SetpointKind.POSITION:
                g = pr.pos_gain_1_s
                sx, sy, sz = g * (sx - px), g * (sy - py), g * (sz - pz)
                n = math.sqrt(sx * sx + sy * sy + sz * sz)
                if n > pr.pos_v_max_m_s:
                    k = pr.pos_v_max_m_s / n
                    sx, sy, sz = sx * k, sy * k, sz * k
            dx, dy, dz = (sx - vx) * inv_tau, (sy - vy) * inv_tau, (sz - vz) * inv_tau
            h = math.hypot(dx, dy)
            if h > ah_max:
                dx, dy = dx * ah_max / h, dy * ah_max / h
            if dz < -up_max:
                dz = -up_max
            elif dz > down_max:
                dz = down_max
            # attitude loop lag: the realised acceleration follows the demand (exact first-order discretisation)
            k = k_full if dt == max_step else 1.0 - math.exp(-dt / pr.tau_att_s)
            ax, ay, az = ax + k * (dx - ax), ay + k * (dy - ay), az + k * (dz - az)
            hdt2 = 0.5 * dt * dt
            px, py, pz = px + vx * dt + ax * hdt2, py + vy * dt + ay * hdt2, pz + vz * dt + az * hdt2
            vx, vy, vz = vx + ax * dt, vy + ay * dt, vz + az * dt
            if yaw != self._yaw_target or yaw_ff:
                dyaw = wrap_angle(self._yaw_target - yaw)
                rate = yaw_ff + pr.yaw_p_1_s * dyaw
                yaw += max(-yaw_rate_max, min(yaw_rate_max, rate)) * dt
            t += dt
        floor = self.floor_down_m
        if floor is not None and pz > floor:
            pz, vz, az = floor, min(vz, 0.0), min(az, 0.0)
            if on_ground or pz0 >= floor:  # friction: a vehicle on the floor does not slide
                px, py, vx, vy, ax, ay = px0, py0, 0.0, 0.0, 0.0, 0.0
        self.p = np.array([px, py, pz])
        self.v = np.array([vx, vy, vz])
        self.a = np.array([ax, ay, az])
        self.yaw = yaw
        self.t_s = t

    # --- outputs -----------------------------------------------------------------------------------------------
    def attitude(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) that realise the current acceleration: thrust along -body z balances a - g."""
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        ax, ay, az = self.a.tolist()
        a_fwd = ax * cy + ay * sy
        a_right = -ax * sy + ay * cy
        up = GRAVITY_M_S2 - az
        pitch = -math.atan2(a_fwd, up)
        roll = math.atan2(a_right, math.hypot(a_fwd, up))
        return roll, pitch, self.yaw

    def pose(self) -> Pose:
        r, p, y = self.attitude()
        return Pose(self.p.copy(), rot_ned_from_body(r, p, y))

    def state(self) -> PursuerState:
        r, p, y = self.attitude()
        return PursuerState(self.t_s, self.p.copy(), self.v.copy(), r, p, y)
