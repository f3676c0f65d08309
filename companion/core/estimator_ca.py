"""The target filter with acceleration: a Singer manoeuvre model on [p, v, a] in NED.

Why: the constant-velocity filter (estimator.py) lags a manoeuvring target, by v_err ~ a * its velocity time constant,
and the tracker cannot feed forward an acceleration it does not estimate. Singer's model (R. A. Singer, IEEE Trans.
AES-6, 1970) treats the acceleration as a first-order Markov process, a' = -a / tau_m + w, whose stationary standard
deviation sigma_m is tied to the target's maximum acceleration: sigma_m^2 = a_max^2 / 3 (Singer's choice for an
acceleration spread evenly over [-a_max, a_max]). The white noise w has spectral density 2 sigma_m^2 / tau_m. As
tau_m grows the model tends to constant acceleration; as it shrinks, to constant velocity.

Discretisation: Singer's closed-form F and the exact Q integral by quadrature (`singer_fq`), cached per dt like the
CV filter. Gating, re-initialisation, out-of-order rejection and counters are the CV filter's (`TargetEstimator`), whose
update works for any state of the form [p, ...] measured through H = [I 0].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.estimator import TargetEstimator, _Gaussian
from companion.core.params import EstimatorParams
from companion.core.types import TargetEstimate

__all__ = ["SingerParams", "SingerTargetEstimator"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SingerParams:
    a_max_m_s2: tuple[float, float, float] = (2.0, 2.0, 2.0)  # the target model's bound (TargetModelParams)
    maneuver_tau_s: float = 1.0  # correlation time of the target's acceleration
    init_acc_sigma_m_s2: float = 2.0

    def __post_init__(self) -> None:
        if not (len(self.a_max_m_s2) == 3 and all(math.isfinite(a) and a > 0 for a in self.a_max_m_s2)):
            raise ValueError("Singer a_max must be three numbers > 0 (m/s^2)")
        if not (math.isfinite(self.maneuver_tau_s) and self.maneuver_tau_s > 0):
            raise ValueError(f"Singer maneuver tau must be > 0 s, got {self.maneuver_tau_s}")
        if not (math.isfinite(self.init_acc_sigma_m_s2) and self.init_acc_sigma_m_s2 > 0):
            raise ValueError("Singer initial acceleration sigma must be > 0")


_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


def _singer_column(s_s: F64, alpha: float) -> F64:
    """F(s)[:, 2] per axis: how an acceleration impulse at time 0 shows in [p, v, a] after s (rows: samples)."""
    e = np.exp(-alpha * s_s)
    return np.stack([(alpha * s_s - 1.0 + e) / alpha**2, (1.0 - e) / alpha, e], axis=-1)


def singer_fq(dt_s: float, a_max_m_s2: tuple[float, float, float], tau_s: float) -> tuple[F64, F64]:
    """Transition and process noise over dt for the 9-state [p, v, a] (blocks of 3 axes).

    F is Singer's closed form; Q = integral over [0, dt] of q f(s) f(s)^T ds with f(s) = F(s)[:, 2] and
    q = 2 sigma_m^2 / tau_m, by 8-point Gauss-Legendre quadrature (the integrand is smooth: exact to rounding for
    the periods a tracker uses; tests/test_lead.py checks it against Van Loan's matrix exponential)."""
    alpha = 1.0 / tau_s
    e = math.exp(-alpha * dt_s)
    F1 = np.array([[1.0, dt_s, (alpha * dt_s - 1.0 + e) / alpha**2], [0.0, 1.0, (1.0 - e) / alpha], [0.0, 0.0, e]])
    s = 0.5 * dt_s * (_GL_X + 1.0)
    f = _singer_column(s, alpha)
    base = (f.T * (0.5 * dt_s * _GL_W)) @ f  # integral of f f^T
    I3 = np.eye(3)
    F = np.kron(F1, I3)
    Q = np.zeros((9, 9))
    for i, a_max in enumerate(a_max_m_s2):
        q = 2.0 * (a_max * a_max / 3.0) / tau_s
        idx = [i, 3 + i, 6 + i]
        Q[np.ix_(idx, idx)] = q * base
    return F, Q


class SingerTargetEstimator(TargetEstimator):
    """The same interface as `TargetEstimator`; its estimates also carry the acceleration."""

    def __init__(self, params: EstimatorParams, singer: SingerParams | None = None) -> None:
        super().__init__(params)
        self._singer = singer or SingerParams()
        self._kf = _Gaussian(np.zeros((9, 1)), np.eye(9))  # the base's update is H = [I 0] for any state size

    def estimate(self, t_s: float) -> TargetEstimate | None:
        if not self._initialised or not math.isfinite(t_s):
            return None
        dt = t_s - self._t_s
        x = self._kf.x[:, 0]
        P = self._kf.P
        if dt > 0.0:
            F, Q = self._fq(dt)
            x = F @ x
            P = F @ P @ F.T + Q
        elif dt < 0.0:  # backwards: mean only, by the polynomial (no negative process noise)
            a = x[6:]
            x = np.concatenate([x[:3] + dt * x[3:6] + 0.5 * dt * dt * a, x[3:6] + dt * a, a])
            P = P.copy()
        else:
            P = P.copy()
        return TargetEstimate(
            t_s=float(t_s),
            p_ned_m=np.array(x[:3]),
            v_ned_m_s=np.array(x[3:6]),
            P=P[:6, :6].copy(),
            t_last_update_s=self._t_last_update_s,
            a_ned_m_s2=np.array(x[6:]),
            P_a=P[6:, 6:].copy(),
        )

    def _initial_state(self, z: F64, sigma_m: float) -> tuple[F64, F64]:
        vs, acs = self._params.init_vel_sigma_m_s, self._singer.init_acc_sigma_m_s2
        return np.concatenate([z, np.zeros(6)]).reshape(9, 1), np.diag([sigma_m**2] * 3 + [vs**2] * 3 + [acs**2] * 3)

    def _model_fq(self, dt: float) -> tuple[F64, F64]:
        return singer_fq(dt, self._singer.a_max_m_s2, self._singer.maneuver_tau_s)
