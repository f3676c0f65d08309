"""The service's live view and its recording, against the real full stack (px4-sitl-mock + `svt-companion run`).

A Foxglove WebSocket client (the `websockets` library) gets serverInfo and the advertisements, subscribes and
receives the service's messages, while a second client that subscribes and then never reads stays connected: the
setpoint rate at the autopilot must not suffer. The run's `flight-*.mcap` is then read back with the mcap reader.

The reading client offers only `foxglove.websocket.v1`, the ws-protocol specification's name, as clients built on
@foxglove/ws-protocol do (Lichtblick among them), and must get that name back; the stalled one offers both names, as
the Foxglove app does, and gets `foxglove.sdk.v1`. Everything after the handshake follows the foxglove.websocket.v1
specification (op names, the binary message-data layout).
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import numpy as np
import pytest

from companion.flightlog import read_flight_log
from companion.recording import TOPICS
from companion.recording.reader import read_recording
from svt_sim.fullstack import fly, interval_stats
from svt_sim.live_client import APP_SUBPROTOCOLS, live_client
from svt_sim.mosquitto import free_port

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_live_view_streams_while_a_stalled_client_costs_the_tick_nothing(tmp_path: Path) -> None:
    port = free_port()
    sets = ["log.mcap=true", "log.mcap_image_hz=5", f"foxglove.port={port}"]
    with fly(tmp_path, sets, mqtt=False) as f, contextlib.ExitStack() as clients:
        # a client that subscribes to everything, images included, and then never reads again
        stalled = clients.enter_context(live_client(port, rcvbuf_bytes=4096, subprotocols=APP_SUBPROTOCOLS))
        assert stalled.ws.subprotocol == "foxglove.sdk.v1"
        stalled.handshake(set(TOPICS))
        stalled.subscribe(list(TOPICS))
        # (websockets reads in the background only into a small bounded buffer, then leaves the socket unread). Once
        # the kernel's buffers are full the server's backlog for it overflows, which the Foxglove SDK logs: measure
        # from then on.
        log_path = f.out_dir / "service.log"
        deadline = time.monotonic() + 90.0
        while "outbox for client" not in log_path.read_text(errors="replace"):
            assert time.monotonic() < deadline, "the stalled client never backed the server up"
            time.sleep(0.5)

        c = clients.enter_context(live_client(port))
        assert c.ws.subprotocol == "foxglove.websocket.v1"
        c.handshake(set(TOPICS))
        info, channels = c.info, c.channels
        assert info["op"] == "serverInfo" and info["name"] == "svt-companion"
        assert {t: channels[t]["schemaName"] for t in TOPICS} == TOPICS
        assert channels["/camera/image"]["encoding"] == "protobuf" and channels["/svt/tick"]["encoding"] == "json"
        c.subscribe(["/svt/tick", "/camera/image"])
        got: dict[str, list[tuple[int, bytes]]] = {"/svt/tick": [], "/camera/image": []}
        t0 = time.monotonic()
        for topic, log_ns, payload in c.messages(6.0):
            got[topic].append((log_ns, payload))
        t_window = (t0, time.monotonic())
        sp = interval_stats([t for t in f.mock.control(f"setpoint_times {t0}")["t_mono_s"] if t <= t_window[1]])
        out = f.out_dir
    # the live stream: ticks at the control rate, images at the recording rate, as JSON and JPEG
    ticks = [json.loads(b) for _, b in got["/svt/tick"]]
    assert len(ticks) >= 0.8 * 50 * 6.0, len(ticks)
    assert {"t_s", "mode", "v_cmd_ned_m_s", "metrics"} <= set(ticks[-1])
    assert all(b - a > 0 for a, b in zip([t["t_s"] for t in ticks], [t["t_s"] for t in ticks][1:], strict=False))
    assert 0.6 * 5 * 6.0 <= len(got["/camera/image"]) <= 1.2 * 5 * 6.0 + 1
    assert any(b"\xff\xd8\xff" in b[:64] for _, b in got["/camera/image"])  # a JPEG inside the CompressedImage
    # with the stalled client backing the server up, the tick kept its rate (as the fault tests ask of a frozen broker)
    assert sp["rate_hz"] is not None and abs(sp["rate_hz"] - 50.0) <= 5.0, sp
    assert sp["interval_max_ms"] is not None and sp["interval_max_ms"] < 100.0, sp

    # the recording beside the flight log: same ticks, read back with the mcap reader
    mcaps = sorted(out.glob("flight-*.mcap"))
    csvs = sorted(out.glob("flight-*.csv"))
    assert len(mcaps) == 1 and len(csvs) == 1 and mcaps[0].stem == csvs[0].stem
    rec = read_recording(mcaps[0])
    assert not rec.truncated
    assert rec.schemas == TOPICS
    flog = read_flight_log(csvs[0])
    t_rec = {round(tk.t_s, 9) for tk in rec.ticks}
    assert {round(tk.t_s, 9) for tk in flog.ticks} <= t_rec  # the recording covers the flight log (and the ground)
    t = np.array([tk.t_s for tk in rec.ticks])
    assert np.all(np.diff(t) > 0)
    assert rec.counts["/tf"] == rec.counts["/scene/tracker"] == len(rec.ticks)
    summary = json.loads(csvs[0].with_suffix(".summary.json").read_text())["recording"]
    assert summary["ticks_written"] == len(rec.ticks) and summary["ticks_dropped"] == 0
    assert summary["frames_written"] == rec.counts["/camera/image"] == rec.counts["/camera/annotations"]
