"""`svt-companion run`: the service on the drone. One asyncio TaskGroup wires the adapters to the pure core.

Tasks:
- perception: a worker thread reads the newest frame, looks up the pursuer's pose at the frame's capture time,
  detects the marker (ROI around the prediction the control tick last published) and queues the observation;
- control: the fixed-rate tick (default 50 Hz): fuse queued observations -> tracker -> safety -> shaper ->
  setpoint; it also writes the flight log row, feeds the systemd watchdog (only while the tick keeps its rate) and
  publishes the status snapshot;
- actions: carries out the supervisor's actions (arm, takeoff, start offboard, hold, land) one at a time, each
  with a timeout, and feeds the outcomes back as triggers;
- mqtt: the bridge (optional): status, events, commands;
- signals: SIGTERM / SIGINT -> the supervisor's configured stop action, then a clean exit.

Blocking work (camera reads, detection, file writes) stays off the event loop. Nothing the broker, the camera or
telemetry does can delay the control tick beyond one await with a timeout.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import json
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.adapters.camera_info import read_camera_info
from companion.adapters.frames import CameraSourceParams, FrameSource, open_source
from companion.adapters.mavsdk_link import LandedState, LinkError, LinkEventKind, LinkParams, MavsdkLink
from companion.adapters.mqtt_bridge import Event, EventKind, MqttBridge, StatusSnapshot
from companion.adapters.sdnotify import NotifyEnv, SdNotifier, TickRateGate
from companion.commands import Command, CommandError, CommandKind, apply_set
from companion.config import CompanionConfig
from companion.core.estimator import UpdateResult
from companion.core.geometry import CameraModel, Pose, rot_y
from companion.core.observer import FullFrameSearch, MarkerObserver
from companion.core.safety import SafetyFilter
from companion.core.shaper import VelocityShaper
from companion.core.trackers import make_estimator, make_tracker
from companion.core.types import Mode, PursuerState, TargetEstimate, TargetObservation, TickRecord
from companion.flightlog import FlightLogWriter
from companion.supervisor import Action, State, Supervisor, Trigger

if sys.version_info >= (3, 11):
    from asyncio import TaskGroup
else:  # pragma: no cover - Python 3.10 (JetPack 6): the maintained backport
    from taskgroup import TaskGroup

__all__ = ["Service", "run_service"]

log = logging.getLogger("svt.service")
EXIT_OK = 0
EXIT_FAILED = 1


@dataclass(frozen=True)
class FrameResult:
    t_capture_s: float
    obs: TargetObservation | None
    t_done_s: float
    no_pose: bool = False


@dataclass
class ServiceStats:
    ticks: int = 0
    late_ticks: int = 0
    setpoints: int = 0
    frames: int = 0
    frames_detected: int = 0
    frames_no_pose: int = 0
    gate_rejections: int = 0
    tick_intervals_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=3000))
    frame_to_setpoint_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=3000))


def camera_model(cfg: CompanionConfig) -> CameraModel:
    cam = cfg.camera
    R_bc = rot_y(math.radians(cam.mount_pitch_deg)) @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return read_camera_info(cam.calibration, R_body_cam=R_bc, t_body_cam_m=np.array(cam.mount_offset_body_m))


class Perception:
    """The worker thread: newest frame -> pose at capture -> detection -> observation, queued for the tick."""

    def __init__(self, source: FrameSource, observer: MarkerObserver, link: MavsdkLink) -> None:
        self.source = source
        self.observer = observer
        self.link = link
        self.results: collections.deque[FrameResult] = collections.deque(maxlen=256)
        self.hint: TargetEstimate | None = None  # published by the control tick (immutable record)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="svt-perception", daemon=True)
        self.t_last_frame_s = -math.inf

    def start(self) -> None:
        self.source.start()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.source.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.source.read(timeout_s=0.2)
            except Exception as e:  # a camera adapter error must not kill the thread silently
                log.warning("camera read failed: %s", e)
                time.sleep(0.2)
                continue
            if frame is None:
                continue
            self.t_last_frame_s = time.monotonic()
            st = self.link.pose_at(frame.t_capture_s)
            if st is None:
                self.results.append(FrameResult(frame.t_capture_s, None, time.monotonic(), no_pose=True))
                continue
            pose = Pose.from_euler(st.p_ned_m, st.roll_rad, st.pitch_rad, st.yaw_rad)
            roi = None
            hint = self.hint
            if hint is not None and hint.is_finite():
                dt = frame.t_capture_s - hint.t_s
                p = hint.p_ned_m + hint.v_ned_m_s * dt
                sigma = math.sqrt(max(0.0, float(np.trace(hint.P[:3, :3])))) + 0.5 * abs(dt)
                roi = self.observer.roi_from_prediction(p, sigma, pose)
            det = self.observer.detect(frame.image, roi)
            obs = self.observer.to_observation(frame.t_capture_s, det, pose) if det is not None else None
            self.results.append(FrameResult(frame.t_capture_s, obs, time.monotonic()))


class LogThread:
    """Flight-log rows are written by a thread so that file I/O never stalls the tick."""

    def __init__(self, path: Path, metadata: dict[str, Any]) -> None:
        self.path = path
        self._q: queue.Queue[TickRecord | None] = queue.Queue(maxsize=10000)
        self._writer = FlightLogWriter(path, metadata)
        self._thread = threading.Thread(target=self._run, name="svt-flightlog", daemon=True)
        self.dropped = 0
        self._thread.start()

    def put(self, tick: TickRecord) -> None:
        try:
            self._q.put_nowait(tick)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                break
            self._writer.write(item)
        self._writer.close()

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(timeout=5.0)


class Service:
    def __init__(self, cfg: CompanionConfig, *, environ: dict[str, str] | None = None) -> None:
        self.cfg = cfg
        env = dict(os.environ if environ is None else environ)
        self.notifier = SdNotifier(NotifyEnv.from_environ(env))
        self.camera = camera_model(cfg)
        self.link = MavsdkLink(
            LinkParams(
                url=cfg.autopilot.url,
                connect_timeout_s=cfg.autopilot.connect_timeout_s,
                command_timeout_s=cfg.autopilot.command_timeout_s,
            )
        )
        src_params = CameraSourceParams(cfg.camera.width, cfg.camera.height, cfg.camera.fps, cfg.camera.fourcc)
        self.source = open_source(cfg.camera.source, src_params)
        # the budgeted search keeps perception at camera rate: no lost frame pays for a whole-frame search
        # (docs/perception.md)
        self.observer = MarkerObserver(self.camera, cfg.marker, use_roi=True, full_frame=FullFrameSearch.BUDGETED)
        self.perception = Perception(self.source, self.observer, self.link)
        self.estimator = make_estimator(cfg.estimator, cfg.tracker)
        self.tracker = make_tracker(
            cfg.tracker, cfg.target_model, self.camera, cfg.safety.geofence, marker_size_m=cfg.marker.size_m
        )
        self.safety = SafetyFilter(cfg.safety)
        dt = 1.0 / cfg.control.rate_hz
        self.shaper = VelocityShaper(replace(cfg.shaper, dt_s=dt))
        self.supervisor = Supervisor(
            auto_takeoff=cfg.supervisor.auto_takeoff,
            auto_start=cfg.supervisor.auto_start,
            on_stop=cfg.supervisor.on_stop.value,
            lost_action=cfg.supervisor.lost_action.value,
        )
        self.gate = TickRateGate(cfg.control.rate_hz, cfg.control.watchdog_min_rate_fraction)
        self.stats = ServiceStats()
        self._actions: asyncio.Queue[Action] = asyncio.Queue()
        self._exit = asyncio.Event()
        self._status: StatusSnapshot | None = None
        self._v_cmd = np.zeros(3)
        self._ftv_frames = 0
        self._ftv_detected = 0
        self._last_mode = Mode.IDLE
        self._t_lost_s = math.inf
        self._yaw_rad = 0.0
        self._seen_t_capture_s = -math.inf
        self.bridge: MqttBridge | None = None
        if cfg.mqtt.host:
            self.bridge = MqttBridge.from_config(cfg.mqtt, cfg.vehicle.id, lambda: self._status, self._on_command)
        self.flight_log: LogThread | None = None

    # --- events and commands -------------------------------------------------------------------------------------
    def _event(self, kind: EventKind, message: str, **data: Any) -> None:
        log.info("%s: %s %s", kind.value, message, data or "")
        if self.bridge is not None:
            self.bridge.post_event(Event.make(time.monotonic(), kind, message, **data))

    def _trigger(self, trig: Trigger, detail: str = "") -> None:
        before = self.supervisor.state
        actions = self.supervisor.handle(time.monotonic(), trig, detail)
        after = self.supervisor.state
        if after is not before:
            self._event(EventKind.STATE_CHANGE, f"{before.value} -> {after.value}", trigger=trig.value, detail=detail)
            self.notifier.status(f"{after.value}: {detail or trig.value}")
        for a in actions:
            self._actions.put_nowait(a)

    def _on_command(self, cmd: Command) -> str | None:
        if cmd.kind is CommandKind.SET:
            try:
                tracker, target_model = apply_set(cmd, self.tracker.p, self.tracker.tm)
            except CommandError as e:
                return e.message
            self.tracker.set_params(tracker, target_model)
            return None
        trig = {
            CommandKind.START: Trigger.CMD_START,
            CommandKind.STOP: Trigger.CMD_STOP,
            CommandKind.HOLD: Trigger.CMD_HOLD,
            CommandKind.LAND: Trigger.CMD_LAND,
        }[cmd.kind]
        before = (self.supervisor.state, len(self._actions_log))
        self._trigger(trig, f"command {cmd.id}")
        if (self.supervisor.state, len(self._actions_log)) == before and self._actions.empty():
            return f"'{cmd.kind.value}' does nothing in state {self.supervisor.state.value}"
        return None

    def request_stop(self, reason: str = "stop requested") -> None:
        """The clean stop SIGTERM gives (the configured on_stop action, then exit), for a caller that embeds the
        service; call it on the service's event loop (loop.call_soon_threadsafe from another thread)."""
        self._trigger(Trigger.SHUTDOWN, reason)

    @property
    def _actions_log(self) -> list[Any]:
        return self.supervisor.history

    # --- actions -------------------------------------------------------------------------------------------------
    async def _do(self, action: Action) -> None:
        link = self.link
        try:
            if action is Action.ARM:
                await link.arm()
                self._trigger(Trigger.ARMED)
            elif action is Action.TAKEOFF:
                await link.set_takeoff_altitude(self.cfg.supervisor.takeoff_alt_m)
                await link.takeoff(wait=True)
                self._trigger(Trigger.AIRBORNE)
            elif action is Action.START_OFFBOARD:
                st = link.latest_pose()
                self._yaw_rad = st.yaw_rad if st is not None else 0.0
                self.tracker = make_tracker(
                    self.tracker.p,
                    self.tracker.tm,
                    self.camera,
                    self.cfg.safety.geofence,
                    yaw_rad=self._yaw_rad,
                    marker_size_m=self.cfg.marker.size_m,
                )
                self._last_mode = Mode.IDLE
                self.shaper.reset(np.zeros(3), np.zeros(3))
                await link.start_offboard((0.0, 0.0, 0.0))
                self._trigger(Trigger.OFFBOARD_STARTED)
            elif action is Action.HOLD:
                await link.hold()
            elif action is Action.STOP_COMMANDING:
                link.stop_commanding()
            elif action is Action.LAND:
                await link.land(wait=True)
                self._trigger(Trigger.LANDED)
            elif action is Action.EXIT:
                self._exit.set()
        except LinkError as e:
            self._event(EventKind.ERROR, f"{action.value} failed: {e}")
            self._trigger(Trigger.ERROR, f"{action.value}: {e}")

    async def _action_loop(self) -> None:
        while True:
            try:
                action = await asyncio.wait_for(self._actions.get(), 0.5)
            except TimeoutError:
                continue
            await self._do(action)

    # --- the control tick ----------------------------------------------------------------------------------------
    def _fuse(self) -> bool:
        detected = False
        res = self.perception.results
        while res:
            r = res.popleft()
            self.stats.frames += 1
            self._ftv_frames += 1
            if r.no_pose:
                self.stats.frames_no_pose += 1
                self.tracker.notify_frame(r.t_capture_s, False)
                continue
            fused = False
            if r.obs is not None:
                out = self.estimator.update(r.obs)
                fused = out in (UpdateResult.FUSED, UpdateResult.INITIALISED)
                self.stats.gate_rejections += out is UpdateResult.REJECTED_GATE
            if fused:
                self.stats.frames_detected += 1
                self._ftv_detected += 1
                detected = True
                self._seen_t_capture_s = max(self._seen_t_capture_s, r.t_capture_s)
            self.tracker.notify_frame(r.t_capture_s, fused)
        return detected

    async def _tick(self, t: float) -> None:
        detected = self._fuse()
        pursuer: PursuerState | None = self.link.latest_pose()
        est = self.estimator.estimate(t)
        self.perception.hint = est
        tracking = self.supervisor.state is State.TRACKING and self.link.commanding
        v_sp = np.zeros(3)
        mode = self.tracker.mode
        recovery = None
        if pursuer is not None:
            out = self.tracker.update(t, pursuer, est)
            mode = out.mode
            recovery = out.recovery
            if out.switch is not None:
                extra: dict[str, Any] = {}
                if out.recovery is not None and out.mode is Mode.RECOVERY:
                    # the paper's Definition 1, reported with every recovery
                    rp = out.recovery
                    extra = {
                        "recoverable": rp.recoverable,
                        "time_to_reach_s": round(rp.time_to_reach_s, 3),
                        "clamped": rp.clamped,
                        "shortfall_m": round(rp.shortfall_m, 3),
                        "corners_in_view": rp.corners_in_view,
                    }
                self._event(
                    EventKind.MODE_SWITCH,
                    f"{self._last_mode.value} -> {out.mode.value}",
                    reason=out.switch.value,
                    **extra,
                )
            if out.mode is Mode.LOST and self._last_mode is not Mode.LOST:
                self._t_lost_s = t
            if tracking and out.mode is Mode.LOST and t - self._t_lost_s >= self.cfg.supervisor.lost_timeout_s:
                self._trigger(Trigger.TARGET_LOST_TOO_LONG, f"target lost for {t - self._t_lost_s:.0f} s")
            self._last_mode = out.mode
            if tracking:
                safe = self.safety.apply(t, out.v_cmd_ned_m_s, pursuer)
                shaped = self.shaper.step(safe.v_ned_m_s)
                v_sp = shaped.v_ned_m_s
                if not self.cfg.safety.geofence.contains(pursuer.p_ned_m):
                    self._trigger(Trigger.GEOFENCE, "pursuer outside the geofence")
        if tracking:
            try:
                sent = await asyncio.wait_for(self.link.set_velocity_ned(v_sp, self._yaw_rad), 0.1)
            except (LinkError, TimeoutError) as e:
                sent = False
                self._event(EventKind.ERROR, f"setpoint not sent: {e}")
            if sent:
                self.stats.setpoints += 1
                if detected and self._seen_t_capture_s > -math.inf:
                    self.stats.frame_to_setpoint_s.append(time.monotonic() - self._seen_t_capture_s)
        self._v_cmd = v_sp
        for ev in self.link.drain_events():
            if ev.kind is LinkEventKind.OFFBOARD_ENDED:
                self._trigger(Trigger.PILOT_TOOK_OVER, ev.detail)
            elif ev.kind is LinkEventKind.DISCONNECTED:
                self._trigger(Trigger.AUTOPILOT_LOST, ev.detail)
            elif ev.kind is LinkEventKind.WATCHDOG_TRIPPED:
                self._trigger(Trigger.ERROR, ev.detail)
        nan3 = np.full(3, np.nan)
        p_p = pursuer.p_ned_m if pursuer is not None else nan3
        rec = TickRecord(
            t_s=t,
            mode=mode,
            detected=detected,
            p_pursuer_ned_m=p_p,
            v_pursuer_ned_m_s=pursuer.v_ned_m_s if pursuer is not None else nan3,
            p_target_est_ned_m=est.p_ned_m if est is not None else nan3,
            v_target_est_ned_m_s=est.v_ned_m_s if est is not None else nan3,
            v_cmd_ned_m_s=v_sp,
            p_target_true_ned_m=nan3,
            offset_ned_m=self.tracker.offset_ned_m,
            frames=self._ftv_frames,
            frames_detected=self._ftv_detected,
            switch_reason=None,
            recovery_pose_ned_m=recovery.pose_ned_m if recovery is not None else None,
            recoverable=recovery.recoverable if recovery is not None else None,
        )
        if self.flight_log is not None and self.supervisor.flying:
            self.flight_log.put(rec)
        total_f = max(1, self.stats.frames)
        st = self.link.status()
        self._status = StatusSnapshot(
            t_s=t,
            state=self.supervisor.state,
            mode=mode,
            visible=detected or (self.tracker.mode is Mode.VISUAL),
            target_ned_m=tuple(est.p_ned_m) if est is not None else None,
            pursuer_ned_m=tuple(p_p) if pursuer is not None else None,
            setpoint_ned_m_s=tuple(v_sp),
            ftv=self.stats.frames_detected / total_f if self.stats.frames else None,
            armed=st.armed,
            flight_mode=st.mode.value,
            frame_rate_hz=self.source.stats().fps,
            tick_rate_hz=self._tick_rate(),
        )
        self._ftv_frames = self._ftv_detected = 0

    def _tick_rate(self) -> float | None:
        iv = self.stats.tick_intervals_s
        if len(iv) < 10:
            return None
        recent = list(iv)[-50:]
        return 1.0 / (sum(recent) / len(recent))

    async def _control_loop(self) -> None:
        period = 1.0 / self.cfg.control.rate_hz
        t_next = time.monotonic()
        t_prev = None
        while True:
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                self.stats.late_ticks += 1
                if delay < -period:  # more than a period behind: skip, don't burst
                    t_next = time.monotonic()
            t = time.monotonic()
            if t_prev is not None:
                self.stats.tick_intervals_s.append(t - t_prev)
            t_prev = t
            self.stats.ticks += 1
            await self._tick(t)
            self.gate.tick(t)
            if self.gate.healthy(t):
                self.notifier.watchdog()

    # --- start-up and shut-down ----------------------------------------------------------------------------------
    async def _wait_exit(self) -> None:
        await self._exit.wait()
        raise _Exit

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread (tests)
                loop.add_signal_handler(sig, self._trigger, Trigger.SHUTDOWN, signal.Signals(sig).name)
        self.notifier.status(State.WAITING_FOR_AUTOPILOT.value)
        try:
            await self.link.connect()
        except LinkError as e:
            log.error("autopilot: %s", e)
            print(f"svt-companion: error: {e}", flush=True)
            await self.link.close()
            return EXIT_FAILED
        # Whether the vehicle is flying decides everything after (a restart in the air must not arm and take off),
        # and the landed state arrives in its own message, after the first position: wait for both.
        try:
            st = await self.link.wait_until(
                lambda s: s.t_last_telemetry_s > -math.inf and s.landed is not LandedState.UNKNOWN,
                10.0,
                "first telemetry with the landed state",
            )
        except LinkError as e:
            st = self.link.status()
            if st.t_last_telemetry_s == -math.inf:
                log.error("autopilot: %s", e)
                print(f"svt-companion: error: {e}", flush=True)
                await self.link.close()
                return EXIT_FAILED
            log.warning("autopilot: no landed state; treating the vehicle as possibly in the air")
        in_air = st.in_air or st.landed is not LandedState.ON_GROUND
        if self.cfg.log.flight_log:
            self.cfg.log.dir.mkdir(parents=True, exist_ok=True)
            name = time.strftime("flight-%Y%m%d-%H%M%S.csv")
            self.flight_log = LogThread(
                self.cfg.log.dir / name, {"vehicle": self.cfg.vehicle.id, "tracker": self.cfg.tracker.kind}
            )
        self.perception.start()
        self._trigger(Trigger.AUTOPILOT_CONNECTED_IN_AIR if in_air else Trigger.AUTOPILOT_CONNECTED)
        self.notifier.ready(f"{self.supervisor.state.value}")
        code = EXIT_OK
        try:
            async with TaskGroup() as tg:
                tg.create_task(self._control_loop(), name="control")
                tg.create_task(self._action_loop(), name="actions")
                if self.bridge is not None:
                    tg.create_task(self.bridge.run(), name="mqtt")
                tg.create_task(self._wait_exit(), name="exit")
        except Exception as group:  # the TaskGroup's ExceptionGroup; _Exit alone is the clean stop
            failures = [e for e in getattr(group, "exceptions", [group]) if not isinstance(e, _Exit)]
            for f in failures:
                log.error("service failed: %r", f)
            code = EXIT_FAILED if failures else EXIT_OK
        finally:
            self.notifier.stopping("stopping")
            summary = self.summary()
            log.info("run summary: %s", json.dumps(summary))
            self.perception.stop()
            if self.flight_log is not None:
                self.flight_log.close()
                with contextlib.suppress(OSError):
                    self.flight_log.path.with_suffix(".summary.json").write_text(json.dumps(summary, indent=1))
            try:
                await asyncio.wait_for(self.link.close(), 10.0)
            except (LinkError, TimeoutError) as e:
                log.error("autopilot link close: %s", e)
            self.notifier.close()
        return code

    def summary(self) -> dict[str, Any]:
        """Counters and timing of this run (also written beside the flight log as *.summary.json)."""
        ob = self.observer.stats
        iv = np.array(self.stats.tick_intervals_s)
        lat = np.array(self.stats.frame_to_setpoint_s)

        def pct(a: np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if len(a) else None

        return {
            "tick_interval_ms": {"median": _ms(pct(iv, 50)), "p99": _ms(pct(iv, 99)), "max": _ms(pct(iv, 100))},
            "frame_to_setpoint_ms": {"median": _ms(pct(lat, 50)), "p99": _ms(pct(lat, 99)), "n": len(lat)},
            "ticks": self.stats.ticks,
            "late_ticks": self.stats.late_ticks,
            "setpoints": self.stats.setpoints,
            "frames": self.stats.frames,
            "frames_detected": self.stats.frames_detected,
            "frames_no_pose": self.stats.frames_no_pose,
            "observer": dataclasses.asdict(ob),
            "estimator": dataclasses.asdict(self.estimator.counters),
            "camera_fps": _finite_or_none(self.source.stats().fps),
            "camera_dropped": self.source.stats().dropped,
            "flight_log_dropped": self.flight_log.dropped if self.flight_log is not None else 0,
        }


def _ms(x: float | None) -> float | None:
    return None if x is None else round(1000.0 * x, 3)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


class _Exit(Exception):
    pass


def run_service(cfg: CompanionConfig) -> int:
    logging.basicConfig(
        level=getattr(logging, cfg.log.level.name, logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return asyncio.run(Service(cfg).run())
