"""Faults against the real full stack: px4-sitl-mock + `svt-companion run` (the real MAVSDK client) + Mosquitto.

Each test flies its own short flight (examples/sim.toml: auto takeoff, auto start, on_stop = land) and injects one
fault: kill -9 and a restart in the air, a frozen event loop, a stalled camera, the broker going away; and a bad
config that must fail before anything connects.
"""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mosquitto import mosquitto_available

from companion.config import load_config
from companion.flightlog import read_flight_log
from companion.service import Service
from svt_sim.fullstack import (
    SIM_CONFIG,
    StatusListener,
    fly,
    interval_stats,
    start_service,
    stop_service,
    wait_state,
)
from svt_sim.mock_process import start_mock

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(not mosquitto_available(), reason="mosquitto is not installed"),
]

OFFBOARD_LOSS_S = 1.0  # the mock's COM_OF_LOSS_T (PX4's default)
LINK_STALE_S = 0.3  # the link watchdog's setpoint_stale_s: a stalled caller stops the refresh after this long
MOCK = ("--scenario", "ellip", "--offset", "1.0")


def setpoints_between(mock: Any, t0: float, t1: float) -> list[float]:
    return [t for t in mock.control(f"setpoint_times {t0}")["t_mono_s"] if t <= t1]


@pytest.mark.slow
def test_kill_9_in_flight_holds_and_a_restart_does_not_resume_until_commanded(tmp_path: Path) -> None:
    with fly(tmp_path) as f:
        time.sleep(3.0)  # tracking
        assert f.mock.state()["mode"] == "OFFBOARD", f.service_log()
        f.proc.kill()
        t_kill = time.monotonic()
        st = wait_state(f.mock, lambda s: s["mode"] != "OFFBOARD", OFFBOARD_LOSS_S + 1.0, "the offboard-loss failsafe")
        dt = time.monotonic() - t_kill
        # PX4's offboard-loss failsafe (COM_OF_LOSS_T), not anything sooner: no setpoint came after the kill
        assert st["mode"] == "HOLD" and st["armed"] and st["landed"] == "IN_AIR", st
        assert OFFBOARD_LOSS_S - 0.2 <= dt <= OFFBOARD_LOSS_S + 0.7, dt
        assert setpoints_between(f.mock, t_kill + 0.05, time.monotonic()) == []

        # restart in the air: it connects, says holding, and leaves the vehicle alone
        assert f.listener is not None
        n = len(f.listener.messages)
        t_restart = time.monotonic()
        proc = start_service(f.mock, f.out_dir, f.sets)
        try:
            f.listener.wait_for("status", lambda b: b["state"] == "holding", 30.0, since=n)
            t_watch = time.monotonic()
            while time.monotonic() - t_watch < 5.0:
                st = f.mock.state()
                assert st["mode"] == "HOLD", st
                time.sleep(0.1)
            assert setpoints_between(f.mock, t_restart, time.monotonic()) == []
            restarted = [b for b in f.listener.of("status")[n:] if isinstance(b, dict)]
            assert {b["state"] for b in restarted} == {"holding"}
            # the new session said online after the old one's will (if any) said offline
            avail = [b for _, t, b in f.listener.messages[n:] if t.endswith("/availability")]
            assert avail and avail[-1] == "online", avail

            # only a command brings it back into OFFBOARD
            ack = f.command({"id": "resume-1", "command": "start"})
            assert ack == {"id": "resume-1", "ok": True, "error": None}
            wait_state(f.mock, lambda s: s["mode"] == "OFFBOARD", 5.0, "OFFBOARD after the start command")
            f.listener.wait_for("status", lambda b: b["state"] == "tracking", 5.0, since=n)
            time.sleep(1.0)
            assert f.mock.state()["mode"] == "OFFBOARD"
        finally:
            code = stop_service(proc)
        assert code == 0, f.service_log()
        wait_state(f.mock, lambda s: s["landed"] == "ON_GROUND", 20.0, "landing after the stop")


def _notify_socket(path: Path) -> tuple[socket.socket, list[tuple[float, bytes]], threading.Event]:
    """A stand-in for systemd's notify socket: every datagram with its arrival time."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.1)
    got: list[tuple[float, bytes]] = []
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            got.append((time.monotonic(), data))

    threading.Thread(target=run, name="notify-socket", daemon=True).start()
    return sock, got, stop


@pytest.mark.slow
def test_a_frozen_event_loop_stops_the_setpoints_and_the_systemd_watchdog(tmp_path: Path) -> None:
    """The service in-process, its event loop in a thread of its own; blocking that loop for 3 s freezes every
    coroutine (the control tick, MQTT, the actions) while MAVSDK's C threads and the link watchdog keep running --
    what a hung service looks like. MAVSDK alone would keep re-sending the last setpoint at 20 Hz."""
    freeze_s = 3.0
    sock, notes, stop_rx = _notify_socket(tmp_path / "notify")
    with start_mock(*MOCK) as mock:
        assert mock.camera is not None
        cfg = load_config(
            SIM_CONFIG,
            [
                f"autopilot.url={mock.mavsdk_url}",
                f"camera.source=tcp://{mock.camera[0]}:{mock.camera[1]}",
                f"log.dir={tmp_path}",
                'mqtt.host=""',
            ],
        )
        svc = Service(cfg, environ={"NOTIFY_SOCKET": str(tmp_path / "notify")})
        loop = asyncio.new_event_loop()
        result: list[int] = []
        th = threading.Thread(target=lambda: result.append(loop.run_until_complete(svc.run())), daemon=True)
        th.start()
        try:
            wait_state(mock, lambda s: s["mode"] == "OFFBOARD", 60.0, "the service starting OFFBOARD")
            time.sleep(2.0)

            def watchdogs(t0: float, t1: float) -> list[float]:
                return [t for t, d in list(notes) if b"WATCHDOG=1" in d.split(b"\n") and t0 <= t <= t1]

            now = time.monotonic()
            before = watchdogs(now - 1.0, now)
            assert len(before) > 20, notes[-5:]  # fed every tick while the tick keeps its rate
            sent = [d for _, d in list(notes)]
            assert any(b"READY=1" in d.split(b"\n") for d in sent)
            assert any(d.startswith(b"STATUS=tracking") for d in sent), sent[:10]
            frozen_at: list[float] = []

            def freeze() -> None:
                frozen_at.append(time.monotonic())
                time.sleep(freeze_s)

            loop.call_soon_threadsafe(freeze)
            st = wait_state(mock, lambda s: s["mode"] != "OFFBOARD", freeze_s - 0.2, "the failsafe while frozen")
            t_hold = time.monotonic()
            t_freeze = frozen_at[0]
            assert st["mode"] == "HOLD" and st["landed"] == "IN_AIR", st
            # the link watchdog stopped MAVSDK's refresh: no setpoint reached the mock after it tripped
            sps = setpoints_between(mock, t_freeze - 1.0, t_hold)
            assert sps and max(sps) - t_freeze < LINK_STALE_S + 0.2, max(sps) - t_freeze if sps else None
            assert svc.link.watchdog_trips >= 1
            assert t_hold - t_freeze < LINK_STALE_S + OFFBOARD_LOSS_S + 0.7
            time.sleep(max(0.0, t_freeze + freeze_s + 0.5 - time.monotonic()))
            # no WATCHDOG=1 while frozen: longer than the unit's WatchdogSec=2s, so systemd would restart it
            quiet = watchdogs(t_freeze + 0.05, t_freeze + freeze_s - 0.05)
            assert quiet == []
            assert watchdogs(t_freeze - 0.5, t_freeze), "the watchdog was fed until the freeze"
            # after the freeze the service saw the failsafe and does not take the vehicle back by itself
            time.sleep(2.0)
            assert mock.state()["mode"] == "HOLD"
        finally:
            loop.call_soon_threadsafe(svc.request_stop, "test over")
            th.join(60.0)
            stop_rx.set()
            sock.close()
        assert not th.is_alive()
        loop.close()
        assert result == [0]
        wait_state(mock, lambda s: s["landed"] == "ON_GROUND", 20.0, "landing after the stop")


@pytest.mark.slow
def test_camera_stall_recovers_searches_holds_and_resumes_when_frames_return(tmp_path: Path) -> None:
    # a short search, so that "lost" comes within seconds (default 6 s)
    with fly(tmp_path, ["tracker.search_timeout_s=2.0"]) as f:
        assert f.listener is not None
        f.listener.wait_for("status", lambda b: b["state"] == "tracking" and b["mode"] == "visual", 10.0)
        time.sleep(2.0)
        n = len(f.listener.messages)
        f.mock.control("camera stop")
        t_stop = time.monotonic()
        f.listener.wait_for("status", lambda b: b["mode"] == "lost", 15.0, since=n)
        modes = [b["mode"] for b in f.listener.of("status")[n:] if isinstance(b, dict)]
        first = {m: modes.index(m) for m in ("visual", "recovery", "search", "lost") if m in modes}
        assert first.get("recovery", 99) < first.get("search", 99) < first["lost"], modes
        # lost: it holds (zero velocity), still in OFFBOARD, the service up
        time.sleep(1.5)
        st = f.mock.state()
        assert st["mode"] == "OFFBOARD" and np.linalg.norm(st["v_ned_m_s"]) < 0.1, st
        assert f.proc.poll() is None
        t_lost = time.monotonic()
        n2 = len(f.listener.messages)
        f.mock.control("camera start")
        back = f.listener.wait_for("status", lambda b: b["mode"] == "visual" and b["visible"], 25.0, since=n2)
        assert back["state"] == "tracking" and back["target_ned_m"] is not None
        assert f.mock.state()["mode"] == "OFFBOARD"
        f.listener.wait_for(
            "event",
            lambda e: e["kind"] == "mode_switch" and e["data"].get("reason") == "reacquired",
            3.0,
            since=n2,
        )
        time.sleep(1.0)
        code = stop_service(f.proc)
        assert code == 0, f.service_log()
    ticks = read_flight_log(f.flight_log()).ticks
    stalled = [tk for tk in ticks if t_stop + 0.5 < tk.t_s < t_lost]
    assert stalled and not any(tk.detected for tk in stalled)
    assert any(tk.detected for tk in ticks if tk.t_s > t_lost)


@pytest.mark.slow
def test_broker_outage_or_stall_does_not_touch_the_setpoint_rate_and_the_bridge_reconnects(tmp_path: Path) -> None:
    outage_s = 5.0
    with fly(tmp_path, ["mqtt.reconnect_max_s=2.0"]) as f:
        assert f.broker is not None and f.listener is not None
        time.sleep(outage_s)
        t0 = time.monotonic()
        f.broker.stop()
        time.sleep(outage_s)
        t1 = time.monotonic()
        f.broker.start()
        listener = StatusListener(f.broker.host, f.broker.port, "svt/sim1/#")
        listener.start()
        try:
            # the broker kept nothing (no persistence): a retained "online" and fresh status mean the service is back
            listener.wait_for("availability", lambda b: b == "online", 15.0)
            listener.wait_for("status", lambda b: b["t_s"] > t1, 15.0)
        finally:
            listener.stop()
        t2 = time.monotonic()
        # then a broker that stalls with its sockets open (SIGSTOP): publishes block instead of failing
        f.broker.pause()
        time.sleep(outage_s)
        t3 = time.monotonic()
        f.broker.resume()
        assert f.mock.state()["mode"] == "OFFBOARD"
        code = stop_service(f.proc)
        assert code == 0, f.service_log()
        before = interval_stats(setpoints_between(f.mock, t0 - outage_s, t0))
        during = interval_stats(setpoints_between(f.mock, t0, t1))
        after = interval_stats(setpoints_between(f.mock, t1, t2))
        stalled = interval_stats(setpoints_between(f.mock, t2, t3))
    print(f"\nsetpoints before the outage {before}\nduring {during}\nwhile reconnecting {after}\nstalled {stalled}")
    for iv in (during, after, stalled):
        assert iv["rate_hz"] is not None and before["rate_hz"] is not None
        assert abs(iv["rate_hz"] - before["rate_hz"]) < 0.1 * before["rate_hz"], (before, iv)
        assert iv["interval_max_ms"] is not None and iv["interval_max_ms"] < 100.0, iv


def test_a_bad_config_exits_2_with_one_line_before_anything_connects(tmp_path: Path) -> None:
    """Against a live mock (which counts every MAVLink packet and camera frame it serves) and a listening socket
    where the broker would be: a bad value found by the config loader, and one found when the service opens what
    the config names (an empty password file), both fail before the first packet."""
    broker = socket.socket()
    broker.bind(("127.0.0.1", 0))
    broker.listen()
    broker.setblocking(False)
    mqtt_port = broker.getsockname()[1]
    # the sim config beside its calibration and an empty password file, named relative to the config file
    conf = tmp_path / "sim.toml"
    conf.write_text(SIM_CONFIG.read_text())
    (tmp_path / "camera_info.yaml").write_text((SIM_CONFIG.parent / "camera_info.yaml").read_text())
    (tmp_path / "password").write_text("")
    cases = [
        (["tracker.offset_m=-1"], "config: tracker.offset_m: must be > 0 and <= 20, got -1"),
        (["control.rate_hz=0"], "config: control.rate_hz:"),
        (
            ["mqtt.host=127.0.0.1", f"mqtt.port={mqtt_port}", "mqtt.username=svt", "mqtt.password_file=password"],
            f"config: mqtt.password_file: {tmp_path / 'password'} is empty",
        ),
    ]
    try:
        with start_mock(*MOCK) as mock:
            assert mock.camera is not None
            base = [
                f"autopilot.url={mock.mavsdk_url}",
                f"camera.source=tcp://{mock.camera[0]}:{mock.camera[1]}",
                f"log.dir={tmp_path / 'logs'}",
            ]
            for sets, message in cases:
                cmd = [sys.executable, "-m", "companion.cli", "run", "--config", str(conf)]
                for s in base + sets:
                    cmd += ["--set", s]
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
                assert r.returncode == 2, (sets, r.stderr)
                assert r.stdout == ""
                lines = r.stderr.splitlines()
                assert len(lines) == 1 and lines[0].startswith(message), (sets, r.stderr)
                assert "Traceback" not in r.stderr
            time.sleep(0.3)
            counters = mock.state()["counters"]
            assert counters["received"] == 0 and counters["frames_sent"] == 0, counters
        with pytest.raises(BlockingIOError):
            broker.accept()  # nobody knocked
        assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())
    finally:
        broker.close()


def test_absolute_mqtt_secret_paths_are_kept_and_checked(tmp_path: Path) -> None:
    from companion.config import ConfigError

    empty = tmp_path / "password"
    empty.write_text("")
    cfg = load_config(SIM_CONFIG, ["mqtt.host=127.0.0.1", "mqtt.username=svt", f"mqtt.password_file={empty}"])
    assert cfg.mqtt.password_file == empty
    with pytest.raises(ConfigError):
        load_config(SIM_CONFIG, ["mqtt.host=127.0.0.1", "mqtt.username=svt", f"mqtt.password_file={tmp_path / 'no'}"])


@pytest.mark.slow
def test_a_start_on_the_ground_with_a_low_battery_does_not_take_off(tmp_path: Path) -> None:
    """Found by the soak: after a low-battery landing the service was restarted (the watchdog), and the new process,
    which had not yet heard from the battery when it got ready, armed and took off by auto_takeoff. It now waits for
    the battery's first report before it is ready on the ground."""
    from svt_sim.mock_process import INSTALL_PX4_PARAMS

    with start_mock(*MOCK, px4_params=INSTALL_PX4_PARAMS) as mock:
        mock.control("battery 0.19")
        proc = start_service(mock, tmp_path, ["supervisor.low_battery_fraction=0.2", 'mqtt.host=""'])
        log = tmp_path / "service.log"
        try:
            deadline = time.monotonic() + 90.0
            while "waiting_for_autopilot -> ready" not in (log.read_text() if log.exists() else ""):
                assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
                time.sleep(0.2)
            time.sleep(3.0)  # auto_takeoff would have armed by now
            st = mock.state()
            assert not st["armed"] and st["landed"] == "ON_GROUND", st
            text = log.read_text()
            assert "battery 19 % below 20 %" in text and "-> arming" not in text
        finally:
            code = stop_service(proc)
        assert code == 0
