"""Serves the pursuer's camera on a local TCP port in the wire format of companion.adapters.tcp_camera.

A frame thread renders at the camera's rate while at least one client is connected and the camera is running;
each client has a sender thread that always sends the newest record (a slow client misses frames, like a camera
whose reader falls behind, instead of building up a queue). `stopped = True` (fault injection) keeps connections
open but sends nothing: a camera that stalls. `corrupt = True` sends damaged records instead of frames, one kind
drawn at random per frame (CORRUPTIONS): a noise image, an image of the wrong size, a capture time from the past,
a truncated image under an intact header, or a bad magic (the last two put the stream out of step).
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import numpy as np

from companion.adapters.tcp_camera import HEADER, encode_frame
from px4_sitl_mock.world import FrameRenderer, World

__all__ = ["CORRUPTIONS", "CameraServer", "corrupt_record"]

CORRUPTIONS = ("noise", "wrong_size", "stale_time", "truncated", "bad_magic")


def corrupt_record(kind: str, seq: int, t_capture_s: float, image: np.ndarray, rng: np.random.Generator) -> bytes:
    """A damaged camera record of one of the CORRUPTIONS kinds, in place of the frame `image`."""
    h, w = image.shape
    if kind == "noise":
        return encode_frame(seq, t_capture_s, rng.integers(0, 256, (h, w), dtype=np.uint8))
    if kind == "wrong_size":
        return encode_frame(seq, t_capture_s, image[: h // 2, : w // 2])
    if kind == "stale_time":
        return encode_frame(seq, t_capture_s - 30.0, image)
    good = encode_frame(seq, t_capture_s, image)
    if kind == "truncated":
        return good[: HEADER.size + (w * h) // 3]
    if kind == "bad_magic":
        return b"XXXX" + good[4:]
    raise ValueError(f"unknown corruption {kind!r}")


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.cond = threading.Condition()
        self.record: bytes | None = None
        self.alive = True
        self.thread = threading.Thread(target=self._run, name="camera-client", daemon=True)

    def offer(self, record: bytes) -> None:
        with self.cond:
            self.record = record
            self.cond.notify()

    def _run(self) -> None:
        try:
            while self.alive:
                with self.cond:
                    while self.record is None and self.alive:
                        self.cond.wait(0.5)
                    record, self.record = self.record, None
                if record is not None:
                    self.sock.sendall(record)
        except OSError:
            pass
        finally:
            self.alive = False
            self.sock.close()

    def close(self) -> None:
        self.alive = False
        with self.cond:
            self.cond.notify()
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)


class CameraServer:
    def __init__(
        self,
        world: World,
        renderer: FrameRenderer,
        fps: float,
        host: str = "127.0.0.1",
        port: int = 0,
        rng: np.random.Generator | None = None,
    ):
        if not fps > 0:
            raise ValueError(f"camera fps must be > 0, got {fps}")
        self.world = world
        self.renderer = renderer
        self.period_s = 1.0 / fps
        self._listen = socket.create_server((host, port))
        self._listen.settimeout(0.2)
        self.address: tuple[str, int] = self._listen.getsockname()[:2]
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.stopped = False  # fault injection: the camera stalls
        self.corrupt = False  # fault injection: damaged records instead of frames
        self.frames_corrupted = 0
        self._rng = rng or np.random.default_rng(0)
        self.frames_sent = 0
        self._threads = [
            threading.Thread(target=self._accept_loop, name="camera-accept", daemon=True),
            threading.Thread(target=self._frame_loop, name="camera-frames", daemon=True),
        ]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                sock, _ = self._listen.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock)
            with self._lock:
                self._clients = [x for x in self._clients if x.alive] + [c]
            c.thread.start()

    def _frame_loop(self) -> None:
        seq = 0
        t_next = time.monotonic()
        while not self._stop.is_set():
            delay = t_next - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            t_next = max(t_next + self.period_s, time.monotonic() - self.period_s)
            with self._lock:
                clients = [c for c in self._clients if c.alive]
            if not clients or self.stopped:
                continue
            t_capture = time.monotonic()
            self.world.step(t_capture)
            snap = self.world.snapshot(t_capture)
            image = self.renderer.render(snap.pose, snap.p_target_ned_m)
            if self.corrupt:
                kind = CORRUPTIONS[int(self._rng.integers(len(CORRUPTIONS)))]
                record = corrupt_record(kind, seq, t_capture, image, self._rng)
                self.frames_corrupted += 1
            else:
                record = encode_frame(seq, t_capture, image)
            seq += 1
            self.frames_sent += 1
            for c in clients:
                c.offer(record)

    def close(self) -> None:
        self._stop.set()
        self._listen.close()
        with self._lock:
            for c in self._clients:
                c.close()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=1.0)
