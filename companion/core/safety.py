"""The last word before a setpoint: NaN / stale input -> hold, speed limits, and a geofence that brakes in time.

Geofence law (per axis and wall). A real multirotor does not follow a velocity setpoint at once: PX4's velocity loop
and the airframe respond roughly like a first-order lag of a few tenths of a second (`response_lag_s`, default
0.3 s), with the acceleration limited (`brake_accel_m_s2`). The speed allowed towards a wall at distance d is

    v_allow(d) = min(d' / t_stop, sqrt(2 a_brake d')),   d' = max(0, d - margin),   t_stop = 4 * response_lag_s

Why: with the command v = d / t_stop, a first-order-lag vehicle (time constant tau) obeys tau d'' + d' + d / t_stop =
0, which is critically damped for t_stop = 4 tau and overdamped above: the distance decays to zero without ever
crossing it (starting from the command's own curve, which is where a vehicle that obeyed the filter so far is). A
smaller t_stop makes it ring through the wall. The square-root term keeps the braking within what the vehicle can
do where the linear term would ask for more; the margin absorbs the control period and the telemetry age. The
pursuer's position is extrapolated with its velocity over the telemetry's age before the distances are taken.

A blackout: if the companion stops (killed, frozen, starved of CPU), PX4 flies the last setpoint for COM_OF_LOSS_T
(`blackout_s`) before its failsafe brakes. So the speed towards a wall is also at most the v_b for which that flight
and the brake (the lag, then `brake_accel_m_s2`) end no more than `blackout_overrun_m` past the wall:

    v_b (blackout_s + response_lag_s) + v_b^2 / (2 a_brake) = d' + blackout_overrun_m

Near the wall the curve above is the tighter one; further out (about a metre and beyond, with the defaults) this is.

The curve alone is not enough when the vehicle's acceleration is limited in norm (its tilt): reversing hard on one
axis takes the acceleration another axis needs to brake, that axis falls behind its command and overshoots (12 cm
through the wall in the closed-loop test). So a vehicle measured faster towards a wall than v_allow(d) is commanded
below the curve by `excess_gain` times the excess, even away from the wall, which makes that axis ask for a larger
share of the acceleration until it is back on the curve.

Outside the fence, on each axis where the vehicle is out, only a small velocity back towards the inside is allowed
(`return_speed_m_s`). `clamp_point` keeps recovery poses inside the fence shrunk by a margin.

The speed limits hold for what leaves the filter, walls included: in a corner at speed both axes are told to reverse
(up to the far walls' curves), which together can exceed v_max_h, and a vehicle climbing into the ceiling is told to
descend faster than v_max_down. So the limits are applied again after the walls. Every axis' wall range contains
zero, so moving an axis towards zero keeps it inside; the horizontal axes that brake for a wall keep their share
first, and only what is left goes to the other one. The same limits bound the shaped setpoint (`SafetyOutput.bound`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import floats3
from companion.core.params import SafetyParams
from companion.core.types import PursuerState

__all__ = ["SafetyFilter", "SafetyOutput", "SafetyReason"]

F64 = NDArray[np.float64]


class SafetyReason(enum.Enum):
    NAN_COMMAND = "nan_command"
    NO_PURSUER_STATE = "no_pursuer_state"
    STALE_PURSUER_STATE = "stale_pursuer_state"
    NAN_PURSUER_STATE = "nan_pursuer_state"
    SPEED_LIMIT_H = "speed_limit_h"
    SPEED_LIMIT_V = "speed_limit_v"
    GEOFENCE_BRAKE = "geofence_brake"
    OUTSIDE_GEOFENCE = "outside_geofence"


HOLD_REASONS = frozenset(
    {
        SafetyReason.NAN_COMMAND,
        SafetyReason.NO_PURSUER_STATE,
        SafetyReason.STALE_PURSUER_STATE,
        SafetyReason.NAN_PURSUER_STATE,
    }
)


_NO_LOW: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)  # no wall known (a hold's output)
_NO_HIGH: tuple[float, float, float] = (math.inf, math.inf, math.inf)


@dataclass(frozen=True, slots=True)
class SafetyOutput:
    v_ned_m_s: F64
    reasons: frozenset[SafetyReason]  # empty when the command passed unchanged
    # Per axis, the velocity range the walls allow this tick: the braking curves (or the way back in, outside).
    lo_m_s: tuple[float, float, float] = _NO_LOW
    hi_m_s: tuple[float, float, float] = _NO_HIGH
    # The speed limits (horizontal, up, down) every setpoint keeps
    limits_m_s: tuple[float, float, float] = (math.inf, math.inf, math.inf)

    def bound(self, v_ned_m_s: F64) -> F64 | None:
        """`v_ned_m_s` clamped into the walls' range and the speed limits, or None if it is inside both. The shaper
        runs after this filter and may lag behind a falling curve (it limits jerk) or overshoot a limit on its way;
        its setpoint is held to them here."""
        v = floats3(v_ned_m_s)
        inside = all(lo <= x <= hi for lo, x, hi in zip(self.lo_m_s, v, self.hi_m_s, strict=True))
        h_max, up, down = self.limits_m_s
        if inside and math.hypot(v[0], v[1]) <= h_max and -up <= v[2] <= down:
            return None
        v = [min(max(x, lo), hi) for lo, x, hi in zip(self.lo_m_s, v, self.hi_m_s, strict=True)]
        _limit_speed(v, (False, False), self.limits_m_s)
        return np.array(v, dtype=np.float64)

    @property
    def hold(self) -> bool:
        """The command was replaced by zero velocity because an input could not be trusted."""
        return not self.reasons.isdisjoint(HOLD_REASONS)


class SafetyFilter:
    def __init__(
        self,
        params: SafetyParams,
        *,
        response_lag_s: float | None = None,
        brake_accel_m_s2: float | None = None,
        wall_margin_m: float | None = None,
        return_speed_m_s: float | None = None,
        excess_gain: float = 2.0,
    ) -> None:
        """response_lag_s: the vehicle's velocity time constant (PX4 multirotors: 0.2-0.4 s); brake_accel_m_s2: the
        deceleration counted on near a wall (below PX4's MPC_ACC_HOR 3 m/s^2, so a tilt limit or wind leaves room);
        wall_margin_m: distance kept from the wall; return_speed_m_s: speed back in when outside; excess_gain: how
        much below the braking curve a vehicle that is faster than the curve is commanded (see the module doc).
        The keyword arguments override the SafetyParams fields of the same name."""
        response_lag_s = params.response_lag_s if response_lag_s is None else response_lag_s
        brake_accel_m_s2 = params.brake_accel_m_s2 if brake_accel_m_s2 is None else brake_accel_m_s2
        wall_margin_m = params.wall_margin_m if wall_margin_m is None else wall_margin_m
        return_speed_m_s = params.return_speed_m_s if return_speed_m_s is None else return_speed_m_s
        for name, val in (
            ("response lag", response_lag_s),
            ("brake acceleration", brake_accel_m_s2),
            ("return speed", return_speed_m_s),
        ):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"safety {name} must be > 0, got {val}")
        if not (math.isfinite(excess_gain) and excess_gain >= 0):
            raise ValueError(f"safety excess gain must be >= 0, got {excess_gain}")
        if not (math.isfinite(wall_margin_m) and wall_margin_m >= 0):
            raise ValueError(f"safety wall margin must be >= 0 m, got {wall_margin_m}")
        self._params = params
        self._t_stop_s = 4.0 * response_lag_s
        self._t_blackout_s = params.blackout_s + response_lag_s  # flown at the last setpoint's speed, then braked
        self._overrun = params.blackout_overrun_m
        self._a_brake = brake_accel_m_s2
        self._margin = wall_margin_m
        self._v_return = return_speed_m_s
        self._excess_gain = excess_gain
        gf = params.geofence
        self._lo = np.array(gf.lo_ned_m, dtype=np.float64)
        self._hi = np.array(gf.hi_ned_m, dtype=np.float64)
        self._lo_f = [float(x) for x in gf.lo_ned_m]
        self._hi_f = [float(x) for x in gf.hi_ned_m]

    @property
    def params(self) -> SafetyParams:
        return self._params

    def v_allow_m_s(self, dist_m: float) -> float:
        """The largest speed towards a wall dist_m away from which the lagged vehicle still stops before it."""
        d = max(0.0, dist_m - self._margin)
        a, t = self._a_brake, self._t_blackout_s
        v_blackout = a * (math.sqrt(t * t + 2.0 * (d + self._overrun) / a) - t)  # the blackout's root (module doc)
        return min(d / self._t_stop_s, math.sqrt(2.0 * a * d), v_blackout)

    def apply(self, t_s: float, v_cmd_ned_m_s: F64, pursuer: PursuerState | None) -> SafetyOutput:
        # Scalar floats throughout: this runs every control tick, thousands of times a second in the lockstep sim.
        v = floats3(v_cmd_ned_m_s)
        if not all(map(math.isfinite, v)):
            return _hold(SafetyReason.NAN_COMMAND)
        if pursuer is None:
            return _hold(SafetyReason.NO_PURSUER_STATE)
        p, vp = floats3(pursuer.p_ned_m), floats3(pursuer.v_ned_m_s)
        if not (all(map(math.isfinite, p)) and all(map(math.isfinite, vp)) and math.isfinite(pursuer.t_s)):
            return _hold(SafetyReason.NAN_PURSUER_STATE)
        age_s = t_s - pursuer.t_s
        if not math.isfinite(age_s) or age_s > self._params.stale_pursuer_s:
            return _hold(SafetyReason.STALE_PURSUER_STATE)

        prm = self._params
        limits = (prm.v_max_h_m_s, prm.v_max_up_m_s, prm.v_max_down_m_s)
        reasons = _limit_speed(v, (False, False), limits)  # the command within the limits, its direction kept

        # Where the vehicle is now, not where telemetry last saw it.
        age = max(0.0, age_s)
        curve_lo, curve_hi = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        braking = [False, False, False]
        for i in range(3):
            p_now = p[i] + vp[i] * age
            d_lo = p_now - self._lo_f[i]  # distance to the wall on the negative side of this axis
            d_hi = self._hi_f[i] - p_now
            outside = d_lo < 0.0 or d_hi < 0.0
            if outside:
                reasons.add(SafetyReason.OUTSIDE_GEOFENCE)
                lo, hi = (0.0, self._v_return) if d_lo < 0.0 else (-self._v_return, 0.0)
                curve_lo[i], curve_hi[i] = lo, hi
            else:
                allow_lo, allow_hi = self.v_allow_m_s(d_lo), self.v_allow_m_s(d_hi)
                curve_lo[i], curve_hi[i] = -allow_lo, allow_hi
                # A vehicle already faster than the curve (it lagged, or its acceleration went to another axis) is
                # commanded below the curve, so that this axis asks for more of the shared acceleration.
                excess_hi = max(0.0, vp[i] - allow_hi)
                excess_lo = max(0.0, -vp[i] - allow_lo)
                hi = allow_hi - self._excess_gain * excess_hi
                lo = -allow_lo + self._excess_gain * excess_lo
                if lo > hi:  # the two walls' corrections conflict: split them, within both braking curves
                    lo = hi = min(max(0.5 * (lo + hi), -allow_lo), allow_hi)
            if v[i] < lo or v[i] > hi:
                v[i] = min(max(v[i], lo), hi)
                braking[i] = True
                if not outside:
                    reasons.add(SafetyReason.GEOFENCE_BRAKE)
        # The walls' corrections can add up past the speed limits (module doc): the limits have the last word.
        reasons |= _limit_speed(v, (braking[0], braking[1]), limits)
        return SafetyOutput(
            np.array(v, dtype=np.float64),
            frozenset(reasons),
            (curve_lo[0], curve_lo[1], curve_lo[2]),
            (curve_hi[0], curve_hi[1], curve_hi[2]),
            limits,
        )

    def clamp_point(self, p_ned_m: F64, margin_m: float | None = None) -> F64:
        """The point clamped into the fence shrunk by margin_m (default: the wall margin), e.g. for recovery
        poses. If the fence is narrower than twice the margin on an axis, that axis is clamped to its centre."""
        m = self._margin if margin_m is None else float(margin_m)
        lo = self._lo + m
        hi = self._hi - m
        mid = 0.5 * (self._lo + self._hi)
        lo, hi = np.where(lo <= hi, lo, mid), np.where(lo <= hi, hi, mid)
        return np.asarray(np.clip(np.asarray(p_ned_m, dtype=np.float64).reshape(3), lo, hi), dtype=np.float64)

    def contains(self, p_ned_m: F64, tol_m: float = 0.0) -> bool:
        return self._params.geofence.contains(p_ned_m, tol_m)


def _limit_speed(v: list[float], keep: tuple[bool, bool], limits: tuple[float, float, float]) -> set[SafetyReason]:
    """Bring v (in place) within the limits (horizontal, up, down), each axis only towards zero. The horizontal axes
    in `keep` (those braking for a wall) keep their share first; the others get what is left of the horizontal
    limit (with none kept, the horizontal direction is kept). Returns the reasons for what was limited."""
    h_max, up, down = limits
    reasons: set[SafetyReason] = set()
    if math.hypot(v[0], v[1]) > h_max:
        kept = math.hypot(*(v[i] for i in (0, 1) if keep[i]))
        k_kept = min(1.0, h_max / kept) if kept > 0.0 else 1.0
        rest = math.hypot(*(v[i] for i in (0, 1) if not keep[i]))
        room = math.sqrt(max(0.0, h_max * h_max - (kept * k_kept) ** 2))
        k_rest = min(1.0, room / rest) if rest > 0.0 else 1.0
        for i in (0, 1):
            v[i] *= k_kept if keep[i] else k_rest
        reasons.add(SafetyReason.SPEED_LIMIT_H)
    if v[2] < -up or v[2] > down:
        v[2] = min(max(v[2], -up), down)
        reasons.add(SafetyReason.SPEED_LIMIT_V)
    return reasons


def _hold(reason: SafetyReason) -> SafetyOutput:
    return SafetyOutput(np.zeros(3), frozenset({reason}))
