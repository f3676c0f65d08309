"""Recordings read back with the `mcap` reader: a lockstep flight (`svt-sim run --mcap` and `run_flight` with a
recorder), a recording cut by SIGKILL, the video and its still, and log-report on MCAP against the CSV."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader

from companion.cli import main as companion_main
from companion.core.geometry import default_camera
from companion.core.params import Geofence
from companion.core.types import Detection
from companion.recording import TOPICS, RecordedEvent, Recorder, RecorderParams
from companion.recording.reader import iter_messages, read_recording
from companion.recording.ticks import TICK_SCHEMA, tick_from_json, tick_to_json
from svt_sim.cli import main as sim_main
from svt_sim.lockstep import SimConfig, run_flight

IMAGE_HZ = 10.0


class KeepingRecorder(Recorder):
    """A Recorder that also keeps a copy of each frame it chose to record, to compare with what it wrote."""

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        self.kept: list[tuple[float, np.ndarray]] = []

    def on_frame(self, t_capture_s: float, image: Any, *a: Any, **k: Any) -> bool:
        kept = super().on_frame(t_capture_s, image, *a, **k)
        if kept:
            self.kept.append((t_capture_s, image.copy()))
        return kept


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, KeepingRecorder]:
    """A 4 s rendered Ellip-1.0 x2.5 flight (the target is lost and recovered) recorded at 10 Hz."""
    path = tmp_path_factory.mktemp("rec") / "flight.mcap"
    cfg = SimConfig(duration_s=4.0, speed_scale=2.5, seed=1)
    rec = KeepingRecorder(
        RecorderParams(mcap_path=path, image_hz=IMAGE_HZ, lossless=True),
        cfg.camera,
        cfg.safety.geofence,
        time_offset_s=1.7e9,
    )
    try:
        res = run_flight(cfg, rec)
    finally:
        rec.close()
    return path, res, rec


def test_schemas_channels_and_counts(flight: tuple[Path, Any, KeepingRecorder]) -> None:
    path, res, rec = flight
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and reader.get_header().profile == "svt"
        got = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert got == TOPICS
        enc = {c.topic: (c.message_encoding, summary.schemas[c.schema_id].encoding) for c in summary.channels.values()}
        assert enc["/svt/tick"] == ("json", "jsonschema")
        assert all(enc[t] == ("protobuf", "protobuf") for t in TOPICS if t != "/svt/tick")
        tick_schema = next(s for s in summary.schemas.values() if s.name == "svt.TickRecord")
        assert json.loads(tick_schema.data) == TICK_SCHEMA
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
    n_ticks = len(res.ticks)
    assert n_ticks == 201  # 4 s at 50 Hz, both ends
    # per tick: the record, the transforms, the tracker's scene; the fence once a second
    assert counts["/svt/tick"] == counts["/tf"] == counts["/scene/tracker"] == n_ticks
    assert counts["/scene/geofence"] == 5
    # per recorded frame: the image, its annotations and the calibration, at the decimation (100 fps -> 10 Hz)
    n_img = counts["/camera/image"]
    assert n_img == len(rec.kept) == counts["/camera/annotations"] == counts["/camera/calibration"]
    assert abs(n_img - 4.0 * IMAGE_HZ) <= 1, n_img
    t_kept = np.array([t for t, _ in rec.kept])
    assert np.allclose(np.diff(t_kept), 1.0 / IMAGE_HZ, atol=0.011)  # one camera frame (10 ms) of slack
    switches = [tk for tk in res.ticks if tk.switch_reason is not None]
    assert len(switches) >= 3  # first detection, a loss, a reacquisition: this flight loses the target
    assert counts["/svt/events"] == len(switches)
    assert rec.stats()["frames_dropped"] == rec.stats()["ticks_dropped"] == 0


def test_ticks_round_trip_and_time_never_goes_backwards(flight: tuple[Path, Any, KeepingRecorder]) -> None:
    path, res, _ = flight
    r = read_recording(path)
    assert not r.truncated
    assert len(r.ticks) == len(res.ticks)
    for a, b in zip(r.ticks, res.ticks, strict=True):
        assert a.t_s == b.t_s and a.mode is b.mode and a.switch_reason is b.switch_reason
        np.testing.assert_array_equal(a.v_cmd_ned_m_s, b.v_cmd_ned_m_s)
        np.testing.assert_array_equal(a.p_target_true_ned_m, b.p_target_true_ned_m)
    assert r.tick_docs[-1]["metrics"]["ae_m"] == pytest.approx(res.metrics["ae_m"], rel=0.02)
    assert r.tick_docs[-1]["metrics"]["ftv"] == pytest.approx(res.metrics["ftv"], rel=1e-9)
    # log times over the whole file, and each channel's own timestamps, never go backwards
    log_t = []
    stamp: dict[str, list[int]] = {}
    for m in iter_messages(path):
        log_t.append(m.log_time_ns)
        ts = getattr(m.decoded, "timestamp", None)
        if ts is not None and hasattr(ts, "seconds"):
            stamp.setdefault(m.topic, []).append(ts.seconds * 1_000_000_000 + ts.nanos)
    assert np.all(np.diff(log_t) >= 0)
    for topic, t in stamp.items():
        assert np.all(np.diff(t) >= 0), topic
    # the recording's clock: simulated time + the offset given
    assert stamp["/camera/image"][0] == round((r.ticks[0].t_s + 1.7e9) * 1e9) or stamp["/camera/image"][0] > 1.7e18


def test_a_decoded_image_matches_the_recorded_frame(flight: tuple[Path, Any, KeepingRecorder]) -> None:
    path, _, rec = flight
    kept = {round(t * 1e9) + round(1.7e9 * 1e9): img for t, img in rec.kept}
    n = 0
    for m in iter_messages(path, ["/camera/image"]):
        d = m.decoded
        assert d.format == "jpeg" and d.frame_id == "camera"
        img = cv2.imdecode(np.frombuffer(d.data, np.uint8), cv2.IMREAD_UNCHANGED)
        orig = kept[d.timestamp.seconds * 1_000_000_000 + d.timestamp.nanos]
        assert img.shape == orig.shape and img.dtype == np.uint8
        diff = np.abs(img.astype(np.int16) - orig.astype(np.int16))
        psnr = 10 * np.log10(255.0**2 / max(1e-9, float(np.mean(diff.astype(np.float64) ** 2))))
        assert psnr > 30.0 and float(np.mean(diff)) < 4.0, (psnr, float(np.mean(diff)))  # JPEG at quality 75
        n += 1
    assert n == len(rec.kept)


def test_annotations_carry_the_detection_and_the_roi(tmp_path: Path) -> None:
    """Unit: a frame with a detection and an ROI gives the marker's corners, the ROI rectangle and the text."""
    from companion.core.observer import Roi

    cam = default_camera()
    path = tmp_path / "ann.mcap"
    rec = Recorder(RecorderParams(mcap_path=path, image_hz=5.0, frames_in_flight=8), cam, Geofence(), time_offset_s=0.0)
    corners = np.array([[300.0, 200.0], [340.0, 201.0], [339.0, 240.0], [301.0, 239.0]])
    det = Detection(0, corners, np.array([0.0, 0.0, 1.0]), 0.1)
    img = np.full((480, 640), 128, np.uint8)
    kept = [rec.on_frame(0.01 * k, img, det, Roi(320.0, 220.0, 50.0, 40.0)) for k in range(100)]
    rec.on_event(RecordedEvent(0.5, "error", "camera stalled", (("after_s", 0.5),)))
    rec.close()
    assert sum(kept) == 5 and kept[0] and kept[20] and not kept[1]
    anns = [m.decoded for m in iter_messages(path, ["/camera/annotations"])]
    assert len(anns) == 5
    loops = [[(p.x, p.y) for p in pa.points] for pa in anns[0].points]
    assert loops[0] == [tuple(c) for c in corners.tolist()]
    assert loops[1] == [(270.0, 180.0), (370.0, 180.0), (370.0, 260.0), (270.0, 260.0)]
    logs = [m.decoded for m in iter_messages(path, ["/svt/events"])]
    assert [(lg.name, lg.message, int(lg.level)) for lg in logs] == [("error", 'camera stalled {"after_s": 0.5}', 4)]


def test_a_writer_that_cannot_keep_up_drops_frames_and_never_blocks(tmp_path: Path) -> None:
    params = RecorderParams(mcap_path=tmp_path / "fast.mcap", image_hz=100.0, frames_in_flight=2)
    rec = Recorder(params, default_camera(), Geofence(), time_offset_s=0.0)
    img = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)  # noise: slow to encode
    kept = [rec.on_frame(0.01 * k, img, None, None) for k in range(300)]
    rec.close()
    st = rec.stats()
    assert 0 < sum(kept) < 300
    assert st["frames_written"] == sum(kept) and st["frames_dropped"] == 300 - sum(kept)
    assert sum(1 for _ in iter_messages(params.mcap_path, ["/camera/image"])) == sum(kept)  # type: ignore[arg-type]


def test_tick_json_rejects_a_record_that_is_not_one() -> None:
    with pytest.raises(ValueError, match="lacks 'mode'"):
        tick_from_json({"t_s": 1.0})
    with pytest.raises(ValueError, match="p_pursuer_ned_m"):
        tick_from_json({**tick_to_json(read_one_tick()), "p_pursuer_ned_m": [1.0, 2.0]})


def read_one_tick() -> Any:
    return run_flight(SimConfig(duration_s=0.1, camera_mode="geometric")).ticks[-1]


@pytest.mark.slow
@pytest.mark.integration
def test_a_recording_cut_by_sigkill_reads_to_its_last_chunk(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "svt_sim.cli", "run", "--duration", "60", "--mcap", str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: the simulator and the recorder's process die together
    )
    try:
        deadline = time.monotonic() + 120.0
        while not (path.exists() and path.stat().st_size > 1_500_000):  # several chunks written
            assert proc.poll() is None, "svt-sim ended before it was killed"
            assert time.monotonic() < deadline, "the recording did not grow"
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    # what is lost: the summary section (index, statistics), so mcap's seeking reader finds none ...
    with path.open("rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except McapError:
            summary = None
    assert summary is None
    # ... and the chunk being filled; reading front to back gets everything before it
    r = read_recording(path)
    assert r.truncated
    # everything in the complete chunks was read: mcap's record stream, which stops at the cut
    chunks = msgs = 0
    # the cut: a record that ends early, or the chunk being written (its length still a placeholder)
    with path.open("rb") as f, contextlib.suppress(EndOfFile, RecordLengthLimitExceeded):
        for record in StreamReader(f, emit_chunks=True).records:
            chunks += isinstance(record, Chunk)
    with path.open("rb") as f, contextlib.suppress(EndOfFile, RecordLengthLimitExceeded):
        for record in StreamReader(f).records:  # chunks unpacked into their messages
            msgs += isinstance(record, Message)
    assert chunks >= 3
    assert sum(r.counts.values()) == msgs
    assert {"/svt/tick", "/camera/image", "/tf"} <= set(r.counts)
    t = np.array([tk.t_s for tk in r.ticks])
    assert np.all(np.diff(t) > 0) and t[0] == 0.0
    # log-report reads it too, with a warning that it was cut
    assert companion_main(["log-report", str(path), "--json"]) == 0


def test_log_report_on_a_recording_matches_the_csv_and_renders_the_video(tmp_path: Path, capsys: Any) -> None:
    mcap, csv = tmp_path / "run.mcap", tmp_path / "run.csv"
    args = ["run", "--duration", "3", "--speed-scale", "2.5", "--seed", "1", "--json"]
    assert sim_main([*args, "--mcap", str(mcap), "--log", str(csv)]) == 0
    capsys.readouterr()
    reports = []
    for p in (csv, mcap):
        assert companion_main(["log-report", str(p), "--json"]) == 0
        reports.append(json.loads(capsys.readouterr().out))
    for k in ("ae_m", "ftv", "switches", "loss_episodes", "d_max_m", "tau_as_s"):
        assert reports[0][k] == reports[1][k], k

    video, still = tmp_path / "run.mp4", tmp_path / "still.png"
    r = read_recording(mcap)
    # the still: the first recorded frame whose annotations hold the marker's corners (a green 4-point loop)
    t_marker = next(
        _ns(m.decoded.timestamp)
        for m in iter_messages(mcap, ["/camera/annotations"])
        if any(len(pa.points) == 4 and pa.outline_color.r < 0.5 for pa in m.decoded.points)  # not the ROI
    )
    at = f"{(t_marker - r.tick_time_ns(0)) / 1e9:.3f}"
    assert (
        companion_main(["log-report", str(mcap), "--video", str(video), "--still", str(still), "--still-at", at]) == 0
    )
    assert "video:" in capsys.readouterr().out
    n_img = r.counts["/camera/image"]
    cap = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, fr = cap.read()
        if not ok:
            break
        frames.append(fr)
    cap.release()
    assert len(frames) == n_img and frames[0].shape == (480, 640 + 240, 3)
    img = cv2.imread(str(still))
    assert img is not None and img.shape == (480, 640 + 240, 3)
    # the overlays are there: the marker outline (green) on the camera frame; the map beside it (its dark
    # background) with the pursuer and the target estimate drawn on it
    b, g, r = (img[:, :640, i].astype(int) for i in range(3))
    assert int(np.sum((g > 200) & (r < 80) & (b < 80))) > 50
    the_map = img[:240, 640:]
    assert float(np.median(the_map)) == 30.0 and int(np.sum(np.any(the_map != 30, axis=2))) > 200


def _ns(ts: Any) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def test_video_of_a_recording_without_images_is_a_one_line_error(tmp_path: Path, capsys: Any) -> None:
    mcap = tmp_path / "geo.mcap"
    assert sim_main(["run", "--duration", "1", "--camera", "geometric", "--mcap", str(mcap)]) == 0
    capsys.readouterr()
    assert companion_main(["log-report", str(mcap), "--video", str(tmp_path / "x.mp4")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no camera images" in err
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 50)
    assert companion_main(["log-report", str(tmp_path / "junk.mcap")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_config_keys_of_the_recording_and_the_live_view() -> None:
    from companion.config import ConfigError, parse_config

    cfg = parse_config({})
    assert (cfg.log.mcap, cfg.log.mcap_image_hz, cfg.foxglove.port, cfg.foxglove.host) == (False, 10.0, 0, "127.0.0.1")
    cfg = parse_config({"log": {"mcap": True, "mcap_image_hz": 5}, "foxglove": {"port": 8765, "host": "0.0.0.0"}})
    assert (cfg.log.mcap, cfg.log.mcap_image_hz, cfg.foxglove.port, cfg.foxglove.host) == (True, 5.0, 8765, "0.0.0.0")
    with pytest.raises(ConfigError) as e:
        parse_config({"foxglove": {"port": 70000, "host": "a b"}, "log": {"mcap_image_hz": -1}})
    assert sorted(e.value.problems) == [
        "config: foxglove.host: must be a host name or IP address, got 'a b'",
        "config: foxglove.port: must be >= 0 and <= 65535, got 70000",
        "config: log.mcap_image_hz: must be >= 0 and <= 100, got -1",
    ]


def test_a_port_in_use_is_a_one_line_error(tmp_path: Path) -> None:
    import socket

    from companion.recording import RecorderError

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(RecorderError) as e:
            Recorder(RecorderParams(server_port=port), default_camera(), Geofence(), time_offset_s=0.0)
    assert f"cannot start the Foxglove server on 127.0.0.1:{port}" in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "exists.mcap").write_bytes(b"")
    with pytest.raises(RecorderError, match="cannot create recording"):
        Recorder(RecorderParams(mcap_path=tmp_path / "exists.mcap"), default_camera(), Geofence(), time_offset_s=0.0)


def test_the_committed_foxglove_layout_is_the_generated_one() -> None:
    from companion.recording.layout import layout_json

    committed = (Path(__file__).parent.parent / "docs" / "foxglove-layout.json").read_text()
    assert committed == layout_json()  # regenerate: python -m companion.recording.layout docs/foxglove-layout.json
    named = {v for v in _strings(json.loads(committed)) if v.startswith("/")}
    assert {t.split(".")[0].split("[")[0] for t in named} <= set(TOPICS)
    assert {"/camera/image", "/camera/annotations", "/scene/tracker", "/svt/tick", "/svt/events"} <= {
        t.split(".")[0] for t in named
    }


def _strings(doc: Any) -> list[str]:
    if isinstance(doc, str):
        return [doc]
    if isinstance(doc, dict):
        return [s for k, v in doc.items() for s in (*_strings(k), *_strings(v))]
    if isinstance(doc, list):
        return [s for v in doc for s in _strings(v)]
    return []


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A 2 s geometric-camera flight's recording, as bytes: cut and damaged copies are made of it."""
    path = tmp_path_factory.mktemp("small") / "f.mcap"
    assert sim_main(["run", "--duration", "2", "--camera", "geometric", "--mcap", str(path)]) == 0
    return path.read_bytes()


@pytest.mark.parametrize("tail", ["cut 10", "cut 30", "cut 300", "cut 1000", "zeros 100", "zeros 3000"])
def test_a_recording_cut_in_its_summary_or_zero_filled_reads_with_a_warning(
    small_recording: bytes, tmp_path: Path, capsys: Any, tail: str
) -> None:
    """A cut in the last bytes (the summary section) ended inside a record, which mcap's reader reports as
    struct.error: it was refused as 'not a readable MCAP file'. A power loss may zero-fill the tail instead."""
    how, n = tail.split()
    cut = small_recording[: -int(n)]
    path = tmp_path / "cut.mcap"
    path.write_bytes(cut if how == "cut" else cut + bytes(int(n)))
    before = path.read_bytes()
    capsys.readouterr()
    assert companion_main(["log-report", str(path), "--json"]) == 0
    err = capsys.readouterr().err
    assert err == f"svt-companion: warning: {path} ends early (cut off); read up to its last chunk\n"
    full = tmp_path / "full.mcap"
    full.write_bytes(small_recording)
    got, want = read_recording(path), read_recording(full)
    assert got.truncated and got.counts == want.counts  # the messages were all before the cut
    assert path.read_bytes() == before


def _first_chunk(data: bytes) -> tuple[int, int]:
    """(where the first chunk's compression name starts, where the chunk ends): after the name come the records'
    length (8 bytes) and the zstd frame; before it, the name's length (4) and the uncompressed CRC (4)."""
    i = data.index(b"\x04\x00\x00\x00zstd")
    length = int.from_bytes(data[i + 8 : i + 16], "little")
    return i, i + 16 + length


@pytest.mark.parametrize(
    ("where", "why"),
    [("crc", "crc validation failed in Chunk"), ("zstd", "error determining content size from frame header")],
)
def test_a_damaged_chunk_is_a_one_line_error(
    small_recording: bytes, tmp_path: Path, capsys: Any, where: str, why: str
) -> None:
    """Changed bytes in a chunk (not at the file's end) are damage, not a cut: one line, exit 2. A chunk that did
    not decompress was zstandard's ZstdError traceback."""
    i, end = _first_chunk(small_recording)
    at = i - 4 if where == "crc" else i + 16  # the CRC, or the zstd frame's magic
    data = bytearray(small_recording)
    data[at] ^= 0xFF
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    capsys.readouterr()
    assert companion_main(["log-report", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"svt-companion: error: recording {path} is damaged before byte {end}: {why}"), err
    assert err.count("\n") == 1 and path.read_bytes() == bytes(data)
