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
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.types import TickRecord
from companion.evaluation.metrics import compute_metrics
from companion.flightlog import read_flight_log
from svt_world.scenarios import make_scenario

from .mock_process import INSTALL_PX4_PARAMS, MockProcess, start_mock
from .mosquitto import Mosquitto, mosquitto_available

__all__ = [
    "Flight",
    "FullStackConfig",
    "FullStackResult",
    "StatusListener",
    "fly",
    "interval_stats",
    "publish",
    "run_fullstack",
    "service_command",
    "start_service",
    "stop_service",
    "wait_state",
]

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
        self.error: str | None = None  # why the subscription ended early (e.g. the broker went away)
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
        import aiomqtt

        try:
            asyncio.run(self._main())
        except (aiomqtt.MqttError, OSError) as e:  # the broker went away: keep what arrived, say why it ended
            self.error = f"{type(e).__name__}: {e}"

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _client(self) -> Any:
        import aiomqtt

        return aiomqtt.Client(self.host, self.port, timeout=5)

    async def _main(self) -> None:
        import aiomqtt

        async with self._client() as client:
            await client.subscribe(self.topic, qos=1, timeout=5)
            self._ready.set()
            msgs = client.messages
            # One pending read kept across turns: cancelling aiomqtt's __anext__ on a timeout (wait_for) can drop
            # the message it had just taken from the queue.
            pending: asyncio.Future[aiomqtt.Message] | None = None
            try:
                while not self._stop.is_set():
                    if pending is None:
                        pending = asyncio.ensure_future(msgs.__anext__())
                    done, _ = await asyncio.wait({pending}, timeout=0.2)
                    if not done:
                        continue
                    m, pending = pending.result(), None
                    self._record(m)
            finally:
                if pending is not None:
                    pending.cancel()
                    with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                        await pending

    def _record(self, m: Any) -> None:
        payload = m.payload if isinstance(m.payload, bytes | bytearray) else str(m.payload).encode()
        try:
            body: Any = json.loads(payload)
        except (ValueError, RecursionError):  # a malformed command on the topic is kept as it came
            body = payload.decode(errors="replace")
        self.messages.append((time.monotonic(), str(m.topic), body))

    def of(self, suffix: str) -> list[Any]:
        return [b for _, t, b in self.messages if t.endswith("/" + suffix)]

    def timed(self, suffix: str, since_s: float = -math.inf) -> list[tuple[float, Any]]:
        """(arrival time, body) of the messages on topics ending in /suffix (that arrived from since_s on)."""
        return [(ta, b) for ta, t, b in list(self.messages) if t.endswith("/" + suffix) and ta >= since_s]

    def wait_for(self, suffix: str, pred: Any, timeout_s: float, since: int = 0) -> Any:
        """The first message on .../suffix, from the `since`-th message on, whose body satisfies pred."""
        deadline = time.monotonic() + timeout_s
        while True:
            for _, t, b in list(self.messages)[since:]:
                if t.endswith("/" + suffix) and pred(b):
                    return b
            if time.monotonic() > deadline:
                raise TimeoutError(f"no matching message on .../{suffix} within {timeout_s:g} s")
            time.sleep(0.02)


def publish(host: str, port: int, topic: str, payload: bytes, *, qos: int = 1, timeout_s: float = 5.0) -> None:
    """Publish one message from a short-lived client of its own (a ground station sending a command)."""
    import aiomqtt

    async def main() -> None:
        async with aiomqtt.Client(host, port, timeout=timeout_s) as client:
            await client.publish(topic, payload, qos=qos, timeout=timeout_s)

    asyncio.run(asyncio.wait_for(main(), timeout_s))


def service_command(mock: MockProcess, out_dir: Path, sets: list[str]) -> list[str]:
    """`svt-companion run` with examples/sim.toml against this mock, logging to out_dir."""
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
    return cmd


def start_service(mock: MockProcess, out_dir: Path, sets: list[str]) -> subprocess.Popen[bytes]:
    cmd = service_command(mock, out_dir, sets)
    with (out_dir / "service.log").open("ab") as log:  # the child keeps its own descriptor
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
    for old in (*out.glob("flight-*.csv"), *out.glob("flight-*.json"), *out.glob("flight-*.mcap"), out / "service.log"):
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


@dataclass
class Flight:
    """A flight in progress: the mock, the service (a subprocess), and the broker and its listener when MQTT is on."""

    mock: MockProcess
    proc: subprocess.Popen[bytes]
    out_dir: Path
    broker: Mosquitto | None
    listener: StatusListener | None
    sets: list[str]
    t_offboard_s: float = math.nan

    @property
    def prefix(self) -> str:
        return "svt/sim1"

    def command(self, payload: bytes | dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """Send one command on .../cmd and return the next ack (commands are sent one at a time)."""
        assert self.broker is not None and self.listener is not None, "MQTT is off in this flight"
        raw = json.dumps(payload).encode() if isinstance(payload, dict) else payload
        n = len(self.listener.messages)
        publish(self.broker.host, self.broker.port, f"{self.prefix}/cmd", raw)
        ack: dict[str, Any] = self.listener.wait_for("ack", lambda b: isinstance(b, dict), timeout_s, since=n)
        return ack

    def service_log(self, n: int = 40) -> str:
        p = self.out_dir / "service.log"
        return "\n".join(p.read_text(errors="replace").splitlines()[-n:]) if p.exists() else "(no service log)"

    def flight_log(self) -> Path:
        logs = sorted(self.out_dir.glob("flight-*.csv"))
        if not logs:
            raise RuntimeError(f"the service wrote no flight log (see {self.out_dir / 'service.log'})")
        return logs[-1]


@contextlib.contextmanager
def fly(
    out_dir: Path,
    sets: tuple[str, ...] | list[str] = (),
    mock_args: tuple[str, ...] | list[str] = ("--scenario", "ellip", "--offset", "1.0"),
    *,
    mqtt: bool = True,
    until_offboard_s: float | None = 90.0,
    px4_params: Sequence[str] = INSTALL_PX4_PARAMS,
) -> Iterator[Flight]:
    """Broker (if mqtt) + listener + mock + `svt-companion run` (examples/sim.toml); waits for OFFBOARD unless
    until_offboard_s is None. The mock boots with px4_params (NAME=VALUE; default: the install guide's). Everything
    started here is stopped on exit (the service with SIGTERM, then SIGKILL)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    all_sets = list(sets)
    with contextlib.ExitStack() as stack:
        broker: Mosquitto | None = None
        listener: StatusListener | None = None
        if mqtt:
            broker = stack.enter_context(Mosquitto(out_dir))
            all_sets += [f"mqtt.host={broker.host}", f"mqtt.port={broker.port}"]
            listener = StatusListener(broker.host, broker.port, "svt/sim1/#")
            listener.start()
            stack.callback(listener.stop)
        mock = stack.enter_context(start_mock(*mock_args, px4_params=px4_params))
        proc = start_service(mock, out_dir, all_sets)
        stack.callback(_kill_if_running, proc)
        stack.callback(stop_service, proc)
        f = Flight(mock, proc, out_dir, broker, listener, all_sets)
        if until_offboard_s is not None:
            wait_state(mock, lambda s: s["mode"] == "OFFBOARD", until_offboard_s, "the service starting OFFBOARD")
            f.t_offboard_s = time.monotonic()
        yield f
