"""The limits the service flies: the configuration's, lowered to the vehicle's envelope wherever the vehicle's is lower.

PX4 clips an offboard velocity setpoint to its envelope (companion/core/envelope.py), so a companion counting on
more than that mis-models its own vehicle: the shaper ramps faster than the vehicle follows, the lead law and the
recoverability check count on acceleration that is not there, and the geofence brake on deceleration that is not
there. The configuration may lower a limit below the vehicle's, never raise it above. Per limit:

- shaper.a_max_m_s2, per axis: min(config, the envelope's per-axis acceleration: the tilt- or thrust-limited
  horizontal acceleration / sqrt(2) on north and east, the smaller of climb and descent on down);
- safety.v_max_h_m_s, v_max_up_m_s, v_max_down_m_s: min(config, MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN);
- safety.brake_accel_m_s2: min(config, the envelope's smallest per-axis acceleration): the brake counts on that
  deceleration along any one axis;
- shaper.j_max_m_s3: kept. Jerk is the companion's own choice (PX4 applies none to offboard setpoints).

Pure: limits and envelope in, the limits to fly and the list of those the vehicle set out.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .envelope import VehicleEnvelope
from .params import SafetyParams, ShaperParams

__all__ = ["FlownLimits", "Lowered", "within_envelope"]

_FLOAT32_REL = 1e-6
_ACC_H = "MPC_TILTMAX_AIR, MPC_THR_MAX, MPC_THR_HOVER"
_ACC_Z = "MPC_THR_MIN, MPC_THR_MAX, MPC_THR_HOVER"


@dataclass(frozen=True)
class Lowered:
    """One limit the vehicle set below the configuration's."""

    key: str  # the config key, with the axis for a per-axis one: "shaper.a_max_m_s2[0]"
    configured: float
    flown: float
    source: str  # the PX4 parameters the vehicle's value comes from

    def __str__(self) -> str:
        return f"{self.key} {self.configured:.3g} -> {self.flown:.3g} ({self.source})"


@dataclass(frozen=True)
class FlownLimits:
    shaper: ShaperParams
    safety: SafetyParams
    lowered: tuple[Lowered, ...]  # empty: every limit is the configuration's

    def describe(self) -> str:
        """One line: which limits came from the vehicle, and what flies."""
        sh, sf = self.shaper, self.safety
        flies = (
            f"shaper a_max {'/'.join(f'{a:.3g}' for a in sh.a_max_m_s2)} m/s^2, speed limits "
            f"{sf.v_max_h_m_s:.3g} h / {sf.v_max_up_m_s:.3g} up / {sf.v_max_down_m_s:.3g} down m/s, "
            f"brake {sf.brake_accel_m_s2:.3g} m/s^2"
        )
        if not self.lowered:
            return f"vehicle envelope: no limit below the config's; flying the config's ({flies})"
        return f"vehicle envelope: from the vehicle: {'; '.join(map(str, self.lowered))}; flying {flies}"


def within_envelope(shaper: ShaperParams, safety: SafetyParams, env: VehicleEnvelope) -> FlownLimits:
    """The configured shaper and safety limits, each lowered to the vehicle's where that is lower (never raised)."""
    lowered: list[Lowered] = []

    def low(key: str, configured: float, vehicle: float, source: str) -> float:
        # MAVLink carries parameters as float32: a vehicle equal to the config reads back a few 1e-7 below it
        if vehicle < configured * (1.0 - _FLOAT32_REL):
            lowered.append(Lowered(key, configured, vehicle, source))
            return vehicle
        return configured

    a_env = env.shaper_a_max_m_s2
    a = tuple(
        low(f"shaper.a_max_m_s2[{i}]", c, v, _ACC_Z if i == 2 else _ACC_H)
        for i, (c, v) in enumerate(zip(shaper.a_max_m_s2, a_env, strict=True))
    )
    new_safety = replace(
        safety,
        v_max_h_m_s=low("safety.v_max_h_m_s", safety.v_max_h_m_s, env.v_max_h_m_s, "MPC_XY_VEL_MAX"),
        v_max_up_m_s=low("safety.v_max_up_m_s", safety.v_max_up_m_s, env.v_max_up_m_s, "MPC_Z_VEL_MAX_UP"),
        v_max_down_m_s=low("safety.v_max_down_m_s", safety.v_max_down_m_s, env.v_max_down_m_s, "MPC_Z_VEL_MAX_DN"),
        brake_accel_m_s2=low(
            "safety.brake_accel_m_s2",
            safety.brake_accel_m_s2,
            min(a_env),
            _ACC_H if min(a_env[:2]) <= a_env[2] else _ACC_Z,
        ),
    )
    return FlownLimits(replace(shaper, a_max_m_s2=(a[0], a[1], a[2])), new_safety, tuple(lowered))
