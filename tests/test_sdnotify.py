"""sd_notify over a real AF_UNIX datagram socket (a path and an abstract name); a no-op without NOTIFY_SOCKET."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.adapters.sdnotify import NotifyEnv, SdNotifier, TickRateGate


@pytest.fixture
def listener(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield s, path
    s.close()


def test_ready_status_watchdog_stopping_reach_the_socket(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    env = NotifyEnv.from_environ({"NOTIFY_SOCKET": path})
    with SdNotifier(env) as n:
        assert n.enabled
        assert n.ready("tracking\nnow")
        assert sock.recv(4096) == b"READY=1\nSTATUS=tracking now"
        assert n.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"
        assert n.status("holding: target lost")
        assert sock.recv(4096) == b"STATUS=holding: target lost"
        assert n.stopping()
        assert sock.recv(4096) == b"STOPPING=1"
        assert n.sent == 4 and n.failures == 0


def test_abstract_socket_name() -> None:
    name = f"svt-test-{os.getpid()}-{id(object())}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(2.0)
    try:
        with SdNotifier(NotifyEnv.from_environ({"NOTIFY_SOCKET": "@" + name})) as n:
            assert n.watchdog()
            assert s.recv(4096) == b"WATCHDOG=1"
    finally:
        s.close()


def test_without_notify_socket_everything_is_a_silent_no_op() -> None:
    env = NotifyEnv.from_environ({})
    assert env == NotifyEnv(None, None)
    n = SdNotifier(env)
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.status("x")
    assert n.sent == 0 and n.failures == 0
    n.close()


def test_a_vanished_socket_is_counted_not_raised(tmp_path: Path) -> None:
    n = SdNotifier(NotifyEnv.from_environ({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")}))
    assert not n.watchdog()
    assert n.failures == 1 and n.last_error
    n.close()


def test_assignments_must_be_single_key_value_lines(listener: tuple[socket.socket, str]) -> None:
    _, path = listener
    with SdNotifier(NotifyEnv.from_environ({"NOTIFY_SOCKET": path})) as n, pytest.raises(ValueError):
        n.notify("READY=1\nWATCHDOG=1")


def test_watchdog_interval_from_watchdog_usec() -> None:
    env = NotifyEnv.from_environ({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "2000000"})
    assert env.watchdog_usec == 2_000_000
    assert env.watchdog_timeout_s == 2.0
    assert env.watchdog_interval_s == 1.0  # half the timeout, as sd_watchdog_enabled(3) advises
    assert NotifyEnv.from_environ({"WATCHDOG_USEC": "0"}).watchdog_interval_s is None
    assert NotifyEnv.from_environ({"WATCHDOG_USEC": "abc"}).watchdog_interval_s is None


def test_watchdog_pid_for_another_process_disables_the_watchdog() -> None:
    env = {"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1234"}
    assert NotifyEnv.from_environ(env, pid=1234).watchdog_usec == 1_000_000
    assert NotifyEnv.from_environ(env, pid=4321).watchdog_usec is None
    assert NotifyEnv.from_environ({**env, "WATCHDOG_PID": str(os.getpid())}).watchdog_usec == 1_000_000


def feed(gate: TickRateGate, t0: float, t1: float, period: float) -> float:
    t = t0
    while t < t1:
        gate.tick(t)
        t += period
    return t - period


def test_tick_rate_gate_healthy_at_rate() -> None:
    gate = TickRateGate(rate_hz=50.0, min_fraction=0.8)
    assert not gate.healthy(0.0)  # no tick yet
    last = feed(gate, 0.0, 3.0, 0.02)
    assert gate.healthy(last + 0.01)
    assert gate.rate(last + 0.01) == pytest.approx(50.0, rel=0.05)


def test_tick_rate_gate_frozen_loop() -> None:
    gate = TickRateGate(rate_hz=50.0, min_fraction=0.8)
    last = feed(gate, 0.0, 2.0, 0.02)
    assert gate.healthy(last + 0.05)
    assert not gate.healthy(last + 0.2)  # 10 periods without a tick


def test_tick_rate_gate_slow_loop() -> None:
    gate = TickRateGate(rate_hz=50.0, min_fraction=0.8)
    last = feed(gate, 0.0, 3.0, 1 / 35.0)  # ticks keep coming, but at 70 % of the rate
    assert not gate.healthy(last + 0.001)
    gate2 = TickRateGate(rate_hz=50.0, min_fraction=0.8)
    last = feed(gate2, 0.0, 3.0, 1 / 45.0)  # 90 %: fine
    assert gate2.healthy(last + 0.001)


def test_tick_rate_gate_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        TickRateGate(rate_hz=0.0, min_fraction=0.8)
    with pytest.raises(ValueError):
        TickRateGate(rate_hz=50.0, min_fraction=1.5)
