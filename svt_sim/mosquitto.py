"""A real Mosquitto broker for tests: a free loopback port, its files in a tmp directory, optional users and TLS.

    from mosquitto import Mosquitto, mosquitto_available
    with Mosquitto(tmp_path, users={"svt": "secret"}, tls=True) as broker:
        broker.port, broker.ca_file ...
        broker.stop(); broker.start()     # same port, e.g. to test reconnection
        broker.pause(); broker.resume()   # SIGSTOP / SIGCONT: a broker that stalls but keeps its sockets
    Mosquitto(tmp_path, persistence=True)  # sessions and queued messages survive stop(); start()
    Mosquitto(tmp_path, max_packet_size=0)  # no packet size limit (default MAX_PACKET_SIZE, as in docs/mqtt.md)

The port is picked free by binding port 0; if another process takes it before Mosquitto binds, `start` retries on a
new port (only the first start; a restart keeps its port and retries binding it for a few seconds).
"""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path
from types import TracebackType

__all__ = ["MAX_PACKET_SIZE", "MOSQUITTO", "Mosquitto", "free_port", "mosquitto_available"]

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None)
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd")
OPENSSL = shutil.which("openssl")
# The broker's limit docs/mqtt.md recommends: the broker disconnects a client that sends a larger packet, so a huge
# command never reaches the vehicle, whose MQTT client would otherwise read all of it on the service's event loop.
MAX_PACKET_SIZE = 65536


def mosquitto_available() -> bool:
    return MOSQUITTO is not None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _make_tls(d: Path) -> tuple[Path, Path, Path]:
    """A throw-away CA and a server certificate for 127.0.0.1 / localhost."""
    if OPENSSL is None:
        raise RuntimeError("openssl is needed for a TLS broker")
    ca_key, ca_crt = d / "ca.key", d / "ca.crt"
    srv_key, srv_csr, srv_crt = d / "server.key", d / "server.csr", d / "server.crt"
    ext = d / "server.ext"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n")

    def run(*args: str) -> None:
        subprocess.run([OPENSSL, *args], check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out", str(ca_crt), "-days", "2",
        "-subj", "/CN=svt-test-ca")  # fmt: skip
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(srv_key), "-out", str(srv_csr), "-subj", "/CN=localhost")
    run("x509", "-req", "-in", str(srv_csr), "-CA", str(ca_crt), "-CAkey", str(ca_key), "-CAcreateserial",
        "-out", str(srv_crt), "-days", "2", "-extfile", str(ext))  # fmt: skip
    return ca_crt, srv_crt, srv_key


class Mosquitto:
    def __init__(
        self,
        tmp_dir: Path,
        *,
        users: dict[str, str] | None = None,
        tls: bool = False,
        port: int | None = None,
        persistence: bool = False,
        max_packet_size: int = MAX_PACKET_SIZE,
    ) -> None:
        if MOSQUITTO is None:
            raise RuntimeError("mosquitto is not installed (Debian package mosquitto)")
        self.dir = Path(tmp_dir) / f"mosquitto-{os.getpid()}-{time.monotonic_ns()}"
        self.dir.mkdir(parents=True)
        self.users = dict(users or {})
        self.tls = tls
        self.persistence = persistence  # sessions, queued QoS 1 messages and retained ones survive a restart
        self.max_packet_size = max_packet_size  # 0: no limit
        self.port = port or free_port()
        self._fixed_port = port is not None
        self._started_once = False
        self.host = "127.0.0.1"
        self.proc: subprocess.Popen[bytes] | None = None
        self.ca_file: Path | None = None
        self.log_file = self.dir / "mosquitto.log"
        self.password_file: Path | None = None
        if self.users:
            if MOSQUITTO_PASSWD is None:
                raise RuntimeError("mosquitto_passwd is needed for a broker with users")
            self.password_file = self.dir / "passwd"
            self.password_file.touch()
            for user, pw in self.users.items():
                subprocess.run(
                    [MOSQUITTO_PASSWD, "-b", str(self.password_file), user, pw],
                    check=True,
                    capture_output=True,
                    timeout=30,
                )
            self.password_file.chmod(0o600)
        self._cert: tuple[Path, Path] | None = None
        if tls:
            self.ca_file, crt, key = _make_tls(self.dir)
            self._cert = (crt, key)

    def _write_conf(self) -> Path:
        lines = [
            "per_listener_settings false",
            f"listener {self.port} 127.0.0.1",
            *(
                ["persistence true", f"persistence_location {self.dir}/", "autosave_interval 0"]
                if self.persistence
                else ["persistence false"]
            ),
            "set_tcp_nodelay true",  # else Nagle + delayed ACK add ~40 ms to every QoS 1 exchange
            *([f"max_packet_size {self.max_packet_size}"] if self.max_packet_size > 0 else []),
            # As root, mosquitto drops to user "mosquitto", which cannot read this test's private tmp directory.
            *([f"user {pwd.getpwuid(os.geteuid()).pw_name}"] if os.geteuid() == 0 else []),
            f"log_dest file {self.log_file}",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "log_type information",
            "connection_messages true",
        ]
        if self.password_file is not None:
            lines += ["allow_anonymous false", f"password_file {self.password_file}"]
        else:
            lines += ["allow_anonymous true"]
        if self._cert is not None and self.ca_file is not None:
            crt, key = self._cert
            lines += [f"cafile {self.ca_file}", f"certfile {crt}", f"keyfile {key}", "require_certificate false"]
        conf = self.dir / "mosquitto.conf"
        conf.write_text("\n".join(lines) + "\n")
        return conf

    def start(self, timeout_s: float = 10.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            return
        deadline = time.monotonic() + timeout_s
        err = ""
        while True:
            self.proc = subprocess.Popen(
                [str(MOSQUITTO), "-c", str(self._write_conf())],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
            while self.proc.poll() is None and time.monotonic() < deadline:
                if self._listening():
                    self._started_once = True
                    return
                time.sleep(0.02)
            if self.proc.poll() is None:
                self.kill()
                raise RuntimeError(f"mosquitto did not listen on port {self.port} within {timeout_s} s")
            err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
            self.kill()
            if time.monotonic() >= deadline:
                raise RuntimeError(f"mosquitto failed to start on port {self.port}: {err.strip() or self.log_tail()}")
            if self._fixed_port or self._started_once:
                time.sleep(0.1)  # clients reconnect to this port: wait for it to come free
            else:
                self.port = free_port()  # someone took the port between free_port() and the bind

    def _listening(self) -> bool:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            try:
                s.connect((self.host, self.port))
            except OSError:
                return False
        return True

    def stop(self, timeout_s: float = 5.0) -> None:
        """A clean stop (SIGTERM), as when the broker is shut down; retained messages are lost (no persistence)."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.resume()
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        self.proc = None

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        if self.proc is not None and self.proc.stderr is not None:
            self.proc.stderr.close()
        self.proc = None

    def pause(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)

    def log_tail(self, n: int = 20) -> str:
        with contextlib.suppress(OSError):
            return "\n".join(self.log_file.read_text(errors="replace").splitlines()[-n:])
        return ""

    def __enter__(self) -> Mosquitto:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
