"""The TCP camera: wire format round trip, and the mock's camera read through the FrameSource interface."""

from __future__ import annotations

import itertools
import socket
import time

import numpy as np
import pytest
from mock_process import start_mock

from companion.adapters.frames import FrameSource, open_source
from companion.adapters.tcp_camera import HEADER, TcpFrameSource, WireError, decode_frame, decode_header, encode_frame


def test_wire_round_trip() -> None:
    img = np.arange(12 * 7, dtype=np.uint8).reshape(7, 12)
    rec = encode_frame(42, 123.456, img)
    assert len(rec) == HEADER.size + img.size
    f = decode_frame(rec)
    assert f.seq == 42 and f.t_capture_s == 123.456
    np.testing.assert_array_equal(f.image, img)


def test_wire_rejects_bad_records() -> None:
    img = np.zeros((4, 4), np.uint8)
    rec = encode_frame(1, 1.0, img)
    with pytest.raises(WireError, match="magic"):
        decode_header(b"XXXX" + rec[4 : HEADER.size])
    with pytest.raises(WireError, match="payload"):
        decode_frame(rec[:-1])
    with pytest.raises(WireError, match="gray"):
        encode_frame(1, 1.0, np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(WireError, match="finite"):
        encode_frame(1, float("nan"), img)


def test_source_survives_a_garbage_server_and_reconnects() -> None:
    """A server sending garbage: the source reports the error and keeps trying instead of dying."""
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    src = TcpFrameSource("127.0.0.1", port)
    src.start()
    conn, _ = srv.accept()
    conn.sendall(b"\x00" * 100)
    conn.close()
    deadline = time.monotonic() + 3.0
    while not src.stats().error and time.monotonic() < deadline:
        time.sleep(0.02)
    assert "magic" in src.stats().error or "closed" in src.stats().error
    conn, _ = srv.accept()  # it came back
    conn.sendall(encode_frame(7, time.monotonic(), np.full((3, 5), 9, np.uint8)))
    f = src.read(2.0)
    assert f is not None and f.seq == 7 and f.image.shape == (3, 5)
    src.close()
    conn.close()
    srv.close()


@pytest.mark.integration
@pytest.mark.slow
def test_mock_camera_streams_monotonic_frames_and_stops_and_resumes_on_command() -> None:
    with start_mock("--camera-fps", "50") as mock:
        assert mock.camera is not None
        host, port = mock.camera
        src = open_source(f"tcp://{host}:{port}")  # the same entry point the service uses for any camera
        assert isinstance(src, FrameSource) and isinstance(src, TcpFrameSource)
        src.start()
        try:
            frames = []
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                f = src.read(1.0)
                if f is not None:
                    frames.append((time.monotonic(), f))
            assert len(frames) >= 20
            seqs = [f.seq for _, f in frames]
            stamps = [f.t_capture_s for _, f in frames]
            assert seqs == sorted(seqs) and all(b > a for a, b in itertools.pairwise(stamps))
            # one clock on one machine: the capture stamp is a little before we got the frame
            lags = [t_rx - f.t_capture_s for t_rx, f in frames]
            assert min(lags) >= 0 and max(lags) < 0.5
            img = frames[-1][1].image
            assert img.shape == (480, 640) and img.dtype == np.uint8 and img.std() > 5  # a rendered scene, not flat

            mock.control("camera stop")
            while src.read(0.2) is not None:  # drain what was in flight
                pass
            assert src.read(0.5) is None
            assert mock.state()["camera_stopped"]
            mock.control("camera start")
            f = src.read(2.0)
            assert f is not None and f.t_capture_s > stamps[-1]
            assert src.stats().frames >= len(frames) + 1
        finally:
            src.close()


def test_each_corruption_is_the_damage_it_names() -> None:
    from px4_sitl_mock.camera_server import CORRUPTIONS, corrupt_record

    rng = np.random.default_rng(0)
    img = np.full((48, 64), 128, np.uint8)
    rec = {k: corrupt_record(k, 5, 100.0, img, rng) for k in CORRUPTIONS}
    noise = decode_frame(rec["noise"])
    assert noise.image.shape == img.shape and noise.image.std() > 50
    assert decode_frame(rec["wrong_size"]).image.shape == (24, 32)
    assert decode_frame(rec["stale_time"]).t_capture_s == 70.0
    _, _, w, h = decode_header(rec["truncated"][: HEADER.size])  # an intact header over too few bytes
    assert (w, h) == (64, 48) and len(rec["truncated"]) < HEADER.size + w * h
    with pytest.raises(WireError, match="magic"):
        decode_header(rec["bad_magic"][: HEADER.size])
    with pytest.raises(ValueError, match="unknown"):
        corrupt_record("melted", 0, 0.0, img, rng)


@pytest.mark.integration
def test_corrupt_frames_on_command_then_good_ones_again() -> None:
    """The soak's corrupt-frames fault: the reader survives every kind (reconnecting when the stream is out of
    step) and delivers good frames once the camera is clean again."""
    with start_mock("--camera-fps", "50") as mock:
        assert mock.camera is not None
        host, port = mock.camera
        src = open_source(f"tcp://{host}:{port}")
        src.start()
        try:
            assert src.read(2.0) is not None
            mock.control("camera corrupt")
            t_end = time.monotonic() + 1.5
            while time.monotonic() < t_end:
                src.read(0.2)
            st = mock.state()
            assert st["camera_corrupt"] and st["counters"]["frames_corrupted"] >= 20
            mock.control("camera clean")
            t_clean = time.monotonic()
            good = None
            deadline = t_clean + 5.0
            while time.monotonic() < deadline:
                f = src.read(0.5)
                if f is not None and f.t_capture_s > t_clean + 0.1 and f.image.shape == (480, 640):
                    good = f
                    break
            assert good is not None and not mock.state()["camera_corrupt"]
        finally:
            src.close()
