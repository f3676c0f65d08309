"""The mock world's camera over a local TCP stream, read through the same FrameSource interface as a real camera.

Wire format (little endian), one record per frame, sent by the server as soon as the frame is rendered:

    header  28 bytes  struct "<4sQdHHI": magic b"SVTF", seq (u64), t_capture_s (f64, CLOCK_MONOTONIC seconds of
                      the machine both processes run on), width (u16), height (u16), payload length (u32)
    payload           width * height bytes: the gray uint8 image, row-major

Both ends run on one machine, so the capture time is directly comparable with the reader's `time.monotonic()`.
A record with a bad magic or a payload length that does not match the size ends the connection (the stream is
out of step); the source then reconnects.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import numpy as np
from numpy.typing import NDArray

from companion.adapters.frames import Frame, FrameSourceError, RateMeter, SourceStats

__all__ = ["HEADER", "MAGIC", "TcpFrameSource", "WireError", "decode_frame", "decode_header", "encode_frame"]

U8 = NDArray[np.uint8]

MAGIC = b"SVTF"
HEADER = struct.Struct("<4sQdHHI")
_MAX_SIDE = 8192
_RECONNECT_S = 0.25


class WireError(ValueError):
    """A record that does not follow the wire format."""


def encode_frame(seq: int, t_capture_s: float, image: U8) -> bytes:
    """One record: header + the gray image's bytes."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 2:
        raise WireError(f"the wire carries gray images, got shape {img.shape}")
    h, w = img.shape
    if not (0 < w <= _MAX_SIDE and 0 < h <= _MAX_SIDE):
        raise WireError(f"image size {w}x{h} out of range")
    if not math.isfinite(t_capture_s):
        raise WireError("capture time must be finite")
    return HEADER.pack(MAGIC, seq, t_capture_s, w, h, w * h) + img.tobytes()


def decode_header(data: bytes) -> tuple[int, float, int, int]:
    """(seq, t_capture_s, width, height) from a header; raises WireError if it is not one."""
    if len(data) != HEADER.size:
        raise WireError(f"header must be {HEADER.size} bytes, got {len(data)}")
    magic, seq, t, w, h, n = HEADER.unpack(data)
    if magic != MAGIC:
        raise WireError(f"bad magic {magic!r}")
    if not (0 < w <= _MAX_SIDE and 0 < h <= _MAX_SIDE) or n != w * h or not math.isfinite(t):
        raise WireError(f"inconsistent header: {w}x{h}, {n} bytes, t={t}")
    return seq, t, w, h


def decode_frame(data: bytes) -> Frame:
    """A whole record -> Frame (for tests and tools; the source decodes incrementally)."""
    seq, t, w, h = decode_header(data[: HEADER.size])
    payload = data[HEADER.size :]
    if len(payload) != w * h:
        raise WireError(f"payload is {len(payload)} bytes, header says {w * h}")
    return Frame(t, np.frombuffer(payload, dtype=np.uint8).reshape(h, w).copy(), seq)


def _recv_exact(sock: socket.socket, n: int, stop: threading.Event) -> bytes | None:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        if stop.is_set():
            return None
        try:
            k = sock.recv_into(view[got:], n - got)
        except TimeoutError:
            continue
        if k == 0:
            return None
        got += k
    return bytes(buf)


class TcpFrameSource:
    """Connects to the mock's camera server; a thread reads records, `read()` hands out the newest frame."""

    def __init__(self, host: str, port: int, connect_timeout_s: float = 2.0) -> None:
        self.host = host
        self.port = port
        self.connect_timeout_s = connect_timeout_s
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._latest: Frame | None = None
        self._unread = False
        self._delivered = 0
        self._dropped = 0
        self._ended = False
        self._error = ""
        self._rate = RateMeter()
        self._sock: socket.socket | None = None

    def __repr__(self) -> str:
        return f"TcpFrameSource(tcp://{self.host}:{self.port})"

    def _connect(self, timeout_s: float) -> socket.socket:
        sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
        sock.settimeout(0.2)  # so the thread sees stop() while no frame arrives
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return sock

    def start(self) -> None:
        if self._thread is not None:
            return
        try:
            self._sock = self._connect(self.connect_timeout_s)
        except OSError as exc:
            raise FrameSourceError(f"camera tcp://{self.host}:{self.port}: cannot connect ({exc})") from None
        self._thread = threading.Thread(target=self._run, name="frames-tcp", daemon=True)
        self._thread.start()

    # --- the reader thread ------------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                try:
                    sock = self._sock = self._connect(1.0)
                except OSError as exc:
                    with self._cond:
                        self._error = f"camera tcp://{self.host}:{self.port}: reconnecting ({exc})"
                    self._stop.wait(_RECONNECT_S)
                    continue
            try:
                self._read_records(sock)
            except (OSError, WireError) as exc:
                with self._cond:
                    self._error = f"camera tcp://{self.host}:{self.port}: {exc}"
            sock.close()
            self._sock = None

    def _read_records(self, sock: socket.socket) -> None:
        while not self._stop.is_set():
            head = _recv_exact(sock, HEADER.size, self._stop)
            if head is None:
                raise OSError("connection closed")
            seq, t, w, h = decode_header(head)
            payload = _recv_exact(sock, w * h, self._stop)
            if payload is None:
                raise OSError("connection closed inside a frame")
            self._publish(Frame(t, np.frombuffer(payload, dtype=np.uint8).reshape(h, w), seq))

    def _publish(self, frame: Frame) -> None:
        with self._cond:
            self._error = ""  # frames flow again
            if self._unread:
                self._dropped += 1
            self._latest = frame
            self._unread = True
            self._cond.notify_all()

    # --- the consumer side ------------------------------------------------------------------------------------
    def read(self, timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while not self._unread:
                remaining = deadline - time.monotonic()
                if self._ended or remaining <= 0:
                    return None
                self._cond.wait(remaining)
            frame = self._latest
            assert frame is not None
            self._unread = False
            self._delivered += 1
            self._rate.add(frame.t_capture_s)
            return frame

    def stats(self) -> SourceStats:
        with self._cond:
            return SourceStats(self._rate.fps(), self._delivered, self._dropped, self._ended, self._error)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def __enter__(self) -> TcpFrameSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
