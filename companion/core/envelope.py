"""The vehicle's envelope in offboard velocity control, from the autopilot's own parameters.

What PX4's multicopter position controller enforces on an offboard velocity setpoint (PX4-Autopilot,
src/modules/mc_pos_control/MulticopterPositionControl.cpp `Run()` and PositionControl/PositionControl.cpp
`_positionControl()`, `_velocityControl()`, `_accelerationControl()`; read at commits 0148665 and 0e548f0):

- velocity: the horizontal norm is constrained to MPC_XY_VEL_MAX, the vertical to MPC_Z_VEL_MAX_UP (up) and
  MPC_Z_VEL_MAX_DN (down): in offboard the constraints are overridden with exactly these two parameters;
- acceleration: the velocity PID's acceleration demand becomes a thrust vector whose body z axis is tilt-limited to
  MPC_TILTMAX_AIR and whose vertical part is scaled by the hover thrust MPC_THR_HOVER (hover thrust = 1 g) and
  saturated to [MPC_THR_MIN, MPC_THR_MAX]; the horizontal thrust is then limited to sqrt(MPC_THR_MAX^2 - T_z^2).
  So, level flight (T_z = hover): a_h <= g min(tan(tilt_max), sqrt(thr_max^2 - hover^2) / hover); climbing:
  a_up <= g (thr_max / hover - 1); descending: a_down <= g (1 - thr_min / hover).
- heading: PX4's attitude controller turns the heading at MC_YAW_P times the heading error (plus the setpoint's
  yaw-rate feed-forward), capped at MC_YAWRATE_MAX (v1.15 src/modules/mc_att_control/AttitudeControl/
  AttitudeControl.cpp `AttitudeControl::update`, mc_att_control_params.c). An offboard heading reaches it
  unsmoothed (no flight task runs in offboard since PX4 PR 16739). SVT+ models its turning camera with these two.
- MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX and MPC_JERK_* shape only PX4's own flight tasks and goto setpoints;
  an offboard velocity setpoint bypasses them, so they are not part of this envelope.

The shaper works per axis, the tilt limit bounds the horizontal norm: each horizontal axis gets a_h / sqrt(2), so
that no shaped demand leaves the envelope whatever its direction. The vertical axis gets the smaller of up and down
(Ruckig's velocity interface takes one symmetric limit per axis).

Jerk is the companion's own choice (PX4 applies none to offboard setpoints): a multicopter's tilt follows its
horizontal acceleration (a = g tan(tilt)), so jerk is the camera's pitch/roll rate, j ~ g * omega near level. The
camera is fixed to the body; `JERK_MAX_M_S3` = 20 m/s^3 keeps the tilt rate near 2 rad/s, at which the reference
camera (457 px focal length, 4 ms exposure) smears by ~3.7 px, a twentieth of the 16 cm marker's edge at 1 m, and
reaches PX4's default tilt-limited horizontal acceleration (6.9 m/s^2 per axis) in ~0.35 s, about the vehicle's own
velocity response time: a faster ramp would buy nothing the velocity loop can follow.

Pure: parameters in, limits out. The configuration may only lower these limits (`lowered`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = [
    "ENVELOPE_PARAMS",
    "JERK_MAX_M_S3",
    "PX4_DEFAULTS",
    "VehicleEnvelope",
    "envelope_from_params",
    "envelope_read",
]

GRAVITY_M_S2 = 9.80665
JERK_MAX_M_S3 = 20.0

# PX4's defaults (src/modules/mc_pos_control/multicopter_position_control_limits_params.yaml and
# multicopter_position_control_params.yaml, PX4-Autopilot main as of 2025): the one table of them in the core.
PX4_DEFAULTS: Mapping[str, float] = {
    "MPC_XY_VEL_MAX": 12.0,  # m/s
    "MPC_Z_VEL_MAX_UP": 3.0,  # m/s
    "MPC_Z_VEL_MAX_DN": 1.5,  # m/s
    "MPC_TILTMAX_AIR": 45.0,  # deg
    "MPC_THR_MIN": 0.12,  # normalised
    "MPC_THR_MAX": 1.0,
    "MPC_THR_HOVER": 0.5,
    # src/modules/mc_att_control/mc_att_control_params.c (v1.15)
    "MC_YAW_P": 2.8,  # 1/s
    "MC_YAWRATE_MAX": 200.0,  # deg/s
}
ENVELOPE_PARAMS = tuple(PX4_DEFAULTS)


@dataclass(frozen=True)
class VehicleEnvelope:
    """Limits the autopilot enforces, as the shaper and the simulated vehicle use them (NED, m/s and m/s^2)."""

    v_max_h_m_s: float
    v_max_up_m_s: float
    v_max_down_m_s: float
    a_max_h_m_s2: float  # horizontal norm
    a_max_up_m_s2: float
    a_max_down_m_s2: float
    yaw_p_1_s: float  # the heading loop: rate = yaw_p x heading error, capped at yaw_rate_max
    yaw_rate_max_rad_s: float
    j_max_m_s3: float = JERK_MAX_M_S3

    def __post_init__(self) -> None:
        for name, v in self.__dict__.items():
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"envelope {name} must be a number > 0, got {v}")

    @property
    def shaper_a_max_m_s2(self) -> tuple[float, float, float]:
        """Per-axis acceleration limits that keep any shaped demand inside the envelope (see the module doc)."""
        a_axis = self.a_max_h_m_s2 / math.sqrt(2.0)
        return (a_axis, a_axis, min(self.a_max_up_m_s2, self.a_max_down_m_s2))

    @property
    def shaper_j_max_m_s3(self) -> tuple[float, float, float]:
        return (self.j_max_m_s3, self.j_max_m_s3, self.j_max_m_s3)

    def lowered(self, **limits: float | None) -> VehicleEnvelope:
        """The envelope with some limits lowered (None: keep). Raising one is an error: the vehicle will not."""
        out = dict(self.__dict__)
        for name, v in limits.items():
            if v is None:
                continue
            if name not in out:
                raise ValueError(f"unknown envelope limit {name!r}")
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"envelope {name} must be a number > 0, got {v}")
            if v > out[name] + 1e-12:
                raise ValueError(f"envelope {name} = {v:g} exceeds the vehicle's {out[name]:g}; it may only be lowered")
            out[name] = v
        return VehicleEnvelope(**out)


def envelope_from_params(params: Mapping[str, float] | None = None) -> VehicleEnvelope:
    """The envelope for PX4 parameters (missing ones take PX4's defaults). Raises ValueError naming a bad one."""
    p = dict(PX4_DEFAULTS)
    if params:
        p.update({k: float(v) for k, v in params.items() if k in PX4_DEFAULTS})
    for k in ENVELOPE_PARAMS:
        if not math.isfinite(p[k]):
            raise ValueError(f"PX4 parameter {k} must be finite, got {p[k]}")
    for k, unit in (
        ("MPC_XY_VEL_MAX", "m/s"),
        ("MPC_Z_VEL_MAX_UP", "m/s"),
        ("MPC_Z_VEL_MAX_DN", "m/s"),
        ("MC_YAW_P", "1/s"),
        ("MC_YAWRATE_MAX", "deg/s"),
    ):
        if p[k] <= 0:
            raise ValueError(f"PX4 parameter {k} must be > 0 {unit}, got {p[k]}")
    tilt = math.radians(p["MPC_TILTMAX_AIR"])
    thr_min, thr_max, hover = p["MPC_THR_MIN"], p["MPC_THR_MAX"], p["MPC_THR_HOVER"]
    if not (0.0 < tilt < math.pi / 2):
        raise ValueError(f"PX4 parameter MPC_TILTMAX_AIR must be within (0, 90) deg, got {p['MPC_TILTMAX_AIR']}")
    # PX4 clamps the hover thrust into [min, max] (MulticopterPositionControl::parameters_update)
    if not (0.0 <= thr_min < thr_max <= 1.0):
        raise ValueError(f"PX4 parameters need 0 <= MPC_THR_MIN < MPC_THR_MAX <= 1, got {thr_min}, {thr_max}")
    hover = min(max(hover, thr_min), thr_max)
    if hover <= 0.0:
        raise ValueError("PX4 parameter MPC_THR_HOVER must be > 0")
    g = GRAVITY_M_S2
    a_tilt = g * math.tan(tilt)
    a_thrust_h = g * math.sqrt(max(0.0, thr_max * thr_max - hover * hover)) / hover
    return VehicleEnvelope(
        v_max_h_m_s=p["MPC_XY_VEL_MAX"],
        v_max_up_m_s=p["MPC_Z_VEL_MAX_UP"],
        v_max_down_m_s=p["MPC_Z_VEL_MAX_DN"],
        a_max_h_m_s2=min(a_tilt, a_thrust_h) if a_thrust_h > 0 else a_tilt * 1e-3,
        a_max_up_m_s2=max(g * (thr_max / hover - 1.0), 1e-3),
        a_max_down_m_s2=max(g * (1.0 - thr_min / hover), 1e-3),
        yaw_p_1_s=p["MC_YAW_P"],
        yaw_rate_max_rad_s=math.radians(p["MC_YAWRATE_MAX"]),
    )


def envelope_read(params: Mapping[str, float]) -> VehicleEnvelope:
    """The envelope of a vehicle whose parameters were read: every ENVELOPE_PARAMS entry must be in `params` (PX4's
    default for one the autopilot did not answer is not that vehicle's). Raises ValueError naming what is missing
    or wrong."""
    missing = [k for k in ENVELOPE_PARAMS if k not in params]
    if missing:
        raise ValueError(f"the autopilot did not answer {', '.join(missing)}")
    return envelope_from_params(params)
