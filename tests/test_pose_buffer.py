"""The pose buffer: interpolation between telemetry samples, angle wrap, bounds and bad samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.adapters.pose_buffer import PoseBuffer, PoseBufferParams
from companion.core.types import PursuerState


def _filled(n: int = 50, dt: float = 0.02, t0: float = 100.0) -> PoseBuffer:
    """Constant velocity (1, -0.5, 0.2) m/s from the origin, yaw turning at 1 rad/s."""
    buf = PoseBuffer(PoseBufferParams(history=64, tolerance_s=0.05))
    v = np.array([1.0, -0.5, 0.2])
    for k in range(n):
        t = t0 + k * dt
        buf.add_position_velocity(t, v * (t - t0), v)
        buf.add_attitude(t + 0.003, 0.01, -0.02, (t - t0) * 1.0)  # attitude stamped a little later
    return buf


def test_linear_interpolation_between_samples() -> None:
    buf = _filled()
    s = buf.pose_at(100.511)
    assert isinstance(s, PursuerState)
    np.testing.assert_allclose(s.p_ned_m, np.array([1.0, -0.5, 0.2]) * 0.511, atol=1e-12)
    np.testing.assert_allclose(s.v_ned_m_s, [1.0, -0.5, 0.2])
    assert s.yaw_rad == pytest.approx(0.511 - 0.003, abs=1e-9)
    assert s.t_s == 100.511


def test_yaw_interpolates_along_the_short_arc_across_pi() -> None:
    buf = PoseBuffer()
    for t, yaw in ((0.0, math.pi - 0.1), (1.0, -math.pi + 0.1)):
        buf.add_position_velocity(t, np.zeros(3), np.zeros(3))
        buf.add_attitude(t, 0.0, 0.0, yaw)
    s = buf.pose_at(0.5)
    assert s is not None
    assert abs(abs(s.yaw_rad) - math.pi) < 1e-9  # through pi, not through 0


def test_outside_the_span_beyond_tolerance_is_none_and_within_extrapolates() -> None:
    buf = _filled()
    t_last = 100.0 + 49 * 0.02
    assert buf.pose_at(99.9) is None
    assert buf.pose_at(t_last + 0.2) is None
    s = buf.pose_at(t_last + 0.003 + 0.04)
    assert s is not None
    np.testing.assert_allclose(s.p_ned_m, np.array([1.0, -0.5, 0.2]) * (t_last + 0.043 - 100.0), atol=1e-9)
    assert buf.pose_at(math.nan) is None


def test_history_is_bounded() -> None:
    buf = _filled(n=200)
    assert len(buf) == 64
    span = buf.span()
    assert span is not None and span[0] > 100.0 + 100 * 0.02
    assert buf.pose_at(100.5) is None  # dropped from the history


def test_non_finite_and_out_of_order_samples_are_rejected() -> None:
    buf = _filled(n=5)
    buf.add_position_velocity(200.0, np.array([math.nan, 0, 0]), np.zeros(3))
    buf.add_position_velocity(100.0, np.zeros(3), np.zeros(3))  # older than the newest
    buf.add_attitude(200.0, 0.0, math.inf, 0.0)
    assert buf.rejected == 3
    latest = buf.latest()
    assert latest is not None and latest.t_s == pytest.approx(100.08)


def test_empty_buffer_answers_none() -> None:
    buf = PoseBuffer()
    assert buf.pose_at(0.0) is None and buf.latest() is None and buf.span() is None


def test_bad_params_rejected() -> None:
    with pytest.raises(ValueError, match="history"):
        PoseBufferParams(history=1)
    with pytest.raises(ValueError, match="tolerance"):
        PoseBufferParams(tolerance_s=-1.0)
