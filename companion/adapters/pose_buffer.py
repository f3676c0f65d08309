"""The pursuer's recent telemetry, answering "where was the pursuer at time t" for a frame's capture time.

Position/velocity and attitude arrive as separate telemetry streams with their own timestamps: monotonic seconds, the
time the autopilot sampled them (its MAVLink `time_boot_ms`, mapped onto the companion's clock by `RemoteClock`)
rather than the time they happened to arrive. Each stream is kept in a bounded history and interpolated on its
own: linear for position and velocity, along the shorter arc for the Euler angles. A query slightly after the
newest sample (within `tolerance_s`) extrapolates position with the newest velocity and the attitude at its rate over
the last samples (before the oldest, it holds the oldest); further outside the buffered span the answer is None:
no pose is better than a made-up one.

Pure: no clock, no I/O; not thread-safe by itself (the link guards it with a lock).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import wrap_angle
from companion.core.types import PursuerState

__all__ = ["PoseBuffer", "PoseBufferParams", "RemoteClock"]

F64 = NDArray[np.float64]
RATE_BASELINE_S = 0.015  # the attitude's rate, for a query after the newest sample, is taken over at least this


@dataclass(frozen=True)
class PoseBufferParams:
    history: int = 512  # samples kept per stream (5 s of PX4's 100 Hz ATTITUDE, 17 s of 30 Hz LOCAL_POSITION_NED)
    tolerance_s: float = 0.1  # how far outside the buffered span a query may still be answered

    def __post_init__(self) -> None:
        if self.history < 2:
            raise ValueError(f"pose buffer history must be >= 2 samples, got {self.history}")
        if not (math.isfinite(self.tolerance_s) and self.tolerance_s >= 0):
            raise ValueError(f"pose buffer tolerance must be >= 0 s, got {self.tolerance_s}")


class RemoteClock:
    """Maps the autopilot's timestamps (seconds of its boot clock) onto the companion's monotonic clock.

    A sample's arrival is its sampling time plus the time it spent in transit: on the autopilot's MAVLink queue, the
    wire, MAVSDK's threads and the wait for Python's interpreter lock, a few milliseconds that vary from sample to
    sample. The offset between the two clocks is taken as the smallest (arrival - remote) over the last `window_s`:
    the sample that waited least. What stays is the least transit time, which one-way timestamps cannot see (below a
    millisecond on a serial link or the loopback); the varying part, which stamping on arrival pairs frames with,
    is gone. The offset falls at once (a sample that waited less) but rises no faster than `drift_max_s_s` seconds a
    second, what two clocks can drift apart (crystals, NTP's slew of CLOCK_MONOTONIC: at most 500 ppm): a link that
    delays every sample by 0.5 s, even for minutes, then shows samples 0.5 s old, and the service holds them as
    stale. (Following the window's minimum, as this did, made them look fresh after `window_s`, and a delay over a
    second was taken for the clocks jumping apart.) A remote clock that goes back more than `reset_s` (the autopilot
    rebooted) starts the estimate over. One clock per telemetry stream: each stream's stamps increase, two streams'
    need not interleave in order.

    Pure: the arrival time is passed in."""

    def __init__(self, window_s: float = 2.0, reset_s: float = 1.0, drift_max_s_s: float = 1e-3) -> None:
        if not (math.isfinite(window_s) and window_s > 0 and math.isfinite(reset_s) and reset_s > 0):
            raise ValueError(f"remote clock window and reset must be > 0 s, got {window_s}, {reset_s}")
        if not (math.isfinite(drift_max_s_s) and 0 <= drift_max_s_s < 0.1):
            raise ValueError(f"remote clock drift must be >= 0 and < 0.1 s/s, got {drift_max_s_s}")
        self.window_s = window_s
        self.reset_s = reset_s
        self.drift_max_s_s = drift_max_s_s
        self._win: deque[tuple[float, float]] = deque()  # (remote time, offset), offsets increasing: a sliding min
        self._offset: float | None = None  # the offset in use, and the remote time it was last updated at
        self._t_offset = 0.0
        self.resets = 0

    def to_local(self, t_arrival_s: float, t_remote_s: float) -> float:
        """The monotonic time at which a sample stamped `t_remote_s` by the autopilot was taken; never later than its
        arrival. A missing remote stamp (0, negative or not finite) gives the arrival time."""
        if not (math.isfinite(t_remote_s) and t_remote_s > 0 and math.isfinite(t_arrival_s)):
            return t_arrival_s
        off = t_arrival_s - t_remote_s
        w = self._win
        if w and t_remote_s < w[-1][0] - self.reset_s:
            w.clear()
            self._offset = None
            self.resets += 1
        while w and w[-1][1] >= off:
            w.pop()
        w.append((t_remote_s, off))
        while w[0][0] < t_remote_s - self.window_s:
            w.popleft()
        least = w[0][1]
        if self._offset is None or least <= self._offset:
            self._offset = least
        else:  # the least transit grew: only drift may move the offset up, and only that fast
            rise = self.drift_max_s_s * max(0.0, t_remote_s - self._t_offset)
            self._offset = min(least, self._offset + rise)
        self._t_offset = t_remote_s
        return min(t_arrival_s, t_remote_s + self._offset)


class _Series:
    """Timestamps and row vectors, strictly increasing in time, bounded."""

    def __init__(self, maxlen: int) -> None:
        self.t: deque[float] = deque(maxlen=maxlen)
        self.x: deque[tuple[float, ...]] = deque(maxlen=maxlen)

    def add(self, t_s: float, x: tuple[float, ...]) -> bool:
        if not (math.isfinite(t_s) and all(math.isfinite(v) for v in x)):
            return False
        if self.t and t_s <= self.t[-1]:
            return False  # out of order or duplicate: keep the series monotonic
        self.t.append(t_s)
        self.x.append(x)
        return True

    def bracket(self, t_s: float) -> tuple[int, int, float] | None:
        """Indices (i, j) around t_s and the fraction between them; None if t_s is outside the span."""
        n = len(self.t)
        if n == 0 or t_s < self.t[0] or t_s > self.t[-1]:
            return None
        if n == 1:
            return 0, 0, 0.0
        j = bisect.bisect_left(self.t, t_s)
        if j == 0:
            return 0, 0, 0.0
        i = j - 1
        t0, t1 = self.t[i], self.t[j]
        return i, j, (t_s - t0) / (t1 - t0)


class PoseBuffer:
    def __init__(self, params: PoseBufferParams | None = None) -> None:
        self.params = params or PoseBufferParams()
        self._pv = _Series(self.params.history)
        self._att = _Series(self.params.history)
        self.rejected = 0  # non-finite or out-of-order samples dropped

    # --- input -------------------------------------------------------------------------------------------------
    def add_position_velocity(self, t_s: float, p_ned_m: F64, v_ned_m_s: F64) -> None:
        x = (*(float(v) for v in p_ned_m), *(float(v) for v in v_ned_m_s))
        if len(x) != 6 or not self._pv.add(t_s, x):
            self.rejected += 1

    def add_attitude(self, t_s: float, roll_rad: float, pitch_rad: float, yaw_rad: float) -> None:
        if not self._att.add(t_s, (float(roll_rad), float(pitch_rad), float(yaw_rad))):
            self.rejected += 1

    def add_state(self, s: PursuerState) -> None:
        """A combined sample (e.g. from a simulator) feeds both streams."""
        self.add_position_velocity(s.t_s, s.p_ned_m, s.v_ned_m_s)
        self.add_attitude(s.t_s, s.roll_rad, s.pitch_rad, s.yaw_rad)

    # --- queries -----------------------------------------------------------------------------------------------
    def span(self) -> tuple[float, float] | None:
        """The time span both streams cover, or None while either is empty."""
        if not self._pv.t or not self._att.t:
            return None
        return max(self._pv.t[0], self._att.t[0]), min(self._pv.t[-1], self._att.t[-1])

    def latest(self) -> PursuerState | None:
        """The newest position/velocity sample with the newest attitude, stamped with the position's time."""
        if not self._pv.t or not self._att.t:
            return None
        x = self._pv.x[-1]
        r, p, y = self._att.x[-1]
        return PursuerState(self._pv.t[-1], np.array(x[:3]), np.array(x[3:]), r, p, y)

    def pose_at(self, t_s: float) -> PursuerState | None:
        """The interpolated state at t_s, or None if t_s is outside the buffered span by more than the tolerance."""
        if not math.isfinite(t_s):
            return None
        pv = self._pos_vel_at(t_s)
        att = self._attitude_at(t_s)
        if pv is None or att is None:
            return None
        return PursuerState(t_s, pv[0], pv[1], *att)

    def _pos_vel_at(self, t_s: float) -> tuple[F64, F64] | None:
        s, tol = self._pv, self.params.tolerance_s
        if not s.t or t_s < s.t[0] - tol or t_s > s.t[-1] + tol:
            return None
        b = s.bracket(t_s)
        if b is None:  # within tolerance outside the span: extrapolate with the edge sample's velocity
            k = 0 if t_s < s.t[0] else -1
            x = np.array(s.x[k])
            return x[:3] + x[3:] * (t_s - s.t[k]), x[3:]
        i, j, f = b
        x = (1 - f) * np.array(s.x[i]) + f * np.array(s.x[j])
        return x[:3], x[3:]

    def _attitude_at(self, t_s: float) -> tuple[float, float, float] | None:
        s, tol = self._att, self.params.tolerance_s
        if not s.t or t_s < s.t[0] - tol or t_s > s.t[-1] + tol:
            return None
        b = s.bracket(t_s)
        if b is None and t_s > s.t[-1] and len(s.t) >= 2:
            # after the newest sample: on at the recent rate (a frame is often taken after the newest attitude
            # sample; held, a turning camera's attitude would be that much behind). The rate is taken over at least
            # RATE_BASELINE_S, so that samples close together (whole-millisecond stamps, a burst) do not amplify noise.
            k = len(s.t) - 2
            while k > 0 and s.t[-1] - s.t[k] < RATE_BASELINE_S:
                k -= 1
            f = (t_s - s.t[-1]) / (s.t[-1] - s.t[k])
            r, p, y = (wrap_angle(v + wrap_angle(v - u) * f) for u, v in zip(s.x[k], s.x[-1], strict=True))
            return r, p, y
        if b is None:
            r, p, y = s.x[0] if t_s < s.t[0] else s.x[-1]
            return r, p, y
        i, j, f = b
        a0, a1 = s.x[i], s.x[j]
        r, p, y = (wrap_angle(u + f * wrap_angle(v - u)) for u, v in zip(a0, a1, strict=True))
        return r, p, y

    def __len__(self) -> int:
        return len(self._pv.t)
