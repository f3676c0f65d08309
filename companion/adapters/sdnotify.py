"""systemd notifications (sd_notify) over an AF_UNIX datagram socket: READY=1, WATCHDOG=1, STATUS=..., STOPPING=1.

The environment is read once at start-up (`NotifyEnv.from_environ(os.environ)`) and passed in; without NOTIFY_SOCKET
every call is a silent no-op, so the service runs the same outside systemd. NOTIFY_SOCKET is a filesystem path or an
abstract socket name starting with '@'. WATCHDOG_USEC (set by WatchdogSec=) gives the interval within which systemd
wants WATCHDOG=1; WATCHDOG_PID, if set, must be our pid or the watchdog is not for us.

Sending never blocks (a non-blocking datagram); a failure is counted and remembered, not raised: losing a
notification must not stop the control loop, and systemd's watchdog catches a service that stops notifying.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["NotifyEnv", "SdNotifier"]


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
