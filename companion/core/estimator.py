"""Kalman filter on the target's NED position and velocity, with outlier gating and prediction between detections.

Model: constant velocity driven by piecewise-constant white acceleration of standard deviation
`EstimatorParams.accel_noise_m_s2` per axis; the measurement is the position, with isotropic noise whose standard
deviation grows with the square of the range (PnP depth error), floored at `meas_sigma_min_m`.

Time is only ever an argument (the capture time of a detection, the time of a query); the filter keeps the time its
state refers to and never moves backwards.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from companion.core.params import EstimatorParams
from companion.core.types import TargetEstimate, TargetObservation

__all__ = ["EstimatorCounters", "TargetEstimator", "UpdateResult"]

F64 = NDArray[np.float64]

_H: F64 = np.hstack([np.eye(3), np.zeros((3, 3))])
_EYE3: F64 = np.eye(3)
_CACHE_MAX = 256  # distinct dt values kept; frame and tick periods repeat, so this rarely overflows


def _mahalanobis2_3(y: F64, S: F64) -> float:
    """y^T S^-1 y for a symmetric 3x3 S, by the adjugate: a few microseconds instead of a LAPACK call."""
    a, b, c = float(S[0, 0]), float(S[0, 1]), float(S[0, 2])
    d, e, f = float(S[1, 1]), float(S[1, 2]), float(S[2, 2])
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not det > 0.0:
        return math.inf
    D, E, G = a * f - c * c, b * c - a * e, a * d - b * b
    y0, y1, y2 = float(y[0]), float(y[1]), float(y[2])
    q = A * y0 * y0 + D * y1 * y1 + G * y2 * y2 + 2.0 * (B * y0 * y1 + C * y0 * y2 + E * y1 * y2)
    return q / det


def _inv_sym3(S: F64) -> F64:
    """Inverse of a symmetric positive-definite 3x3 by the adjugate (S = H P H^T + R, R > 0)."""
    a, b, c = float(S[0, 0]), float(S[0, 1]), float(S[0, 2])
    d, e, f = float(S[1, 1]), float(S[1, 2]), float(S[2, 2])
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not det > 0.0:
        return np.asarray(np.linalg.inv(S), dtype=np.float64)  # raises LinAlgError as filterpy's own inverse would
    D, E, G = a * f - c * c, b * c - a * e, a * d - b * b
    k = 1.0 / det
    return np.array([[A * k, B * k, C * k], [B * k, D * k, E * k], [C * k, E * k, G * k]])


class UpdateResult(enum.Enum):
    FUSED = "fused"
    INITIALISED = "initialised"  # first detection, or a re-initialisation (stale estimate, target really moved)
    REJECTED_GATE = "rejected_gate"  # far outside the predicted covariance: counted, not fused
    REJECTED_OLD = "rejected_old"  # captured before the filter's time
    REJECTED_INVALID = "rejected_invalid"  # NaN / inf position, range or time


@dataclass(frozen=True, slots=True)
class EstimatorCounters:
    fused: int = 0
    rejected_gate: int = 0
    rejected_old: int = 0
    rejected_invalid: int = 0
    resets: int = 0  # re-initialisations after the first one (stale estimate or repeated gate rejections)


class TargetEstimator:
    """One target, one filter. `update` with each observation, `estimate` at any later time (pure query)."""

    def __init__(self, params: EstimatorParams) -> None:
        self._params = params
        self._kf = KalmanFilter(dim_x=6, dim_z=3)
        self._kf.H = _H.copy()
        self._kf.inv = _inv_sym3  # filterpy lets the inverse be replaced; S is always a symmetric 3x3 here
        self._fq_cache: dict[int, tuple[F64, F64]] = {}
        self._initialised = False
        self._t_s = -math.inf  # the time the filter's state refers to
        self._t_last_update_s = -math.inf
        self._gate_streak = 0
        self._fused = 0
        self._rejected_gate = 0
        self._rejected_old = 0
        self._rejected_invalid = 0
        self._resets = 0

    # -- public API --------------------------------------------------------------------------------------------------

    @property
    def counters(self) -> EstimatorCounters:
        return EstimatorCounters(
            fused=self._fused,
            rejected_gate=self._rejected_gate,
            rejected_old=self._rejected_old,
            rejected_invalid=self._rejected_invalid,
            resets=self._resets,
        )

    @property
    def initialised(self) -> bool:
        return self._initialised

    def reset(self) -> None:
        """Forget the target (the counters, being statistics of the run, are kept)."""
        self._initialised = False
        self._t_s = -math.inf
        self._t_last_update_s = -math.inf
        self._gate_streak = 0

    def meas_sigma_m(self, range_m: float) -> float:
        p = self._params
        return max(p.meas_sigma_min_m, p.meas_sigma_m * range_m * range_m)

    def update(self, obs: TargetObservation) -> UpdateResult:
        z = np.asarray(obs.p_ned_m, dtype=np.float64).reshape(3)
        t = float(obs.t_capture_s)
        z0, z1, z2 = float(z[0]), float(z[1]), float(z[2])
        finite = math.isfinite(t) and math.isfinite(z0) and math.isfinite(z1) and math.isfinite(z2)
        if not (finite and math.isfinite(obs.range_m) and obs.range_m >= 0):
            self._rejected_invalid += 1
            return UpdateResult.REJECTED_INVALID
        sigma = self.meas_sigma_m(float(obs.range_m))

        if not self._initialised:
            self._initialise(z, sigma, t)
            return UpdateResult.INITIALISED
        if t < self._t_s:
            self._rejected_old += 1
            return UpdateResult.REJECTED_OLD
        if t - self._t_last_update_s > self._params.reset_after_s:
            self._resets += 1
            self._initialise(z, sigma, t)
            return UpdateResult.INITIALISED

        if t > self._t_s:
            F, Q = self._fq(t - self._t_s)
            self._kf.predict(F=F, Q=Q)
            self._t_s = t
        R = _EYE3 * (sigma * sigma)
        x = self._kf.x
        y = z - x[:3, 0]
        d2 = _mahalanobis2_3(y, self._kf.P[:3, :3] + R)
        if not math.isfinite(d2) or d2 > self._params.gate_chi2:
            if self._gate_streak >= self._params.max_gate_rejections:
                # This many detections in a row disagree with the prediction: the target really moved.
                self._resets += 1
                self._initialise(z, sigma, t)
                return UpdateResult.INITIALISED
            self._gate_streak += 1
            self._rejected_gate += 1
            return UpdateResult.REJECTED_GATE

        self._kf.update(z.reshape(3, 1), R=R)
        self._gate_streak = 0
        self._t_last_update_s = t
        self._fused += 1
        return UpdateResult.FUSED

    def estimate(self, t_s: float) -> TargetEstimate | None:
        """The filter's prediction to t_s, without changing the filter. None before the first detection.

        A query before the filter's time extrapolates the mean backwards and keeps the covariance (no negative Q).
        """
        if not self._initialised or not math.isfinite(t_s):
            return None
        x = self._kf.x[:, 0]
        dt = t_s - self._t_s
        P = self._kf.P.copy()
        if dt > 0.0:
            # F P F^T for F = [[I, dt I], [0, I]] by rows then columns, far cheaper than two 6x6 products.
            P[:3, :] += dt * P[3:, :]
            P[:, :3] += dt * P[:, 3:]
            P += self._fq(dt)[1]
        return TargetEstimate(
            t_s=float(t_s),
            p_ned_m=x[:3] + dt * x[3:],  # backwards for dt < 0: mean only, no negative process noise
            v_ned_m_s=x[3:].copy(),
            P=P,
            t_last_update_s=self._t_last_update_s,
        )

    # -- internals ---------------------------------------------------------------------------------------------------

    def _initialise(self, z: F64, sigma_m: float, t_s: float) -> None:
        self._kf.x = np.concatenate([z, np.zeros(3)]).reshape(6, 1)
        vs = self._params.init_vel_sigma_m_s
        self._kf.P = np.diag([sigma_m**2] * 3 + [vs**2] * 3)
        self._initialised = True
        self._t_s = t_s
        self._t_last_update_s = t_s
        self._gate_streak = 0

    def _fq(self, dt: float) -> tuple[F64, F64]:
        # Keyed by whole microseconds: float time makes equal periods differ in the last bits, and a 0.5 us error
        # in dt is far below anything the model resolves.
        key = round(dt * 1e6)
        cached = self._fq_cache.get(key)
        if cached is not None:
            return cached
        dt = key * 1e-6
        F = np.eye(6)
        F[0:3, 3:6] = np.eye(3) * dt
        # Piecewise-constant white acceleration: G = [dt^2/2, dt] per axis, Q = G G^T sigma_a^2.
        q = self._params.accel_noise_m_s2**2
        q_pp = q * dt**4 / 4.0
        q_pv = q * dt**3 / 2.0
        q_vv = q * dt**2
        Q = np.zeros((6, 6))
        Q[0:3, 0:3] = np.eye(3) * q_pp
        Q[0:3, 3:6] = np.eye(3) * q_pv
        Q[3:6, 0:3] = np.eye(3) * q_pv
        Q[3:6, 3:6] = np.eye(3) * q_vv
        if len(self._fq_cache) >= _CACHE_MAX:
            self._fq_cache.clear()
        self._fq_cache[key] = (F, Q)
        return F, Q
