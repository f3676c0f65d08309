"""A minimal Foxglove WebSocket client (the `websockets` library) for the tests and `svt-bench live`: handshake,
advertisements, subscriptions, message data. It speaks the foxglove.websocket.v1 specification and offers that name
alone by default, as clients built on @foxglove/ws-protocol do (Lichtblick among them); the Foxglove app offers both
names (`APP_SUBPROTOCOLS`).
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from websockets.sync.client import ClientConnection, connect

__all__ = ["APP_SUBPROTOCOLS", "SPEC_SUBPROTOCOL", "LiveClient", "ReadingClient", "live_client"]

SPEC_SUBPROTOCOL = "foxglove.websocket.v1"
APP_SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
OP_MESSAGE_DATA = 0x01


@dataclass
class LiveClient:
    ws: ClientConnection
    info: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)  # topic -> advertisement
    subs: dict[int, str] = field(default_factory=dict)  # subscription id -> topic

    def handshake(self, topics: set[str], timeout_s: float = 10.0) -> None:
        """serverInfo, then advertisements until every topic in `topics` has been advertised."""
        self.info = json.loads(self.ws.recv(timeout=timeout_s))
        deadline = time.monotonic() + timeout_s
        while topics - set(self.channels) and time.monotonic() < deadline:
            msg = self.ws.recv(timeout=timeout_s)
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc.get("op") == "advertise":
                    self.channels.update({c["topic"]: c for c in doc["channels"]})

    def subscribe(self, topics: list[str]) -> None:
        start = len(self.subs) + 1
        new = {start + i: t for i, t in enumerate(topics)}
        subs = [{"id": i, "channelId": self.channels[t]["id"]} for i, t in new.items()]
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        self.subs.update(new)

    def messages(self, duration_s: float) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, payload) of the message data received over `duration_s`."""
        t_end = time.monotonic() + duration_s
        while (left := t_end - time.monotonic()) > 0:
            try:
                msg = self.ws.recv(timeout=min(left, 1.0))
            except TimeoutError:
                continue
            if isinstance(msg, bytes) and msg[:1] == bytes([OP_MESSAGE_DATA]):
                sub_id, log_ns = struct.unpack_from("<IQ", msg, 1)
                yield self.subs.get(sub_id, "?"), log_ns, msg[13:]


@contextlib.contextmanager
def live_client(
    port: int,
    host: str = "127.0.0.1",
    connect_timeout_s: float = 20.0,
    rcvbuf_bytes: int | None = None,
    subprotocols: tuple[str, ...] = (SPEC_SUBPROTOCOL,),
) -> Iterator[LiveClient]:
    """A connected client. `rcvbuf_bytes`: a small kernel receive buffer, so that a client that stops reading backs
    the server up within a second instead of after the loopback's megabytes of buffering."""
    deadline = time.monotonic() + connect_timeout_s
    while True:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            if rcvbuf_bytes is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            sock.settimeout(5.0)
            sock.connect((host, port))
            conn = connect(
                f"ws://{host}:{port}",
                sock=sock,
                subprotocols=list(subprotocols),  # type: ignore[arg-type]
                max_size=None,
                open_timeout=5.0,
                ping_interval=None,  # a client that stops reading would time its own pings out
                close_timeout=2.0,
            )
            break
        except OSError:
            sock.close()
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    with conn as ws:
        yield LiveClient(ws)


class ReadingClient:
    """A client that subscribes to `topics` and reads everything in a thread of its own, counting messages."""

    def __init__(self, port: int, topics: list[str]) -> None:
        self.port, self.topics = port, topics
        self.counts: dict[str, int] = {}
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="foxglove-reader", daemon=True)

    def __enter__(self) -> ReadingClient:
        self._thread.start()
        if not self.ready.wait(30.0):
            raise RuntimeError(f"no Foxglove server on port {self.port}")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        with live_client(self.port) as c:
            c.handshake(set(self.topics))
            c.subscribe(self.topics)
            self.ready.set()
            while not self._stop.is_set():
                for topic, _, _ in c.messages(0.5):
                    self.counts[topic] = self.counts.get(topic, 0) + 1
