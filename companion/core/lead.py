"""The lag-compensated ("lead") visual law's feed-forward.

The paper's law commands v = v_T + k (p_T - offset - p). Behind a first-order velocity loop (time constant tau,
tau v' + v = u) a target accelerating at a leaves a steady error e = tau a / k: the vehicle's velocity trails the
command by tau a. Delays add to it: the setpoint's transport delay d shifts the command by d a; the jerk-limited
shaper (Ruckig's velocity interface re-planned each tick towards a zero final acceleration) tracks a ramp of slope a
a^2 / (2 j) behind. The lead law feeds the acceleration forward over that delay, per axis:

    v_ff = v_T + (tau + d) a_T + sign(a_T) a_T^2 / (2 j)

which makes the steady error of a constant-acceleration target zero (tests/test_lead.py against the closed form).
The attitude loop's own lag sits inside the velocity loop (the vehicle's velocity is what PX4 feeds back): it shapes
the transient, not a ramp's steady lag, and is not part of tau.
The perception latency is compensated before this: the estimate is the filter's prediction to the tick's time from
the frame's capture time, which with an acceleration-estimating filter (estimator_ca.py) follows the curve.
Without an acceleration estimate (the constant-velocity filter) the lead law is the paper's law.

The filter's estimate itself trails a manoeuvring target: on the reference trajectories at x3 its acceleration lags
the truth by 0.12-0.18 s (the Singer filter at a_max 4 m/s^2, fed 100 Hz positions with 1 cm noise). The lead
horizon therefore adds `ESTIMATE_LAG_S` to the loop's delay. Its value, 0.33 s, was chosen on the geometric camera
among lead horizons of 0.32-0.65 s in total (the loop's delay alone is 0.32 s; docs/svt-plus.md gives the sweep):
it is a tuned parameter of the law, the same for every tracker that flies it.
"""

from __future__ import annotations

from .geometry import floats3
from .types import TargetEstimate

__all__ = ["ESTIMATE_LAG_S", "feedforward_velocity"]

ESTIMATE_LAG_S = 0.33


def feedforward_velocity(est: TargetEstimate, lead: bool, lead_tau_s: float, jerk_m_s3: float) -> list[float]:
    """The target velocity the visual law feeds forward, as three floats."""
    vt = floats3(est.v_ned_m_s)
    if not lead or est.a_ned_m_s2 is None:
        return vt
    a = floats3(est.a_ned_m_s2)
    k = 0.5 / jerk_m_s3
    return [vt[i] + lead_tau_s * a[i] + k * a[i] * abs(a[i]) for i in range(3)]
