"""The target filter with acceleration: a Singer manoeuvre model on [p, v, a] in NED.

Why: the constant-velocity filter (estimator.py) lags a manoeuvring target, by v_err ~ a * its velocity time constant,
and the tracker cannot feed forward an acceleration it does not estimate. Singer's model (R. A. Singer, IEEE Trans.
AES-6, 1970) treats the acceleration as a first-order Markov process, a' = -a / tau_m + w, whose stationary standard
deviation sigma_m is tied to the target's maximum acceleration: sigma_m^2 = a_max^2 / 3 (Singer's choice for an
acceleration spread evenly over [-a_max, a_max]). The white noise w has spectral density 2 sigma_m^2 / tau_m. As
tau_m grows the model tends to constant acceleration; as it shrinks, to constant velocity.

Discretisation: F = expm(A dt) and Q by Van Loan's method (exact for the linear model), cached per dt like the CV
filter. Gating, re-initialisation, out-of-order rejection and counters are the CV filter's (`TargetEstimator`), whose
update works for any state of the form [p, ...] measured through H = [I 0].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray
from scipy.linalg import expm

from companion.core.estimator import _CACHE_MAX, TargetEstimator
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


def singer_fq(dt_s: float, a_max_m_s2: tuple[float, float, float], tau_s: float) -> tuple[F64, F64]:
    """Transition and process noise over dt for the 9-state [p, v, a] (axis-major blocks of 3), Van Loan."""
    F = np.zeros((9, 9))
    Q = np.zeros((9, 9))
    for i, a_max in enumerate(a_max_m_s2):
        A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau_s]])
        Qc = np.zeros((3, 3))
        Qc[2, 2] = 2.0 * (a_max * a_max / 3.0) / tau_s
        M = np.zeros((6, 6))
        M[:3, :3] = -A
        M[:3, 3:] = Qc
        M[3:, 3:] = A.T
        E = expm(M * dt_s)
        Fi = E[3:, 3:].T
        Qi = Fi @ E[:3, 3:]
        idx = [i, 3 + i, 6 + i]
        F[np.ix_(idx, idx)] = Fi
        Q[np.ix_(idx, idx)] = 0.5 * (Qi + Qi.T)
    return F, Q


class SingerTargetEstimator(TargetEstimator):
    """The same interface as `TargetEstimator`; its estimates also carry the acceleration."""

    def __init__(self, params: EstimatorParams, singer: SingerParams | None = None) -> None:
        super().__init__(params)
        self._singer = singer or SingerParams()
        self._kf = KalmanFilter(dim_x=9, dim_z=3)
        self._kf.H = np.hstack([np.eye(3), np.zeros((3, 6))])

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

    def _initialise(self, z: F64, sigma_m: float, t_s: float) -> None:
        self._kf.x = np.concatenate([z, np.zeros(6)]).reshape(9, 1)
        vs, acs = self._params.init_vel_sigma_m_s, self._singer.init_acc_sigma_m_s2
        self._kf.P = np.diag([sigma_m**2] * 3 + [vs**2] * 3 + [acs**2] * 3)
        self._initialised = True
        self._t_s = t_s
        self._t_last_update_s = t_s
        self._gate_streak = 0

    def _fq(self, dt: float) -> tuple[F64, F64]:
        key = round(dt * 1e6)
        cached = self._fq_cache.get(key)
        if cached is not None:
            return cached
        F, Q = singer_fq(key * 1e-6, self._singer.a_max_m_s2, self._singer.maneuver_tau_s)
        if len(self._fq_cache) >= _CACHE_MAX:
            self._fq_cache.clear()
        self._fq_cache[key] = (F, Q)
        return F, Q
