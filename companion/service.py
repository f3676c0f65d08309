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
- signals: SIGTERM / SIGINT -> the supervisor's configured stop action, then a clean exit;
- recording (optional, `log.mcap` / `foxglove.port`): frames, ticks and events go to companion.recording.Recorder,
  whose own process writes the MCAP file and feeds the live Foxglove server; the callers only enqueue.

Blocking work (camera reads, detection, the flight log's fsync) stays off the event loop; the tick writes its
log row itself, a few hundred bytes into the page cache, so that no tick that ran is lost with the process.
Nothing the broker, the camera or telemetry does can delay the control tick beyond one await with a timeout.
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
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion import __version__
from companion.adapters.aio import check_cancelled
from companion.adapters.camera_info import read_camera_info
from companion.adapters.frames import (
    CameraSourceParams,
    Frame,
    FrameSkipped,
    FrameSource,
    FrameSourceError,
    SourceStats,
    open_source,
)
from companion.adapters.mavsdk_link import (
    LandedState,
    LinkError,
    LinkEventKind,
    LinkParams,
    LinkStatus,
    MavsdkLink,
    Overruled,
)
from companion.adapters.mqtt_bridge import MqttBridge, StatusSnapshot
from companion.adapters.sdnotify import NotifyEnv, SdNotifier, TickRateGate
from companion.commands import Command, CommandDesk, CommandError, CommandHandler, CommandKind, apply_set
from companion.config import CompanionConfig, ConfigError, MqttConfig, read_password, tls_context
from companion.core.envelope import envelope_read
from companion.core.events import Event, EventKind
from companion.core.geometry import CameraModel, Pose, rot_y
from companion.core.observer import FullFrameSearch, MarkerObserver, Roi
from companion.core.pipeline import FrameInput, Pipeline, PipelineParams
from companion.core.types import Mode, PursuerState, TickRecord
from companion.core.vehicle_limits import within_envelope
from companion.flightlog import FlightLogWriter
from companion.preflight import PREFLIGHT_PARAMS, evaluate, failures, limits_from_config
from companion.supervisor import Action, State, Supervisor, Trigger

if TYPE_CHECKING:  # imported only when recording or streaming is configured (it loads the Foxglove SDK)
    from companion.recording import Recorder

if sys.version_info >= (3, 11):
    from asyncio import TaskGroup
else:  # pragma: no cover - Python 3.10 (JetPack 6): the maintained backport
    from taskgroup import TaskGroup

__all__ = ["Service", "run_service"]

log = logging.getLogger("svt.service")
EXIT_OK = 0
EXIT_FAILED = 1
SETPOINT_TIMEOUT_S = 0.1  # the tick's wait for MAVSDK to take a setpoint
BATTERY_WAIT_S = 5.0  # at start-up on the ground, for the battery's first report
CAMERA_WAIT_S = 10.0  # before arming, for the camera's frames (a network camera takes a few seconds to connect)


@dataclass(frozen=True)
class FrameResult:
    frame: FrameInput
    t_done_s: float  # monotonic time the perception thread finished with it


@dataclass
class ServiceStats:
    ticks: int = 0
    late_ticks: int = 0
    setpoints: int = 0
    tick_intervals_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=3000))
    frame_to_setpoint_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=3000))


def make_bridge(
    m: MqttConfig,
    vehicle_id: str,
    status_source: Callable[[], StatusSnapshot | None],
    on_command: CommandHandler | None = None,
    *,
    clock: Callable[[], float] = time.monotonic,
) -> MqttBridge:
    """The MQTT bridge for the `mqtt` section; reads the password file and the TLS files now, so that their errors
    show at start-up."""
    password = read_password(m.password_file) if m.password_file is not None else None
    desk = CommandDesk(on_command, m.commands_enabled, m.allowed_commands, m.timeout_s)
    return MqttBridge(m, vehicle_id, status_source, desk, password=password, ssl_context=tls_context(m), clock=clock)


def pipeline_params(cfg: CompanionConfig) -> PipelineParams:
    return PipelineParams(
        tracker=cfg.tracker,
        target_model=cfg.target_model,
        estimator=cfg.estimator,
        safety=cfg.safety,
        shaper=replace(cfg.shaper, dt_s=1.0 / cfg.control.rate_hz),
        marker=cfg.marker,
        stale_frame_s=cfg.camera.stale_frame_s,
    )


def camera_model(cfg: CompanionConfig) -> CameraModel:
    cam = cfg.camera
    R_bc = rot_y(math.radians(cam.mount_pitch_deg)) @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return read_camera_info(cam.calibration, R_body_cam=R_bc, t_body_cam_m=np.array(cam.mount_offset_body_m))


class Perception:
    """The worker thread: newest frame -> pose at capture -> detection (in the pipeline's ROI), queued for the tick.

    A source that ends (end of file, camera unplugged) or fails to open is reported (`notices`, drained by the
    tick) and opened again after a back-off that doubles up to BACKOFF_MAX_S, so the thread never spins; the
    back-off starts over once a source has delivered for longer than BACKOFF_MAX_S (a flapping one keeps it). A
    frame whose processing raises is counted (`frame_errors`), reported and passed on without a detection. A read
    that raises is counted (`read_errors`) and reported; a frame the source skipped (FrameSkipped: an image file
    that does not decode) is read past at once, any other read error is retried after READ_RETRY_S.
    """

    BACKOFF_MIN_S = 0.5
    BACKOFF_MAX_S = 8.0
    REPORT_EVERY = 100  # a frame that cannot be read or processed is reported the first time and every this many
    READ_RETRY_S = 0.2

    def __init__(
        self,
        open_source: Callable[[], FrameSource],
        observer: MarkerObserver,
        link: MavsdkLink,
        roi: Callable[[float, Pose], Roi | None],
    ) -> None:
        self._open_source = open_source
        self.source: FrameSource | None = None
        self.observer = observer
        self.link = link
        self._roi = roi
        self.results: collections.deque[FrameResult] = collections.deque(maxlen=256)
        self.notices: collections.deque[str] = collections.deque(maxlen=64)  # thread-safe appends, for events
        self.reopens = 0
        self.frame_errors = 0
        self.read_errors = 0
        self.recorder: Recorder | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="svt-perception", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._close_source()

    def stats(self) -> SourceStats:
        src = self.source
        return src.stats() if src is not None else SourceStats(math.nan, 0, 0, True, "not open")

    def _close_source(self) -> None:
        src, self.source = self.source, None
        if src is not None:
            with contextlib.suppress(Exception):
                src.close()

    def _run(self) -> None:
        backoff = self.BACKOFF_MIN_S
        t_opened = -math.inf
        while not self._stop.is_set():
            if self.source is None:
                try:
                    src = self._open_source()
                    src.start()
                    self.source = src
                    t_opened = time.monotonic()
                except (FrameSourceError, OSError, ValueError) as e:
                    self.notices.append(f"camera cannot be opened: {e}; retrying in {backoff:.1f} s")
                    self._stop.wait(backoff)
                    backoff = min(self.BACKOFF_MAX_S, 2.0 * backoff)
                    continue
            try:
                frame = self.source.read(timeout_s=0.2)
            except FrameSkipped as e:  # the source has moved past the bad frame: the next one can come at once
                self._read_failed(e)
                continue
            except Exception as e:  # a camera adapter error must not kill the thread silently
                self._read_failed(e)
                self._stop.wait(self.READ_RETRY_S)
                continue
            if frame is None:
                st = self.source.stats()
                if st.ended:
                    if time.monotonic() - t_opened > self.BACKOFF_MAX_S:
                        backoff = self.BACKOFF_MIN_S
                    why = st.error or "the source ended"
                    self.notices.append(f"camera stopped delivering frames ({why}); reopening in {backoff:.1f} s")
                    self._close_source()
                    self.reopens += 1
                    self._stop.wait(backoff)
                    backoff = min(self.BACKOFF_MAX_S, 2.0 * backoff)
                continue
            try:
                self._process(frame)
            except Exception as e:  # one bad frame (or a detector fault) must not end perception for the flight
                self.frame_errors += 1
                if self.frame_errors == 1 or self.frame_errors % self.REPORT_EVERY == 0:
                    why = f"a frame could not be processed ({type(e).__name__}: {e}); {self.frame_errors} so far"
                    log.warning("%s", why)
                    self.notices.append(why)
                # the tick sees a frame without a detection, not a stalled camera: the notice names the fault
                self.results.append(FrameResult(FrameInput(frame.t_capture_s, None, None), time.monotonic()))

    def _read_failed(self, e: Exception) -> None:
        self.read_errors += 1
        if self.read_errors == 1 or self.read_errors % self.REPORT_EVERY == 0:
            what = "a camera frame was skipped" if isinstance(e, FrameSkipped) else "a camera read failed"
            why = f"{what} ({e}); {self.read_errors} so far"
            log.warning("%s", why)
            self.notices.append(why)  # the tick turns it into an event for the ground

    def _process(self, frame: Frame) -> None:
        st_c = self.link.pose_at(frame.t_capture_s)
        if st_c is None:
            t_done = time.monotonic()
            self.results.append(FrameResult(FrameInput(frame.t_capture_s, None, None), t_done))
            if self.recorder is not None:
                self.recorder.on_frame(frame.t_capture_s, frame.image, None, None, t_done_s=t_done)
            return
        pose = Pose.from_euler(st_c.p_ned_m, st_c.roll_rad, st_c.pitch_rad, st_c.yaw_rad)
        roi = self._roi(frame.t_capture_s, pose)
        det = self.observer.detect(frame.image, roi)
        t_done = time.monotonic()
        self.results.append(FrameResult(FrameInput(frame.t_capture_s, pose, det), t_done))
        if self.recorder is not None:
            self.recorder.on_frame(frame.t_capture_s, frame.image, det, roi, pose, t_done_s=t_done)


class LogThread:
    """The flight log: each row is written by the tick that made it, straight to the kernel (one write of a few
    hundred bytes into the page cache), so a kill -9 or the watchdog's abort loses no tick that ran; a thread
    fsyncs the file every SYNC_S, so that the disk's own latency never reaches the tick. A row that cannot be
    written is counted in `dropped`, never raised; it leaves nothing in the file (FlightLogWriter's direct rows),
    so the rows on disk plus `dropped` are the rows put, through a full disk too."""

    SYNC_S = 1.0

    def __init__(self, path: Path, metadata: dict[str, Any]) -> None:
        self.path = path
        self._writer = FlightLogWriter(path, metadata, direct=True)
        self._fd = self._writer.fileno()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="svt-flightlog-sync", daemon=True)
        self.dropped = 0
        self._thread.start()

    def put(self, tick: TickRecord) -> None:
        try:
            self._writer.write(tick)
        except (OSError, ValueError):  # a full or failing disk must not stop the tick
            self.dropped += 1

    def _run(self) -> None:
        while not self._stop.wait(self.SYNC_S):
            with contextlib.suppress(OSError):  # the rows are flushed as written: fsync needs only the descriptor
                os.fsync(self._fd)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._writer.close()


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
        open_source(cfg.camera.source, src_params)  # a spec it cannot parse fails here, at start-up
        # the budgeted search keeps perception at camera rate: no lost frame pays for a whole-frame search
        # (docs/perception.md)
        self.observer = MarkerObserver(self.camera, cfg.marker, use_roi=True, full_frame=FullFrameSearch.BUDGETED)
        self.pipeline = Pipeline(pipeline_params(cfg), self.camera)
        self.perception = Perception(
            lambda: open_source(cfg.camera.source, src_params), self.observer, self.link, self.pipeline.roi
        )
        self.supervisor = Supervisor(
            auto_takeoff=cfg.supervisor.auto_takeoff,
            auto_start=cfg.supervisor.auto_start,
            on_stop=cfg.supervisor.on_stop,
            lost_action=cfg.supervisor.lost_action,
            lost_timeout_s=cfg.supervisor.lost_timeout_s,
            low_battery_fraction=cfg.supervisor.low_battery_fraction,
        )
        self.gate = TickRateGate(cfg.control.rate_hz, cfg.control.watchdog_min_rate_fraction)
        self.stats = ServiceStats()
        self._actions: asyncio.Queue[Action] = asyncio.Queue()
        self._exit = asyncio.Event()
        self._status: StatusSnapshot | None = None
        self._yaw_rad = 0.0
        self.bridge: MqttBridge | None = None
        if cfg.mqtt.host:
            self.bridge = make_bridge(cfg.mqtt, cfg.vehicle.id, lambda: self._status, self._on_command)
        self.flight_log: LogThread | None = None
        self.recorder: Recorder | None = None

    # --- events and commands -------------------------------------------------------------------------------------
    def _event(self, kind: EventKind, message: str, **data: Any) -> None:
        self._publish(Event.make(time.monotonic(), kind, message, **data))

    def _publish(self, ev: Event) -> None:
        log.info("%s: %s %s", ev.kind.value, ev.message, dict(ev.data) or "")
        if self.bridge is not None:
            self.bridge.post_event(ev)
        if self.recorder is not None:
            self.recorder.on_event(ev)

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
            tr = self.pipeline.tracker
            try:
                tracker, target_model = apply_set(cmd, tr.p, tr.tm)
            except CommandError as e:
                return e.message
            self.pipeline.set_tracker_params(tracker, target_model)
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
                if not await self._camera_delivering(CAMERA_WAIT_S):
                    # a flight that can never see the target is not started; the perception notices say why
                    why = f"the camera delivered no frame within {CAMERA_WAIT_S:.0f} s: not arming"
                    self._event(EventKind.ERROR, why, cause="camera")
                    self._trigger(Trigger.ERROR, why)
                    return
                await link.arm()
                self._trigger(Trigger.ARMED)
            elif action is Action.TAKEOFF:
                await link.set_takeoff_altitude(self.cfg.supervisor.takeoff_alt_m)
                await link.takeoff(wait=True)
                self._trigger(Trigger.AIRBORNE)
            elif action is Action.START_OFFBOARD:
                st = link.latest_pose()
                self._yaw_rad = st.yaw_rad if st is not None else 0.0
                self.pipeline.engage(self._yaw_rad)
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
            # Overruled: the pilot or a failsafe has the vehicle, hands off (an ERROR would put it in Hold)
            trig = Trigger.PILOT_TOOK_OVER if isinstance(e, Overruled) else Trigger.ERROR
            self._trigger(trig, f"{action.value}: {e}")

    async def _camera_delivering(self, timeout_s: float) -> bool:
        """Whether the control tick has fused a fresh frame, waiting up to timeout_s for one."""
        deadline = time.monotonic() + timeout_s
        while not self.pipeline.camera_live(time.monotonic()):
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.05)
        return True

    async def _action_loop(self) -> None:
        while True:
            check_cancelled()  # a shutdown's cancel that a wait_for swallowed (Python 3.11) would hang the stop
            try:
                action = await asyncio.wait_for(self._actions.get(), 0.5)
            except TimeoutError:
                continue
            await self._do(action)

    # --- the control tick ----------------------------------------------------------------------------------------
    def _fuse(self) -> None:
        res = self.perception.results
        while res:
            self.pipeline.frame(res.popleft().frame)
        while self.perception.notices:
            self._event(EventKind.WARNING, self.perception.notices.popleft())

    async def _tick(self, t: float) -> None:
        """One control tick: the pipeline's step, then its I/O (setpoint, events, log row, status)."""
        self._fuse()
        pursuer: PursuerState | None = self.link.latest_pose()
        tracking = self.supervisor.state is State.TRACKING and self.link.commanding
        out = self.pipeline.tick(t, pursuer, engaged=tracking)
        for ev in out.events:
            self._publish(ev)
        if tracking:
            policy = self.supervisor.tick_trigger(lost_for_s=out.lost_for_s, outside_geofence=out.outside_geofence)
            if policy is not None:
                self._trigger(*policy)
            try:
                sending = self.link.set_velocity_ned(out.setpoint_ned_m_s, out.yaw_rad)
                sent = await asyncio.wait_for(sending, SETPOINT_TIMEOUT_S)
            except (LinkError, TimeoutError) as e:
                sent = False
                why = str(e) or f"MAVSDK did not take it within {SETPOINT_TIMEOUT_S} s"
                self._event(EventKind.ERROR, f"setpoint not sent: {why}")
            if sent:
                self.stats.setpoints += 1
                if out.record.detected:
                    self.stats.frame_to_setpoint_s.append(time.monotonic() - self.pipeline.t_newest_fused_s)
        for lev in self.link.drain_events():
            if lev.kind in (LinkEventKind.OFFBOARD_ENDED, LinkEventKind.TAKEOFF_ENDED):
                what = "offboard" if lev.kind is LinkEventKind.OFFBOARD_ENDED else "takeoff"
                self._event(EventKind.FAILSAFE, f"{what} ended ({lev.detail}): stopped commanding", cause="mode_change")
                self._trigger(Trigger.PILOT_TOOK_OVER, lev.detail)
            elif lev.kind is LinkEventKind.DISCONNECTED:
                self._trigger(Trigger.AUTOPILOT_LOST, lev.detail)
            elif lev.kind is LinkEventKind.WATCHDOG_TRIPPED:
                self._trigger(Trigger.ERROR, lev.detail)
        rec = out.record
        if self.flight_log is not None and self.supervisor.flying:
            self.flight_log.put(rec)
        if self.recorder is not None:
            self.recorder.on_tick(rec)
        c = self.pipeline.counters
        est_p = rec.p_target_est_ned_m
        st = self.link.status()
        self._check_battery(st.battery_fraction)
        self._status = StatusSnapshot(
            t_s=t,
            state=self.supervisor.state,
            mode=rec.mode,
            visible=rec.detected or (rec.mode is Mode.VISUAL),
            target_ned_m=tuple(est_p) if math.isfinite(est_p[0]) else None,
            pursuer_ned_m=tuple(rec.p_pursuer_ned_m) if pursuer is not None else None,
            setpoint_ned_m_s=tuple(rec.v_cmd_ned_m_s),
            ftv=c.fused / c.frames if c.frames else None,
            armed=st.armed,
            flight_mode=st.mode.value,
            frame_rate_hz=self.perception.stats().fps,
            tick_rate_hz=self._tick_rate(),
            battery_fraction=st.battery_fraction,
        )

    def _check_battery(self, fraction: float | None) -> None:
        """The supervisor decides; this reports it (an event naming the charge) and carries it out."""
        why = self.supervisor.low_battery(fraction)
        if why is not None and fraction is not None:
            self._event(
                EventKind.FAILSAFE,
                f"{why}: stop tracking and land",
                cause="low_battery",
                battery_fraction=round(fraction, 3),
                threshold=self.supervisor.low_battery_fraction,
            )
            self._trigger(Trigger.LOW_BATTERY, why)

    async def _read_params(self) -> tuple[dict[str, float], str | None]:
        """The autopilot's parameters the envelope and the pre-flight check need, in one read; on a failed read,
        ({}, why)."""
        try:
            return await self.link.get_params(PREFLIGHT_PARAMS), None
        except LinkError as e:
            log.error("autopilot parameters: %s", e)
            return {}, str(e)

    def _fly_envelope(self, params: dict[str, float], read_error: str | None) -> str | None:
        """Fly the configured limits lowered to the vehicle's envelope (companion/core/vehicle_limits.py): one log
        line and an event saying which came from the vehicle. An envelope that cannot be known (the read failed or
        left a parameter out, or a value is impossible) is not guessed: returns why, and nothing flies."""
        env = None
        if read_error is None:
            try:
                env = envelope_read(params)
            except ValueError as e:
                read_error = str(e)
        if env is None:
            why = f"vehicle envelope unknown: {read_error}"
            self._event(EventKind.FAILSAFE, f"{why}; not flying on guessed limits", cause="envelope")
            return why
        flown = within_envelope(self.pipeline.params.shaper, self.pipeline.params.safety, env)
        self.pipeline.set_limits(flown.shaper, flown.safety, env)
        data: dict[str, Any] = {"from_vehicle": ",".join(x.key for x in flown.lowered)}
        data |= {f"shaper_a_max_{ax}_m_s2": round(a, 4) for ax, a in zip("ned", flown.shaper.a_max_m_s2, strict=True)}
        sf = flown.safety
        data |= {
            "v_max_h_m_s": sf.v_max_h_m_s,
            "v_max_up_m_s": sf.v_max_up_m_s,
            "v_max_down_m_s": sf.v_max_down_m_s,
            "brake_accel_m_s2": round(sf.brake_accel_m_s2, 4),
            "yaw_p_1_s": round(env.yaw_p_1_s, 4),
            "yaw_rate_max_deg_s": round(math.degrees(env.yaw_rate_max_rad_s), 2),
        }
        self._event(EventKind.INFO, flown.describe(), cause="envelope", **data)
        return None

    def _preflight(self, params: dict[str, float]) -> bool:
        """Judge the parameters the companion's safety relies on; an event per wrong one. True when all are ok."""
        bad = failures(evaluate(params, limits_from_config(self.cfg)))
        for v in bad:
            self._event(
                EventKind.FAILSAFE,
                f"preflight: {v.message()}",
                cause="preflight",
                parameter=v.name,
                value=v.value,
                expected=v.expected,
            )
        return not bad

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
            check_cancelled()  # as in _action_loop: the tick's wait_for on the setpoint can swallow the stop's cancel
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
        # once the config and what it names have been read: a bad config stays the one line that says so
        log.info(
            "svt-companion %s: vehicle %s, tracker %s", __version__, self.cfg.vehicle.id, self.cfg.tracker.kind.value
        )
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread (tests)
                loop.add_signal_handler(sig, self._trigger, Trigger.SHUTDOWN, signal.Signals(sig).name)
        self.notifier.status(State.WAITING_FOR_AUTOPILOT.value)
        try:
            await self.link.connect()
        except LinkError as e:
            log.error("autopilot: %s", e)
            print(f"svt-companion: error: {e}", file=sys.stderr, flush=True)
            await self.link.close()
            return EXIT_FAILED
        name = time.strftime("flight-%Y%m%d-%H%M%S.csv")
        if self.cfg.log.flight_log or self.cfg.log.mcap:
            self.cfg.log.dir.mkdir(parents=True, exist_ok=True)
        if self.cfg.log.flight_log:
            self.flight_log = LogThread(self.cfg.log.dir / name, self._log_metadata())
        wants_recorder = self.cfg.log.mcap or self.cfg.foxglove.port
        if wants_recorder and not self._open_recorder(self.cfg.log.dir / Path(name).with_suffix(".mcap")):
            if self.flight_log is not None:
                self.flight_log.close()
            await self.link.close()
            return EXIT_FAILED
        self.perception.recorder = self.recorder
        self.perception.start()
        code = EXIT_OK
        try:
            async with TaskGroup() as tg:
                tg.create_task(self._control_loop(), name="control")
                tg.create_task(self._action_loop(), name="actions")
                tg.create_task(self._become_ready(), name="ready")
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
            if self.recorder is not None:
                self.perception.recorder = None
                self.recorder.close()  # before the summary: it reports what was written
            summary = self.summary()
            log.info("run summary: %s", json.dumps(summary))
            self.perception.stop()
            if self.recorder is not None and self.flight_log is None and self.recorder.p.mcap_path is not None:
                with contextlib.suppress(OSError):
                    self.recorder.p.mcap_path.with_suffix(".summary.json").write_text(json.dumps(summary, indent=1))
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

    async def _become_ready(self) -> None:
        """Whether the vehicle is flying decides everything after (a restart in the air must not arm and take off),
        and the landed state arrives in its own message, after the first position: wait for both, at most
        `supervisor.ready_timeout_s`. Past that with no telemetry at all, the supervisor goes to FAILSAFE (nothing
        is armed; the status says so) and the wait goes on."""
        timeout_s = self.cfg.supervisor.ready_timeout_s
        link = self.link

        def has_telemetry(s: LinkStatus) -> bool:
            return s.t_last_telemetry_s > -math.inf

        try:
            st = await link.wait_until(
                lambda s: has_telemetry(s) and s.landed is not LandedState.UNKNOWN,
                timeout_s,
                "first telemetry with the landed state",
            )
        except LinkError as e:
            st = link.status()
            if not has_telemetry(st):
                self._event(
                    EventKind.FAILSAFE, f"autopilot not ready: {e}", cause="ready_timeout", ready_timeout_s=timeout_s
                )
                self._trigger(Trigger.READY_TIMEOUT, f"no telemetry within {timeout_s:.0f} s")
                self.notifier.ready(self.supervisor.state.value)
                while not has_telemetry(st):
                    with contextlib.suppress(LinkError):
                        st = await link.wait_until(has_telemetry, 5.0, "first telemetry")
                self._event(EventKind.INFO, "autopilot telemetry arrived")
            if st.landed is LandedState.UNKNOWN:
                log.warning("autopilot: no landed state; treating the vehicle as possibly in the air")
        in_air = st.in_air or st.landed is not LandedState.ON_GROUND
        if not in_air and self.supervisor.low_battery_fraction > 0:
            # The battery has its own message: a restart after a low-battery landing must know the charge before
            # auto_takeoff could arm (the supervisor's "no new flight" is this process's memory only).
            with contextlib.suppress(LinkError):
                st = await link.wait_until(lambda s: s.battery_fraction is not None, BATTERY_WAIT_S, "battery")
            if st.battery_fraction is None:  # said, not silently passed: the check cannot gate this flight
                self._event(
                    EventKind.WARNING,
                    f"battery charge not reported within {BATTERY_WAIT_S:.0f} s: the low-battery check cannot "
                    "stop a takeoff until it is",
                )
            self._check_battery(st.battery_fraction)
        params, read_error = await self._read_params()
        # the envelope in the air too (a `start` after a restart flies offboard); the check only before the first
        # arm (a restart in the air has armed already: nothing to gate)
        unknown = self._fly_envelope(params, read_error)
        if unknown is not None:
            self._trigger(Trigger.PREFLIGHT_FAILED, unknown)
        elif not in_air and self.cfg.supervisor.preflight and not self._preflight(params):
            self._trigger(Trigger.PREFLIGHT_FAILED, "autopilot parameters make a companion failure unsafe")
        else:
            self._trigger(Trigger.AUTOPILOT_CONNECTED_IN_AIR if in_air else Trigger.AUTOPILOT_CONNECTED)
        self.notifier.ready(f"{self.supervisor.state.value}")

    def _log_metadata(self) -> dict[str, Any]:
        """What every flight log and recording says of the run: which vehicle, which tracker, which version flew."""
        return {"vehicle": self.cfg.vehicle.id, "tracker": self.cfg.tracker.kind, "software_version": __version__}

    def _open_recorder(self, mcap_path: Path) -> bool:
        """The MCAP recording and/or the live Foxglove server (companion/recording); False if it cannot start."""
        from companion.recording import Recorder, RecorderError, RecorderParams

        cfg = self.cfg
        params = RecorderParams(
            mcap_path=mcap_path if cfg.log.mcap else None,
            server_port=cfg.foxglove.port or None,
            server_host=cfg.foxglove.host,
            image_hz=cfg.log.mcap_image_hz,
        )
        try:
            self.recorder = Recorder(
                params,
                self.camera,
                cfg.safety.geofence,
                time_offset_s=time.time() - time.monotonic(),
                metadata=self._log_metadata(),
            )
        except RecorderError as e:
            log.error("%s", e)
            print(f"svt-companion: error: {e}", file=sys.stderr, flush=True)
            return False
        if self.recorder.port is not None:
            log.info("Foxglove live view on ws://%s:%d", cfg.foxglove.host, self.recorder.port)
        return True

    def summary(self) -> dict[str, Any]:
        """Counters and timing of this run (also written beside the flight log as *.summary.json)."""
        ob = self.observer.stats
        c = self.pipeline.counters
        cam = self.perception.stats()
        iv = np.array(self.stats.tick_intervals_s)
        lat = np.array(self.stats.frame_to_setpoint_s)

        def pct(a: np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if len(a) else None

        return {
            "tick_interval_ms": {"median": _ms(pct(iv, 50)), "p99": _ms(pct(iv, 99)), "max": _ms(pct(iv, 100))},
            "frame_to_setpoint_ms": {"median": _ms(pct(lat, 50)), "p99": _ms(pct(lat, 99)), "n": len(lat)},
            "ticks": self.stats.ticks,
            "process_cpu_s": round(time.process_time(), 3),  # all threads: what the recorder and server cost shows here
            "late_ticks": self.stats.late_ticks,
            "setpoints": self.stats.setpoints,
            "frames": c.frames,
            "frames_detected": c.fused,
            "frames_no_pose": c.frames_no_pose,
            "gate_rejections": c.gate_rejections,
            "observer": dataclasses.asdict(ob),
            "estimator": dataclasses.asdict(self.pipeline.estimator.counters),
            "camera_fps": _finite_or_none(cam.fps),
            "camera_dropped": cam.dropped,
            "camera_reopens": self.perception.reopens,
            "camera_read_errors": self.perception.read_errors,
            "flight_log_dropped": self.flight_log.dropped if self.flight_log is not None else 0,
            "recording": self.recorder.stats() if self.recorder is not None else None,
        }


def _ms(x: float | None) -> float | None:
    return None if x is None else round(1000.0 * x, 3)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


class _Exit(Exception):
    pass


def check_log_dir(cfg: CompanionConfig) -> None:
    """ConfigError unless the flight log's folder can be made and written: found before anything connects, not
    after the takeoff."""
    if not (cfg.log.flight_log or cfg.log.mcap):
        return
    from companion.outputs import folder_problem

    why = folder_problem(cfg.log.dir)
    if why is not None:
        raise ConfigError([f"config: log.dir: cannot write flight logs in {cfg.log.dir}: {why}"])


def run_service(cfg: CompanionConfig) -> int:
    logging.basicConfig(
        level=getattr(logging, cfg.log.level.name, logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    check_log_dir(cfg)
    return asyncio.run(Service(cfg).run())
