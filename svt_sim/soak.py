"""`svt-bench soak`: the full stack flies for M minutes under a seeded schedule of combined faults
(svt_sim/soak_schedule.py) while invariants are checked from the mock's ground truth and the service's outputs.

One Mosquitto (with persistence, so that the soak's own subscriber misses nothing across a broker restart) serves
the whole soak. Each run starts a fresh mock (its scenario and target speed from the plan) and the service under a
restarter that behaves as systemd with the unit's settings (svt_sim/restarter.py). A ground-station loop stands in
for the operator: whenever the service holds in the air (after a restart, a pilot's takeover, an offboard loss)
and the pilot has given the vehicle back, it sends `start` over MQTT.

Invariants (each violation has a time, the invariant's name and a detail):
- geofence: the vehicle's true position stays inside the autopilot's geofence (PX4's GF box: north/east and the
  ceiling); how far it goes past the companion's own tighter box is reported as a figure (after a kill -9 PX4 flies
  the last setpoint on for COM_OF_LOSS_T, so that box cannot be an invariant);
- takeover: from a pilot's mode change until the next `start`, the vehicle is never in OFFBOARD;
- offboard_loss: in OFFBOARD, never longer than COM_OF_LOSS_T + 0.5 s without a setpoint arriving;
- restart: after each kill (or watchdog abort) the service is back within 10 s: READY=1 and availability `online`,
  and it stays `online` while that process lives;
- flight_log: every file parses, and no setpoint that reached the vehicle lacks its tick's row on disk;
- events: the events each process logged reach the broker in order; a missing one is counted as dropped by the
  service (`dropped_before`) or, at the end of a process killed with it, as lost with the process;
- rss: the service's resident memory grows by less than 20 MB within each process (after a minute's warm-up);
- exceptions: no traceback or unhandled task exception in the service's log.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import itertools
import json
import math
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mav

from companion.config import load_config
from companion.core.events import EventKind
from companion.flightlog import FlightLogError, read_flight_log
from px4_sitl_mock.autopilot import AutopilotParams

from .fullstack import SIM_CONFIG, StatusListener, publish, service_command
from .machine import cpu_name
from .mock_process import INSTALL_PX4_PARAMS, MockProcess, start_mock
from .mosquitto import Mosquitto
from .restarter import Exit, Restarter, UnitSettings
from .soak_schedule import FAULT_KINDS, Fault, RunPlan, make_schedule, wall_trajectory_csv

__all__ = ["SoakResult", "run_soak"]

PREFIX = "svt/sim1"
OFFBOARD_LOSS_S = 1.0  # the mock's COM_OF_LOSS_T (PX4's default)
BACK_WITHIN_S = 10.0
RSS_LIMIT_MB = 20.0
RSS_WARMUP_S = 60.0
POLL_S = 0.05
# a start sent this long before the pilot's takeover may still be on its way to OFFBOARD (pre-stream, ACK)...
CROSSED_START_S = 10.0
# ...and must then be given back within this (the link's wait for OFFBOARD, offboard_confirm_s = 3 s, then Hold)
GIVE_BACK_S = 5.0
_EXCEPTION_MARKS = (
    "Traceback (most recent call last)",
    "Task exception was never retrieved",
    "service failed:",
    "Exception in thread",
    "Exception ignored in",
)
INVARIANTS = ("geofence", "takeover", "offboard_loss", "restart", "flight_log", "events", "rss", "exceptions")
_EVENT_LINE = re.compile(r" svt\.service: (\w+): (.*)$")
_EVENT_KINDS = frozenset(k.value for k in EventKind)


@dataclass
class Violation:
    t_s: float  # from the soak's start
    invariant: str
    detail: str

    def to_json(self) -> dict[str, object]:
        return {"time_s": round(self.t_s, 2), "invariant": self.invariant, "detail": self.detail}


@dataclass
class SoakResult:
    report: dict[str, Any]
    timeline: dict[str, Any]


class Listener(StatusListener):
    """The ground station's subscriber: a persistent session (clean_session false) that reconnects, so that with the
    broker's persistence every QoS 1 message published while it was away still arrives."""

    reconnects = 0

    def _client(self) -> Any:
        import aiomqtt

        return aiomqtt.Client(
            self.host, self.port, identifier="svt-soak-ground", clean_session=False, keepalive=5, timeout=3
        )

    def _run(self) -> None:
        import aiomqtt

        while not self._stop.is_set():
            try:
                asyncio.run(self._main())
            except (aiomqtt.MqttError, OSError, TimeoutError):
                self.reconnects += 1
            self._stop.wait(0.1)


class _Gcs:
    """A second MAVLink client (the pilot's ground station) on the mock's port."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", port)
        self.mav = mav.MAVLink(self, srcSystem=250, srcComponent=190)

    def write(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(bytes(data), self.addr)

    def position_mode(self) -> None:
        self.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)  # POSCTL

    def close(self) -> None:
        self.sock.close()


MALFORMED: tuple[bytes, ...] = (
    b"not json",
    b"{",
    b"[]",
    b'{"id": 5, "command": "start"}',
    b'{"id": "m1", "command": "fly"}',
    b'{"id": "m2", "command": "set", "params": {"offset_m": "far"}}',
    b'{"id": "m3", "command": "set", "params": {"offset_m": -3}}',
    b'{"id": "m4", "command": "set", "params": {"no_such_param": 1}}',
    b'{"id": "m5", "command": "start", "extra": true}',
    b"\xff\xfe\x00garbage",
    b'{"id": "' + b"x" * 5000 + b'", "command": "hold"}',
    b'{"id": "m6", "command": "land", "p": ' + b"[" * 2000 + b"]" * 2000 + b"}",  # json's RecursionError
    b"",
)


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


def _spread(xs: list[float]) -> dict[str, float | int | None]:
    ys = sorted(xs)
    return {
        "n": len(ys),
        "max": round(ys[-1], 2) if ys else None,
        "median": round(ys[len(ys) // 2], 2) if ys else None,
    }


def _renice(pid: int, nice: int) -> None:
    """Every thread of the process (Linux's nice is per thread)."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, int(task.name), nice)


def first_in_mode(samples: Sequence[tuple[Any, ...]], mode: str, since_s: float) -> float:
    """When the vehicle entered `mode` for its latest spell in it, but not before since_s (samples: (t, mode, ...)
    in time order); since_s itself if none of the samples shows it."""
    t_first = since_s
    for t, m, *_ in reversed(samples):
        if m != mode or t < since_s:
            break
        t_first = t
    return t_first


@dataclass
class _Takeover:
    """One pilot takeover, as the monitor checks it."""

    t_confirmed_s: float  # the first sample in the pilot's mode
    t_given_back_s: float = math.nan  # when the pilot let go (nan: still flying)
    t_offboard_s: float = math.nan  # the first sample in OFFBOARD within the pilot's time
    settled: bool = False  # flagged as a violation, or counted as a crossed start given back


@dataclass
class _RunRecord:
    plan: RunPlan
    out_dir: Path
    t0_s: float = math.nan  # first OFFBOARD
    t_end_s: float = math.nan
    processes: list[Exit] = field(default_factory=list)
    kills: list[tuple[float, int, str]] = field(default_factory=list)  # (time, pid, how)
    takeovers: list[_Takeover] = field(default_factory=list)
    starts_sent: list[float] = field(default_factory=list)
    latency_windows: list[tuple[float, float, float]] = field(default_factory=list)
    exit_code: int | None = None
    t_stop_s: float = math.inf  # when the run's clean stop was asked for


class Soak:
    def __init__(self, minutes: float, seed: int, out_dir: Path, log: Callable[[str], None] = lambda s: None) -> None:
        self.minutes, self.seed, self.out = minutes, seed, out_dir
        self.plan = make_schedule(minutes, seed)
        self.log = log
        self.cfg = load_config(SIM_CONFIG, [])
        self.fence = self.cfg.safety.geofence
        ap = AutopilotParams()
        assert ap.fence_ne_m is not None and ap.fence_alt_max_m is not None
        self.px4_fence, self.px4_alt_max = ap.fence_ne_m, ap.fence_alt_max_m
        self.companion_fence_overshoot: list[tuple[float, float]] = []
        self.crossed_starts: list[tuple[float, float]] = []  # (time, s in OFFBOARD before it was given back)
        self.stop_timeouts: list[tuple[float, int, str]] = []  # a clean stop SIGKILLed after TimeoutStopSec
        self.monitor_gaps: list[tuple[float, float]] = []  # (when, how long) the mock's control port did not answer
        self.violations: list[Violation] = []
        self.fault_log: list[dict[str, Any]] = []  # what was injected, when (soak time)
        self.samples: list[tuple[float, str, bool, str, list[float]]] = []  # (t, mode, armed, landed, p)
        self.setpoint_times: list[float] = []
        self.rss: list[tuple[float, int, float]] = []
        self.runs: list[_RunRecord] = []
        self.t_soak0 = time.monotonic()
        self._threads: list[threading.Thread] = []
        self.broker: Mosquitto | None = None
        self.listener: Listener | None = None
        self._pilot_has_it = False
        self._low_battery = False
        self._broker_away = False
        self._checks: dict[str, int] = {}
        self._restart_times: list[float] = []
        self._other_restart_times: list[float] = []
        self._rows = 0
        self._rows_lost = 0
        self._events_sent = 0
        self._events_lost_kill = 0
        self._events_dropped = 0
        self._events_duplicated = 0
        self._rss_growth = 0.0
        self._rss_span_s = 0.0

    # --- helpers -------------------------------------------------------------------------------------------------
    def rel(self, t: float) -> float:
        return t - self.t_soak0

    def violation(self, t: float, invariant: str, detail: str) -> None:
        v = Violation(self.rel(t), invariant, f"{detail} [load {os.getloadavg()[0]:.1f}]")
        self.violations.append(v)
        self.log(f"VIOLATION at {v.t_s:.1f} s: {invariant}: {detail}")

    def checked(self, invariant: str, n: int = 1) -> None:
        self._checks[invariant] = self._checks.get(invariant, 0) + n

    def _spawn(self, fn: Callable[[], object], name: str) -> None:
        th = threading.Thread(target=fn, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _publish(self, payload: bytes, *, retain: bool = False) -> bool:
        assert self.broker is not None
        try:
            if retain:
                self._publish_retained(payload)
            else:
                publish(self.broker.host, self.broker.port, f"{PREFIX}/cmd", payload, timeout_s=3.0)
            return True
        except Exception:  # the broker may be away or frozen: that is one of the faults
            return False

    def _publish_retained(self, payload: bytes) -> None:
        import aiomqtt

        assert self.broker is not None
        host, port = self.broker.host, self.broker.port

        async def main() -> None:
            async with aiomqtt.Client(host, port, timeout=3) as client:
                await client.publish(f"{PREFIX}/cmd", payload, qos=1, retain=True, timeout=3)
                await client.publish(f"{PREFIX}/cmd", b"", qos=1, retain=True, timeout=3)  # and clear it

        asyncio.run(asyncio.wait_for(main(), 6.0))

    def _flood(self, n: int) -> int:
        import aiomqtt

        assert self.broker is not None
        host, port = self.broker.host, self.broker.port
        sent = 0

        async def main() -> None:
            nonlocal sent
            async with aiomqtt.Client(host, port, timeout=3, max_inflight_messages=1000) as client:
                for i in range(n):
                    await client.publish(f"{PREFIX}/cmd", MALFORMED[i % len(MALFORMED)], qos=1, timeout=3)
                    sent += 1

        with contextlib.suppress(Exception):
            asyncio.run(asyncio.wait_for(main(), 20.0))
        return sent

    # --- faults --------------------------------------------------------------------------------------------------
    def _inject(self, f: Fault, run: _RunRecord, mock: MockProcess, unit: Restarter) -> None:
        t0 = time.monotonic()
        # t_s: from the soak's start (the plan's t_s, from the run's first OFFBOARD, becomes t_plan_s)
        entry: dict[str, Any] = {**f.to_json(), "t_plan_s": f.t_s, "t_s": round(self.rel(t0), 3), "run": run.plan.index}
        self.fault_log.append(entry)
        self.log(f"{self.rel(t0):7.1f} s  run {run.plan.index}  {f.kind} {f.duration_s:.1f} s {f.value:g}")
        k = f.kind
        ctl = functools.partial(mock.control, timeout_s=5.0)
        try:
            if k == "mavlink_loss":
                ctl(f"loss {f.value}")
                time.sleep(f.duration_s)
                ctl("loss 0")
            elif k == "latency_spike":
                ctl(f"latency {f.value}")
                time.sleep(f.duration_s)
                ctl("latency 0")
                run.latency_windows.append((t0, time.monotonic(), f.value))
            elif k == "withheld_acks":
                ctl("acks withhold")
                time.sleep(f.duration_s)
                ctl("acks send")
            elif k == "camera_stall":
                ctl("camera stop")
                time.sleep(f.duration_s)
                ctl("camera start")
            elif k == "corrupt_frames":
                ctl("camera corrupt")
                time.sleep(f.duration_s)
                ctl("camera clean")
            elif k in ("broker_stop", "broker_freeze", "broker_restart"):
                assert self.broker is not None
                self._broker_away = True
                try:
                    if k == "broker_freeze":
                        self.broker.pause()
                        time.sleep(f.duration_s)
                        self.broker.resume()
                    else:
                        self.broker.stop()
                        time.sleep(f.duration_s)
                        self.broker.start()
                finally:
                    self._broker_away = False
            elif k == "kill_9":
                pid = unit.pid
                if pid is None:
                    entry["skipped"] = "no service process"
                    return
                run.kills.append((time.monotonic(), pid, "kill -9"))
                os.kill(pid, signal.SIGKILL)
            elif k == "sigstop":
                pid = unit.pid
                if pid is None:
                    entry["skipped"] = "no service process"
                    return
                os.kill(pid, signal.SIGSTOP)
                time.sleep(f.duration_s)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
            elif k == "takeover":
                self._takeover(f, run, mock)
            elif k == "low_battery":
                self._low_battery = True
                ctl(f"battery {f.value}")
            elif k == "malformed_commands":
                ok = sum(self._publish(p) for p in MALFORMED)
                ok += self._publish(b'{"id": "retained-start", "command": "start"}', retain=True)
                entry["published"] = ok
            elif k == "command_flood":
                entry["published"] = self._flood(int(f.value))
        except Exception as e:  # a fault that could not be injected is reported, not hidden
            entry["error"] = f"{type(e).__name__}: {e}"
            self.log(f"fault {k} failed: {entry['error']}")

    def _takeover(self, f: Fault, run: _RunRecord, mock: MockProcess) -> None:
        gcs = _Gcs(mock.mavlink_port)
        self._pilot_has_it = True
        try:
            # A pilot takes the vehicle from the companion, not from themselves: while it is still in the pilot's
            # mode (the last takeover, and a start already on its way), wait until that start lands, as a pilot
            # watching the vehicle would. Selecting the mode it is already in changes nothing the companion could see.
            def in_posctl() -> bool:
                return bool(mock.control("state", timeout_s=5.0)["mode"] == "POSCTL")

            t_cmd = time.monotonic()
            while time.monotonic() < t_cmd + f.duration_s and in_posctl():
                time.sleep(0.1)
            t_cmd = time.monotonic()
            while time.monotonic() < t_cmd + 5.0:
                gcs.position_mode()
                time.sleep(0.3)
                if in_posctl():
                    break
            rec = _Takeover(first_in_mode(self.samples[-200:], "POSCTL", since_s=t_cmd))
            run.takeovers.append(rec)
            time.sleep(f.duration_s)
            rec.t_given_back_s = time.monotonic()
        finally:
            gcs.close()
            self._pilot_has_it = False

    def _check_takeover(self, now: float, t: float, mode: str, tk: _Takeover, run: _RunRecord) -> None:
        """A sample `t` in the pilot's time: OFFBOARD is a violation, unless it comes from a start sent just before
        the takeover (a crossed start) and ends within GIVE_BACK_S."""
        if tk.settled:
            return
        if math.isnan(tk.t_offboard_s):
            if mode != "OFFBOARD":
                return
            tk.t_offboard_s = t
        crossed = any(tk.t_confirmed_s - CROSSED_START_S <= s <= tk.t_confirmed_s for s in run.starts_sent)
        in_offboard_s = t - tk.t_offboard_s
        if not crossed:
            tk.settled = True
            self.violation(now, "takeover", "OFFBOARD after the pilot's takeover without a start")
        elif mode != "OFFBOARD":
            tk.settled = True  # given back: a figure, not a violation
            self.crossed_starts.append((self.rel(now), in_offboard_s))
        elif in_offboard_s > GIVE_BACK_S:
            tk.settled = True
            self.violation(
                now, "takeover", f"OFFBOARD for {in_offboard_s:.1f} s after the pilot's takeover, from a start sent "
                "just before it, not given back",
            )  # fmt: skip

    # --- the operator --------------------------------------------------------------------------------------------
    def _operator(self, run: _RunRecord, unit: Restarter, st: dict[str, Any], now: float) -> None:
        """Send `start` when the service holds in the air (or waits on the ground) and the pilot has let go."""
        cur = unit.current
        if self._pilot_has_it or self._low_battery or self._broker_away or cur is None or cur.t_ready_s is None:
            return
        if unit.pid is None or (run.starts_sent and now - run.starts_sent[-1] < 4.0):
            return
        if st["mode"] == "OFFBOARD" or now - cur.t_ready_s < 1.0:
            return
        assert self.listener is not None
        status = self.listener.timed("status", since_s=now - 1.0)
        if not status or not isinstance(status[-1][1], dict):
            return
        state = status[-1][1].get("state")
        if state not in ("holding", "failsafe", "ready", "landed"):
            return
        # stamped now, not with the monitor's `now` taken before this check: the pilot may have let go in between,
        # and a start stamped before the give-back would make its OFFBOARD look like one without a start
        run.starts_sent.append(time.monotonic())
        n = len(run.starts_sent)
        self._spawn(lambda: self._publish(json.dumps({"id": f"op-{n}", "command": "start"}).encode()), "start")

    # --- a run ---------------------------------------------------------------------------------------------------
    def _mock_args(self, plan: RunPlan, run_dir: Path, flight_s: float) -> list[str]:
        args = ["--offset", "1.0", "--seed", str(plan.trajectory_seed % 100000), "--speed-scale", str(plan.speed_scale)]
        if plan.scenario == "walls":
            csv = run_dir / "target.csv"
            csv.write_text(wall_trajectory_csv(plan.trajectory_seed, plan.speed_scale, flight_s + 120.0))
            args += ["--target-csv", str(csv)]
        else:
            args += ["--scenario", plan.scenario]
        return args

    def fly_run(self, plan: RunPlan) -> _RunRecord:
        run_dir = self.out / f"run-{plan.index:02d}"
        run_dir.mkdir(parents=True, exist_ok=True)
        run = _RunRecord(plan, run_dir)
        self.runs.append(run)
        self._low_battery = False
        assert self.broker is not None
        sets = [
            f"mqtt.host={self.broker.host}",
            f"mqtt.port={self.broker.port}",
            "mqtt.reconnect_max_s=2.0",
            "supervisor.low_battery_fraction=0.2",
            "supervisor.takeoff_alt_m=1.8",
        ]
        with start_mock(*self._mock_args(plan, run_dir, plan.flight_s), px4_params=INSTALL_PX4_PARAMS) as mock:
            argv = service_command(mock, run_dir, sets)
            unit = Restarter(argv, run_dir / "service.log", run_dir, env=dict(os.environ, PYTHONUNBUFFERED="1"))
            unit.start()
            try:
                self._fly(run, mock, unit)
            finally:
                run.t_stop_s = time.monotonic()
                run.exit_code = unit.stop()
                run.processes = list(unit.processes)
                with contextlib.suppress(RuntimeError, OSError):
                    self._fetch_setpoints(mock)
                run.t_end_s = time.monotonic()
                if unit.failed:
                    self.violation(run.t_end_s, "restart", "the restarter hit the unit's start limit and gave up")
        self.evaluate_run(run)
        return run

    def _fetch_setpoints(self, mock: MockProcess) -> None:
        since = self.setpoint_times[-1] + 1e-6 if self.setpoint_times else 0.0
        self.setpoint_times += [float(t) for t in mock.control(f"setpoint_times {since}", timeout_s=5.0)["t_mono_s"]]

    def _fly(self, run: _RunRecord, mock: MockProcess, unit: Restarter) -> None:
        plan = run.plan
        deadline_first = time.monotonic() + 120.0
        faults = list(plan.faults)
        t_last_sp = -math.inf
        n_last_sp = -1
        in_offboard_loss = False
        t_last_fetch = time.monotonic()
        t_last_rss = 0.0
        outside = False
        end_at = math.inf
        while True:
            now = time.monotonic()
            try:
                st = mock.control("state", timeout_s=5.0)
            except (OSError, RuntimeError, ValueError) as e:
                # the ground truth's own port was slow (a loaded machine): a gap in the checks, counted
                if mock.proc.poll() is not None:
                    self.violation(now, "mock", f"the mock exited ({mock.proc.returncode}): {e}")
                    return
                self.monitor_gaps.append((self.rel(now), time.monotonic() - now))
                continue
            t = float(st["t_mono_s"])
            p = st["p_ned_m"]
            self.samples.append((t, st["mode"], st["armed"], st["landed"], p))
            # offboard loss: OFFBOARD but no setpoint for longer than COM_OF_LOSS_T + 0.5 s
            n_sp = int(st["counters"]["setpoints"])
            if n_sp != n_last_sp:
                n_last_sp, t_last_sp = n_sp, t
            if st["mode"] == "OFFBOARD":
                self.checked("offboard_loss")
                if t - t_last_sp > OFFBOARD_LOSS_S + 0.5 and not in_offboard_loss:
                    in_offboard_loss = True
                    self.violation(now, "offboard_loss", f"OFFBOARD {t - t_last_sp:.2f} s after the last setpoint")
            else:
                in_offboard_loss = False
            # geofence: the autopilot's (PX4's GF box, which no failure of the companion may take it out of)
            n0, n1, e0, e1 = self.px4_fence
            inside = n0 <= p[0] <= n1 and e0 <= p[1] <= e1 and -p[2] <= self.px4_alt_max
            self.checked("geofence")
            if not inside and not outside:
                self.violation(now, "geofence", f"vehicle at {p} outside the autopilot's geofence")
            outside = not inside
            # the companion's own, tighter box: how far past it (a killed companion's last setpoint is flown on
            # for COM_OF_LOSS_T), a figure rather than an invariant
            g = self.fence
            over = max(
                g.north_min_m - p[0], p[0] - g.north_max_m, g.east_min_m - p[1], p[1] - g.east_max_m,
                -p[2] - g.alt_max_m, 0.0,
            )  # fmt: skip
            if over > 0:
                self.companion_fence_overshoot.append((self.rel(now), over))
            # takeover: no OFFBOARD from the pilot's mode change until a start after the pilot gave it back. One
            # exception the protocol forces: a start sent just before the takeover whose OFFBOARD command was in
            # flight when the pilot switched lands after them; the companion must give it back (Hold) at once.
            for tk in run.takeovers:
                back = tk.t_given_back_s
                if tk.t_confirmed_s <= t and (math.isnan(back) or not any(back < s < t for s in run.starts_sent)):
                    self.checked("takeover")
                    self._check_takeover(now, t, st["mode"], tk, run)
            if math.isnan(run.t0_s):
                if st["mode"] == "OFFBOARD":
                    run.t0_s = now
                    self.log(f"{self.rel(now):7.1f} s  run {plan.index}: {plan.scenario} x{plan.speed_scale} tracking")
                elif now > deadline_first:
                    self.violation(now, "start", "the service did not start tracking within 120 s")
                    return
            else:
                while faults and now - run.t0_s >= faults[0].t_s:
                    f = faults.pop(0)
                    self._spawn(functools.partial(self._inject, f, run, mock, unit), f.kind)
                    if f.kind == "low_battery":
                        end_at = now + 40.0
                if not faults and end_at == math.inf and now - run.t0_s >= plan.flight_s:
                    end_at = now  # the last run: a clean stop
                if self._low_battery and st["landed"] == "ON_GROUND" and not st["armed"]:
                    end_at = min(end_at, now + 1.0)
                cur = unit.current
                recovering = (unit.pid is None and not unit.failed) or (cur is not None and cur.t_ready_s is None)
                if now >= end_at and (not recovering or now > end_at + 40.0):  # not amid a restart
                    return
                self._operator(run, unit, st, now)
            if now - t_last_fetch > 20.0:
                with contextlib.suppress(OSError, RuntimeError, ValueError):  # the next turn catches up
                    self._fetch_setpoints(mock)
                    t_last_fetch = now
            pid = unit.pid
            if pid is not None and now - t_last_rss > 2.0:
                r = _rss_mb(pid)
                if r is not None:
                    self.rss.append((now, pid, r))
                t_last_rss = now
            time.sleep(max(0.0, POLL_S - (time.monotonic() - now)))

    # --- after a run ---------------------------------------------------------------------------------------------
    def evaluate_run(self, run: _RunRecord) -> None:
        for th in self._threads:
            th.join(30.0)
        self._threads = [th for th in self._threads if th.is_alive()]
        text = (run.out_dir / "service.log").read_text(errors="replace")
        chunks = text.split("--- restarter: start")[1:]
        self._check_exceptions(run, text)
        self._check_restarts(run)
        self._check_flight_logs(run)
        self._check_events(run, chunks)
        self._check_rss(run)

    def _check_exceptions(self, run: _RunRecord, text: str) -> None:
        self.checked("exceptions")
        lines = text.splitlines()
        for i, line in enumerate(lines):
            if any(mark in line for mark in _EXCEPTION_MARKS):
                self.violation(run.t_end_s, "exceptions", f"run {run.plan.index}: {' | '.join(lines[i : i + 6])[:400]}")

    def _abnormal_ends(self, run: _RunRecord) -> list[tuple[float, Exit, Exit | None]]:
        """(time of the kill or death, the process, its successor) for each process that did not end cleanly."""
        out = []
        procs = run.processes
        for i, p in enumerate(procs):
            if p.result in ("", "success") or p.t_end_s is None:
                continue
            if p.t_end_s >= run.t_stop_s:  # the run's own stop, past TimeoutStopSec: reported apart
                self.stop_timeouts.append((self.rel(p.t_end_s), p.pid, p.result))
                continue
            kill = [k for k in run.kills if k[1] == p.pid]
            t = kill[0][0] if kill else p.t_end_s
            out.append((t, p, procs[i + 1] if i + 1 < len(procs) else None))
        return out

    def _check_restarts(self, run: _RunRecord) -> None:
        """After a kill -9 the service is back within 10 s; after any other abnormal end (the watchdog's abort) it
        comes back too (recorded, with no time limit but the run's). Back: READY=1 and availability `online`, which
        stays `online` while that process lives (until the run's clean stop)."""
        assert self.listener is not None
        avail = self.listener.timed("availability")
        for t, p, nxt in self._abnormal_ends(run):
            killed = any(k[1] == p.pid for k in run.kills)
            self.checked("restart")
            if nxt is None:
                self.violation(t, "restart", f"pid {p.pid} ({p.result}) was not restarted")
                continue
            online = [ta for ta, b in avail if ta > nxt.t_start_s and b == "online"]
            ready = nxt.t_ready_s
            if ready is None or not online:
                self.violation(t, "restart", f"pid {p.pid} ({p.result}): successor never ready/online")
                continue
            back = max(ready, online[0]) - t
            (self._restart_times if killed else self._other_restart_times).append(back)
            if killed and back > BACK_WITHIN_S:
                self.violation(
                    t,
                    "restart",
                    f"pid {p.pid} (kill -9): back after {back:.1f} s (start {nxt.t_start_s - t:.1f} s, ready "
                    f"{ready - nxt.t_start_s:.1f} s, online {online[0] - nxt.t_start_s:.1f} s after it)",
                )
            # until that process's own end began: the run's stop, a kill, the watchdog's signal, its exit
            ends = [run.t_stop_s, nxt.t_end_s if nxt.t_end_s is not None else run.t_end_s]
            ends += [k[0] for k in run.kills if k[1] == nxt.pid] + [nxt.t_signal_s or math.inf]
            end = min(ends) - 0.1
            later = [(ta, b) for ta, b in avail if online[0] < ta < end]
            if later and later[-1][1] != "online":
                self.violation(t, "restart", f"availability {later[-1][1]!r} while pid {nxt.pid} was up")

    def _check_flight_logs(self, run: _RunRecord) -> None:
        files = sorted(run.out_dir.glob("flight-*.csv"))
        logs = []
        for fpath in files:
            self.checked("flight_log")
            try:
                fl = read_flight_log(fpath)
            except FlightLogError as e:
                self.violation(run.t_end_s, "flight_log", f"{fpath.name} does not parse: {e}")
                continue
            logs.append(fl)
            self._rows += len(fl.ticks)
        ends = {p.pid: t for t, p, _ in self._abnormal_ends(run)}
        assert self.listener is not None
        flying = ("taking_off", "tracking", "holding", "landing", "failsafe")
        status = [b for _, b in self.listener.timed("status") if isinstance(b, dict) and b.get("state") in flying]
        period = 1.0 / self.cfg.control.rate_hz
        for p in run.processes:
            if p.pid not in ends or p.t_end_s is None:
                continue
            mine = [fl for fl in logs if fl.ticks and p.t_start_s <= fl.ticks[0].t_s <= p.t_end_s]
            t_last = max((fl.ticks[-1].t_s for fl in mine), default=-math.inf)
            # a status snapshot is taken by a tick after that tick's row was handed to the log: a status from a
            # later tick than the last row on disk means rows were lost with the process
            later = [float(b["t_s"]) for b in status if p.t_start_s <= float(b["t_s"]) <= p.t_end_s]
            later = [t for t in later if t > t_last + 0.5 * period]
            if later:
                t_first = t_last if math.isfinite(t_last) else min(later)
                n = max(1, round((max(later) - t_first) / period))
                self._rows_lost += n
                self.violation(
                    ends[p.pid],
                    "flight_log",
                    f"pid {p.pid} ({p.result}): the tick of a status {max(later) - t_first:.3f} s after its last row "
                    f"on disk (>= {n} row(s) lost)",
                )

    def _check_events(self, run: _RunRecord, chunks: list[str]) -> None:
        assert self.listener is not None
        got = []
        seen: set[tuple[object, object, object]] = set()
        for ta, b in self.listener.timed("event"):
            key = (b.get("t_s"), b.get("kind"), b.get("message")) if isinstance(b, dict) else None
            if key is None or key in seen:  # QoS 1 is at least once: a re-delivery after a broker restart
                self._events_duplicated += key is not None
                continue
            seen.add(key)
            got.append((ta, b))
        killed = {p.pid for p in run.processes if p.result not in ("", "success")}
        for p, chunk in zip(run.processes, chunks, strict=False):
            end = p.t_end_s if p.t_end_s is not None else run.t_end_s
            logged = []
            for line in chunk.splitlines():
                m = _EVENT_LINE.search(line)
                if m and m.group(1) in _EVENT_KINDS:
                    logged.append((m.group(1), m.group(2)))
            mine = [b for _, b in got if p.t_start_s <= float(b.get("t_s", -1)) <= end]
            self._events_sent += len(logged)
            self.checked("events", len(logged))
            i = 0
            missing: list[int] = []
            dropped = sum(int(b.get("dropped_before", 0)) for b in mine)
            for b in mine:
                j = i
                while j < len(logged) and not (
                    logged[j][0] == b["kind"] and logged[j][1].startswith(str(b["message"]))
                ):
                    j += 1
                if j == len(logged):
                    self.violation(end, "events", f"pid {p.pid}: {b['kind']} {b['message']!r} out of order or unknown")
                    continue
                missing += range(i, j)
                i = j + 1
            tail = len(logged) - i
            if p.pid in killed:
                self._events_lost_kill += tail
            else:
                missing += range(i, len(logged))
            self._events_dropped += dropped
            if len(missing) > dropped:
                lost = [logged[k] for k in missing][:3]
                self.violation(
                    end, "events", f"pid {p.pid}: {len(missing)} event(s) missing, {dropped} counted dropped: {lost}"
                )

    def _check_rss(self, run: _RunRecord) -> None:
        for p in run.processes:
            if p.t_ready_s is None:
                continue
            xs = [(t, r) for t, pid, r in self.rss if pid == p.pid and t >= p.t_ready_s + RSS_WARMUP_S]
            if len(xs) < 2:
                continue
            self.checked("rss")
            growth = xs[-1][1] - min(r for _, r in xs)
            self._rss_growth = max(self._rss_growth, growth)
            self._rss_span_s = max(self._rss_span_s, xs[-1][0] - xs[0][0])
            if growth >= RSS_LIMIT_MB:
                self.violation(xs[-1][0], "rss", f"pid {p.pid}: RSS grew {growth:.1f} MB")

    # --- the soak ------------------------------------------------------------------------------------------------
    def run(self) -> SoakResult:
        self.out.mkdir(parents=True, exist_ok=True)
        # The soak stands for systemd (PID 1, never starved) and for the autopilot's own processor: it and all it
        # starts run at the companion unit's Nice=, so that the load of other jobs on a shared machine does not
        # inject faults (a late restart, a stalled autopilot) that the schedule did not draw.
        _renice(os.getpid(), UnitSettings.from_unit().nice)
        load0 = os.getloadavg()
        with Mosquitto(self.out, persistence=True) as broker:
            self.broker = broker
            self.listener = Listener(broker.host, broker.port, f"{PREFIX}/#")
            self.listener.start()
            try:
                for plan in self.plan:
                    self.fly_run(plan)
            finally:
                self.listener.stop()
                with (self.out / "messages.jsonl").open("w") as fh:  # for a look after the fact
                    for ta, top, b in self.listener.messages:
                        if not top.endswith("/status"):
                            fh.write(json.dumps([round(self.rel(ta), 3), top, b]) + "\n")
        return SoakResult(self.report(load0), self.timeline())

    def report(self, load0: tuple[float, float, float]) -> dict[str, Any]:
        kinds = {k: 0 for k in FAULT_KINDS}
        for f in self.fault_log:
            if "skipped" not in f and "error" not in f:
                kinds[f["kind"]] += 1
        restarts = sum(1 for r in self.runs for p in r.processes if p.restarted)
        results: dict[str, int] = {}
        for r in self.runs:
            for p in r.processes:
                results[p.result or "running"] = results.get(p.result or "running", 0) + 1
        by_inv = dict.fromkeys(INVARIANTS, 0)
        for v in self.violations:
            by_inv[v.invariant] = by_inv.get(v.invariant, 0) + 1
        wall = time.monotonic() - self.t_soak0
        return {
            "minutes": self.minutes,
            "seed": self.seed,
            "wall_minutes": round(wall / 60.0, 2),
            "runs": [
                {**r.plan.to_json(), "faults": len(r.plan.faults), "processes": len(r.processes)} for r in self.runs
            ],
            "faults": sum(kinds.values()),
            "fault_kinds": {k: v for k, v in kinds.items() if v},
            "faults_not_injected": [f for f in self.fault_log if "skipped" in f or "error" in f],
            "violations": [v.to_json() for v in self.violations],
            "violations_by_invariant": by_inv,
            "checks": dict(self._checks),
            "restarts": restarts,
            "process_ends": results,
            "stop_timeouts": sorted(set(self.stop_timeouts)),
            "restart_back_s": _spread(self._restart_times),
            "watchdog_restart_back_s": _spread(self._other_restart_times),
            "log_rows": self._rows,
            "log_rows_lost": self._rows_lost,
            "log_flush": "each row is handed to the kernel as it is written (a kill -9 loses none); fsync each second",
            "events": self._events_sent,
            "events_lost": self._events_lost_kill,
            "events_dropped_counted": self._events_dropped,
            "events_duplicated": self._events_duplicated,
            "rss_growth_mb": round(self._rss_growth, 2),
            "rss_window_s": round(self._rss_span_s, 1),
            "setpoints": len(self.setpoint_times),
            "monitor_gaps": {
                "n": len(self.monitor_gaps),
                "max_s": round(max((g for _, g in self.monitor_gaps), default=0.0), 2),
            },
            "max_state_interval_s": round(self._max_sample_gap(), 3),
            "companion_fence_overshoot_m": round(max((o for _, o in self.companion_fence_overshoot), default=0.0), 3),
            "takeover_crossed_starts": [
                {"time_s": round(t, 2), "offboard_s": round(d, 2)} for t, d in self.crossed_starts
            ],
            "companion_fence_outside_s": round(len(self.companion_fence_overshoot) * POLL_S, 2),
            "machine": {
                "cpu": cpu_name(),
                "cores": os.cpu_count(),
                "load_avg_1_before": round(load0[0], 2),
                "load_avg_1_after": round(os.getloadavg()[0], 2),
            },
        }

    def _max_sample_gap(self) -> float:
        """The longest time between two ground-truth samples within a run (the checks' resolution)."""
        ts = [t for t, *_ in self.samples]
        gaps = [b - a for a, b in itertools.pairwise(ts) if 0 < b - a < 60.0]
        return max(gaps, default=0.0)

    def timeline(self) -> dict[str, Any]:
        assert self.listener is not None
        status = [
            (self.rel(t), b.get("state"))
            for t, b in self.listener.timed("status")
            if isinstance(b, dict) and "state" in b
        ]
        return {
            "samples": [(self.rel(t), m, a, ld) for t, m, a, ld, _ in self.samples[::4]],
            "status": status[::2],
            "faults": self.fault_log,
            "violations": [v.to_json() for v in self.violations],
            "runs": [(self.rel(r.t0_s), self.rel(r.t_end_s), r.plan.scenario) for r in self.runs],
        }


def run_soak(minutes: float, seed: int, out_dir: Path, log: Callable[[str], None] = lambda s: None) -> SoakResult:
    return Soak(minutes, seed, out_dir, log).run()


def table(report: dict[str, Any]) -> str:
    lines = [
        f"soak: {report['minutes']:g} min planned, {report['wall_minutes']:.1f} min flown, seed {report['seed']}, "
        f"{len(report['runs'])} runs; {report['machine']['cpu']}, {report['machine']['cores']} cores, load "
        f"{report['machine']['load_avg_1_before']} -> {report['machine']['load_avg_1_after']}",
        "",
        f"{'fault':22s} {'count':>6s}",
    ]
    for k, v in report["fault_kinds"].items():
        lines.append(f"{k:22s} {v:6d}")
    lines.append(f"{'total':22s} {report['faults']:6d}  ({len(report['fault_kinds'])} kinds)")
    lines += ["", f"{'invariant':22s} {'checks':>8s} {'violations':>10s}"]
    for k, v in report["violations_by_invariant"].items():
        lines.append(f"{k:22s} {report['checks'].get(k, 0):8d} {v:10d}")
    lines += [
        "",
        f"restarts {report['restarts']} (ends: {report['process_ends']}); back after a kill: "
        f"max {report['restart_back_s']['max']} s, median {report['restart_back_s']['median']} s; after a "
        f"watchdog abort: max {report['watchdog_restart_back_s']['max']} s",
        f"flight-log rows {report['log_rows']}, lost {report['log_rows_lost']}; events {report['events']}, lost with a "
        f"killed process {report['events_lost']}, counted dropped {report['events_dropped_counted']}",
        f"RSS growth {report['rss_growth_mb']} MB (longest window {report['rss_window_s']} s); "
        f"setpoints {report['setpoints']}; past the companion's own fence: max {report['companion_fence_overshoot_m']}"
        f" m, {report['companion_fence_outside_s']} s in all",
    ]
    for v in report["violations"]:
        lines.append(f"VIOLATION {v['time_s']:8.1f} s {v['invariant']}: {v['detail']}")
    return "\n".join(lines)


def plot_timeline(tl: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_f, ax_m, ax_s) = plt.subplots(
        3, 1, figsize=(14, 8), sharex=True, gridspec_kw={"height_ratios": [3, 1, 1.4]}
    )
    kinds = list(FAULT_KINDS)
    for f in tl["faults"]:
        y = kinds.index(f["kind"])
        x0 = f["t_s"] / 60.0
        w = max(f["duration_s"], 0.6) / 60.0
        ax_f.broken_barh([(x0, w)], (y - 0.4, 0.8), color="tab:orange")
    ax_f.set_yticks(range(len(kinds)), kinds, fontsize=8)
    for v in tl["violations"]:
        ax_f.axvline(v["time_s"] / 60.0, color="red", lw=1.5)
    ax_f.set_title("faults (bars), invariant violations (red lines)")
    modes = sorted({m for _, m, _, _ in tl["samples"]})
    xs = [t / 60.0 for t, *_ in tl["samples"]]
    ax_m.scatter(xs, [modes.index(m) for _, m, _, _ in tl["samples"]], s=1, color="tab:blue")
    ax_m.set_yticks(range(len(modes)), modes, fontsize=8)
    ax_m.set_title("the vehicle's flight mode (the mock's ground truth)")
    states = sorted({s for _, s in tl["status"] if s})
    ax_s.scatter(
        [t / 60.0 for t, s in tl["status"] if s],
        [states.index(s) for _, s in tl["status"] if s],
        s=1,
        color="tab:green",
    )
    ax_s.set_yticks(range(len(states)), states, fontsize=8)
    ax_s.set_title("the service's state (MQTT status)")
    for t0, t1, scen in tl["runs"]:
        for ax in (ax_f, ax_m, ax_s):
            ax.axvspan(t0 / 60.0, t1 / 60.0, color="0.93", zorder=-1)
        ax_f.text(t0 / 60.0, len(kinds) - 0.3, scen, fontsize=7)
    ax_s.set_xlabel("soak time, min")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
