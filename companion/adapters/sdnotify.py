"""systemd notifications (sd_notify) over an AF_UNIX datagram socket: READY=1, WATCHDOG=1, STATUS=..., STOPPING=1.

The environment is read once at start-up (`NotifyEnv.from_environ(os.environ)`) and passed in; without NOTIFY_SOCKET
every call is a silent no-op, so the service runs the same outside systemd. NOTIFY_SOCKET is a filesystem path or an
abstract socket name starting with '@'. WATCHDOG_USEC (set by WatchdogSec=) gives the interval within which systemd
wants WATCHDOG=1; WATCHDOG_PID, if set, must be our pid or the watchdog is not for us.

Sending never blocks (a non-blocking datagram); a failure is counted and remembered, not raised: losing a
notification must not stop the control loop, and systemd's watchdog catches a service that stops notifying.
"""

from __future__ import annotations

import collections
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["NotifyEnv", "SdNotifier", "TickRateGate"]


@dataclass(frozen=True)
class NotifyEnv:
    socket_path: str | None  # NOTIFY_SOCKET as given ('@name' = abstract)
    watchdog_usec: int | None  # WATCHDOG_USEC, if the watchdog is on and meant for this process

    @staticmethod
    def from_environ(environ: Mapping[str, str], pid: int | None = None) -> NotifyEnv:
        path = environ.get("NOTIFY_SOCKET") or None
        wd: int | None = None
        raw = environ.get("WATCHDOG_USEC", "")
        if raw.isdigit() and int(raw) > 0:
            wd = int(raw)
            wd_pid = environ.get("WATCHDOG_PID", "")
            if wd_pid and (not wd_pid.isdigit() or int(wd_pid) != (os.getpid() if pid is None else pid)):
                wd = None
        return NotifyEnv(path, wd)

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1: half of WATCHDOG_USEC, as sd_watchdog_enabled(3) advises."""
        return None if self.watchdog_usec is None else self.watchdog_usec / 2e6

    @property
    def watchdog_timeout_s(self) -> float | None:
        return None if self.watchdog_usec is None else self.watchdog_usec / 1e6


class SdNotifier:
    """Sends notifications to systemd; a no-op without NOTIFY_SOCKET. Close it at exit."""

    def __init__(self, env: NotifyEnv) -> None:
        self.env = env
        self.sent = 0
        self.failures = 0
        self.last_error = ""
        self._sock: socket.socket | None = None
        self._addr: str | bytes | None = None
        if env.socket_path:
            path = env.socket_path
            # Abstract namespace: a leading NUL byte instead of '@'.
            self._addr = b"\0" + path[1:].encode() if path.startswith("@") else path
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *assignments: str) -> bool:
        """Send 'KEY=VALUE' lines in one datagram; True if sent (False when disabled or on error)."""
        if self._sock is None or self._addr is None:
            return False
        for a in assignments:
            if "=" not in a or "\n" in a:
                raise ValueError(f"sd_notify: expected one KEY=VALUE line, got {a!r}")
        try:
            self._sock.sendto("\n".join(assignments).encode(), self._addr)
        except OSError as e:
            self.failures += 1
            self.last_error = f"{e.strerror or e}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_one_line(text)}")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def watchdog_trigger(self) -> bool:
        """Ask systemd to act as if the watchdog had expired (WATCHDOG=trigger)."""
        return self.notify("WATCHDOG=trigger")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> SdNotifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _one_line(text: str) -> str:
    return " ".join(text.split())[:200]


class TickRateGate:
    """Decides whether WATCHDOG=1 may be sent: only while the control tick keeps its rate.

    Feed it the monotonic time of every control tick; `healthy(now_s)` is True while, over the last `window_s`, the
    ticks came at >= `min_fraction` x `rate_hz` and the latest tick is no older than `max_gap_periods` periods. A
    frozen or starved loop stops the watchdog, so systemd restarts the service and the autopilot's offboard-loss
    failsafe fires (MAVSDK would otherwise keep re-sending the last setpoint). Pure: time comes in as an argument.
    """

    def __init__(
        self, rate_hz: float, min_fraction: float, window_s: float = 1.0, max_gap_periods: float = 5.0
    ) -> None:
        if not (rate_hz > 0 and 0 < min_fraction <= 1 and window_s > 0 and max_gap_periods >= 1):
            raise ValueError("TickRateGate: rate_hz > 0, 0 < min_fraction <= 1, window_s > 0, max_gap_periods >= 1")
        self.rate_hz = rate_hz
        self.min_fraction = min_fraction
        self.window_s = window_s
        self.max_gap_s = max_gap_periods / rate_hz
        self._ticks: collections.deque[float] = collections.deque()
        self._first_s: float | None = None

    def tick(self, t_s: float) -> None:
        if self._first_s is None:
            self._first_s = t_s
        self._ticks.append(t_s)
        self._trim(t_s)

    def _trim(self, now_s: float) -> None:
        while self._ticks and self._ticks[0] < now_s - self.window_s:
            self._ticks.popleft()

    def rate(self, now_s: float) -> float:
        """Ticks per second over the last window (or since the first tick, if that is shorter)."""
        self._trim(now_s)
        if self._first_s is None:
            return 0.0
        span = min(self.window_s, now_s - self._first_s)
        if span <= 0:
            return 0.0
        return len(self._ticks) / span

    def healthy(self, now_s: float) -> bool:
        if not self._ticks or now_s - self._ticks[-1] > self.max_gap_s:
            return False
        assert self._first_s is not None
        if now_s - self._first_s < self.window_s:
            return True  # not a full window yet: only the gap test applies
        return self.rate(now_s) >= self.min_fraction * self.rate_hz
