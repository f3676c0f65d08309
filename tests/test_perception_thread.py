"""The service's perception thread: a camera that ends or cannot be opened is reported and retried with back-off,
never in a busy loop; frames from a source that comes back flow again."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from companion.adapters.frames import Frame, FrameSourceError, SourceStats, open_source
from companion.core.geometry import default_camera
from companion.core.observer import FullFrameSearch, MarkerObserver
from companion.core.params import MarkerParams
from companion.service import Perception


@dataclass
class EndingSource:
    """Delivers `frames` blank frames, then ends (as a file does at its end, or an unplugged camera)."""

    frames: int = 0
    fail_open: bool = False
    _left: int = 0

    def start(self) -> None:
        if self.fail_open:
            raise FrameSourceError("cannot open v4l2 source /dev/video9")
        self._left = self.frames

    def read(self, timeout_s: float) -> Frame | None:
        if self._left <= 0:
            return None
        self._left -= 1
        return Frame(time.monotonic(), np.zeros((48, 64), np.uint8), self.frames - self._left)

    def stats(self) -> SourceStats:
        return SourceStats(0.0, 0, 0, self._left <= 0, "")

    def close(self) -> None:
        self._left = 0


@dataclass
class Opener:
    make: EndingSource
    opens: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self) -> EndingSource:
        with self.lock:
            self.opens.append(time.monotonic())
        return EndingSource(self.make.frames, self.make.fail_open)


class NoPoseLink:
    def pose_at(self, t_s: float) -> None:
        return None


def run_perception(opener: Opener, seconds: float) -> Perception:
    obs = MarkerObserver(default_camera(), MarkerParams(), use_roi=True, full_frame=FullFrameSearch.BUDGETED)
    p = Perception(opener, obs, NoPoseLink(), lambda t, pose: None)  # type: ignore[arg-type]
    p.start()
    time.sleep(seconds)
    p.stop()
    return p


def test_a_source_that_ends_is_reported_and_reopened_with_back_off() -> None:
    """GIVEN a source that delivers 3 frames and ends WHEN the thread runs for 2.4 s THEN it is reopened after
    0.5 s, then 1 s, ... (3 or 4 opens, not thousands), each end is reported, and every delivered frame reached the
    tick's queue (placed without a pose: the fake telemetry has none)."""
    opener = Opener(EndingSource(frames=3))
    p = run_perception(opener, 2.4)
    assert 3 <= len(opener.opens) <= 4, opener.opens
    gaps = np.diff(opener.opens)
    assert gaps[0] >= 0.45 and gaps[1] >= 0.95, gaps
    assert any("stopped delivering frames" in n for n in p.notices)
    assert len(p.results) == 3 * len(opener.opens) and all(r.frame.pose is None for r in p.results)


def test_a_camera_that_cannot_be_opened_is_retried_with_back_off() -> None:
    """GIVEN a camera that fails to open WHEN the thread runs for 2.4 s THEN it tries 3 or 4 times, says why each
    time, and the service keeps running (nothing raised)."""
    opener = Opener(EndingSource(fail_open=True))
    p = run_perception(opener, 2.4)
    assert 3 <= len(opener.opens) <= 4, opener.opens
    assert p.notices and all("/dev/video9" in n for n in p.notices)
    assert p.stats().ended and not p.results


@dataclass
class _Attitude:
    p_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0


class PoseLink:
    def pose_at(self, t_s: float) -> _Attitude:
        return _Attitude()


class FaultyObserver:
    """Raises on the second frame only, as a detector bug on one odd image would."""

    def __init__(self) -> None:
        self.calls = 0

    def detect(self, image: np.ndarray, roi: object = None) -> None:
        self.calls += 1
        if self.calls == 2:
            raise ValueError("corner refinement got an empty patch")
        return None


def test_a_frame_that_raises_is_reported_and_perception_goes_on() -> None:
    """GIVEN a detector that raises on the second of 5 frames WHEN the thread runs THEN it does not die: every
    frame reaches the tick's queue (the bad one without a detection), the fault is counted and named in a notice."""
    obs = FaultyObserver()
    p = Perception(Opener(EndingSource(frames=5)), obs, PoseLink(), lambda t, pose: None)  # type: ignore[arg-type]
    p.start()
    time.sleep(0.4)  # the 5 frames, before the first reopen at 0.5 s
    alive = p._thread.is_alive()
    p.stop()
    assert alive and obs.calls == 5
    assert p.frame_errors == 1 and len(p.results) == 5
    assert [r.frame.pose is None for r in p.results] == [False, True, False, False, False]
    assert any("could not be processed" in n and "empty patch" in n for n in p.notices)


def test_an_image_that_does_not_decode_is_reported_once_and_the_rest_reach_the_tick(tmp_path: Path) -> None:
    """Found on an images: camera: the first file did not decode, the source raised on it at every read without
    moving on, and the thread retried it every 0.2 s for good: no frame reached the tick and the ground heard
    nothing. Now the file is skipped, the fault is counted and named in one notice (an event), the rest flow."""
    (tmp_path / "a.png").write_bytes(b"not a png")
    for name in "bcd":
        cv2.imwrite(str(tmp_path / f"{name}.png"), np.zeros((48, 64), np.uint8))
    p = Perception(lambda: open_source(f"images:{tmp_path}"), None, NoPoseLink(), lambda t, pose: None)  # type: ignore[arg-type]
    p.start()
    time.sleep(0.3)  # the folder once, before the first reopen at 0.5 s
    p.stop()
    assert len(p.results) == 3 and p.read_errors == 1
    named = [n for n in p.notices if "a.png" in n]
    assert len(named) == 1 and "skipped" in named[0] and "not a decodable image" in named[0]
