"""The full stack in real time: the mock autopilot with its world and camera, the companion service against it over
MAVLink (the real MAVSDK client) and the mock's TCP camera, and a local Mosquitto when one is installed.

The harness reads ground truth from the mock's control port (the pursuer and the target at 20 Hz) and the
service's own flight log and run summary, so the metrics are those of `svt-sim`: the same code computes them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.metrics import compute_metrics
from companion.core.types import TickRecord
from companion.flightlog import read_flight_log
from px4_sitl_mock.scenarios import make_scenario

from .mock_process import MockProcess, start_mock
from .mosquitto import Mosquitto, mosquitto_available

__all__ = ["FullStackConfig", "FullStackResult", "StatusListener", "run_fullstack", "start_service"]

REPO = Path(__file__).resolve().parent.parent
SIM_CONFIG = REPO / "examples" / "sim.toml"


@dataclass(frozen=True)
class FullStackConfig:
    scenario: str = "ellip"
    offset_m: float = 1.0
    tracker: str = "svt"
    speed_scale: float = 1.0
    duration_s: float = 60.0  # of tracking, from the first OFFBOARD
    seed: int = 0
    mqtt: bool | None = None  # None: when Mosquitto is installed
    out_dir: Path = Path("out/fullstack")
    extra_sets: tuple[str, ...] = ()
    mock_args: tuple[str, ...] = ()


@dataclass
class FullStackResult:
    metrics: dict[str, Any]
    service_summary: dict[str, Any]
    setpoints: dict[str, float | None]
    status: list[dict[str, Any]]
    events: list[dict[str, Any]]
    ticks: list[TickRecord]
    service_exit: int | None
    t_offboard_s: float
    log_path: Path
    extra: dict[str, Any] = field(default_factory=dict)


class StatusListener:
    """Collects the service's MQTT messages in a thread of its own (aiomqtt needs an event loop)."""

    def __init__(self, host: str, port: int, topic: str) -> None:
        self.host, self.port, self.topic = host, port, topic
        self.messages: list[tuple[float, str, Any]] = []
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status-listener", daemon=True)

    def start(self, timeout_s: float = 10.0) -> None:
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"could not subscribe to the broker at {self.host}:{self.port}")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        import aiomqtt

        async with aiomqtt.Client(self.host, self.port, timeout=5) as client:
            await client.subscribe(self.topic, qos=1)
            self._ready.set()
            msgs = client.messages
            while not self._stop.is_set():
                try:
                    m = await asyncio.wait_for(msgs.__anext__(), 0.2)
                except (TimeoutError, asyncio.TimeoutError):
                    continue
                payload = m.payload if isinstance(m.payload, bytes | bytearray) else str(m.payload).encode()
                try:
                    body: Any = json.loads(payload)
                except ValueError:
                    body = payload.decode(errors="replace")
                self.messages.append((time.monotonic(), str(m.topic), body))

    def of(self, suffix: str) -> list[Any]:
        return [b for _, t, b in self.messages if t.endswith("/" + suffix)]


def start_service(mock: MockProcess, out_dir: Path, sets: list[str]) -> subprocess.Popen[bytes]:
    assert mock.camera is not None
    host, port = mock.camera
    cmd = [
        sys.executable,
        "-m",
        "companion.cli",
        "run",
        "--config",
        str(SIM_CONFIG),
        "--set",
        f"autopilot.url={mock.mavsdk_url}",
        "--set",
        f"camera.source=tcp://{host}:{port}",
        "--set",
        f"log.dir={out_dir.resolve()}",
    ]
    for s in sets:
        cmd += ["--set", s]
    log = (out_dir / "service.log").open("ab")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)


def _kill_if_running(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5)


def stop_service(proc: subprocess.Popen[bytes], timeout_s: float = 40.0) -> int | None:
    """SIGTERM (the configured stop action: land), then wait; SIGKILL if it hangs."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)
        return None


def wait_state(mock: MockProcess, pred: Any, timeout_s: float, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        st = mock.state()
        if pred(st):
            return st
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout_s:.0f} s (mock: mode {st['mode']}, armed {st['armed']})")
        time.sleep(0.05)


def interval_stats(t: list[float]) -> dict[str, float | None]:
    if len(t) < 3:
        return {
            "count": float(len(t)),
            "rate_hz": None,
            "interval_median_ms": None,
            "jitter_std_ms": None,
            "interval_p99_ms": None,
            "interval_max_ms": None,
        }
    iv = np.diff(np.sort(np.asarray(t)))
    return {
        "count": float(len(t)),
        "rate_hz": float((len(t) - 1) / (t[-1] - t[0])),
        "interval_median_ms": float(1000 * np.median(iv)),
        "jitter_std_ms": float(1000 * np.std(iv)),
        "interval_p99_ms": float(1000 * np.percentile(iv, 99)),
        "interval_max_ms": float(1000 * np.max(iv)),
    }


def with_ground_truth(
    ticks: list[TickRecord], samples: list[tuple[float, list[float], list[float]]]
) -> list[TickRecord]:
    """The flight log's ticks with the mock's true target position interpolated to each tick's time."""
    if len(samples) < 2:
        return ticks
    ts = np.array([s[0] for s in samples])
    pt = np.array([s[2] for s in samples])
    out = []
    for tk in ticks:
        if ts[0] <= tk.t_s <= ts[-1]:
            p = np.array([np.interp(tk.t_s, ts, pt[:, k]) for k in range(3)])
            out.append(replace(tk, p_target_true_ned_m=p))
    return out


def run_fullstack(cfg: FullStackConfig) -> FullStackResult:
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    for old in (*out.glob("flight-*.csv"), *out.glob("flight-*.json"), out / "service.log"):
        old.unlink(missing_ok=True)
    use_mqtt = mosquitto_available() if cfg.mqtt is None else cfg.mqtt
    alt0 = -float(make_scenario(cfg.scenario).position(0.0)[2])  # take off to the target's starting altitude
    sets = [
        f"tracker.kind={cfg.tracker}",
        f"tracker.offset_m={cfg.offset_m}",
        f"supervisor.takeoff_alt_m={alt0:.2f}",
        *cfg.extra_sets,
    ]
    with contextlib.ExitStack() as stack:
        listener: StatusListener | None = None
        if use_mqtt:
            broker = stack.enter_context(Mosquitto(out))
            sets += [f"mqtt.host={broker.host}", f"mqtt.port={broker.port}"]
            listener = StatusListener(broker.host, broker.port, "svt/sim1/#")
            listener.start()
            stack.callback(listener.stop)
        mock = stack.enter_context(
            start_mock(
                "--scenario",
                cfg.scenario,
                "--offset",
                str(cfg.offset_m),
                "--speed-scale",
                str(cfg.speed_scale),
                "--seed",
                str(cfg.seed),
                *cfg.mock_args,
            )
        )
        proc = start_service(mock, out, sets)
        stack.callback(_kill_if_running, proc)
        st = wait_state(mock, lambda s: s["mode"] == "OFFBOARD", 90.0, "the service taking off and starting OFFBOARD")
        t_off = time.monotonic()
        samples: list[tuple[float, list[float], list[float]]] = []
        modes: list[str] = []
        while time.monotonic() - t_off < cfg.duration_s:
            st = mock.state()
            samples.append((float(st["t_mono_s"]), st["p_ned_m"], st["p_target_ned_m"]))
            modes.append(st["mode"])
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        t_end = time.monotonic()
        sp_times = mock.control(f"setpoint_times {t_off}")["t_mono_s"]
        sp_times = [t for t in sp_times if t <= t_end]
        code = stop_service(proc)
        final = mock.state()
    logs = sorted(out.glob("flight-*.csv"))
    if not logs:
        raise RuntimeError(f"the service wrote no flight log (see {out / 'service.log'})")
    flog = read_flight_log(logs[-1])
    window = [tk for tk in flog.ticks if t_off <= tk.t_s <= t_end]
    ticks = with_ground_truth(window, samples)
    metrics = compute_metrics(ticks).to_dict() if ticks else {}
    summary_path = logs[-1].with_suffix(".summary.json")
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    status = listener.of("status") if listener is not None else []
    events = listener.of("event") if listener is not None else []
    return FullStackResult(
        metrics=metrics,
        service_summary=summary,
        setpoints=interval_stats(sp_times),
        status=status,
        events=events,
        ticks=ticks,
        service_exit=code,
        t_offboard_s=t_off,
        log_path=logs[-1],
        extra={
            "mock_final": final,
            "modes": modes,
            "mqtt": use_mqtt,
            "availability": listener.of("availability") if listener is not None else [],
        },
    )


def _fmt(v: Any, f: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, f)
