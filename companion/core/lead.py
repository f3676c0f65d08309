"""The lag-compensated ("lead") visual law's feed-forward.

The paper's law commands v = v_T + k (p_T - offset - p). Behind a first-order velocity loop (time constant tau,
tau v' + v = u) a target accelerating at a leaves a steady error e = tau a / k: the vehicle's velocity trails the
command by tau a. Delays add to it: the setpoint's transport delay d shifts the command by d a; the jerk-limited
shaper (Ruckig's velocity interface re-planned each tick towards a zero final acceleration) tracks a ramp of slope a
a^2 / (2 j) behind. The lead law feeds the acceleration forward over that delay, per axis:

    v_ff = v_T + (tau + d) a_T + sign(a_T) a_T^2 / (2 j)

which makes the steady error of a constant-acceleration target zero (tests/test_lead.py against the closed form).
The perception latency is compensated before this: the estimate is the filter's prediction to the tick's time from
the frame's capture time, which with an acceleration-estimating filter (estimator_ca.py) follows the curve.
Without an acceleration estimate (the constant-velocity filter) the lead law is the paper's law.
"""

from __future__ import annotations

from .geometry import floats3
from .types import TargetEstimate

__all__ = ["feedforward_velocity"]


def feedforward_velocity(est: TargetEstimate, lead: bool, lead_tau_s: float, jerk_m_s3: float) -> list[float]:
    """The target velocity the visual law feeds forward, as three floats."""
    vt = floats3(est.v_ned_m_s)
    if not lead or est.a_ned_m_s2 is None:
        return vt
    a = floats3(est.a_ned_m_s2)
    k = 0.5 / jerk_m_s3
    return [vt[i] + lead_tau_s * a[i] + k * a[i] * abs(a[i]) for i in range(3)]
