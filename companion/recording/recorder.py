"""Record a flight as MCAP and stream it live to Foxglove, off the control tick.

`Recorder` consumes what the pipeline produces: processed frames (`on_frame`), tick records (`on_tick`) and events
(`on_event`). Each call only decides what to keep and puts it on a bounded queue (it never blocks: when the queue is
full the item is dropped and counted). A writer process turns the items into Foxglove's well-known messages (JPEG
encoding included) and logs them through the Foxglove SDK to its sinks: an MCAP file and/or the Foxglove WebSocket
server. The server keeps a bounded backlog per client and drops a slow client's oldest messages, so a client that
never reads costs nothing but that backlog.

Channels (docs/visualize.md):

| topic | schema | rate |
|---|---|---|
| /camera/image | foxglove.CompressedImage (JPEG) | frames, decimated to `image_hz` |
| /camera/annotations | foxglove.ImageAnnotations | with each recorded image |
| /camera/calibration | foxglove.CameraCalibration | with each recorded image |
| /tf | foxglove.FrameTransforms (map -> world -> body -> camera) | every tick |
| /scene/tracker | foxglove.SceneUpdate (estimate, covariance, setpoint, reach box, recovery pose) | every tick |
| /scene/geofence | foxglove.SceneUpdate | every `fence_period_s` |
| /svt/tick | svt.TickRecord (JSON Schema) | every tick |
| /svt/events | foxglove.Log | every event |

Times: the pipeline's clock (monotonic on the drone, simulated in svt-sim) plus `time_offset_s`, so that a recording
shows wall-clock time. A message's log time is when the pipeline produced it (a frame: when its processing ended),
never earlier than the message logged before it; its own `timestamp` field is the exact time (a frame's capture).
"""

from __future__ import annotations

import contextlib
import enum
import json
import logging
import math
import multiprocessing
import queue
import signal
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import foxglove
import numpy as np
from foxglove.channels import (
    CameraCalibrationChannel,
    CompressedImageChannel,
    FrameTransformsChannel,
    ImageAnnotationsChannel,
    LogChannel,
    SceneUpdateChannel,
)
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import CompressedImage, Log, LogLevel
from numpy.typing import NDArray

from companion.core.geometry import CameraModel, Pose
from companion.core.observer import Roi
from companion.core.params import Geofence
from companion.core.types import Detection, TickRecord

from . import scene
from .relay import SubprotocolRelay
from .ticks import TICK_SCHEMA, TICK_SCHEMA_NAME, RunningMetrics, tick_to_json

__all__ = ["TOPICS", "EventLike", "RecordedEvent", "Recorder", "RecorderError", "RecorderParams"]

log = logging.getLogger("svt.recording")

TOPIC_IMAGE = "/camera/image"
TOPIC_ANNOTATIONS = "/camera/annotations"
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_TF = "/tf"
TOPIC_SCENE = "/scene/tracker"
TOPIC_FENCE = "/scene/geofence"
TOPIC_TICK = "/svt/tick"
TOPIC_EVENTS = "/svt/events"
# topic -> schema name
TOPICS: dict[str, str] = {
    TOPIC_IMAGE: "foxglove.CompressedImage",
    TOPIC_ANNOTATIONS: "foxglove.ImageAnnotations",
    TOPIC_CALIBRATION: "foxglove.CameraCalibration",
    TOPIC_TF: "foxglove.FrameTransforms",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_FENCE: "foxglove.SceneUpdate",
    TOPIC_TICK: TICK_SCHEMA_NAME,
    TOPIC_EVENTS: "foxglove.Log",
}
PROFILE = "svt"
CLOCK_METADATA = "svt.clock"  # {"time_offset_ns": ...}: message timestamps = the pipeline's t_s + this


class RecorderError(RuntimeError):
    """The recording could not be started (file or port); the message is one line."""


class EventLike(Protocol):
    """What the recorder needs of an event (companion.adapters.mqtt_bridge.Event has it)."""

    @property
    def t_s(self) -> float: ...
    @property
    def kind(self) -> enum.Enum | str: ...
    @property
    def message(self) -> str: ...
    @property
    def data(self) -> tuple[tuple[str, Any], ...]: ...


@dataclass(frozen=True)
class RecordedEvent:
    """An event of a pipeline that has no event type of its own (the lockstep simulator)."""

    t_s: float
    kind: str
    message: str
    data: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class RecorderParams:
    mcap_path: Path | None = None  # None: no file
    overwrite: bool = False  # replace an existing file at mcap_path (else: RecorderError)
    lossless: bool = False  # wait for room instead of dropping (a simulation that runs faster than real time)
    server_port: int | None = None  # None: no live server; 0: any free port
    server_host: str = "127.0.0.1"
    image_hz: float = 10.0  # camera frames kept per second (0: none); the rest are not recorded
    jpeg_quality: int = 75  # 0-100
    queue_size: int = 1024  # items waiting for the writer process (a tick, an event or a frame each)
    frames_in_flight: int = 4  # of which at most this many frames (the big items)
    chunk_size_bytes: int = 256 * 1024  # MCAP chunk: what a SIGKILL can lose at most (uncompressed)
    client_backlog: int = 256  # messages queued per live client before its oldest are dropped
    fence_period_s: float = 1.0  # the geofence is repeated so that a live client joining late sees it

    def __post_init__(self) -> None:
        if not (math.isfinite(self.image_hz) and self.image_hz >= 0):
            raise ValueError(f"image rate must be >= 0 Hz, got {self.image_hz}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"JPEG quality must be 0-100, got {self.jpeg_quality}")
        if self.server_port is not None and not 0 <= self.server_port <= 65535:
            raise ValueError(f"port must be 0-65535, got {self.server_port}")


@dataclass(frozen=True, slots=True)
class _Frame:
    t_ns: int
    t_log_ns: int
    image: NDArray[np.uint8]
    detection: Detection | None
    roi: Roi | None
    pose: Pose | None
    t_s: float


@dataclass(frozen=True, slots=True)
class _Tick:
    t_ns: int
    rec: TickRecord


@dataclass(frozen=True, slots=True)
class _Event:
    t_ns: int
    event: EventLike


_STOP = "stop"  # crosses the process boundary: compared by value
_LEVELS = {"error": LogLevel.Error, "failsafe": LogLevel.Error, "warning": LogLevel.Warning}


class _Writer:
    """The writing side, in the recorder's own process: the Foxglove SDK's sinks and channels, the messages."""

    def __init__(
        self,
        params: RecorderParams,
        camera: CameraModel,
        geofence: Geofence,
        offset_ns: int,
        metadata: Mapping[str, Any] | None,
        frame_slots: Any,
    ) -> None:
        self.p = params
        self.camera = camera
        self.geofence = geofence
        self._offset_ns = offset_ns
        self._frame_slots = frame_slots
        self._ctx = foxglove.Context()
        self._writer: foxglove.MCAPWriter | None = None
        self._server: foxglove.WebSocketServer | None = None
        self._relay: SubprotocolRelay | None = None
        if params.mcap_path is not None:
            opts = MCAPWriteOptions(
                compression=MCAPCompression.Zstd,
                profile=PROFILE,
                chunk_size=params.chunk_size_bytes,
                compression_threads=0,  # compress in the writer process: no extra threads on a small computer
            )
            try:
                self._writer = foxglove.open_mcap(
                    params.mcap_path, allow_overwrite=params.overwrite, context=self._ctx, writer_options=opts
                )
            except Exception as e:  # the SDK raises its own error types for file problems
                raise RecorderError(f"cannot create recording {params.mcap_path}: {e}") from None
            self._writer.write_metadata(CLOCK_METADATA, {"time_offset_ns": str(self._offset_ns)})
            if metadata:
                self._writer.write_metadata("svt.run", {str(k): _meta_str(v) for k, v in metadata.items()})
        if params.server_port is not None:
            try:
                # the SDK's server on a loopback port of its own, behind the relay that takes both protocol names
                self._server = foxglove.start_server(
                    name="svt-companion",
                    host="127.0.0.1",
                    port=0,
                    context=self._ctx,
                    message_backlog_size=params.client_backlog,
                )
                self._relay = SubprotocolRelay(params.server_host, params.server_port, int(self._server.port))
            except Exception as e:
                self.close()
                raise RecorderError(
                    f"cannot start the Foxglove server on {params.server_host}:{params.server_port}: {e}"
                ) from None
        c = self._ctx
        self._ch_image = CompressedImageChannel(TOPIC_IMAGE, context=c)
        self._ch_ann = ImageAnnotationsChannel(TOPIC_ANNOTATIONS, context=c)
        self._ch_cal = CameraCalibrationChannel(TOPIC_CALIBRATION, context=c)
        self._ch_tf = FrameTransformsChannel(TOPIC_TF, context=c)
        self._ch_scene = SceneUpdateChannel(TOPIC_SCENE, context=c)
        self._ch_fence = SceneUpdateChannel(TOPIC_FENCE, context=c)
        self._ch_tick = foxglove.Channel(
            TOPIC_TICK,
            schema=foxglove.Schema(name=TICK_SCHEMA_NAME, encoding="jsonschema", data=json.dumps(TICK_SCHEMA).encode()),
            message_encoding="json",
            context=c,
        )
        self._ch_log = LogChannel(TOPIC_EVENTS, context=c)

        self.frames_written = 0
        self.ticks_written = 0
        self.events_written = 0
        self._last_log_ns = 0
        self._t_next_fence_ns = -(1 << 62)
        self._last_tick: TickRecord | None = None
        self._metrics = RunningMetrics()

    @property
    def port(self) -> int | None:
        return None if self._relay is None else self._relay.port

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._relay is not None:
            self._relay.stop()
            self._relay = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def counts(self) -> dict[str, int]:
        return {
            "frames_written": self.frames_written,
            "ticks_written": self.ticks_written,
            "events_written": self.events_written,
        }

    def _log_ns(self, t_ns: int) -> int:
        self._last_log_ns = max(self._last_log_ns, t_ns)
        return self._last_log_ns

    def write(self, item: object) -> None:
        try:
            if isinstance(item, _Tick):
                self._write_tick(item)
            elif isinstance(item, _Frame):
                try:
                    self._write_frame(item)
                finally:
                    self._frame_slots.release()
            elif isinstance(item, _Event):
                self._write_event(item)
        except Exception:  # a bad record must not end the recording
            log.exception("recorder: could not write %s", type(item).__name__)

    def _write_tick(self, it: _Tick) -> None:
        rec = it.rec
        t_log = self._log_ns(it.t_ns)
        if it.t_ns >= self._t_next_fence_ns:
            self._ch_fence.log(scene.fence_scene(it.t_ns, self.geofence), log_time=t_log)
            self._t_next_fence_ns = it.t_ns + round(self.p.fence_period_s * 1e9)
        tf = scene.transforms(it.t_ns, rec, self.camera)
        if tf is not None:
            self._ch_tf.log(tf, log_time=t_log)
        self._ch_scene.log(scene.tracker_scene(it.t_ns, rec), log_time=t_log)
        self._ch_tick.log(tick_to_json(rec, self._metrics.update(rec)), log_time=t_log)
        self._last_tick = rec
        self.ticks_written += 1

    def _predicted_px(self, fr: _Frame) -> tuple[float, float] | None:
        tk = self._last_tick
        if tk is None or fr.pose is None or not np.all(np.isfinite(tk.p_target_est_ned_m)):
            return None
        v = tk.v_target_est_ned_m_s if np.all(np.isfinite(tk.v_target_est_ned_m_s)) else np.zeros(3)
        p = tk.p_target_est_ned_m + v * (fr.t_s - tk.t_s)
        uv, front = self.camera.project_ned(p, fr.pose)
        return (float(uv[0, 0]), float(uv[0, 1])) if bool(front[0]) else None

    def _write_frame(self, fr: _Frame) -> None:
        ok, jpg = cv2.imencode(".jpg", fr.image, [cv2.IMWRITE_JPEG_QUALITY, self.p.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        t_log = self._log_ns(fr.t_log_ns)
        ts = scene.timestamp(fr.t_ns)
        self._ch_image.log(
            CompressedImage(timestamp=ts, frame_id=scene.FRAME_CAMERA, data=jpg.tobytes(), format="jpeg"),
            log_time=t_log,
        )
        self._ch_cal.log(scene.calibration(fr.t_ns, self.camera), log_time=t_log)
        tk = self._last_tick
        label = "no tick yet"
        if tk is not None:
            v = tk.v_cmd_ned_m_s
            label = f"{tk.mode.value}  v_sp N {v[0]:+.2f} E {v[1]:+.2f} D {v[2]:+.2f} m/s"
        self._ch_ann.log(
            scene.frame_annotations(fr.t_ns, fr.detection, fr.roi, self._predicted_px(fr), label), log_time=t_log
        )
        self.frames_written += 1

    def _write_event(self, it: _Event) -> None:
        ev = it.event
        kind = ev.kind.value if isinstance(ev.kind, enum.Enum) else str(ev.kind)
        data = dict(ev.data)
        text = ev.message + (f" {json.dumps(data, sort_keys=True, default=str)}" if data else "")
        self._ch_log.log(
            Log(timestamp=scene.timestamp(it.t_ns), level=_LEVELS.get(kind, LogLevel.Info), message=text, name=kind),
            log_time=self._log_ns(it.t_ns),
        )
        self.events_written += 1


class Recorder:
    """See the module docstring. Call `close()` at the end (it drains the queue and finishes the file).

    The writing runs in a process of its own (multiprocessing, spawned): a thread would share the interpreter's
    lock with the control tick, and on a loaded computer a writer thread preempted while holding it stalls the tick
    for as long as the scheduler keeps it off the CPU (hundreds of ms were measured with 20 runnable processes on 2
    cores). The callers' cost is a copy of a kept frame and a put on a bounded queue.
    """

    def __init__(
        self,
        params: RecorderParams,
        camera: CameraModel,
        geofence: Geofence,
        *,
        time_offset_s: float,
        metadata: Mapping[str, Any] | None = None,
        start_timeout_s: float = 60.0,
    ) -> None:
        self.p = params
        self._offset_ns = round(time_offset_s * 1e9)
        ctx = multiprocessing.get_context("spawn")  # no fork of a process with threads (MAVSDK, asyncio)
        self._q: Any = ctx.Queue(maxsize=params.queue_size)
        self._frame_slots: Any = ctx.BoundedSemaphore(max(1, params.frames_in_flight))
        self._conn, child_conn = ctx.Pipe()
        meta = dict(metadata) if metadata else None
        self._proc = ctx.Process(
            target=_writer_main,
            args=(params, camera, geofence, self._offset_ns, meta, self._q, self._frame_slots, child_conn),
            name="svt-recorder",
            daemon=True,
        )
        self._proc.start()
        child_conn.close()
        if not self._conn.poll(start_timeout_s):
            self._proc.kill()
            raise RecorderError(f"the recorder did not start within {start_timeout_s:.0f} s")
        kind, value = self._conn.recv()
        if kind == "error":
            self._proc.join(timeout=5.0)
            raise RecorderError(str(value))
        self._port: int | None = value
        self._t_next_frame_s = -math.inf
        self._closed = False
        self._written: dict[str, int] = {"frames_written": 0, "ticks_written": 0, "events_written": 0}
        # counters (each written by one thread)
        self.ticks_dropped = 0
        self.frames_dropped = 0
        self.events_dropped = 0

    # --- what the pipeline calls (any thread; never blocks) ------------------------------------------------------
    @property
    def port(self) -> int | None:
        """The live server's port (the one bound when `server_port` was 0), or None without a server."""
        return self._port

    def _ns(self, t_s: float) -> int:
        return round(t_s * 1e9) + self._offset_ns

    def on_frame(
        self,
        t_capture_s: float,
        image: NDArray[np.uint8] | None,
        detection: Detection | None,
        roi: Roi | None,
        pose: Pose | None = None,
        *,
        t_done_s: float | None = None,
    ) -> bool:
        """A processed frame: its image, the detection, the ROI searched and the pursuer's pose at capture.
        Kept at `image_hz` (by capture time); returns whether it was kept. `t_done_s`: when processing ended."""
        if image is None or self.p.image_hz <= 0:
            return False
        period = 1.0 / self.p.image_hz
        # Slots on a fixed grid, so that the kept rate is image_hz whatever the camera's rate; a frame up to 1 ms
        # early for its slot (capture-time jitter, float sums) takes it.
        if t_capture_s < self._t_next_frame_s - 1e-3:
            return False
        nxt = self._t_next_frame_s + period
        self._t_next_frame_s = nxt if t_capture_s < nxt else t_capture_s + period  # after a gap: a new grid
        if not (self._frame_slots.acquire(True, 60.0) if self.p.lossless else self._frame_slots.acquire(False)):
            self.frames_dropped += 1
            return False
        item = _Frame(
            self._ns(t_capture_s),
            self._ns(t_capture_s if t_done_s is None else t_done_s),
            image.copy(),  # the source may reuse its buffer
            detection,
            roi,
            pose,
            t_capture_s,
        )
        if not self._put(item):
            self._frame_slots.release()
            self.frames_dropped += 1
            return False
        return True

    def on_tick(self, record: TickRecord) -> None:
        if not self._put(_Tick(self._ns(record.t_s), record)):
            self.ticks_dropped += 1

    def on_event(self, event: EventLike) -> None:
        if not self._put(_Event(self._ns(event.t_s), event)):
            self.events_dropped += 1

    def _put(self, item: object) -> bool:
        if self._closed:
            return False
        try:
            if self.p.lossless:
                self._q.put(item, timeout=60.0)
            else:
                self._q.put_nowait(item)
        except queue.Full:
            return False
        return True

    def stats(self) -> dict[str, Any]:
        return {
            "path": None if self.p.mcap_path is None else str(self.p.mcap_path),
            "port": self.port,
            **self._written,  # known once closed
            "frames_dropped": self.frames_dropped,
            "ticks_dropped": self.ticks_dropped,
            "events_dropped": self.events_dropped,
        }

    def close(self, timeout_s: float = 30.0) -> None:
        """Drain what is queued, finish the MCAP file (summary and index) and stop the server."""
        if self._closed:
            return
        self._closed = True
        try:
            self._q.put(_STOP, timeout=timeout_s)
        except queue.Full:
            log.warning("recorder: queue still full after %.0f s; stopping it without the rest", timeout_s)
            self._proc.terminate()
        if self._conn.poll(timeout_s):
            with contextlib.suppress(EOFError, OSError):
                kind, value = self._conn.recv()
                if kind == "stats":
                    self._written = value
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
        self._q.close()
        self._q.join_thread()


def _writer_main(
    params: RecorderParams,
    camera: CameraModel,
    geofence: Geofence,
    offset_ns: int,
    metadata: Mapping[str, Any] | None,
    q: Any,
    frame_slots: Any,
    conn: Any,
) -> None:
    """The recorder's process: build the sinks, say whether that worked, then write until told to stop (or until
    the parent is gone: its end of the queue closed)."""
    # The parent decides when recording ends: a Ctrl-C or SIGTERM to the process group must not cut the file first.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        w = _Writer(params, camera, geofence, offset_ns, metadata, frame_slots)
    except RecorderError as e:
        conn.send(("error", str(e)))
        return
    conn.send(("ok", w.port))
    try:
        while True:
            try:
                item = q.get()
            except (EOFError, OSError):  # the parent died: finish the file with what came
                break
            if item == _STOP:
                break
            w.write(item)
    finally:
        w.close()
        with contextlib.suppress(OSError):
            conn.send(("stats", w.counts()))


def _meta_str(v: Any) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, enum.Enum):
        return str(v.value)
    if isinstance(v, Iterable) and not isinstance(v, Mapping):
        return json.dumps(list(v), default=str)
    return json.dumps(v, default=str)
