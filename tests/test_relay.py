"""The live server's relay: a client offering either name of the Foxglove WebSocket protocol reaches the Foxglove
SDK's server (a real one, in this process) and gets its own name back; what the SDK refuses stays refused; a client
that never speaks or never reads is let go."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator

import foxglove
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from companion.recording.relay import SubprotocolRelay, rename_answer, rename_offer
from svt_sim.live_client import APP_SUBPROTOCOLS, live_client

REQUEST = (
    b"GET / HTTP/1.1\r\nHost: 127.0.0.1:1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
    b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
)


@pytest.mark.parametrize(
    ("offer", "renamed"),
    [
        (b"Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n", True),
        (b"sec-websocket-protocol: x.v2, foxglove.websocket.v1\r\n", True),
        (b"Sec-WebSocket-Protocol: x.v2\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n", True),
        (b"Sec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1\r\n", False),
        (b"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n", False),
        (b"Sec-WebSocket-Protocol: x.v2\r\n", False),
        (b"", False),
    ],
)
def test_only_an_offer_of_the_specifications_name_alone_is_renamed(offer: bytes, renamed: bool) -> None:
    request = REQUEST + offer + b"\r\n"
    out, did = rename_offer(request)
    assert did == renamed
    if renamed:
        assert out.endswith(b"\r\n\r\n") and out.count(b"\r\n\r\n") == 1
        lines = out.split(b"\r\n")
        protos = [ln for ln in lines if ln.lower().startswith(b"sec-websocket-protocol")]
        assert protos == [b"Sec-WebSocket-Protocol: foxglove.sdk.v1"]
        assert lines[0] == b"GET / HTTP/1.1" and set(REQUEST.split(b"\r\n")) <= set(lines)  # nothing else touched
    else:
        assert out == request


def test_the_answer_names_the_protocol_back() -> None:
    answer = b"HTTP/1.1 101 Switching Protocols\r\nsec-websocket-protocol: foxglove.sdk.v1\r\nUpgrade: ws\r\n\r\n"
    assert rename_answer(answer) == answer.replace(b"sec-websocket-protocol: foxglove.sdk.v1", SPEC_LINE)


SPEC_LINE = b"Sec-WebSocket-Protocol: foxglove.websocket.v1"


@pytest.fixture
def served() -> Iterator[tuple[foxglove.Channel, SubprotocolRelay]]:
    ctx = foxglove.Context()
    server = foxglove.start_server(name="relay-test", host="127.0.0.1", port=0, context=ctx)
    relay = SubprotocolRelay("127.0.0.1", 0, int(server.port), handshake_s=0.5, stall_s=1.0)
    ch = foxglove.Channel("/t", message_encoding="json", context=ctx)
    try:
        yield ch, relay
    finally:
        relay.stop()
        server.stop()


@pytest.mark.parametrize(
    ("offer", "picked"),
    [
        (("foxglove.websocket.v1",), "foxglove.websocket.v1"),
        (APP_SUBPROTOCOLS, "foxglove.sdk.v1"),
        (("foxglove.sdk.v1",), "foxglove.sdk.v1"),
    ],
)
def test_a_client_of_either_name_gets_its_name_and_the_messages(
    served: tuple[foxglove.Channel, SubprotocolRelay], offer: tuple[str, ...], picked: str
) -> None:
    ch, relay = served
    with live_client(relay.port, subprotocols=offer) as c:
        assert c.ws.subprotocol == picked
        c.handshake({"/t"})
        assert c.info["op"] == "serverInfo" and c.info["name"] == "relay-test"
        c.subscribe(["/t"])
        time.sleep(0.3)  # the subscription reaches the server
        for i in range(5):
            ch.log(json.dumps({"i": i}).encode())
        got = [json.loads(p)["i"] for _, _, p in c.messages(1.5)]
    assert got == [0, 1, 2, 3, 4]


def test_what_the_sdk_refuses_stays_refused(served: tuple[foxglove.Channel, SubprotocolRelay]) -> None:
    _, relay = served
    with pytest.raises(InvalidStatus, match="400"), connect(f"ws://127.0.0.1:{relay.port}", open_timeout=5):
        pass
    with live_client(relay.port) as c:  # and the relay still serves the next client
        assert c.ws.subprotocol == "foxglove.websocket.v1"


def test_a_client_that_never_speaks_is_let_go(served: tuple[foxglove.Channel, SubprotocolRelay]) -> None:
    _, relay = served
    with socket.create_connection(("127.0.0.1", relay.port), timeout=5.0) as s:
        assert s.recv(1) == b""  # closed after handshake_s, without an answer


def test_a_client_that_never_reads_is_disconnected_and_the_others_are_served(
    served: tuple[foxglove.Channel, SubprotocolRelay],
) -> None:
    ch, relay = served
    with live_client(relay.port, rcvbuf_bytes=4096) as stalled, live_client(relay.port) as reader:
        for c in (stalled, reader):
            c.handshake({"/t"})
            c.subscribe(["/t"])
        time.sleep(0.3)
        blob = json.dumps({"pad": "x" * 20000}).encode()
        deadline = time.monotonic() + 30.0
        got = 0
        # the stalled client takes nothing: once the buffers between it and the server are full, the relay waits
        # stall_s (1 s) for it and then closes its connection
        while not _gone(stalled.ws.socket):
            assert time.monotonic() < deadline, "the stalled client was never let go"
            ch.log(blob)
            got += sum(1 for _ in reader.messages(0.05))
        ch.log(b'{"last": 1}')
        deadline = time.monotonic() + 10.0
        while not any(p == b'{"last": 1}' for _, _, p in reader.messages(0.5)):
            assert time.monotonic() < deadline, "the reading client lost the stream"
    assert got > 0


def _gone(sock: socket.socket) -> bool:
    """True once the relay has closed the connection: a send then fails (the first one after its FIN draws a reset).
    The probe is a masked, empty pong frame, which a live server ignores."""
    try:
        sock.send(b"\x8a\x80\x00\x00\x00\x00")
    except OSError:
        return True
    return False
