"""Camera frame sources: the one interface the service and the calibration tool read frames through.

A source delivers gray uint8 images stamped with CLOCK_MONOTONIC seconds. Live sources (V4L2, GStreamer, a video
file played in real time) are read in a thread; `read()` hands out the newest frame, and frames that were replaced
before anybody read them are counted as dropped, so a slow consumer sees fresh frames instead of a growing queue.
Recorded sources read losslessly (`CameraSourceParams.realtime=False`, and always for image folders) so that
calibration and tests see every frame.

Specs for `open_source`:
    v4l2:/dev/video0   v4l2:0   /dev/video0   a V4L2 device (path or index)
    file:flight.mp4    flight.mp4                a video file
    gst:<pipeline>                               a GStreamer pipeline ending in appsink (needs OpenCV with GStreamer)
    images:dir/*.png   images:dir                images from a glob or a folder, in name order
    tcp://host:port                              the mock world's camera (companion.adapters.tcp_camera)
"""

from __future__ import annotations

import collections
import contextlib
import glob
import math
import os
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "IMAGE_SUFFIXES",
    "CameraSourceParams",
    "Frame",
    "FrameSkipped",
    "FrameSource",
    "FrameSourceError",
    "ImageFolderSource",
    "OpenCVSource",
    "SourceStats",
    "driver_time_s",
    "expand_images",
    "open_source",
    "to_gray_u8",
]

U8 = NDArray[np.uint8]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
_VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".mjpg", ".mjpeg", ".h264", ".m4v")
_FPS_WINDOW = 60  # delivered frames over which the measured rate is averaged


class FrameSourceError(RuntimeError):
    """A source that cannot be opened or stopped delivering; the message is one line for the user."""


@contextlib.contextmanager
def _opencv_quiet() -> Iterator[None]:
    """OpenCV's own warnings while a capture opens ("[ WARN:0] ... can't be used to capture by name") come before
    the one-line FrameSourceError that says what failed; errors still print."""
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        log.setLogLevel(level)


class FrameSkipped(FrameSourceError):
    """One frame the source could not decode and has passed over: the next read() goes on with the next one."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One image: capture time (CLOCK_MONOTONIC s), gray uint8 pixels (H, W) and the source's frame number."""

    t_capture_s: float
    image: U8
    seq: int


@dataclass(frozen=True, slots=True)
class SourceStats:
    """What a source measured about itself. `fps` is the rate of frames handed out by read(), measured."""

    fps: float  # delivered frames per second over the last frames (NaN until two were delivered)
    frames: int  # frames handed out by read()
    dropped: int  # frames replaced by a newer one before being read
    ended: bool = False  # the source will deliver no more frames (end of file, device gone)
    error: str = ""  # why it ended, if it was not a clean end of file
    skipped: int = 0  # frames that could not be decoded and were passed over (FrameSkipped)


@dataclass(frozen=True)
class CameraSourceParams:
    """How to open a camera. Zero / empty means "leave the device's default".

    The reference camera is 640x480 at 100 fps; USB cameras deliver high rates only as MJPG, hence the default fourcc.
    """

    width_px: int = 0
    height_px: int = 0
    fps: float = 0.0
    fourcc: str = "MJPG"  # four characters, e.g. MJPG, YUYV; "" leaves the device's format
    realtime: bool = True  # video files: True plays at the file's rate (newest wins), False delivers every frame
    buffer_frames: int = 1  # V4L2 driver queue: 1 keeps latency low

    def __post_init__(self) -> None:
        if self.width_px < 0 or self.height_px < 0 or (self.width_px == 0) != (self.height_px == 0):
            raise ValueError(f"camera resolution must be both > 0 or both 0, got {self.width_px}x{self.height_px}")
        if not (math.isfinite(self.fps) and self.fps >= 0):
            raise ValueError(f"camera fps must be >= 0, got {self.fps}")
        if self.fourcc and len(self.fourcc) != 4:
            raise ValueError(f"fourcc must be four characters such as MJPG, got {self.fourcc!r}")
        if self.buffer_frames < 1:
            raise ValueError(f"camera buffer must hold >= 1 frame, got {self.buffer_frames}")


@runtime_checkable
class FrameSource(Protocol):
    """What the service and the calibration tool need from a camera."""

    def start(self) -> None:
        """Open the device and begin capturing; raises FrameSourceError with a one-line reason."""
        ...

    def read(self, timeout_s: float) -> Frame | None:
        """The newest frame not yet read, waiting up to timeout_s; None on timeout or after the end."""
        ...

    def stats(self) -> SourceStats: ...

    def close(self) -> None:
        """Stop capturing and release the device; safe to call twice."""
        ...


def driver_time_s(pos_msec: float, now_s: float, max_age_s: float = 1.0) -> float:
    """A V4L2 buffer timestamp (ms, CLOCK_MONOTONIC) if plausible: not in the future, under max_age_s old; else now_s.

    OpenCV reports the kernel's buffer timestamp as CAP_PROP_POS_MSEC. Drivers that stamp with another clock (or not
    at all) give values far from CLOCK_MONOTONIC, and then the time grab() returned is the better estimate.
    """
    t = pos_msec / 1000.0
    if math.isfinite(t) and now_s - max_age_s <= t <= now_s:
        return t
    return now_s


def to_gray_u8(image: NDArray[np.generic]) -> U8:
    """Any OpenCV image (gray, BGR, BGRA, 16-bit) -> gray uint8."""
    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise FrameSourceError(f"unsupported image shape {img.shape}")
    return np.ascontiguousarray(img)


class RateMeter:
    """Delivered rate from the capture times of the last frames handed out."""

    def __init__(self) -> None:
        self._t: collections.deque[float] = collections.deque(maxlen=_FPS_WINDOW)

    def add(self, t_s: float) -> None:
        self._t.append(t_s)

    def fps(self) -> float:
        if len(self._t) < 2 or self._t[-1] <= self._t[0]:
            return math.nan
        return (len(self._t) - 1) / (self._t[-1] - self._t[0])


class OpenCVSource:
    """A V4L2 device, a GStreamer pipeline or a video file, read by cv2.VideoCapture in a thread.

    The capture time of a V4L2 frame is the driver's buffer timestamp (CLOCK_MONOTONIC, taken when the frame
    started arriving) when OpenCV reports one that is plausible; otherwise, and for other sources, it is
    `time.monotonic()` when `grab()` returns, i.e. when the driver handed the frame over.
    """

    def __init__(self, kind: str, target: str | int, params: CameraSourceParams | None = None) -> None:
        if kind not in ("v4l2", "gst", "file"):
            raise ValueError(f"unknown OpenCV source kind {kind!r} (v4l2, gst or file)")
        self.kind = kind
        self.target = target
        self.params = params or CameraSourceParams()
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._unread = False
        self._delivered = 0
        self._dropped = 0
        self._ended = False
        self._error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cap: cv2.VideoCapture | None = None
        self._rate = RateMeter()
        self._lossless = kind == "file" and not self.params.realtime
        self.negotiated: CameraSourceParams | None = None  # what the device agreed to, read back after start()

    def __repr__(self) -> str:
        return f"OpenCVSource({self.kind}:{self.target})"

    # --- opening ----------------------------------------------------------------------------------------------
    def _open(self) -> cv2.VideoCapture:
        with _opencv_quiet():
            return self._open_loud()

    def _open_loud(self) -> cv2.VideoCapture:
        p = self.params
        if self.kind == "gst":
            if "GStreamer:                   YES" not in cv2.getBuildInformation():
                raise FrameSourceError("this OpenCV build has no GStreamer support; use a v4l2: source")
            cap = cv2.VideoCapture(str(self.target), cv2.CAP_GSTREAMER)
        elif self.kind == "file":
            if not Path(str(self.target)).is_file():
                raise FrameSourceError(f"video file {self.target} does not exist")
            cap = cv2.VideoCapture(str(self.target))
        else:
            cap = cv2.VideoCapture(self.target, cv2.CAP_V4L2)
            if cap.isOpened():
                # The format first: many UVC cameras only offer high resolutions and rates as MJPG.
                if p.fourcc:
                    cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*p.fourcc))
                if p.width_px:
                    cap.set(cv2.CAP_PROP_FRAME_WIDTH, p.width_px)
                    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, p.height_px)
                if p.fps:
                    cap.set(cv2.CAP_PROP_FPS, p.fps)
                cap.set(cv2.CAP_PROP_BUFFERSIZE, p.buffer_frames)
        if not cap.isOpened():
            cap.release()
            raise FrameSourceError(f"cannot open {self.kind} source {self.target}")
        return cap

    def start(self) -> None:
        if self._thread is not None:
            return
        cap = self._open()
        ok, img = cap.read()
        if not ok or img is None:
            cap.release()
            raise FrameSourceError(f"{self.kind} source {self.target} opened but delivered no frame")
        t0 = time.monotonic()
        gray = to_gray_u8(img)
        p = self.params
        if self.kind != "file" and p.width_px and (gray.shape[1], gray.shape[0]) != (p.width_px, p.height_px):
            cap.release()
            raise FrameSourceError(
                f"camera {self.target} delivers {gray.shape[1]}x{gray.shape[0]}, asked for {p.width_px}x{p.height_px}"
            )
        self._cap = cap
        self.negotiated = _read_back(cap, gray, self.params)
        self._publish(Frame(t0, gray, 0))
        self._thread = threading.Thread(target=self._run, name=f"frames-{self.kind}", daemon=True)
        self._thread.start()

    # --- the capture thread -----------------------------------------------------------------------------------
    def _file_period_s(self) -> float:
        assert self._cap is not None
        fps = self.params.fps or float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        return 1.0 / fps if math.isfinite(fps) and fps > 0 else 1.0 / 30.0

    def _publish(self, frame: Frame) -> None:
        with self._cond:
            if self._lossless:
                # Recorded source read losslessly: wait for the consumer instead of overwriting.
                while self._unread and not self._stop.is_set():
                    self._cond.wait(0.1)
            elif self._unread:
                self._dropped += 1
            self._latest = frame
            self._unread = True
            self._cond.notify_all()

    def _finish(self, error: str) -> None:
        with self._cond:
            self._ended = True
            self._error = error
            self._cond.notify_all()

    def _run(self) -> None:
        assert self._cap is not None
        cap = self._cap
        seq = 1
        paced = self.kind == "file" and self.params.realtime
        period = self._file_period_s() if paced else 0.0
        t_next = time.monotonic() + period
        failures = 0
        try:
            while not self._stop.is_set():
                if paced:
                    delay = t_next - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                    t_next += period
                if not cap.grab():
                    if self.kind == "file":
                        self._finish("")
                        return
                    failures += 1
                    if failures >= 10:  # a live camera that fails ten grabs in a row is gone
                        self._finish(f"{self.kind} source {self.target} stopped delivering frames")
                        return
                    time.sleep(0.01)
                    continue
                t_capture = time.monotonic()
                if self.kind == "v4l2":
                    t_capture = driver_time_s(float(cap.get(cv2.CAP_PROP_POS_MSEC)), t_capture)
                ok, img = cap.retrieve()
                if not ok or img is None:
                    failures += 1
                    continue
                failures = 0
                self._publish(Frame(t_capture, to_gray_u8(img), seq))
                seq += 1
        except (cv2.error, FrameSourceError) as exc:
            self._finish(f"{self.kind} source {self.target}: {str(exc).strip().splitlines()[-1]}")

    # --- the consumer side ------------------------------------------------------------------------------------
    def read(self, timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while not self._unread:
                if self._ended:
                    return None
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            frame = self._latest
            self._unread = False
            self._delivered += 1
            assert frame is not None
            self._rate.add(frame.t_capture_s)
            self._cond.notify_all()
            return frame

    def stats(self) -> SourceStats:
        with self._cond:
            ended = self._ended and not self._unread
            return SourceStats(self._rate.fps(), self._delivered, self._dropped, ended, self._error)

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        with self._cond:
            self._ended = True

    def __enter__(self) -> OpenCVSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _read_back(cap: cv2.VideoCapture, first: U8, asked: CameraSourceParams) -> CameraSourceParams:
    """The format the device reports after opening (drivers silently substitute what they cannot do)."""
    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    fourcc = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)) if code > 0 else ""
    if not (fourcc.isprintable() and len(fourcc.strip()) == 4):
        fourcc = ""
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    return CameraSourceParams(
        width_px=int(first.shape[1]),
        height_px=int(first.shape[0]),
        fps=fps if math.isfinite(fps) and fps > 0 else 0.0,
        fourcc=fourcc,
        realtime=asked.realtime,
        buffer_frames=asked.buffer_frames,
    )


class ImageFolderSource:
    """Still images from a folder, a glob or a list, in name order, each delivered once (lossless).

    For calibration and tests. `seq` is the index into `paths`, so a frame can be traced back to its file. An image
    that cannot be decoded raises FrameSkipped naming the file, once: the source has moved past it, so a caller that
    wants the rest (the service) reads on, and one that wants every image (calibration) stops with the file's name.
    """

    def __init__(self, images: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> None:
        self.paths: list[Path] = expand_images(images)
        self._next = 0
        self._delivered = 0
        self._skipped = 0
        self._started = False
        self._rate = RateMeter()

    def __repr__(self) -> str:
        return f"ImageFolderSource({len(self.paths)} images)"

    def start(self) -> None:
        if not self.paths:
            raise FrameSourceError("no images found")
        self._started = True

    def read(self, timeout_s: float) -> Frame | None:
        if not self._started or self._next >= len(self.paths):
            return None
        seq = self._next
        path = self.paths[seq]
        self._next += 1  # before decoding: a bad file is passed over, not read again at every call
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        gray: U8 | None = None
        why = "not a decodable image"
        if img is not None:
            try:
                gray = to_gray_u8(img)
            except FrameSourceError as exc:
                why = str(exc)
        if gray is None:
            self._skipped += 1
            raise FrameSkipped(f"cannot read image {path}: {why}")
        frame = Frame(time.monotonic(), gray, seq)
        self._delivered += 1
        self._rate.add(frame.t_capture_s)
        return frame

    def stats(self) -> SourceStats:
        return SourceStats(self._rate.fps(), self._delivered, 0, self._next >= len(self.paths), skipped=self._skipped)

    def close(self) -> None:
        self._next = len(self.paths)

    def __enter__(self) -> ImageFolderSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def expand_images(images: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> list[Path]:
    """A folder, a glob or a list of those -> image files in name order (a folder keeps only image suffixes)."""
    items = [images] if isinstance(images, str | os.PathLike) else list(images)
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES))
        elif p.exists():
            out.append(p)
        elif glob.has_magic(str(item)):
            out.extend(sorted(Path(q) for q in glob.glob(str(item)) if Path(q).is_file()))
        else:
            raise FrameSourceError(f"image {p} does not exist")
    return out


def open_source(spec: str, params: CameraSourceParams | None = None) -> FrameSource:
    """A source from a spec string (see the module doc). Raises ValueError for a spec it cannot parse.

    The source is not started yet: call start() (and close() when done).
    """
    params = params or CameraSourceParams()
    spec = spec.strip()
    if not spec:
        raise ValueError("empty camera source")
    if spec.startswith("tcp://"):
        host, port = _parse_host_port(spec[len("tcp://") :], spec)
        # The mock world's camera lives in its own module: import it only when asked for.
        from companion.adapters.tcp_camera import TcpFrameSource

        src: FrameSource = TcpFrameSource(host, port)
        return src
    kind, sep, rest = spec.partition(":")
    if sep and kind in ("v4l2", "file", "gst", "images"):
        if not rest:
            raise ValueError(f"camera source {spec!r} names no device, file or pipeline")
        if kind == "v4l2":
            return OpenCVSource("v4l2", int(rest) if rest.isdigit() else rest, params)
        if kind == "file":
            return OpenCVSource("file", rest, params)
        if kind == "gst":
            return OpenCVSource("gst", rest, params)
        try:
            return ImageFolderSource(rest)
        except FrameSourceError as exc:
            raise ValueError(str(exc)) from None
    # Bare forms: a device path or index, a folder of images, a video or an image file.
    if spec.isdigit() or spec.startswith("/dev/video"):
        return OpenCVSource("v4l2", int(spec) if spec.isdigit() else spec, params)
    p = Path(spec)
    if p.is_dir() or glob.has_magic(spec) or p.suffix.lower() in IMAGE_SUFFIXES:
        try:
            return ImageFolderSource(spec)
        except FrameSourceError as exc:
            raise ValueError(str(exc)) from None
    if p.suffix.lower() in _VIDEO_SUFFIXES or p.is_file():
        return OpenCVSource("file", spec, params)
    raise ValueError(
        f"cannot tell what camera source {spec!r} is: use v4l2:/dev/videoN, file:PATH, gst:PIPELINE, "
        "images:GLOB or tcp://HOST:PORT"
    )


def _parse_host_port(text: str, spec: str) -> tuple[str, int]:
    host, sep, port_s = text.rstrip("/").rpartition(":")
    if not sep or not host or not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise ValueError(f"camera source {spec!r} must be tcp://HOST:PORT with a port in 1..65535")
    return host.strip("[]"), int(port_s)
