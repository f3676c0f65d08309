"""The pose buffer: interpolation between telemetry samples, angle wrap, bounds and bad samples; and the mapping of
the autopilot's timestamps onto the companion's clock (`RemoteClock`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.adapters.pose_buffer import PoseBuffer, PoseBufferParams, RemoteClock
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
    """A frame is often taken after the newest telemetry sample: within the tolerance the pose goes on from it."""
    buf = _filled()
    t_last = 100.0 + 49 * 0.02
    assert buf.pose_at(99.9) is None
    assert buf.pose_at(t_last + 0.2) is None
    s = buf.pose_at(t_last + 0.003 + 0.04)
    assert s is not None
    np.testing.assert_allclose(s.p_ned_m, np.array([1.0, -0.5, 0.2]) * (t_last + 0.043 - 100.0), atol=1e-9)
    # the attitude goes on at the last two samples' rate (1 rad/s), not held at the newest
    assert s.yaw_rad == pytest.approx(t_last + 0.043 - 0.003 - 100.0, abs=1e-9)
    assert (s.roll_rad, s.pitch_rad) == pytest.approx((0.01, -0.02), abs=1e-12)
    assert buf.pose_at(math.nan) is None


def test_the_attitude_rate_is_taken_over_more_than_two_close_samples() -> None:
    """GIVEN a steady 1 rad/s turn sampled at 50 Hz whose newest two samples are 1 ms apart, the newer 0.5 mrad off
    (a burst, whole-millisecond stamps) WHEN a frame 20 ms later asks THEN its yaw is within 1 mrad of the turn, not
    the 0.5 rad/s-off rate the two close samples alone would give."""
    buf = PoseBuffer(PoseBufferParams(tolerance_s=0.05))
    ts = [*(0.02 * k for k in range(10)), 0.181]
    for t in ts:
        buf.add_position_velocity(t, np.zeros(3), np.zeros(3))
        buf.add_attitude(t, 0.0, 0.0, t + (0.0005 if t == 0.181 else 0.0))
    s = buf.pose_at(0.201)
    assert s is not None and s.yaw_rad == pytest.approx(0.201, abs=0.001)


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


# --- RemoteClock -------------------------------------------------------------------------------------------------

BOOT_AT = 1000.0  # the companion's monotonic time at the autopilot's boot


def _stream(clock: RemoteClock, remote: np.ndarray, delay: np.ndarray) -> np.ndarray:
    """Samples taken at `remote` (autopilot time) arriving `delay` later: their mapped times less the true ones."""
    return np.array([clock.to_local(BOOT_AT + r + d, r) - (BOOT_AT + r) for r, d in zip(remote, delay, strict=True)])


def test_the_varying_part_of_the_transit_time_is_removed() -> None:
    """GIVEN 50 Hz samples that wait 0.5 ms plus a random 0-30 ms in transit WHEN mapped THEN after the first 0.5 s
    each lies within 0.5-1.5 ms of when it was taken (the least transit time stays; one-way stamps cannot see it),
    where its arrival is up to 30 ms late; and no mapped time is later than its arrival."""
    rng = np.random.default_rng(3)
    remote = 5.0 + 0.02 * np.arange(300)
    delay = 0.0005 + 0.03 * rng.random(300)
    err = _stream(RemoteClock(), remote, delay)
    assert np.all(err <= delay + 1e-12)
    assert np.all(err[25:] >= 0.0005 - 1e-12) and np.max(err[25:]) < 0.0015
    assert np.mean(delay) > 0.01  # what stamping on arrival would have been off by


def test_a_reboot_of_the_autopilot_starts_the_mapping_over() -> None:
    """GIVEN a synced clock WHEN the autopilot reboots (its time starts again from 0.1 s, 60 s later) THEN the next
    samples map to their true times again, not 60 s off."""
    clock = RemoteClock()
    remote = 30.0 + 0.02 * np.arange(100)
    _stream(clock, remote, np.full(100, 0.002))
    t_reboot = 30.0 + 2.0 + 60.0  # the companion's clock went on; the autopilot's restarts
    after = [clock.to_local(BOOT_AT + t_reboot + r + 0.002, r) - (BOOT_AT + t_reboot + r) for r in (0.1, 0.12, 0.14)]
    assert clock.resets == 1
    assert max(abs(e - 0.002) for e in after) < 1e-9


@pytest.mark.parametrize(("ppm", "seed"), [(100.0, 5), (-200.0, 6)])
def test_the_offset_follows_a_drifting_autopilot_clock(ppm: float, seed: int) -> None:
    """GIVEN an autopilot clock 100 ppm fast (1 ms in 10 s: the offset falls) or 200 ppm slow (it rises 0.2 ms a
    second, within the 1 ms/s that drift may move it up) WHEN mapped over 60 s THEN the error stays within 1 ms of
    the least transit time (the 2 s window's drift plus the window's least random delay), where an offset fixed at
    the start would be 6-12 ms off by the end."""
    remote = 0.02 * np.arange(3000)
    local_true = remote / (1.0 + ppm * 1e-6)
    clock = RemoteClock()
    rng = np.random.default_rng(seed)
    errs = [
        clock.to_local(BOOT_AT + t + 0.001 + 0.01 * rng.random(), r) - (BOOT_AT + t)
        for r, t in zip(remote, local_true, strict=True)
    ]
    assert max(abs(e - 0.001) for e in errs[100:]) < 0.001


@pytest.mark.parametrize("extra_s", [0.3, 0.9, 1.5])
def test_a_link_that_delays_every_sample_shows_them_old_for_as_long_as_it_lasts(extra_s: float) -> None:
    """GIVEN a synced clock (2 ms in transit) WHEN every sample is delayed `extra_s` more, for 20 s THEN each is
    mapped to when it was taken, so it reads `extra_s` old and the service's staleness check holds it. Following the
    window's least transit made them read fresh after its 2 s (0.3, 0.9 s), and a delay over reset_s (1.5 s) was
    taken for a clock jump and restamped fresh at once: the geofence then flew on the pursuer's position of 1.5 s
    before. Once the delay ends the mapping is as before."""
    clock = RemoteClock()
    before = 20.0 + 0.02 * np.arange(500)
    assert np.max(np.abs(_stream(clock, before, np.full(500, 0.002)) - 0.002)) < 1e-9
    during = before[-1] + 0.02 * np.arange(1, 1001)
    err = _stream(clock, during, np.full(1000, 0.002 + extra_s))
    # mapped within 20 ms of the sampling time: the offset rises at most 1 ms/s (clock drift), 20 ms over 20 s
    assert np.all(err >= 0.002 - 1e-9) and np.all(err <= 0.002 + 0.02 + 1e-9), (err.min(), err.max())
    assert clock.resets == 0
    after = during[-1] + 0.02 * np.arange(1, 51)
    assert np.max(np.abs(_stream(clock, after, np.full(50, 0.002)) - 0.002)) < 1e-9


def test_a_sample_without_an_autopilot_time_keeps_its_arrival() -> None:
    clock = RemoteClock()
    assert clock.to_local(12.5, 0.0) == 12.5  # MAVSDK gives 0 when it has no time
    assert clock.to_local(12.6, math.nan) == 12.6
    with pytest.raises(ValueError, match="window"):
        RemoteClock(window_s=0.0)
    with pytest.raises(ValueError, match="drift"):
        RemoteClock(drift_max_s_s=math.inf)
