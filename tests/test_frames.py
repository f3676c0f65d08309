"""Frame sources: video files (lossless and real-time), image folders, spec parsing."""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.adapters.frames import (
    CameraSourceParams,
    Frame,
    FrameSkipped,
    FrameSource,
    FrameSourceError,
    ImageFolderSource,
    OpenCVSource,
    driver_time_s,
    open_source,
    to_gray_u8,
)

W, H = 160, 120


def _frame_image(i: int) -> np.ndarray:
    """A BGR frame whose frame number can be read back from its brightness despite MJPG compression."""
    img = np.full((H, W, 3), 10 + 8 * i, np.uint8)
    cv2.putText(img, str(i), (10, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2)
    return img


def _write_video(path: Path, n: int, fps: float) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for i in range(n):
        writer.write(_frame_image(i))
    writer.release()
    return path


def _frame_number(frame: Frame) -> int:
    return round((float(np.median(frame.image[100:, :])) - 10) / 8)


def _drain(src: FrameSource, timeout_s: float = 2.0) -> list[Frame]:
    frames: list[Frame] = []
    while True:
        f = src.read(timeout_s)
        if f is None:
            return frames
        frames.append(f)


def test_video_file_lossless_delivers_every_frame_in_order(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "v.avi", 20, 30.0)
    src = open_source(f"file:{video}", CameraSourceParams(realtime=False))
    assert isinstance(src, FrameSource)
    src.start()
    try:
        frames = _drain(src)
        stats = src.stats()
    finally:
        src.close()
    assert [f.seq for f in frames] == list(range(20))
    assert [_frame_number(f) for f in frames] == list(range(20))
    assert all(f.image.dtype == np.uint8 and f.image.shape == (H, W) for f in frames)
    ts = [f.t_capture_s for f in frames]
    assert ts == sorted(ts) and abs(ts[-1] - time.monotonic()) < 60  # monotonic clock, not wall clock
    assert stats.frames == 20 and stats.dropped == 0 and stats.ended and stats.error == ""
    assert isinstance(src, OpenCVSource) and src.negotiated is not None
    assert (src.negotiated.width_px, src.negotiated.height_px, src.negotiated.fps) == (W, H, 30.0)
    assert src.negotiated.fourcc in ("MJPG", "")


def test_video_file_realtime_paces_at_file_rate_and_counts_drops(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "v.avi", 24, 40.0)
    with OpenCVSource("file", str(video), CameraSourceParams(realtime=True)) as src:
        first = src.read(1.0)
        assert first is not None
        time.sleep(0.2)  # a slow consumer: frames arriving meanwhile are overwritten
        late = src.read(1.0)
        assert late is not None
        rest = _drain(src, 1.0)
        stats = src.stats()
    got = [first, late, *rest]
    seqs = [f.seq for f in got]
    assert seqs == sorted(set(seqs))  # newest wins, never an older frame after a newer one
    assert late.seq - first.seq >= 4  # ~8 frames came in during the 0.2 s nap
    assert stats.dropped == 24 - len(got)
    assert stats.dropped >= 3
    assert stats.frames == len(got)
    # The measured rate follows the file's 40 fps (frames are paced by the file, not by how fast we can decode).
    dt = got[-1].t_capture_s - got[0].t_capture_s
    assert 23 / dt == pytest.approx(40.0, rel=0.35)
    assert math.isfinite(stats.fps)


def test_read_times_out_when_no_frame_arrives(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "v.avi", 2, 1.0)  # one frame a second
    with OpenCVSource("file", str(video), CameraSourceParams(realtime=True)) as src:
        assert src.read(1.0) is not None
        t0 = time.monotonic()
        assert src.read(0.05) is None
        assert time.monotonic() - t0 < 0.9


def test_missing_video_file_raises_one_line(tmp_path: Path) -> None:
    src = open_source(f"file:{tmp_path / 'nope.mp4'}")
    with pytest.raises(FrameSourceError, match="does not exist") as exc:
        src.start()
    assert "\n" not in str(exc.value)


def test_image_folder_in_name_order_with_seq_index(tmp_path: Path) -> None:
    for i in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"img_{i}.png"), _frame_image(i))
    (tmp_path / "notes.txt").write_text("not an image")
    src = open_source(f"images:{tmp_path}")
    assert isinstance(src, ImageFolderSource)
    src.start()
    frames = _drain(src)
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [_frame_number(f) for f in frames] == [0, 1, 2]
    assert [src.paths[f.seq].name for f in frames] == ["img_0.png", "img_1.png", "img_2.png"]
    assert src.stats().ended and src.stats().frames == 3
    glob_src = open_source(str(tmp_path / "img_[01].png"))
    glob_src.start()
    assert len(_drain(glob_src)) == 2


def test_an_unreadable_image_is_named_once_and_the_rest_still_play(tmp_path: Path) -> None:
    """An image that does not decode used to raise before the source moved on, so every later read raised on the
    same file and the images after it never came. It is named once (FrameSkipped, still a FrameSourceError for
    a caller that wants every image), counted, and the next read goes on with the next file."""
    cv2.imwrite(str(tmp_path / "a.png"), _frame_image(0))
    (tmp_path / "b.png").write_bytes(b"\x89PNG garbage")
    cv2.imwrite(str(tmp_path / "c.png"), _frame_image(2))
    src = ImageFolderSource(tmp_path)
    src.start()
    first = src.read(0.1)
    assert first is not None and first.seq == 0
    with pytest.raises(FrameSkipped, match=r"cannot read image .*b\.png") as exc:
        src.read(0.1)
    assert isinstance(exc.value, FrameSourceError)
    after = src.read(0.1)
    assert after is not None and after.seq == 2 and _frame_number(after) == 2
    assert src.read(0.1) is None
    st = src.stats()
    assert (st.frames, st.skipped, st.ended) == (2, 1, True)


def test_empty_image_folder_cannot_start(tmp_path: Path) -> None:
    with pytest.raises(FrameSourceError, match="no images"):
        ImageFolderSource(tmp_path).start()


@pytest.mark.parametrize(
    ("spec", "kind", "target"),
    [
        ("v4l2:/dev/video0", "v4l2", "/dev/video0"),
        ("v4l2:2", "v4l2", 2),
        ("/dev/video1", "v4l2", "/dev/video1"),
        ("0", "v4l2", 0),
        ("file:flight.mp4", "file", "flight.mp4"),
        ("flight.mkv", "file", "flight.mkv"),
        ("gst:videotestsrc ! appsink", "gst", "videotestsrc ! appsink"),
    ],
)
def test_spec_parsing(spec: str, kind: str, target: str | int) -> None:
    src = open_source(spec, CameraSourceParams(640, 480, 100.0))
    assert isinstance(src, OpenCVSource)
    assert (src.kind, src.target) == (kind, target)
    assert src.params.width_px == 640 and src.params.fourcc == "MJPG"


@pytest.mark.parametrize("spec", ["", "v4l2:", "tcp://localhost", "tcp://host:99999", "what:ever", "no_such_thing"])
def test_bad_specs_raise_value_error(spec: str) -> None:
    with pytest.raises(ValueError):
        open_source(spec)


def test_tcp_spec_uses_the_tcp_camera_lazily() -> None:
    tcp = pytest.importorskip("companion.adapters.tcp_camera")
    src = open_source("tcp://127.0.0.1:5600")
    assert isinstance(src, tcp.TcpFrameSource)


def test_gstreamer_without_support_says_so() -> None:
    if "GStreamer:                   YES" in cv2.getBuildInformation():
        pytest.skip("this OpenCV has GStreamer")
    with pytest.raises(FrameSourceError, match="no GStreamer support"):
        open_source("gst:videotestsrc ! appsink").start()


def test_bad_params_rejected() -> None:
    with pytest.raises(ValueError, match="fourcc"):
        CameraSourceParams(fourcc="MJPEG")
    with pytest.raises(ValueError, match="resolution"):
        CameraSourceParams(width_px=640)


def test_to_gray_u8_handles_common_layouts() -> None:
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 255
    assert to_gray_u8(bgr).shape == (4, 5)
    assert to_gray_u8(np.full((4, 5), 65535, np.uint16)).max() == 255
    assert to_gray_u8(np.zeros((4, 5, 4), np.uint8)).dtype == np.uint8


def test_driver_timestamp_used_only_when_plausible() -> None:
    now = 1000.0
    assert driver_time_s(999_980.0, now) == pytest.approx(999.98)  # 20 ms before grab returned: the driver's stamp
    assert driver_time_s(0.0, now) == now  # no timestamp
    assert driver_time_s(1_700_000_000_000.0, now) == now  # a wall-clock stamp, not CLOCK_MONOTONIC
    assert driver_time_s(1_000_500.0, now) == now  # in the future
    assert driver_time_s(float("nan"), now) == now
