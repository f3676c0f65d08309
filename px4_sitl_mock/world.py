"""The mock's real-time world: the PX4 rules, the pursuer's dynamics, the target's trajectory and the camera.

Thread-safe: the MAVLink loop steps it and feeds it commands, the camera server thread takes snapshots. World time
runs `speed` times faster than CLOCK_MONOTONIC from the mock's start; the camera's capture stamps stay in
CLOCK_MONOTONIC seconds so the companion can compare them with its own clock.

Frames: local NED is the room's frame (design.md: north [-2.8, 2.8], east [-2.7, 2.7], altitude [0, 3]), as an
indoor PX4 with motion capture reports it. Home is where the pursuer starts: on the floor at target(0) - (offset,
0, 0), camera looking north (yaw 0).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import CameraModel, Pose, default_camera
from companion.core.params import MarkerParams
from companion.core.types import PursuerState
from px4_sitl_mock.autopilot import (
    Autopilot,
    AutopilotParams,
    BatteryWarning,
    CommandResult,
    DemandKind,
    FlightMode,
    LandedState,
    Setpoint,
    VehicleState,
    with_param,
)
from svt_world.dynamics import GRAVITY_M_S2, PursuerParams, PursuerSim
from svt_world.scenarios import TargetTrajectory

__all__ = ["FrameRenderer", "PlaceholderCamera", "World", "WorldParams", "WorldSnapshot", "make_renderer"]

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


class FrameRenderer(Protocol):
    """What the camera server needs: one gray frame for the pursuer's pose and the target's position."""

    def render(self, pose: Pose, p_target_ned_m: F64) -> U8: ...


class PlaceholderCamera:
    """A flat gray frame: enough to exercise the transport when rendering is not wanted (--camera-render flat)."""

    def __init__(self, camera: CameraModel, level: int = 128) -> None:
        self._img = np.full((camera.height_px, camera.width_px), level, dtype=np.uint8)

    def render(self, pose: Pose, p_target_ned_m: F64) -> U8:
        return self._img


class _Rendered:
    """svt_world.camera.RenderedCamera behind the FrameRenderer shape."""

    def __init__(self, camera: CameraModel, rng: np.random.Generator, fps: float) -> None:
        from svt_world.camera import CameraSimParams, RenderedCamera

        self._cam = RenderedCamera(camera, MarkerParams(), CameraSimParams(fps=fps), rng)

    def render(self, pose: Pose, p_target_ned_m: F64) -> U8:
        return self._cam.render(pose, p_target_ned_m)


def make_renderer(kind: str, camera: CameraModel, rng: np.random.Generator, fps: float) -> FrameRenderer:
    if kind == "flat":
        return PlaceholderCamera(camera)
    if kind == "rendered":
        return _Rendered(camera, rng, fps)
    raise ValueError(f"unknown camera renderer {kind!r} (rendered or flat)")


@dataclass(frozen=True)
class WorldParams:
    offset_m: float = 1.0  # the pursuer starts this far south of the target's start
    speed: float = 1.0  # world seconds per monotonic second
    # When the target starts its trajectory: "offboard" (it hovers at its start point until the pursuer first
    # enters OFFBOARD, as a target pilot waits for the pursuer to be ready), or "now" (at the mock's start).
    target_start: str = "offboard"
    pursuer: PursuerParams = field(default_factory=PursuerParams)
    autopilot: AutopilotParams = field(default_factory=AutopilotParams)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.offset_m) and self.offset_m > 0):
            raise ValueError(f"offset must be > 0 m, got {self.offset_m}")
        if not (math.isfinite(self.speed) and 0 < self.speed <= 20):
            raise ValueError(f"speed factor must be within (0, 20], got {self.speed}")
        if self.target_start not in ("offboard", "now"):
            raise ValueError(f"target start must be 'offboard' or 'now', got {self.target_start!r}")


@dataclass(frozen=True)
class WorldSnapshot:
    t_world_s: float
    t_mono_s: float
    pursuer: PursuerState
    pose: Pose
    p_target_ned_m: F64
    armed: bool
    mode: FlightMode
    landed: LandedState
    frozen: bool
    battery: float = 1.0  # state of charge
    battery_warning: BatteryWarning = BatteryWarning.NONE

    def to_json(self) -> dict[str, object]:
        s = self.pursuer
        return {
            "t_world_s": round(self.t_world_s, 4),
            "t_mono_s": round(self.t_mono_s, 4),
            "p_ned_m": [round(float(v), 4) for v in s.p_ned_m],
            "v_ned_m_s": [round(float(v), 4) for v in s.v_ned_m_s],
            "yaw_deg": round(math.degrees(s.yaw_rad), 3),
            "p_target_ned_m": [round(float(v), 4) for v in self.p_target_ned_m],
            "armed": self.armed,
            "mode": self.mode.name,
            "landed": self.landed.name,
            "frozen": self.frozen,
            "battery": round(self.battery, 5),
            "battery_warning": self.battery_warning.name,
        }


def _envelope(pursuer: PursuerParams, ap: AutopilotParams) -> PursuerParams:
    """The dynamics inside PX4's envelope: MPC_TILTMAX_AIR bounds the horizontal acceleration to g tan(tilt)
    (PositionControl.cpp limits the thrust vector's tilt), and position moves (hold, takeoff) fly no faster than
    MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / _DN; the heading turns as MC_YAW_P and MC_YAWRATE_MAX say."""
    a_tilt = GRAVITY_M_S2 * math.tan(math.radians(ap.tilt_max_air_deg))
    v_pos = min(pursuer.pos_v_max_m_s, ap.xy_vel_max_m_s, ap.z_vel_max_up_m_s, ap.z_vel_max_dn_m_s)
    return replace(
        pursuer,
        a_max_h_m_s2=min(pursuer.a_max_h_m_s2, a_tilt),
        pos_v_max_m_s=v_pos,
        yaw_p_1_s=ap.yaw_p_1_s,
        yaw_rate_max_rad_s=math.radians(ap.yaw_rate_max_deg_s),
    )


class World:
    def __init__(self, params: WorldParams, target: TargetTrajectory, t0_mono_s: float) -> None:
        self.params = params
        self.target = target
        self.t0_mono_s = t0_mono_s
        self.camera_model = default_camera()
        p0 = np.asarray(target.position(0.0), dtype=float) - np.array([params.offset_m, 0.0, 0.0])
        p0[2] = 0.0  # on the floor below
        self.home_ned_m = p0.copy()
        self.sim = PursuerSim(_envelope(params.pursuer, params.autopilot), p0, 0.0, 0.0, floor_down_m=0.0)
        self.ap = Autopilot(params.autopilot, 0.0)
        self._lock = threading.Lock()
        self._t = 0.0
        self._yaw_ref = 0.0
        self._yaw_rate_mode = False
        self.frozen = False
        self.t_target_start_s: float | None = 0.0 if params.target_start == "now" else None
        self.ap.step(0.0, self._vehicle_state())

    # --- time --------------------------------------------------------------------------------------------------
    def world_time(self, t_mono_s: float) -> float:
        return (t_mono_s - self.t0_mono_s) * self.params.speed

    def target_position(self, t_world_s: float) -> F64:
        """The target where it is at world time t: at its start point until its trajectory has started."""
        t0 = self.t_target_start_s
        return np.asarray(self.target.position(0.0 if t0 is None else max(0.0, t_world_s - t0)), dtype=float)

    def start_target(self, t_mono_s: float) -> None:
        with self._lock:
            if self.t_target_start_s is None:
                self.t_target_start_s = self.world_time(t_mono_s)

    def _vehicle_state(self) -> VehicleState:
        return VehicleState(self.sim.p.copy(), self.sim.v.copy(), self.sim.yaw)

    def step(self, t_mono_s: float) -> None:
        t = self.world_time(t_mono_s)
        with self._lock:
            if t <= self._t:
                return
            dt = t - self._t
            self._t = t
            if self.frozen:
                self.sim.skip_to(t)  # the vehicle does not move; telemetry repeats the same state
                self.ap.step(t, self._vehicle_state())
                return
            demand = self.ap.step(t, self._vehicle_state())
            if self.t_target_start_s is None and self.ap.mode is FlightMode.OFFBOARD:
                self.t_target_start_s = t
            sim = self.sim
            if demand.kind is DemandKind.IDLE:
                if sim.floor_down_m is None or sim.p[2] >= sim.floor_down_m:
                    sim.freeze(t)
                    return
                # motors off in the air (a terminate or disarm failsafe): it drops, as fast as the dynamics let it
                # (MPC_ACC_DOWN_MAX, not free fall), straight down, until the floor stops it
                sim.command_velocity(sim.t_s, np.array([0.0, 0.0, 20.0]), sim.yaw)
                sim.advance(t)
                return
            yaw_ff = 0.0
            if demand.yaw_rate_rad_s is not None:
                if not self._yaw_rate_mode:
                    self._yaw_ref = sim.yaw
                self._yaw_rate_mode = True
                self._yaw_ref += demand.yaw_rate_rad_s * dt
                yaw_ff = demand.yaw_rate_rad_s  # PX4 feeds a yaw-rate setpoint forward
            else:
                self._yaw_rate_mode = False
                if demand.yaw_rad is not None:
                    self._yaw_ref = demand.yaw_rad
            if demand.kind is DemandKind.POSITION:
                sim.command_position(sim.t_s, demand.vec, self._yaw_ref, yaw_ff)
            else:
                sim.command_velocity(sim.t_s, demand.vec, self._yaw_ref, yaw_ff)
            sim.advance(t, on_ground=self.ap.landed_state is LandedState.ON_GROUND)

    # --- inputs (from the MAVLink loop) ------------------------------------------------------------------------
    def arm(self, t_mono_s: float, arm: bool, force: bool = False) -> CommandResult:
        with self._lock:
            return self.ap.arm(self.world_time(t_mono_s), arm, force)

    def takeoff(self, t_mono_s: float, alt_m: float | None) -> CommandResult:
        with self._lock:
            return self.ap.takeoff(self.world_time(t_mono_s), alt_m)

    def reposition(self, t_mono_s: float, p_ned_m: F64) -> CommandResult:
        with self._lock:
            return self.ap.reposition(self.world_time(t_mono_s), p_ned_m)

    def land(self, t_mono_s: float) -> CommandResult:
        with self._lock:
            return self.ap.land(self.world_time(t_mono_s))

    def set_mode(self, t_mono_s: float, mode: FlightMode | None) -> CommandResult:
        with self._lock:
            return self.ap.set_mode(self.world_time(t_mono_s), mode)

    def setpoint(self, t_mono_s: float, sp: Setpoint) -> bool:
        with self._lock:
            return self.ap.setpoint(self.world_time(t_mono_s), sp)

    def set_autopilot_param(self, name: str, value: float) -> None:
        """A PARAM_SET (PX4's name): raises ValueError (params unchanged) if unknown, read-only or invalid."""
        with self._lock:
            self.ap.params = with_param(self.ap.params, name, value)
            self.sim.params = _envelope(self.params.pursuer, self.ap.params)

    def autopilot_params(self) -> AutopilotParams:
        with self._lock:
            return self.ap.params

    def set_battery(self, fraction: float) -> None:
        with self._lock:
            self.ap.set_battery(fraction)

    def set_frozen(self, frozen: bool) -> None:
        with self._lock:
            self.frozen = frozen

    def drain_statustexts(self) -> list[tuple[int, str]]:
        with self._lock:
            out = list(self.ap.statustexts)
            self.ap.statustexts.clear()
            return out

    # --- outputs -----------------------------------------------------------------------------------------------
    def snapshot(self, t_mono_s: float) -> WorldSnapshot:
        with self._lock:
            t = self._t
            return WorldSnapshot(
                t,
                t_mono_s,
                self.sim.state(),
                self.sim.pose(),
                self.target_position(t),
                self.ap.armed,
                self.ap.mode,
                self.ap.landed_state,
                self.frozen,
                self.ap.battery,
                self.ap.battery_warning,
            )
