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
from numpy.typing import NDArray

from companion.core.params import EstimatorParams
from companion.core.types import TargetEstimate, TargetObservation

__all__ = ["EstimatorCounters", "TargetEstimator", "UpdateResult"]

F64 = NDArray[np.float64]


@dataclass
class _Gaussian:
    """The filter's state: mean x (6x1) and covariance P (6x6), and the gain and S^-1 of the last update.

    The fields and `predict` are filterpy's KalmanFilter's (tests/test_estimator.py checks both steps against it),
    without its import: filterpy.kalman pulls in scipy.stats, which was most of the service's start-up time."""

    x: F64
    P: F64
    K: F64 | None = None
    SI: F64 | None = None

    def predict(self, F: F64, Q: F64) -> None:
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q


_CACHE_MAX = 256  # distinct dt values kept; frame and tick periods repeat, so this rarely overflows


def _inv_sym3(
    a: float, b: float, c: float, d: float, e: float, f: float
) -> tuple[F64, float, float, float, float, float, float] | None:
    """Inverse of the symmetric 3x3 [[a b c] [b d e] [c e f]] by the adjugate (a few microseconds instead of a LAPACK
    call), with its six distinct entries as floats for the gate; None unless positive definite."""
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not (det > 0.0 and math.isfinite(det)):
        return None
    k = 1.0 / det
    A, B, C = A * k, B * k, C * k
    D, E, G = (a * f - c * c) * k, (b * c - a * e) * k, (a * d - b * b) * k
    return np.array([[A, B, C], [B, D, E], [C, E, G]]), A, B, C, D, E, G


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
        self._kf = _Gaussian(np.zeros((6, 1)), np.eye(6))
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
        z0, z1, z2 = z.tolist()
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
        kf = self._kf
        P = kf.P
        # S = H P H^T + R with H = [I 0] and R = sigma^2 I
        r2 = sigma * sigma
        (a, b, c), (_, d, e), (_, _, f) = P[:3, :3].tolist()
        x0, x1, x2 = kf.x[:3, 0].tolist()
        y0, y1, y2 = z0 - x0, z1 - x1, z2 - x2
        inv = _inv_sym3(a + r2, b, c, d + r2, e, f + r2)
        d2 = math.inf
        if inv is not None:
            _, A, B, C, D, E, G = inv
            d2 = A * y0 * y0 + D * y1 * y1 + G * y2 * y2 + 2.0 * (B * y0 * y1 + C * y0 * y2 + E * y1 * y2)
        if not math.isfinite(d2) or d2 > self._params.gate_chi2:
            if self._gate_streak >= self._params.max_gate_rejections:
                # This many detections in a row disagree with the prediction: the target really moved.
                self._resets += 1
                self._initialise(z, sigma, t)
                return UpdateResult.INITIALISED
            self._gate_streak += 1
            self._rejected_gate += 1
            return UpdateResult.REJECTED_GATE

        assert inv is not None
        # filterpy's update, specialised to H = [I 0]: the same gain and posterior (tests/test_estimator.py checks
        # it against KalmanFilter.update), without the generic 6x6 products that cost a quarter of the geometric
        # simulator's time per frame. P - K S K^T = P - K P[:3, :] since K S = P H^T; its asymmetry stays at
        # rounding level (filterpy's Joseph form is not exactly symmetric either), and only P's upper triangle is
        # read for S.
        K = P[:, :3] @ inv[0]
        kf.x = kf.x + K @ np.array([[y0], [y1], [y2]])
        kf.P = P - K @ P[:3, :]
        kf.K, kf.SI = K, inv[0]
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
        x = self._kf.x[:, 0].tolist()
        dt = t_s - self._t_s
        P = self._kf.P
        if dt > 0.0:
            F, Q = self._fq(dt)
            P = F @ P @ F.T + Q  # two 6x6 products: at this size cheaper than structured slicing
        else:
            P = P.copy()
        return TargetEstimate(
            t_s=float(t_s),
            # backwards for dt < 0: mean only, no negative process noise
            p_ned_m=np.array([x[0] + dt * x[3], x[1] + dt * x[4], x[2] + dt * x[5]]),
            v_ned_m_s=np.array(x[3:]),
            P=P,
            t_last_update_s=self._t_last_update_s,
        )

    # -- internals ---------------------------------------------------------------------------------------------------

    def _initial_state(self, z: F64, sigma_m: float) -> tuple[F64, F64]:
        """The state and covariance a first detection starts from (the Singer filter adds the acceleration)."""
        vs = self._params.init_vel_sigma_m_s
        return np.concatenate([z, np.zeros(3)]).reshape(6, 1), np.diag([sigma_m**2] * 3 + [vs**2] * 3)

    def _model_fq(self, dt: float) -> tuple[F64, F64]:
        """The model's transition and process noise over dt (uncached)."""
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
        return F, Q

    def _initialise(self, z: F64, sigma_m: float, t_s: float) -> None:
        self._kf.x, self._kf.P = self._initial_state(z, sigma_m)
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
        F, Q = self._model_fq(key * 1e-6)
        if len(self._fq_cache) >= _CACHE_MAX:
            self._fq_cache.clear()
        self._fq_cache[key] = (F, Q)
        return F, Q
