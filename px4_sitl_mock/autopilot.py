"""PX4's commander and offboard rules as a pure state machine: time comes in, decisions come out.

No MAVLink, no sockets, no clock: `mavlink_mock.py` turns messages into these calls, `world.py` feeds the vehicle
state and applies the returned `Demand` to the dynamics. Each rule names its PX4 source in docs/mock-autopilot.md;
in short:

- arming only when landed and disarmed; disarming only when landed; auto-disarm COM_DISARM_LAND after landing and
  COM_DISARM_PRFLT after arming without taking off (0 or less: never);
- takeoff (MAV_CMD_NAV_TAKEOFF) only when armed and landed: climb to MIS_TAKEOFF_ALT above home, then Hold; a
  requested altitude above the fence is flown until the fence stops it (navigator's takeoff does not check it);
- OFFBOARD is accepted when the last valid setpoint is younger than COM_OF_LOSS_T (offboardCheck.cpp), else
  TEMPORARILY_REJECTED; in OFFBOARD, no valid setpoint for COM_OF_LOSS_T -> COM_OBL_RC_ACT (without RC: NAV_RCL_ACT);
- a setpoint with NaN or infinity in a field its type mask uses is dropped (it neither moves the vehicle nor counts
  as a sign of life);
- leaving the geofence (horizontal box and maximum altitude; PX4 has no minimum altitude fence) -> GF_ACTION;
- the battery drains with armed time; BAT_LOW_THR / BAT_CRIT_THR / BAT_EMERGEN_THR raise warnings that only get
  worse while armed, and COM_LOW_BAT_ACT acts on critical and emergency after COM_FAIL_ACT_T of Hold;
- any client may change the mode (a ground station, or the pilot's RC switch): that ends OFFBOARD at once.

The parameters (PX4's names, types and defaults) are the table PX4_PARAMS below, the one place the mock names them.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "PX4_PARAMS",
    "PX4_PARAM_BY_NAME",
    "Autopilot",
    "AutopilotParams",
    "BatteryWarning",
    "CommandResult",
    "Demand",
    "DemandKind",
    "FenceAction",
    "FlightMode",
    "LandedState",
    "Px4Param",
    "Setpoint",
    "SetpointFrame",
    "VehicleState",
    "param_value",
    "with_param",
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
    """Commander.cpp DO_SET_MODE: the main mode names the mode, whatever the sub mode, except AUTO (4), whose sub mode
    names it (AUTO without one is Mission, which the mock does not have)."""
    for m, (main, sub) in _MAIN_SUB.items():
        if main == main_mode and (main != 4 or sub == sub_mode):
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


class FenceAction(enum.IntEnum):
    """GF_ACTION (failsafe.h geofence_violation_action)."""

    NONE = 0
    WARNING = 1
    HOLD = 2
    RETURN = 3
    TERMINATE = 4
    LAND = 5


class _Failsafe(enum.Enum):
    """What a failsafe does to the vehicle (PX4's FailsafeBase::Action, the ones the mock can carry out)."""

    NONE = "none"
    WARN = "warn"
    HOLD = "hold"
    LAND = "land"
    RTL = "return"  # not emulated: the mock lands in place instead (docs/mock-autopilot.md)
    DISARM = "disarm"  # Terminate and Disarm: motors off, the vehicle drops


class BatteryWarning(enum.IntEnum):
    """battery_status_s::WARNING_* (= MAV_BATTERY_CHARGE_STATE - 1)."""

    NONE = 0
    LOW = 1
    CRITICAL = 2
    EMERGENCY = 3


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
    """PX4's parameters with PX4's defaults (the names: PX4_PARAMS), plus the mock's own (no PX4 name)."""

    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    offboard_loss_action: int = 0  # COM_OBL_RC_ACT: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, ...
    rc_loss_action: int = 2  # NAV_RCL_ACT: 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm
    failsafe_delay_s: float = 5.0  # COM_FAIL_ACT_T: Hold this long before a delayed failsafe action
    land_speed_m_s: float = 0.7  # MPC_LAND_SPEED
    disarm_land_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    fence_action: FenceAction = FenceAction.HOLD  # GF_ACTION
    bat_low_thr: float = 0.15  # BAT_LOW_THR
    bat_crit_thr: float = 0.07  # BAT_CRIT_THR
    bat_emergen_thr: float = 0.05  # BAT_EMERGEN_THR
    low_bat_action: int = 0  # COM_LOW_BAT_ACT: 0 Warning, 1 Return, 2 Land, 3 Return then Land at emergency
    xy_vel_max_m_s: float = 12.0  # MPC_XY_VEL_MAX
    z_vel_max_up_m_s: float = 3.0  # MPC_Z_VEL_MAX_UP
    z_vel_max_dn_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN
    tilt_max_air_deg: float = 45.0  # MPC_TILTMAX_AIR
    thr_min: float = 0.12  # MPC_THR_MIN (PX4: mc_pos_control/multicopter_position_control_params.c; 0.05 is its @min)
    thr_max: float = 1.0  # MPC_THR_MAX
    thr_hover: float = 0.5  # MPC_THR_HOVER
    yaw_p_1_s: float = 2.8  # MC_YAW_P (mc_att_control_params.c)
    yaw_rate_max_deg_s: float = 200.0  # MC_YAWRATE_MAX
    # the mock's own
    battery_endurance_s: float = 900.0  # full to empty in this much armed time
    takeoff_reached_m: float = 0.15  # takeoff done when this close to the takeoff altitude
    landed_alt_m: float = 0.05  # below this altitude above home the vehicle is on the ground
    # geofence: north/east box and maximum altitude above home; None = no fence
    fence_ne_m: tuple[float, float, float, float] | None = (-2.8, 2.8, -2.7, 2.7)
    fence_alt_max_m: float | None = 3.0

    def __post_init__(self) -> None:
        for name in (
            "takeoff_alt_m",
            "offboard_loss_s",
            "land_speed_m_s",
            "battery_endurance_s",
            "xy_vel_max_m_s",
            "z_vel_max_up_m_s",
            "z_vel_max_dn_m_s",
            "yaw_p_1_s",
            "yaw_rate_max_deg_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"autopilot {name} must be > 0, got {v}")
        if not 0 < self.tilt_max_air_deg < 90:
            raise ValueError(f"autopilot MPC_TILTMAX_AIR must be within (0, 90) deg, got {self.tilt_max_air_deg}")
        if not isinstance(self.fence_action, FenceAction):
            object.__setattr__(self, "fence_action", FenceAction(int(self.fence_action)))
        if self.fence_ne_m is not None:
            n0, n1, e0, e1 = self.fence_ne_m
            if not (n0 < n1 and e0 < e1):
                raise ValueError(f"geofence box must have min < max, got {self.fence_ne_m}")


@dataclass(frozen=True)
class Px4Param:
    """One PX4 parameter the mock serves: its name, the AutopilotParams field (None: read-only), INT32 or REAL32."""

    name: str
    field: str | None
    is_int: bool
    fixed: float = 0.0  # the value of a read-only parameter


# The one table of PX4 parameter names in the mock (MAVLink PARAM_*, the --param flag, the control port).
PX4_PARAMS: tuple[Px4Param, ...] = (
    Px4Param("MIS_TAKEOFF_ALT", "takeoff_alt_m", False),
    Px4Param("COM_OF_LOSS_T", "offboard_loss_s", False),
    Px4Param("COM_OBL_RC_ACT", "offboard_loss_action", True),
    Px4Param("NAV_RCL_ACT", "rc_loss_action", True),
    Px4Param("COM_FAIL_ACT_T", "failsafe_delay_s", False),
    Px4Param("COM_DISARM_LAND", "disarm_land_s", False),
    Px4Param("COM_DISARM_PRFLT", "disarm_preflight_s", False),
    Px4Param("MPC_LAND_SPEED", "land_speed_m_s", False),
    Px4Param("GF_ACTION", "fence_action", True),
    Px4Param("BAT_LOW_THR", "bat_low_thr", False),
    Px4Param("BAT_CRIT_THR", "bat_crit_thr", False),
    Px4Param("BAT_EMERGEN_THR", "bat_emergen_thr", False),
    Px4Param("COM_LOW_BAT_ACT", "low_bat_action", True),
    Px4Param("MPC_XY_VEL_MAX", "xy_vel_max_m_s", False),
    Px4Param("MPC_Z_VEL_MAX_UP", "z_vel_max_up_m_s", False),
    Px4Param("MPC_Z_VEL_MAX_DN", "z_vel_max_dn_m_s", False),
    Px4Param("MPC_TILTMAX_AIR", "tilt_max_air_deg", False),
    Px4Param("MPC_THR_MIN", "thr_min", False),
    Px4Param("MPC_THR_MAX", "thr_max", False),
    Px4Param("MPC_THR_HOVER", "thr_hover", False),
    Px4Param("MC_YAW_P", "yaw_p_1_s", False),
    Px4Param("MC_YAWRATE_MAX", "yaw_rate_max_deg_s", False),
    Px4Param("SYS_AUTOSTART", None, True, 4001.0),  # read-only: a generic quadrotor x
)
PX4_PARAM_BY_NAME = {p.name: p for p in PX4_PARAMS}


def param_value(params: AutopilotParams, p: Px4Param) -> float:
    return p.fixed if p.field is None else float(getattr(params, p.field))


def with_param(params: AutopilotParams, name: str, value: float) -> AutopilotParams:
    """params with PX4 parameter `name` set; ValueError naming the problem if unknown, read-only or invalid."""
    p = PX4_PARAM_BY_NAME.get(name)
    if p is None:
        raise ValueError(f"unknown parameter {name!r}")
    if p.field is None:
        raise ValueError(f"parameter {name} is read-only")
    if not math.isfinite(value) or (p.is_int and value != int(value)):
        raise ValueError(f"parameter {name} must be {'an integer' if p.is_int else 'finite'}, got {value}")
    v: float | int = int(value) if p.is_int else float(value)
    if p.name == "GF_ACTION":
        try:
            v = FenceAction(int(value))
        except ValueError:
            raise ValueError(f"GF_ACTION must be 0..5, got {value}") from None
    return replace(params, **{p.field: v})  # type: ignore[arg-type]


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
    simulation rate; read `armed`, `mode`, `landed_state`, `battery` and drain `statustexts` for the telemetry."""

    def __init__(self, params: AutopilotParams, t0_s: float = 0.0) -> None:
        self.params = params
        self.armed = False
        self.mode = FlightMode.HOLD  # PX4 boots multicopters into Hold (AUTO.LOITER) without RC
        self.landed_state = LandedState.ON_GROUND
        self.statustexts: deque[tuple[int, str]] = deque(maxlen=64)  # (MAV_SEVERITY, text)
        self.battery = 1.0  # state of charge, 0..1
        self.battery_warning = BatteryWarning.NONE
        self._warning_at_arming = BatteryWarning.NONE
        self._bat_failsafe_done = BatteryWarning.NONE  # the worst warning whose action was already taken
        self._delayed: tuple[float, _Failsafe, str] | None = None  # (due, action, why): COM_FAIL_ACT_T running
        self._t_last = t0_s
        self._t_armed = t0_s
        self._t_landed: float | None = t0_s
        self._sp: Setpoint | None = None
        self._t_sp_last = -math.inf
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
        self._delayed = None  # a mode change (the user's or a failsafe's) ends a pending delayed action
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.ALTCTL, FlightMode.MANUAL, FlightMode.STABILIZED):
            # hold where the vehicle is (a pilot with centred sticks does the same)
            self._hold_p = self._state.p_ned_m.copy()
            self._hold_yaw = self._state.yaw_rad

    def offboard_available(self, t_s: float) -> bool:
        """offboardCheck.cpp: the last (valid) setpoint is younger than COM_OF_LOSS_T; the estimate it needs is
        always valid here. Nothing else: one setpoint, then the switch, is accepted."""
        return self._sp is not None and t_s < self._t_sp_last + self.params.offboard_loss_s

    def _failsafe(self, t_s: float, action: _Failsafe, why: str) -> None:
        """Carry out a failsafe action now."""
        if action in (_Failsafe.NONE, _Failsafe.WARN):
            return
        if action is _Failsafe.HOLD:
            self._text(3, f"Failsafe activated: {why}, switching to Hold")
            self._enter(FlightMode.HOLD)
        elif action in (_Failsafe.LAND, _Failsafe.RTL):
            extra = " (Return not emulated: landing here)" if action is _Failsafe.RTL else ""
            self._text(3, f"Failsafe activated: {why}, landing{extra}")
            self.land(t_s)
        elif action is _Failsafe.DISARM:
            self._text(2, f"Failsafe activated: {why}, disarming")
            self._disarm("failsafe")

    def _offboard_loss_action(self) -> _Failsafe:
        """failsafe.cpp fromOffboardLossActParam + checkModeFallback. The mock has no RC, so the fallbacks that
        need the sticks (Position, Altitude, Manual) become NAV_RCL_ACT's action (manualControlLossFallbackAction);
        with NAV_RCL_ACT disabled, Position mode cannot run and the fallback chain ends in Return."""
        obl = self.params.offboard_loss_action
        direct = {3: _Failsafe.RTL, 4: _Failsafe.LAND, 5: _Failsafe.HOLD, 6: _Failsafe.DISARM, 7: _Failsafe.DISARM}
        if obl in direct:
            return direct[obl]
        rcl = {1: _Failsafe.HOLD, 2: _Failsafe.RTL, 3: _Failsafe.LAND, 5: _Failsafe.DISARM, 6: _Failsafe.DISARM}
        return rcl.get(self.params.rc_loss_action, _Failsafe.RTL)

    def _fence_failsafe(self) -> _Failsafe:
        return {
            FenceAction.NONE: _Failsafe.NONE,
            FenceAction.WARNING: _Failsafe.WARN,
            FenceAction.HOLD: _Failsafe.HOLD,
            FenceAction.RETURN: _Failsafe.RTL,
            FenceAction.TERMINATE: _Failsafe.DISARM,
            FenceAction.LAND: _Failsafe.LAND,
        }[self.params.fence_action]

    def _battery_failsafe(self, warning: BatteryWarning) -> _Failsafe:
        """failsafe.cpp fromBatteryWarningActParam; only a warning worse than at arming acts (else: Warning)."""
        act = self.params.low_bat_action if warning > self._warning_at_arming else 0
        if warning is BatteryWarning.CRITICAL:
            return {1: _Failsafe.RTL, 2: _Failsafe.LAND, 3: _Failsafe.RTL}.get(act, _Failsafe.WARN)
        if warning is BatteryWarning.EMERGENCY:
            return {1: _Failsafe.RTL, 2: _Failsafe.LAND, 3: _Failsafe.LAND}.get(act, _Failsafe.WARN)
        return _Failsafe.WARN if warning is BatteryWarning.LOW else _Failsafe.NONE

    def set_battery(self, fraction: float) -> None:
        """The battery's state of charge now (the control port's `battery FRACTION`)."""
        if not (math.isfinite(fraction) and 0.0 <= fraction <= 1.0):
            raise ValueError(f"battery fraction must be within [0, 1], got {fraction}")
        self.battery = fraction

    def _warning_for(self, soc: float) -> BatteryWarning:
        """battery.cpp Battery::determineWarning."""
        pr = self.params
        if soc < pr.bat_emergen_thr:
            return BatteryWarning.EMERGENCY
        if soc < pr.bat_crit_thr:
            return BatteryWarning.CRITICAL
        if soc < pr.bat_low_thr:
            return BatteryWarning.LOW
        return BatteryWarning.NONE

    # --- commands ----------------------------------------------------------------------------------------------
    def arm(self, t_s: float, arm: bool, force: bool = False) -> CommandResult:
        if arm:
            if self.armed:
                return CommandResult.ACCEPTED
            if self._in_air() and not force:
                self._text(4, "Arming denied: vehicle not landed")
                return CommandResult.DENIED
            if self.battery_warning >= BatteryWarning.CRITICAL and not force:
                # batteryCheck.cpp: a critical or emergency battery is an arming failure
                self._text(4, "Arming denied: battery level too low")
                return CommandResult.DENIED
            self.armed = True
            self._t_armed = t_s
            self._warning_at_arming = self.battery_warning
            self._bat_failsafe_done = self.battery_warning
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
        self._delayed = None
        self._text(6, f"Disarmed by {why}")
        if self.mode in (FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.OFFBOARD):
            self._enter(FlightMode.HOLD)

    def takeoff(self, t_s: float, alt_m: float | None = None) -> CommandResult:
        """Commander.cpp accepts NAV_TAKEOFF as a switch to Takeoff, also in the air, and again while in Takeoff;
        navigator's takeoff (takeoff.cpp set_takeoff_position): NaN altitude = MIS_TAKEOFF_ALT above where it is,
        a requested altitude below the vehicle is raised to it. The geofence is not checked here: a takeoff above
        the fence climbs until the geofence failsafe stops it. (Disarmed, PX4 accepts the mode and waits for the
        arming; the mock refuses.)"""
        if not self.armed:
            self._text(4, "Takeoff denied: disarmed")
            return CommandResult.DENIED
        if self.mode is FlightMode.TAKEOFF:
            return CommandResult.ACCEPTED  # Commander.cpp: already in Takeoff -> ACCEPTED (a client's retry)
        here = -float(self._state.p_ned_m[2])
        if alt_m is None or not math.isfinite(alt_m):
            alt = here + self.params.takeoff_alt_m
            self._text(6, f"Using default takeoff altitude: {self.params.takeoff_alt_m:.1f} m")
        else:
            alt = max(alt_m, here)
        p = self._state.p_ned_m.copy()
        p[2] = -alt
        self._takeoff_p = p
        self._enter(FlightMode.TAKEOFF)
        if not self._in_air():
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

    def reposition(self, t_s: float, p_ned_m: F64) -> CommandResult:
        """DO_REPOSITION (MAVSDK's goto_location): commander acknowledges it and switches to Hold; navigator flies
        there only if the point is inside the geofence, else says "Reposition is outside geofence" and holds."""
        if not self.armed or not self._in_air():
            return CommandResult.DENIED
        self._enter(FlightMode.HOLD)
        if self._inside_fence(p_ned_m):
            self._hold_p = np.asarray(p_ned_m, dtype=float).copy()
        else:
            self._text(3, "Reposition is outside geofence")
        return CommandResult.ACCEPTED

    def set_mode(self, t_s: float, mode: FlightMode | None) -> CommandResult:
        """A mode change from any client (or the pilot's switch)."""
        if mode is None:
            return CommandResult.UNSUPPORTED
        if mode is self.mode:
            return CommandResult.ACCEPTED
        if mode is FlightMode.OFFBOARD:
            if not self.offboard_available(t_s):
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
        dt = max(0.0, t_s - self._t_last)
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
        if not self.armed and self._in_air() and alt <= pr.landed_alt_m:
            self.landed_state = LandedState.ON_GROUND  # disarmed in the air (terminate): it fell
            self._t_landed = t_s

        if self.armed and self.landed_state is LandedState.ON_GROUND:
            # Commander.cpp handleAutoDisarm: a hysteresis (it switches once the time is reached) of COM_DISARM_LAND
            # after landing, or of COM_DISARM_PRFLT after arming without a takeoff; a value <= 0 turns it off
            t_ref = self._t_landed if self._t_landed is not None else t_s
            if self._t_armed >= t_ref:  # armed after (or as) it last landed: preflight rule
                if 0 < pr.disarm_preflight_s <= t_s - self._t_armed:
                    self._disarm("auto preflight disarming")
            elif 0 < pr.disarm_land_s <= t_s - t_ref:
                self._disarm("landing")

        self._step_battery(t_s, dt)

        # failsafes
        if self.mode is FlightMode.OFFBOARD and not self.offboard_available(t_s):
            self._failsafe(t_s, self._offboard_loss_action(), "offboard signal lost")
        breached = self._in_air() and not self._inside_fence(p)
        if breached and not self.fence_breached and self.mode is not FlightMode.LAND:
            action = self._fence_failsafe()
            if action is not _Failsafe.NONE:
                self._text(3, "Geofence breached")
            self._failsafe(t_s, action, "geofence breached")
        self.fence_breached = breached
        if self._delayed is not None and t_s >= self._delayed[0]:
            _, action, why = self._delayed
            self._delayed = None
            self._failsafe(t_s, action, why)

        reached = self._takeoff_p is not None and alt >= -float(self._takeoff_p[2]) - pr.takeoff_reached_m
        if self.mode is FlightMode.TAKEOFF and self.landed_state is LandedState.IN_AIR and reached:
            self._text(6, "Takeoff complete, holding")
            self._enter(FlightMode.HOLD)
            if self._takeoff_p is not None:
                self._hold_p = self._takeoff_p.copy()  # hold at the takeoff altitude, not where the climb ended

        return self._demand(state)

    def _step_battery(self, t_s: float, dt: float) -> None:
        pr = self.params
        if self.armed:
            self.battery = max(0.0, self.battery - dt / pr.battery_endurance_s)
        new = self._warning_for(self.battery)
        # batteryCheck.cpp: while armed the warning only gets worse (a recovering voltage does not clear it)
        if not self.armed or new > self.battery_warning:
            if new > self.battery_warning and new is not BatteryWarning.NONE:
                pct = round(100 * self.battery)
                self._text(
                    {BatteryWarning.LOW: 4, BatteryWarning.CRITICAL: 2, BatteryWarning.EMERGENCY: 1}[new],
                    f"Battery {new.name.lower()}: {pct}% remaining",
                )
            self.battery_warning = new
        w = self.battery_warning
        if self.armed and self._in_air() and w > self._bat_failsafe_done:
            self._bat_failsafe_done = w
            action = self._battery_failsafe(w)
            if action in (_Failsafe.LAND, _Failsafe.RTL, _Failsafe.DISARM) and pr.failsafe_delay_s > 0.1:
                # framework.cpp: an action the user may take over from starts after COM_FAIL_ACT_T of Hold
                self._text(3, f"Failsafe: battery {w.name.lower()}, {action.value} in {pr.failsafe_delay_s:g} s")
                self._enter(FlightMode.HOLD)
                self._delayed = (t_s + pr.failsafe_delay_s, action, f"battery {w.name.lower()}")
            else:
                self._failsafe(t_s, action, f"battery {w.name.lower()}")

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

    def _offboard_demand(self, sp: Setpoint, state: VehicleState) -> Demand:
        cy, sy = math.cos(state.yaw_rad), math.sin(state.yaw_rad)

        def to_ned(v: tuple[float, float, float]) -> F64:
            x, y, z = v
            return np.array([cy * x - sy * y, sy * x + cy * y, z])

        if sp.v_m_s is not None:
            v = np.array(sp.v_m_s, dtype=float) if sp.frame is SetpointFrame.LOCAL_NED else to_ned(sp.v_m_s)
            return Demand(DemandKind.VELOCITY, self.limit_velocity(v), sp.yaw_rad, sp.yaw_rate_rad_s)
        assert sp.p_m is not None
        p = np.array(sp.p_m, dtype=float)
        return Demand(DemandKind.POSITION, p, sp.yaw_rad, sp.yaw_rate_rad_s)

    def limit_velocity(self, v_ned_m_s: F64) -> F64:
        """PositionControl.cpp: the velocity setpoint is constrained to MPC_XY_VEL_MAX horizontally (its
        direction kept), MPC_Z_VEL_MAX_UP up and MPC_Z_VEL_MAX_DN down."""
        pr = self.params
        v = np.asarray(v_ned_m_s, dtype=float).copy()
        h = math.hypot(float(v[0]), float(v[1]))
        if h > pr.xy_vel_max_m_s:
            v[:2] *= pr.xy_vel_max_m_s / h
        v[2] = min(max(float(v[2]), -pr.z_vel_max_up_m_s), pr.z_vel_max_dn_m_s)
        return v
