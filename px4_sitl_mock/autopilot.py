"""PX4's commander and offboard rules as a pure state machine: time comes in, decisions come out.

No MAVLink, no sockets, no clock: `mavlink_mock.py` turns messages into these calls, `world.py` feeds the vehicle
state and applies the returned `Demand` to the dynamics. What is copied from PX4 (v1.14-v1.15 behaviour):

- arming only when landed and disarmed; disarming only when landed; auto-disarm COM_DISARM_LAND after landing and
  COM_DISARM_PRFLT after arming without taking off;
- takeoff (MAV_CMD_NAV_TAKEOFF) only when armed and landed: climb to MIS_TAKEOFF_ALT above home, then Hold;
- OFFBOARD is accepted only after a setpoint stream above 2 Hz for about a second (PX4's "proof of life"), else
  TEMPORARILY_REJECTED; in OFFBOARD, no valid setpoint for COM_OF_LOSS_T -> the failsafe action (Hold);
- a setpoint with NaN or infinity in a field its type mask uses is dropped (it neither moves the vehicle nor counts
  as a sign of life);
- leaving the geofence (horizontal box and maximum altitude; PX4 has no minimum altitude fence) -> Hold or Land;
- any client may change the mode (a ground station, or the pilot's RC switch): that ends OFFBOARD at once.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Autopilot",
    "AutopilotParams",
    "CommandResult",
    "Demand",
    "DemandKind",
    "FenceAction",
    "FlightMode",
    "LandedState",
    "Setpoint",
    "SetpointFrame",
    "VehicleState",
]

F64 = NDArray[np.float64]


class FlightMode(enum.Enum):
    """PX4 modes by their custom_mode (main_mode << 16 | sub_mode << 24)."""

    MANUAL = 65536
    ALTCTL = 131072
    POSCTL = 196608
    OFFBOARD = 393216
    STABILIZED = 458752
    TAKEOFF = 33816576
    HOLD = 50593792  # AUTO.LOITER
    RTL = 84148224
    LAND = 100925440

    @staticmethod
    def from_custom_mode(custom_mode: int) -> FlightMode | None:
        try:
            return FlightMode(int(custom_mode))
        except ValueError:
            return None


# main_mode, sub_mode of each mode (as DO_SET_MODE / SET_MODE carry them)
_MAIN_SUB = {m: ((m.value >> 16) & 0xFF, (m.value >> 24) & 0xFF) for m in FlightMode}


def mode_from_main_sub(main_mode: int, sub_mode: int) -> FlightMode | None:
    for m, (main, sub) in _MAIN_SUB.items():
        if main == main_mode and (sub == sub_mode or (main != 4 and sub_mode == 0)):
            return m
    return None


class LandedState(enum.Enum):
    """MAV_LANDED_STATE."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class CommandResult(enum.Enum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class FenceAction(enum.Enum):
    HOLD = "hold"
    LAND = "land"


class SetpointFrame(enum.Enum):
    LOCAL_NED = 1  # MAV_FRAME_LOCAL_NED
    BODY_NED = 8  # MAV_FRAME_BODY_NED: x along the vehicle's heading, z down (PX4 rotates by yaw only)


@dataclass(frozen=True)
class Setpoint:
    """A decoded SET_POSITION_TARGET_LOCAL_NED: None = the type mask ignores that field."""

    frame: SetpointFrame
    p_m: tuple[float, float, float] | None
    v_m_s: tuple[float, float, float] | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None

    def is_valid(self) -> bool:
        used = [*(self.p_m or ()), *(self.v_m_s or ())]
        if self.yaw_rad is not None:
            used.append(self.yaw_rad)
        if self.yaw_rate_rad_s is not None:
            used.append(self.yaw_rate_rad_s)
        return (self.p_m is not None or self.v_m_s is not None) and all(math.isfinite(x) for x in used)


@dataclass(frozen=True)
class AutopilotParams:
    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    proof_of_life_s: float = 1.0  # setpoints must have streamed this long ...
    proof_min_rate_hz: float = 2.0  # ... with no gap longer than 1 / this
    land_speed_m_s: float = 0.7  # MPC_LAND_SPEED
    disarm_land_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    takeoff_reached_m: float = 0.15  # takeoff done when this close to the takeoff altitude
    landed_alt_m: float = 0.05  # below this altitude above home the vehicle is on the ground
    # geofence: north/east box and maximum altitude above home; None = no fence
    fence_ne_m: tuple[float, float, float, float] | None = (-2.8, 2.8, -2.7, 2.7)
    fence_alt_max_m: float | None = 3.0
    fence_action: FenceAction = FenceAction.HOLD

    def __post_init__(self) -> None:
        for name in ("takeoff_alt_m", "offboard_loss_s", "proof_of_life_s", "proof_min_rate_hz", "land_speed_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"autopilot {name} must be > 0, got {v}")
        if self.fence_ne_m is not None:
            n0, n1, e0, e1 = self.fence_ne_m
            if not (n0 < n1 and e0 < e1):
                raise ValueError(f"geofence box must have min < max, got {self.fence_ne_m}")


@dataclass(frozen=True)
class VehicleState:
    """What the estimator knows: position and velocity NED relative to home, heading."""

    p_ned_m: F64
    v_ned_m_s: F64
    yaw_rad: float


class DemandKind(enum.Enum):
    IDLE = "idle"  # disarmed: motors off
    POSITION = "position"  # fly to / hold a position
    VELOCITY = "velocity"


@dataclass(frozen=True)
class Demand:
    """What the position controller is asked to do now (NED, world frame)."""

    kind: DemandKind
    vec: F64
    yaw_rad: float | None = None  # None: keep the heading
    yaw_rate_rad_s: float | None = None


class Autopilot:
    """PX4's rules. Call the command methods as commands arrive, `setpoint` per offboard setpoint and `step` at the
    simulation rate; read `armed`, `mode`, `landed_state` and drain `statustexts` for the telemetry."""

    def __init__(self, params: AutopilotParams, t0_s: float = 0.0) -> None:
        self.params = params
        self.armed = False
        self.mode = FlightMode.HOLD  # PX4 boots multicopters into Hold (AUTO.LOITER) without RC
        self.landed_state = LandedState.ON_GROUND
        self.statustexts: deque[tuple[int, str]] = deque(maxlen=64)  # (MAV_SEVERITY, text)
        self._t_last = t0_s
        self._t_armed = t0_s
        self._t_landed: float | None = t0_s
        self._sp: Setpoint | None = None
        self._t_sp_last = -math.inf
        self._t_stream_start = -math.inf
        self._hold_p: F64 | None = None
        self._hold_yaw: float | None = None
        self._takeoff_p: F64 | None = None
        self._state = VehicleState(np.zeros(3), np.zeros(3), 0.0)
        self.fence_breached = False

    # --- helpers -----------------------------------------------------------------------------------------------
    def _text(self, severity: int, text: str) -> None:
        self.statustexts.append((severity, text))

    def _in_air(self) -> bool:
        return self.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)

    def _enter(self, mode: FlightMode) -> None:
        if mode is self.mode:
            return
        self.mode = mode
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.ALTCTL, FlightMode.MANUAL, FlightMode.STABILIZED):
            # hold where the vehicle is (a pilot with centred sticks does the same)
            self._hold_p = self._state.p_ned_m.copy()
            self._hold_yaw = self._state.yaw_rad

    def stream_ok(self, t_s: float) -> bool:
        """PX4's proof of life: setpoints arrived above the minimum rate for long enough, and are still arriving."""
        gap = 1.0 / self.params.proof_min_rate_hz
        streamed_s = self._t_sp_last - self._t_stream_start
        return t_s - self._t_sp_last <= gap and streamed_s >= 0.9 * self.params.proof_of_life_s

    # --- commands ----------------------------------------------------------------------------------------------
    def arm(self, t_s: float, arm: bool, force: bool = False) -> CommandResult:
        if arm:
            if self.armed:
                return CommandResult.ACCEPTED
            if self._in_air() and not force:
                self._text(4, "Arming denied: vehicle not landed")
                return CommandResult.DENIED
            self.armed = True
            self._t_armed = t_s
            self._text(6, "Armed by external command")
            return CommandResult.ACCEPTED
        if not self.armed:
            return CommandResult.ACCEPTED
        if self._in_air() and not force:
            self._text(4, "Disarming denied: not landed")
            return CommandResult.DENIED
        self._disarm("external command")
        return CommandResult.ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._text(6, f"Disarmed by {why}")
        if self.mode in (FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.OFFBOARD):
            self._enter(FlightMode.HOLD)

    def takeoff(self, t_s: float, alt_m: float | None = None) -> CommandResult:
        if not self.armed:
            self._text(4, "Takeoff denied: disarmed")
            return CommandResult.DENIED
        if self._in_air():
            self._text(4, "Takeoff denied: already in air")
            return CommandResult.DENIED
        alt = self.params.takeoff_alt_m if alt_m is None or not math.isfinite(alt_m) else alt_m
        if self.params.fence_alt_max_m is not None and alt > self.params.fence_alt_max_m:
            self._text(4, "Takeoff denied: altitude above geofence")
            return CommandResult.DENIED
        p = self._state.p_ned_m.copy()
        p[2] = -alt
        self._takeoff_p = p
        self.mode = FlightMode.TAKEOFF
        self.landed_state = LandedState.TAKEOFF
        self._t_landed = None
        self._text(6, "Takeoff detected")
        return CommandResult.ACCEPTED

    def land(self, t_s: float) -> CommandResult:
        if not self.armed:
            return CommandResult.DENIED
        self._enter(FlightMode.LAND)
        if self._in_air():
            self.landed_state = LandedState.LANDING
        return CommandResult.ACCEPTED

    def set_mode(self, t_s: float, mode: FlightMode | None) -> CommandResult:
        """A mode change from any client (or the pilot's switch)."""
        if mode is None:
            return CommandResult.UNSUPPORTED
        if mode is self.mode:
            return CommandResult.ACCEPTED
        if mode is FlightMode.OFFBOARD:
            if not self.stream_ok(t_s):
                self._text(4, "Switching to Offboard is currently not available")
                return CommandResult.TEMPORARILY_REJECTED
            if self.fence_breached:
                self._text(4, "Offboard denied: outside geofence")
                return CommandResult.DENIED
        elif mode is FlightMode.TAKEOFF:
            return self.takeoff(t_s)
        elif mode is FlightMode.LAND:
            return self.land(t_s)
        elif mode is FlightMode.RTL:
            return CommandResult.DENIED  # not emulated: no return point logic
        if self.mode is FlightMode.OFFBOARD:
            self._text(6, f"Offboard ended: switched to {mode.name}")
        self._enter(mode)
        return CommandResult.ACCEPTED

    def setpoint(self, t_s: float, sp: Setpoint) -> bool:
        """An offboard setpoint. Returns False (and ignores it) if a used field is NaN or infinite."""
        if not sp.is_valid():
            return False
        if t_s - self._t_sp_last > 1.0 / self.params.proof_min_rate_hz:
            self._t_stream_start = t_s
        self._t_sp_last = t_s
        if sp.frame is SetpointFrame.BODY_NED and sp.p_m is not None:
            # a body-frame position is an offset from where the vehicle is when it arrives
            st = self._state
            cy, sy = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
            x, y, z = sp.p_m
            n, e, d = (float(c) for c in st.p_ned_m)
            p = (n + cy * x - sy * y, e + sy * x + cy * y, d + z)
            sp = Setpoint(SetpointFrame.LOCAL_NED, p, None, sp.yaw_rad, sp.yaw_rate_rad_s)
        self._sp = sp
        return True

    # --- time --------------------------------------------------------------------------------------------------
    def step(self, t_s: float, state: VehicleState) -> Demand:
        """Advance the rules to t_s with the vehicle's current state; returns what the controller must do."""
        pr = self.params
        self._state = state
        self._t_last = t_s
        p = state.p_ned_m
        alt = -float(p[2])
        if self._hold_p is None:
            self._hold_p = p.copy()
            self._hold_yaw = state.yaw_rad

        # landed detection
        if self.landed_state is LandedState.TAKEOFF:
            if self._takeoff_p is not None and alt >= -self._takeoff_p[2] - pr.takeoff_reached_m:
                self.landed_state = LandedState.IN_AIR
        elif self.landed_state is LandedState.ON_GROUND:
            if self.armed and alt > pr.landed_alt_m + 0.05:
                self.landed_state = LandedState.IN_AIR
                self._t_landed = None
        elif alt <= pr.landed_alt_m and abs(float(state.v_ned_m_s[2])) < 0.1:
            self.landed_state = LandedState.ON_GROUND
            self._t_landed = t_s
            self._text(6, "Landing detected")
            self._hold_p = p.copy()

        if self.armed and self.landed_state is LandedState.ON_GROUND:
            t_ref = self._t_landed if self._t_landed is not None else t_s
            if self._t_armed >= t_ref:  # armed after (or as) it last landed: preflight rule
                if t_s - self._t_armed > pr.disarm_preflight_s:
                    self._disarm("auto preflight disarming")
            elif t_s - t_ref > pr.disarm_land_s:
                self._disarm("landing")

        # failsafes
        if self.mode is FlightMode.OFFBOARD and t_s - self._t_sp_last > pr.offboard_loss_s:
            self._text(3, "Failsafe activated: offboard signal lost, switching to Hold")
            self._enter(FlightMode.HOLD)
        breached = self._in_air() and not self._inside_fence(p)
        if breached and not self.fence_breached and self.mode is not FlightMode.LAND:
            self._text(3, f"Geofence breached, switching to {pr.fence_action.name.title()}")
            if pr.fence_action is FenceAction.LAND:
                self.land(t_s)
            else:
                self._enter(FlightMode.HOLD)
        self.fence_breached = breached

        if self.mode is FlightMode.TAKEOFF and self.landed_state is LandedState.IN_AIR:
            self._text(6, "Takeoff complete, holding")
            self._enter(FlightMode.HOLD)
            if self._takeoff_p is not None:
                self._hold_p = self._takeoff_p.copy()  # hold at the takeoff altitude, not where the climb ended

        return self._demand(state)

    def _inside_fence(self, p: F64) -> bool:
        pr = self.params
        if pr.fence_ne_m is not None:
            n0, n1, e0, e1 = pr.fence_ne_m
            if not (n0 <= p[0] <= n1 and e0 <= p[1] <= e1):
                return False
        return pr.fence_alt_max_m is None or -float(p[2]) <= pr.fence_alt_max_m

    def _demand(self, state: VehicleState) -> Demand:
        if not self.armed:
            return Demand(DemandKind.IDLE, np.zeros(3))
        if self.landed_state is LandedState.ON_GROUND and self.mode is not FlightMode.OFFBOARD:
            return Demand(DemandKind.IDLE, np.zeros(3))  # armed on the ground: spinning, not climbing
        if self.mode is FlightMode.TAKEOFF and self._takeoff_p is not None:
            return Demand(DemandKind.POSITION, self._takeoff_p.copy())
        if self.mode is FlightMode.LAND:
            return Demand(DemandKind.VELOCITY, np.array([0.0, 0.0, self.params.land_speed_m_s]))
        if self.mode is FlightMode.OFFBOARD and self._sp is not None:
            return self._offboard_demand(self._sp, state)
        assert self._hold_p is not None
        return Demand(DemandKind.POSITION, self._hold_p.copy(), self._hold_yaw)

    @staticmethod
    def _offboard_demand(sp: Setpoint, state: VehicleState) -> Demand:
        cy, sy = math.cos(state.yaw_rad), math.sin(state.yaw_rad)

        def to_ned(v: tuple[float, float, float]) -> F64:
            x, y, z = v
            return np.array([cy * x - sy * y, sy * x + cy * y, z])

        if sp.v_m_s is not None:
            v = np.array(sp.v_m_s, dtype=float) if sp.frame is SetpointFrame.LOCAL_NED else to_ned(sp.v_m_s)
            return Demand(DemandKind.VELOCITY, v, sp.yaw_rad, sp.yaw_rate_rad_s)
        assert sp.p_m is not None
        p = np.array(sp.p_m, dtype=float)
        return Demand(DemandKind.POSITION, p, sp.yaw_rad, sp.yaw_rate_rad_s)
