"""The live server's public port: the Foxglove WebSocket protocol under both of its names.

foxglove-sdk's server (0.30) accepts only the subprotocol name `foxglove.sdk.v1` and answers HTTP 400 to a client
that offers only `foxglove.websocket.v1`, the name the ws-protocol specification gives the same protocol and the only
one that clients built on @foxglove/ws-protocol offer (Lichtblick, Foxglove Studio before the rename, the ws-protocol
examples). This relay listens on the configured address; in a client's upgrade request it renames an offer of the
specification's name to the SDK's, hands the connection to the SDK's server on a loopback port of its own, names the
protocol back the client's way in the answer, and from then on copies bytes both ways unchanged (the subprotocol name
takes no part in Sec-WebSocket-Accept or in the frames). A client that offers `foxglove.sdk.v1` passes untouched.

Back-pressure is kept: a client that reads slowly stops the relay reading from the SDK's server (small socket buffers
on both sides), whose per-client backlog then drops the oldest messages as it would without the relay. A client that
takes nothing for `stall_s` is disconnected.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import threading

__all__ = ["SDK_NAME", "SPEC_NAME", "SubprotocolRelay", "rename_answer", "rename_offer"]

SDK_NAME = b"foxglove.sdk.v1"
SPEC_NAME = b"foxglove.websocket.v1"
_HEADER = b"sec-websocket-protocol:"
_END = b"\r\n\r\n"
_LIMIT = 64 * 1024  # an upgrade request or answer longer than this is not a Foxglove client's

log = logging.getLogger(__name__)


def _offered(lines: list[bytes]) -> list[bytes]:
    return [t.strip() for ln in lines if ln.lower().startswith(_HEADER) for t in ln[len(_HEADER) :].split(b",")]


def rename_offer(request: bytes) -> tuple[bytes, bool]:
    """The upgrade request with an offer of only the specification's name made as the SDK's; True when renamed (the
    answer must then be renamed back)."""
    lines = request.split(b"\r\n")
    offered = _offered(lines)
    if SDK_NAME in offered or SPEC_NAME not in offered:
        return request, False
    kept = [ln for ln in lines if not ln.lower().startswith(_HEADER)]
    kept.insert(1, b"Sec-WebSocket-Protocol: " + SDK_NAME)
    return b"\r\n".join(kept), True


def rename_answer(answer: bytes) -> bytes:
    """The server's upgrade answer naming the protocol as the client offered it."""
    named = b"Sec-WebSocket-Protocol: " + SPEC_NAME
    return b"\r\n".join(named if ln.lower().startswith(_HEADER) else ln for ln in answer.split(b"\r\n"))


class SubprotocolRelay:
    """Listens on host:port (0: any free port, read back from `port`) and relays to 127.0.0.1:upstream_port, in a
    thread of its own. Binding errors raise OSError from the constructor."""

    def __init__(
        self,
        host: str,
        port: int,
        upstream_port: int,
        *,
        handshake_s: float = 10.0,
        stall_s: float = 30.0,
        buffer_bytes: int = 64 * 1024,
    ) -> None:
        self.upstream_port = upstream_port
        self.handshake_s, self.stall_s, self.buffer_bytes = handshake_s, stall_s, buffer_bytes
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.create_server((host, port), family=family)
        self.port: int = self._sock.getsockname()[1]
        self._loop = asyncio.new_event_loop()
        self._stopping = asyncio.Event()  # set from stop(), in the loop's thread
        self._ready = threading.Event()
        self._conns: set[asyncio.Task[None]] = set()
        self._thread = threading.Thread(target=self._run, name="foxglove-relay", daemon=True)
        self._thread.start()
        if not self._ready.wait(5.0):
            self.stop()
            raise OSError("the relay's event loop did not start")

    def stop(self, timeout_s: float = 5.0) -> None:
        with contextlib.suppress(RuntimeError):  # the loop already ended
            self._loop.call_soon_threadsafe(self._stopping.set)
        self._thread.join(timeout_s)
        self._sock.close()

    def _run(self) -> None:
        try:
            self._loop.run_until_complete(self._serve())
        finally:
            self._loop.close()

    async def _serve(self) -> None:
        server = await asyncio.start_server(self._client, sock=self._sock, limit=_LIMIT)
        self._ready.set()
        async with server:
            await self._stopping.wait()
        for t in list(self._conns):
            t.cancel()
        await asyncio.gather(*self._conns, return_exceptions=True)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._conns.add(task)
        up_w: asyncio.StreamWriter | None = None
        try:
            _small_buffer(writer, socket.SO_SNDBUF, self.buffer_bytes)
            request, renamed = rename_offer(await asyncio.wait_for(reader.readuntil(_END), self.handshake_s))
            up_r, up = await asyncio.wait_for(
                asyncio.open_connection("127.0.0.1", self.upstream_port, limit=_LIMIT), self.handshake_s
            )
            up_w = up
            _small_buffer(up, socket.SO_RCVBUF, self.buffer_bytes)
            up.write(request)
            answer = await asyncio.wait_for(up_r.readuntil(_END), self.handshake_s)
            writer.write(rename_answer(answer) if renamed else answer)
            pipes = {asyncio.ensure_future(self._pipe(reader, up)), asyncio.ensure_future(self._pipe(up_r, writer))}
            _, pending = await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)
            for p in pending:
                p.cancel()
            # either side ended: so does the connection
            for r in await asyncio.gather(*pipes, return_exceptions=True):
                if isinstance(r, TimeoutError):
                    peer = writer.get_extra_info("peername")
                    log.warning("live client %s took nothing for %g s: disconnected", peer, self.stall_s)
        except (OSError, TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
            pass  # a client that went away or never spoke WebSocket; the SDK's server never saw it or saw it leave
        finally:
            for w in (writer, up_w):
                if w is not None:  # a goodbye where the peer still takes bytes, else a reset (a stalled client)
                    w.transport.abort() if w.transport.get_write_buffer_size() else w.close()
            self._conns.discard(task)

    async def _pipe(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        with contextlib.suppress(OSError):
            while data := await src.read(_LIMIT):
                dst.write(data)
                await asyncio.wait_for(dst.drain(), self.stall_s)  # TimeoutError: a peer that takes nothing


def _small_buffer(w: asyncio.StreamWriter, option: int, size: int) -> None:
    """A small kernel buffer, so that a stalled reader backs the SDK's server up within a second or so instead of
    after the loopback's megabytes; asyncio's own write buffer stops at 64 KiB before drain() waits. (Much smaller
    than 64 KiB throttles a reading client too: a tiny TCP window meets delayed ACKs.)"""
    sock = w.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.SOL_SOCKET, option, size)
