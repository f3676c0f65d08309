"""svt-calibrate capture: keeps sharp, new views from a frame source, shows progress, and its views solve."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.capture import CaptureParams, CaptureSession, Verdict, edge_sharpness, run_capture
from calibration.cli import main
from calibration.synth import LensRenderer, clutter_background, render_board_views
from companion.adapters.camera_info import read_camera_info
from companion.adapters.frames import ImageFolderSource
from companion.core.geometry import CameraModel

CAMERA = CameraModel(640, 480, 460.0, 455.0, 322.5, 236.0, (-0.30, 0.10, 0.001, -0.0005, 0.0))
SPEC = BoardSpec()
BOARD_ARGS = ["--board-squares", "7x5", "--square-m", "0.04", "--marker-m", "0.03", "--dict", "DICT_5X5_100"]

# The rendered views are cached per process: keep this module's tests on one xdist worker (make test: loadgroup).
pytestmark = pytest.mark.xdist_group("calibration_capture")


@functools.cache
def _poses_images() -> tuple[np.ndarray, ...]:
    images, _ = render_board_views(CAMERA, SPEC, np.random.default_rng(11), 18, renderer=LensRenderer(CAMERA, 2))
    return tuple(images)


def _imread(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return np.asarray(img, dtype=np.uint8)


def _motion_blur(img: np.ndarray, length_px: int) -> np.ndarray:
    k = np.full((1, length_px), 1.0 / length_px, np.float32)
    return np.asarray(cv2.filter2D(img, -1, k), dtype=np.uint8)


def _stream() -> tuple[list[np.ndarray], list[str]]:
    """What a hand-held session looks like: each pose held for a few frames, blurred moves between, empty frames."""
    rng = np.random.default_rng(12)
    frames: list[np.ndarray] = []
    kinds: list[str] = []
    for i, img in enumerate(_poses_images()):
        frames.append(_motion_blur(img, (6, 8, 10)[i % 3]))
        kinds.append("blurred")
        for _ in range(2):
            frames.append(img)
            kinds.append("still")
        if rng.random() < 0.3:
            frames.append(clutter_background(rng, 640, 480))
            kinds.append("empty")
    return frames, kinds


def test_sharpness_separates_still_from_moving() -> None:
    sharp_vals, blurred_vals = [], []
    for img in _poses_images()[:6]:
        cc, _ci, _, _ = cv2.aruco.CharucoDetector(SPEC.board()).detectBoard(img)
        pts = cc.reshape(-1, 2).astype(float)
        sharp_vals.append(edge_sharpness(img, pts))
        blurred_vals.append(edge_sharpness(_motion_blur(img, 9), pts))
    assert min(sharp_vals) > CaptureParams().min_sharpness > max(blurred_vals)


def test_session_keeps_only_sharp_new_views(tmp_path: Path) -> None:
    frames, kinds = _stream()
    folder = tmp_path / "stream"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), f)
    src = ImageFolderSource(folder)
    src.start()
    session = CaptureSession(SPEC, CaptureParams(target_views=40, max_views=60))
    out = tmp_path / "views"
    out.mkdir()
    lines: list[str] = []
    summary = run_capture(src, session, out, say=lines.append)
    assert summary.stopped_by == "end of source"
    assert summary.frames == len(frames)
    kept = summary.saved
    assert 12 <= len(kept) <= 18
    # Every kept view is one of the still frames, never a blurred or an empty one, and no still frame twice.
    stills = {i for i, k in enumerate(kinds) if k == "still"}
    kept_idx: list[int] = []
    for p in kept:
        img = _imread(p)
        matches = [i for i, f in enumerate(frames) if np.array_equal(f, img)]
        assert matches and set(matches) <= stills
        kept_idx.extend(i for i, f in enumerate(_poses_images()) if np.array_equal(f, img))
    assert len(set(kept_idx)) == len(kept_idx)
    c = summary.counts
    assert c[Verdict.NOT_NEW] >= 18  # the second frame of every held pose
    # Moving frames are either too blurred to find the board at all or found and refused as blurred.
    assert c[Verdict.NO_BOARD] >= kinds.count("empty")
    assert c[Verdict.BLURRED] + c[Verdict.NO_BOARD] + c[Verdict.FEW_CORNERS] == kinds.count("blurred") + kinds.count(
        "empty"
    )
    assert c[Verdict.BLURRED] > 0
    # Progress on the terminal: one line per kept view with coverage, and a hint until done.
    kept_lines = [line for line in lines if line.startswith("kept ")]
    assert len(kept_lines) == len(kept)
    assert "coverage" in kept_lines[-1]
    assert summary.progress.coverage >= 0.6
    assert set(summary.coverage_map.replace("\n", "")) <= {"#", "."}


def test_hint_points_to_the_missing_side() -> None:
    session = CaptureSession(SPEC, CaptureParams(target_views=5, coverage_goal=0.9))
    assert "hold the whole board" in session.progress().hint
    # Only views with the board in the left part of the image.
    left = [img for img in _poses_images() if _board_centre_x(img) < 0.4]
    assert left
    for img in left:
        session.offer(img)
    hint = session.progress().hint
    assert "right" in hint, hint
    assert not session.progress().done


def _board_centre_x(img: np.ndarray) -> float:
    cc, _, _, _ = cv2.aruco.CharucoDetector(SPEC.board()).detectBoard(img)
    return float(cc.reshape(-1, 2)[:, 0].mean() / img.shape[1])


def test_stops_when_coverage_is_good() -> None:
    session = CaptureSession(SPEC, CaptureParams(target_views=8, coverage_goal=0.5, skew_goal=0.1, size_span_goal=0.0))
    done_at = None
    for i, img in enumerate(_poses_images()):
        session.offer(img)
        if session.progress().done:
            done_at = i
            break
    assert done_at is not None and len(session.kept) == 8
    assert session.progress().hint == ""


def test_wrong_size_frames_are_refused() -> None:
    session = CaptureSession(SPEC)
    session.offer(_poses_images()[0])
    assert session.offer(np.asarray(cv2.resize(_poses_images()[1], (320, 240)), np.uint8)).verdict is Verdict.WRONG_SIZE


def test_cli_capture_from_video_then_solve(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frames, _ = _stream()
    video = tmp_path / "session.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (640, 480), False)
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    views = tmp_path / "views"
    args = ["capture", "--source", f"file:{video}", "--every-frame", *BOARD_ARGS, "--out-dir", str(views)]
    assert main([*args, "--views", "30", "--coverage", "0.6"]) == 0
    out = capsys.readouterr().out
    saved = sorted(views.glob("view_*.png"))
    assert len(saved) >= 12
    assert out.count("kept view_") == len(saved)
    assert "next: svt-calibrate solve" in out
    cam_file = tmp_path / "camera.yaml"
    assert main(["solve", *map(str, saved), *BOARD_ARGS, "--out", str(cam_file)]) == 0
    cam = read_camera_info(cam_file)
    # Through MJPG compression the recovery is still within the bounds.
    assert cam.fx_px == pytest.approx(CAMERA.fx_px, rel=0.005)
    assert cam.fy_px == pytest.approx(CAMERA.fy_px, rel=0.005)
    assert abs(cam.cx_px - CAMERA.cx_px) < 2 and abs(cam.cy_px - CAMERA.cy_px) < 2


def test_cli_capture_refuses_a_used_folder_and_a_missing_source(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    used = tmp_path / "used"
    used.mkdir()
    (used / "view_000.png").write_bytes(b"")
    assert main(["capture", "--source", "images:" + str(tmp_path), "--out-dir", str(used)]) == 2
    err = capsys.readouterr().err
    assert "already holds views" in err and err.count("\n") == 1
    new = tmp_path / "new"
    assert main(["capture", "--source", f"file:{tmp_path / 'missing.avi'}", "--out-dir", str(new)]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and err.count("\n") == 1
    assert not new.exists()
