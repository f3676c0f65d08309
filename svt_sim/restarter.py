"""A restarter that treats a process as systemd treats the unit systemd/svt-companion.service, for the soak.

It reads the unit's own settings (Restart=, RestartSec=, RestartPreventExitStatus=, StartLimitIntervalSec=,
StartLimitBurst=, WatchdogSec=, TimeoutStartSec=, TimeoutStopSec=, NotifyAccess=) and behaves as systemd does with
them (systemd.service(5), systemd.unit(5)):

- it passes NOTIFY_SOCKET and WATCHDOG_USEC and takes notifications only from the main process (NotifyAccess=main,
  checked with the sender's SCM_CREDENTIALS);
- no READY=1 within TimeoutStartSec: SIGTERM, a failure;
- the watchdog is armed at READY=1; no WATCHDOG=1 for WatchdogSec: SIGABRT (WatchdogSignal's default), SIGKILL
  after TimeoutStopSec if it is still there, a failure;
- Restart=on-failure: a non-zero exit (but not one in RestartPreventExitStatus), a death by a signal other than
  SIGHUP / SIGINT / SIGTERM / SIGPIPE, a watchdog or start timeout is restarted after RestartSec; more than
  StartLimitBurst starts within StartLimitIntervalSec and it gives up (the unit's state `failed`);
- every process the main process left behind is killed when it ends (the unit's control group; here its session);
- Nice= is applied from the start (the soak runs as root, as systemd does before it drops to User=).

Every start, notification, failure and restart is recorded with its CLOCK_MONOTONIC time for the soak's report.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Exit", "Restarter", "UnitSettings", "parse_timespan"]

REPO = Path(__file__).resolve().parent.parent
UNIT_FILE = REPO / "systemd" / "svt-companion.service"
_CLEAN_SIGNALS = frozenset({signal.SIGHUP, signal.SIGINT, signal.SIGTERM, signal.SIGPIPE})
_UNITS_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "hr": 3600.0}


def parse_timespan(text: str) -> float:
    """systemd.time(7) time spans as the unit uses them: '2s', '90s', '1min 30s', '120' (seconds)."""
    total = 0.0
    for part in text.split():
        num = part.rstrip("abcdefghijklmnopqrstuvwxyz")
        unit = part[len(num) :] or "s"
        if not num or unit not in _UNITS_S:
            raise ValueError(f"not a systemd time span: {text!r}")
        total += float(num) * _UNITS_S[unit]
    return total


@dataclass(frozen=True)
class UnitSettings:
    restart: str = "no"
    restart_s: float = 0.1
    restart_prevent_exit_status: frozenset[int] = frozenset()
    start_limit_interval_s: float = 10.0
    start_limit_burst: int = 5
    watchdog_s: float = 0.0
    timeout_start_s: float = 90.0
    timeout_stop_s: float = 90.0
    notify_access_main: bool = False
    nice: int = 0

    @staticmethod
    def from_unit(path: Path = UNIT_FILE) -> UnitSettings:
        kv: dict[str, str] = {}
        for line in path.read_text().splitlines():
            line = line.strip()
            if line and not line.startswith(("#", ";", "[")):
                key, _, value = line.partition("=")
                kv[key.strip()] = value.strip()  # the last assignment wins, as in systemd
        d = UnitSettings()
        return UnitSettings(
            restart=kv.get("Restart", d.restart),
            restart_s=parse_timespan(kv["RestartSec"]) if "RestartSec" in kv else d.restart_s,
            restart_prevent_exit_status=frozenset(int(x) for x in kv.get("RestartPreventExitStatus", "").split()),
            start_limit_interval_s=parse_timespan(kv.get("StartLimitIntervalSec", "10s")),
            start_limit_burst=int(kv.get("StartLimitBurst", d.start_limit_burst)),
            watchdog_s=parse_timespan(kv.get("WatchdogSec", "0")),
            timeout_start_s=parse_timespan(kv.get("TimeoutStartSec", "90s")),
            timeout_stop_s=parse_timespan(kv.get("TimeoutStopSec", "90s")),
            notify_access_main=kv.get("NotifyAccess", "") == "main",
            nice=int(kv.get("Nice", "0")),
        )


@dataclass
class Exit:
    """One process of the unit: when it started, got ready, and how it ended."""

    pid: int
    t_start_s: float
    t_ready_s: float | None = None
    t_end_s: float | None = None
    returncode: int | None = None
    result: str = ""  # systemd's: success, exit-code, signal, core-dump, watchdog, timeout
    restarted: bool = False
    watchdog_pings: int = 0
    t_signal_s: float | None = None  # when the watchdog or the start timeout signalled it


@dataclass
class _Notes:
    lines: list[tuple[float, int, str]] = field(default_factory=list)  # (time, sender pid, message)


class Restarter:
    """Runs `argv` as the unit's main process until stop(); restarts it as the unit's settings say."""

    def __init__(
        self,
        argv: list[str],
        log_path: Path,
        notify_dir: Path,
        settings: UnitSettings | None = None,
        env: dict[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.argv = argv
        self.settings = settings or UnitSettings.from_unit()
        self.log_path = log_path
        self.env = dict(os.environ if env is None else env)
        self.clock = clock
        self.processes: list[Exit] = []
        self.failed = False  # the start limit was hit: given up
        self.notes = _Notes()
        self._sock_path = notify_dir / f"notify-{os.getpid()}-{time.monotonic_ns()}"
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(str(self._sock_path))
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self._sock.settimeout(0.05)
        self._proc: subprocess.Popen[bytes] | None = None
        self._current: Exit | None = None
        self._last_ping = -1.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="restarter", daemon=True)

    # --- the caller's side ---------------------------------------------------------------------------------------
    def start(self) -> None:
        self._spawn()
        self._thread.start()

    @property
    def pid(self) -> int | None:
        with self._lock:
            return self._proc.pid if self._proc is not None and self._proc.poll() is None else None

    @property
    def current(self) -> Exit | None:
        with self._lock:
            return self._current

    def stop(self, timeout_s: float | None = None) -> int | None:
        """`systemctl stop`: SIGTERM, SIGKILL after TimeoutStopSec; no restart. Returns the last exit code."""
        self._stopping = True
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(self.settings.timeout_stop_s if timeout_s is None else timeout_s)
            except subprocess.TimeoutExpired:
                self._kill_group(proc)
                proc.wait(5)
        self._stop.set()
        self._thread.join(10.0)
        self._sock.close()
        with contextlib.suppress(OSError):
            self._sock_path.unlink()
        return None if proc is None else proc.returncode

    # --- the unit ------------------------------------------------------------------------------------------------
    def _spawn(self) -> None:
        env = dict(self.env, NOTIFY_SOCKET=str(self._sock_path))
        if self.settings.watchdog_s > 0:
            env["WATCHDOG_USEC"] = str(round(self.settings.watchdog_s * 1e6))
        # Nice= as systemd applies it: from the first instruction, so every thread the service starts inherits it
        rel = self.settings.nice - os.getpriority(os.PRIO_PROCESS, 0)  # nice(1) adds to the caller's niceness
        argv = ["nice", "-n", str(rel), *self.argv] if rel else self.argv
        with self.log_path.open("ab") as log:
            log.write(f"--- restarter: start at {self.clock():.3f}\n".encode())
            log.flush()
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        with self._lock:
            self._proc = proc
            self._current = Exit(proc.pid, self.clock())
            self.processes.append(self._current)
        self._last_ping = -1.0

    def _starts_within_limit(self, now: float) -> bool:
        recent = [p for p in self.processes if now - p.t_start_s < self.settings.start_limit_interval_s]
        return len(recent) < self.settings.start_limit_burst

    def _receive(self) -> None:
        try:
            data, anc, _flags, _addr = self._sock.recvmsg(4096, socket.CMSG_SPACE(12))
        except TimeoutError:
            return
        except OSError:
            return
        pid = -1
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS and len(payload) >= 12:
                pid = struct.unpack("iII", payload[:12])[0]
        now = self.clock()
        cur = self._current
        text = data.decode(errors="replace")
        self.notes.lines.append((now, pid, text))
        if cur is None or (self.settings.notify_access_main and pid != cur.pid):
            return  # NotifyAccess=main: another process's notification is ignored
        for line in text.split("\n"):
            if line == "READY=1" and cur.t_ready_s is None:
                cur.t_ready_s = now
                self._last_ping = now  # the watchdog is armed once start-up is complete
            elif line == "WATCHDOG=1":
                cur.watchdog_pings += 1
                self._last_ping = now

    def _kill_group(self, proc: subprocess.Popen[bytes], sig: int = signal.SIGKILL) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)

    def _run(self) -> None:
        s = self.settings
        t_abort: float | None = None
        result = ""
        while not self._stop.is_set():
            self._receive()
            proc, cur = self._proc, self._current
            if proc is None or cur is None:
                continue
            now = self.clock()
            code = proc.poll()
            if code is None:
                if self._stopping:
                    continue
                if cur.t_ready_s is None and now - cur.t_start_s > s.timeout_start_s and not result:
                    result = "timeout"
                    proc.send_signal(signal.SIGTERM)
                    t_abort = cur.t_signal_s = now
                elif (
                    s.watchdog_s > 0
                    and cur.t_ready_s is not None
                    and not result
                    and now - self._last_ping > s.watchdog_s
                ):
                    result = "watchdog"
                    proc.send_signal(signal.SIGABRT)
                    t_abort = cur.t_signal_s = now
                if t_abort is not None and now - t_abort > s.timeout_stop_s:
                    self._kill_group(proc)
                continue
            # the main process ended: the rest of its group goes with it
            self._kill_group(proc)
            cur.t_end_s, cur.returncode = now, code
            if not result:
                if code == 0 or (code < 0 and -code in _CLEAN_SIGNALS):
                    result = "success"  # SIGTERM and the like are a clean end to systemd
                elif code > 0:
                    result = "exit-code"
                else:
                    result = "core-dump" if -code in (signal.SIGABRT, signal.SIGSEGV, signal.SIGQUIT) else "signal"
            cur.result = result
            clean = code == 0 or (code < 0 and -code in _CLEAN_SIGNALS and result not in ("watchdog", "timeout"))
            restart = (
                s.restart in ("on-failure", "always")
                and not self._stopping
                and not (code > 0 and code in s.restart_prevent_exit_status)
                and (not clean or s.restart == "always")
            )
            with self._lock:
                self._proc = None
            result, t_abort = "", None
            if not restart:
                continue
            if self._stop.wait(s.restart_s) or self._stopping:
                continue
            if not self._starts_within_limit(self.clock()):
                self.failed = True
                continue
            cur.restarted = True
            self._spawn()
