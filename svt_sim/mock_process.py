"""Start px4-sitl-mock as a subprocess on free ports and talk to its control port (a helper for tests).

with start_mock("--scenario", "ellip") as mock:
    mock.mavlink_port        # connect MAVSDK with udpout://127.0.0.1:<port>
    mock.camera              # ("127.0.0.1", port) or None
    mock.state()             # ground truth: position, mode, armed, counters
    mock.control("camera stop")
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["INSTALL_PX4_PARAMS", "MockProcess", "free_udp_port", "start_mock"]

# What docs/install.md has a vehicle set before its first flight (PX4's defaults otherwise): the offboard-loss
# failsafe holds (COM_OBL_RC_ACT 5) instead of handing a vehicle without RC to NAV_RCL_ACT's Return. The pre-flight
# check refuses PX4's default; the mock keeps PX4's defaults unless told, so tests start it with these.
INSTALL_PX4_PARAMS: tuple[str, ...] = ("COM_OBL_RC_ACT=5",)


def free_udp_port() -> int:
    """A UDP port free right now (for a client that must listen, e.g. MAVSDK's udpin)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _host_port(url: str) -> tuple[str, int]:
    rest = url.split("://", 1)[1]
    host, _, port = rest.rpartition(":")
    return host, int(port)


@dataclass
class MockProcess:
    proc: subprocess.Popen[bytes]
    endpoints: dict[str, str]

    @property
    def mavlink_port(self) -> int:
        return _host_port(self.endpoints["mavlink"])[1]

    @property
    def mavsdk_url(self) -> str:
        return f"udpout://127.0.0.1:{self.mavlink_port}"

    @property
    def camera(self) -> tuple[str, int] | None:
        return _host_port(self.endpoints["camera"]) if "camera" in self.endpoints else None

    def control(self, command: str, timeout_s: float = 2.0) -> dict[str, Any]:
        with socket.create_connection(_host_port(self.endpoints["control"]), timeout=timeout_s) as s:
            s.sendall(command.encode() + b"\n")
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        reply: dict[str, Any] = json.loads(buf)
        if not reply.get("ok"):
            raise RuntimeError(f"mock refused {command!r}: {reply.get('error')}")
        return reply

    def state(self) -> dict[str, Any]:
        return self.control("state")

    def wait_for(self, pred: Any, timeout_s: float, poll_s: float = 0.05) -> dict[str, Any]:
        """Poll the state until pred(state) holds; returns that state or raises TimeoutError with the last one."""
        deadline = time.monotonic() + timeout_s
        st = self.state()
        while not pred(st):
            if time.monotonic() > deadline:
                raise TimeoutError(f"condition not met within {timeout_s} s; last state {st}")
            time.sleep(poll_s)
            st = self.state()
        return st

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return int(self.proc.returncode)


@contextlib.contextmanager
def start_mock(
    *args: str, timeout_s: float = 15.0, bind: bool = True, px4_params: Sequence[str] = INSTALL_PX4_PARAMS
) -> Iterator[MockProcess]:
    """The mock on a free UDP port (plus free camera and control ports); stopped on exit.

    bind=False leaves the networking to args (e.g. "--target", "127.0.0.1:PORT": PX4 SITL's way). px4_params are
    NAME=VALUE parameters set at boot (default: the install guide's; () keeps all of PX4's defaults)."""
    params = [a for p in px4_params for a in ("--param", p)]
    cmd = [sys.executable, "-m", "px4_sitl_mock.cli", *(["--bind", "127.0.0.1:0"] if bind else []), *params, *args]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # a file, not a pipe: a chatty mock can never block on a full pipe
    err_file = tempfile.TemporaryFile()  # noqa: SIM115 (closed in the finally below)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_file, env=env)
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    line = b""
    while not line.endswith(b"\n"):
        remaining = deadline - time.monotonic()
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, remaining))
        if not ready:
            proc.kill()
            proc.wait(timeout=5)
            proc.stdout.close()
            err_file.close()
            raise TimeoutError(f"mock did not print its endpoints within {timeout_s} s")
        chunk = os.read(proc.stdout.fileno(), 4096)
        if not chunk:
            proc.wait(timeout=5)
            proc.stdout.close()
            err_file.seek(0)
            err = err_file.read().decode(errors="replace")
            err_file.close()
            raise RuntimeError(f"mock exited before it was ready: {err.strip()}")
        line += chunk
    mock = MockProcess(proc, json.loads(line.decode()))
    try:
        yield mock
    finally:
        mock.stop()
        err_file.close()
