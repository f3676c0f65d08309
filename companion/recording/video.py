"""A video of what the tracker saw and decided, from a recording: each recorded camera frame with the detected
marker, the ROI searched and the predicted target, and beside it a small top-down map (north up) of the pursuer, its
setpoint, the target (estimate and, in simulation, the truth), the reach box, the recovery pose and the geofence,
with the time, mode and setpoint. OpenCV only (cv2.VideoWriter, MPEG-4 Part 2), so it runs wherever the service does.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.types import TickRecord

from .reader import Recording, RecordingError, iter_messages, read_recording
from .recorder import TOPIC_ANNOTATIONS, TOPIC_IMAGE

__all__ = ["VideoResult", "render_video"]

U8 = NDArray[np.uint8]
MAP_PX = 240  # side of the map beside the camera frame
_GREEN, _YELLOW, _MAGENTA, _WHITE = (40, 230, 40), (0, 220, 255), (255, 60, 255), (255, 255, 255)
_ORANGE, _RED, _BLUE, _GREY = (0, 150, 255), (40, 40, 230), (255, 160, 40), (150, 150, 150)
_MODE_BGR = {"idle": _GREY, "visual": _GREEN, "recovery": _ORANGE, "search": (0, 90, 255), "lost": _RED}


@dataclass(frozen=True)
class VideoResult:
    path: Path | None
    frames: int
    fps: float
    size_bytes: int
    still: Path | None


def _ns(ts: Any) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


class _Map:
    """North-east to inset pixels, fitted to the geofence (or to the flown positions without one)."""

    def __init__(self, rec: Recording) -> None:
        if rec.fence_ned_m is not None:
            lo, hi = np.array(rec.fence_ned_m[0][:2]), np.array(rec.fence_ned_m[1][:2])
        else:
            pts = np.array([tk.p_pursuer_ned_m[:2] for tk in rec.ticks if np.all(np.isfinite(tk.p_pursuer_ned_m))])
            lo, hi = (pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0) if len(pts) else (np.full(2, -3.0), np.full(2, 3.0))
        self.lo, self.hi = lo - 0.3, hi + 0.3
        span = float(max(self.hi - self.lo))
        self.scale = (MAP_PX - 8) / span
        self.fence = rec.fence_ned_m

    def px(self, p_ned: Any) -> tuple[int, int] | None:
        n, e = float(p_ned[0]), float(p_ned[1])
        if not (math.isfinite(n) and math.isfinite(e)):
            return None
        return (round(4 + (e - self.lo[1]) * self.scale), round(MAP_PX - 4 - (n - self.lo[0]) * self.scale))

    def draw(self, tk: TickRecord | None, trail: list[tuple[int, int]]) -> U8:
        img = np.full((MAP_PX, MAP_PX, 3), 30, np.uint8)
        if self.fence is not None:
            a, b = self.px(self.fence[0]), self.px(self.fence[1])
            if a and b:
                cv2.rectangle(img, (a[0], b[1]), (b[0], a[1]), _RED, 1)
        if len(trail) > 1:
            cv2.polylines(img, [np.array(trail, np.int32)], False, (90, 90, 90), 1)
        if tk is not None:
            if tk.reach_lo_ned_m is not None and tk.reach_hi_ned_m is not None:
                a, b = self.px(tk.reach_lo_ned_m), self.px(tk.reach_hi_ned_m)
                if a and b:
                    cv2.rectangle(img, (a[0], b[1]), (b[0], a[1]), _ORANGE, 1)
            if tk.recovery_pose_ned_m is not None and (q := self.px(tk.recovery_pose_ned_m)):
                cv2.drawMarker(img, q, _YELLOW, cv2.MARKER_TILTED_CROSS, 10, 2)
            if q := self.px(tk.p_target_true_ned_m):
                cv2.circle(img, q, 4, _WHITE, -1)
            if q := self.px(tk.p_target_est_ned_m):
                cv2.circle(img, q, 5, _MAGENTA, 1)
            if q := self.px(tk.p_pursuer_ned_m):
                col = _MODE_BGR.get(tk.mode.value, _BLUE)
                cv2.circle(img, q, 5, col, -1)
                v = tk.v_cmd_ned_m_s
                if np.all(np.isfinite(v)):
                    tip = (int(q[0] + v[1] * self.scale), int(q[1] - v[0] * self.scale))
                    cv2.arrowedLine(img, q, tip, _BLUE, 1, tipLength=0.3)
        cv2.putText(img, "N", (MAP_PX - 16, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _WHITE, 1, cv2.LINE_AA)
        return img


def _annotate(img: U8, ann: Any) -> None:
    for pa in ann.points:
        pts = np.array([[p.x, p.y] for p in pa.points], np.float64)
        if len(pts) < 2:
            continue
        c = pa.outline_color
        bgr = (int(255 * c.b), int(255 * c.g), int(255 * c.r))
        cv2.polylines(img, [np.round(pts).astype(np.int32)], True, bgr, max(1, int(pa.thickness)), cv2.LINE_AA)
    for ci in ann.circles:
        c = ci.outline_color
        centre = (round(ci.position.x), round(ci.position.y))
        cv2.circle(img, centre, int(ci.diameter / 2), (int(255 * c.b), int(255 * c.g), int(255 * c.r)), 2, cv2.LINE_AA)


def _frames(rec: Recording) -> Iterator[tuple[int, U8, Any]]:
    """(capture time ns, BGR image, its annotations or None) of each recorded frame, in order."""
    images: dict[int, U8] = {}
    anns: dict[int, Any] = {}
    for m in iter_messages(rec.path, [TOPIC_IMAGE, TOPIC_ANNOTATIONS]):
        if m.decoded is None:
            continue
        t = _ns(m.decoded.timestamp)
        if m.topic == TOPIC_IMAGE:
            img = cv2.imdecode(np.frombuffer(m.decoded.data, np.uint8), cv2.IMREAD_COLOR)
            if img is not None:
                images[t] = np.asarray(img, np.uint8)
        else:
            anns[t] = m.decoded
        for k in sorted(k for k in images if k in anns):
            yield k, images.pop(k), anns.pop(k)
        while len(images) > 8:  # an image whose annotations never came: show it bare
            k = min(images)
            yield k, images.pop(k), None
        while len(anns) > 8:
            anns.pop(min(anns))
    for k in sorted(images):
        yield k, images[k], anns.get(k)


def render_video(
    path: str | Path, out: str | Path | None, *, still: str | Path | None = None, still_at_s: float | None = None
) -> VideoResult:
    """Render `path` (an MCAP recording) to `out` (MP4) and/or one frame to `still` (PNG) at `still_at_s` seconds
    after the first tick (default: the middle). Raises RecordingError for a recording without images."""
    rec = read_recording(path)
    if not rec.counts.get(TOPIC_IMAGE):
        raise RecordingError(
            f"recording {rec.path} has no camera images (record with a rendered or real camera and an image rate > 0)"
        )
    if not rec.ticks:
        raise RecordingError(f"recording {rec.path} has no tick records")
    tick_ns = [rec.tick_time_ns(i) for i in range(len(rec.ticks))]
    t0_ns = tick_ns[0]
    n_img = rec.counts[TOPIC_IMAGE]
    dur_s = (tick_ns[-1] - t0_ns) / 1e9
    fps = max(1.0, min(60.0, round(n_img / dur_s, 2))) if dur_s > 0 else 10.0
    want_still_ns = t0_ns + int(1e9 * (dur_s / 2 if still_at_s is None else still_at_s))
    the_map = _Map(rec)
    writer: cv2.VideoWriter | None = None
    trail: list[tuple[int, int]] = []
    n = 0
    best_still: tuple[int, U8] | None = None
    try:
        for t_ns, img, ann in _frames(rec):
            i = bisect.bisect_right(tick_ns, t_ns) - 1
            tk = rec.ticks[i] if i >= 0 else None
            if tk is not None and (q := the_map.px(tk.p_pursuer_ned_m)):
                trail.append(q)
                del trail[:-300]
            if ann is not None:
                _annotate(img, ann)
            frame = _compose(img, tk, the_map.draw(tk, trail), (t_ns - t0_ns) / 1e9)
            if out is not None:
                if writer is None:
                    h, w = frame.shape[:2]
                    writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
                    if not writer.isOpened():
                        raise RecordingError(f"cannot write video {out} (OpenCV's VideoWriter did not open it)")
                writer.write(frame)
            if still is not None and (
                best_still is None or abs(t_ns - want_still_ns) < abs(best_still[0] - want_still_ns)
            ):
                best_still = (t_ns, frame)
            n += 1
    finally:
        if writer is not None:
            writer.release()
    if still is not None and best_still is not None:
        cv2.imwrite(str(still), best_still[1])
    size = Path(out).stat().st_size if out is not None and Path(out).exists() else 0
    return VideoResult(Path(out) if out is not None else None, n, fps, size, Path(still) if still is not None else None)


def _compose(img: U8, tk: TickRecord | None, map_img: U8, t_s: float) -> U8:
    """The camera frame with a side panel: the map on top, the time, mode, setpoint and the legend below it."""
    h, w = img.shape[:2]
    m = map_img.shape[1]
    panel = np.full((max(h, m + 150), m, 3), 20, np.uint8)
    panel[:m] = map_img
    mode = tk.mode.value if tk is not None else ""
    lines: list[tuple[str, tuple[int, int, int]]] = [(f"t {t_s:.2f} s", _WHITE)]
    if tk is not None:
        v = tk.v_cmd_ned_m_s
        lines += [
            (mode.upper(), _MODE_BGR.get(mode, _WHITE)),
            (f"v_sp N {v[0]:+.2f} E {v[1]:+.2f}", _BLUE),
            (f"     D {v[2]:+.2f} m/s", _BLUE),
        ]
    lines += [("marker", _GREEN), ("ROI", _YELLOW), ("predicted target", _MAGENTA)]
    y = m + 20
    for text, col in lines:
        cv2.putText(panel, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1, cv2.LINE_AA)
        y += 20
    out = np.zeros((max(h, panel.shape[0]), w + m, 3), np.uint8)
    out[:h, :w] = img
    out[: panel.shape[0], w:] = panel
    return out
