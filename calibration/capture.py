"""Guided capture of calibration views from a camera, for a terminal over SSH (no screen needed).

A frame is kept when the board is detected with enough corners, is sharp, and is a new view: its place in the image,
its apparent size (distance) or its tilt differs enough from every view kept so far (the test ROS's camera_calibration
uses: an L1 distance over position, size and skew). Capture is done when enough views are kept, the corners found
cover enough of the image area (a grid of cells) and the views include tilted and near and far ones. Progress is
printed as plain lines, one per kept view, with a hint where views are still missing.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.board import BoardSpec
from calibration.solve import ViewDetection, detect_view, make_detector
from companion.adapters.frames import FrameSource

__all__ = [
    "CaptureParams",
    "CaptureSession",
    "CaptureSummary",
    "Offer",
    "Progress",
    "Verdict",
    "ViewFeatures",
    "edge_sharpness",
    "run_capture",
]

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CaptureParams:
    target_views: int = 20  # stop when this many are kept and coverage is good
    max_views: int = 60
    coverage_goal: float = 0.8  # fraction of grid cells with a detected corner
    grid: tuple[int, int] = (8, 6)  # coverage cells across x down
    min_corners: int = 8
    min_sharpness: float = 0.2  # edge sharpness (see edge_sharpness): ~0.27 sharp, ~0.19 with 5 px of motion blur
    novelty: float = 0.2  # L1 distance in (x, y, size, skew) a view must be from every kept one
    skew_goal: float = 0.3  # the most tilted view must reach this skew (~25 deg of tilt)
    size_span_goal: float = 0.15  # largest minus smallest board size (fraction of the image): near and far

    def __post_init__(self) -> None:
        if not 1 <= self.target_views <= self.max_views:
            raise ValueError(f"target views must be within 1..max views, got {self.target_views}/{self.max_views}")
        if not 0 < self.coverage_goal <= 1:
            raise ValueError(f"coverage goal must be within (0, 1], got {self.coverage_goal}")
        if self.grid[0] < 2 or self.grid[1] < 2:
            raise ValueError(f"coverage grid must be at least 2x2, got {self.grid}")
        if not (math.isfinite(self.min_sharpness) and self.min_sharpness >= 0):
            raise ValueError(f"minimum sharpness must be >= 0, got {self.min_sharpness}")


class Verdict(enum.Enum):
    KEPT = "kept"
    NO_BOARD = "no board"
    FEW_CORNERS = "too few corners"
    BLURRED = "blurred"
    NOT_NEW = "not a new view"
    WRONG_SIZE = "wrong image size"


@dataclass(frozen=True)
class ViewFeatures:
    """Where the board is: centre x, y and size as fractions of the image, skew 0 (face-on) .. 1 (~60 deg)."""

    x: float
    y: float
    size: float
    skew: float

    def distance(self, other: ViewFeatures) -> float:
        return abs(self.x - other.x) + abs(self.y - other.y) + abs(self.size - other.size) + abs(self.skew - other.skew)


@dataclass(frozen=True)
class Offer:
    verdict: Verdict
    n_corners: int = 0
    sharpness: float = math.nan
    features: ViewFeatures | None = None


@dataclass(frozen=True)
class Progress:
    views: int
    coverage: float
    max_skew: float
    size_span: float
    done: bool
    hint: str


def edge_sharpness(image: U8, corners_px: F64) -> float:
    """Edge steepness over the board, independent of contrast and size: ~1 / (2.5 x edge blur in px).

    The 97th percentile of the gradient in x and in y (after a light smoothing that keeps sensor noise out) divided by
    the board's contrast; the worse of the two directions, so motion blur along either axis counts.
    """
    h, w = image.shape
    x0, y0 = np.floor(corners_px.min(axis=0)).astype(int)
    x1, y1 = np.ceil(corners_px.max(axis=0)).astype(int)
    roi = image[max(0, y0) : min(h, y1 + 1), max(0, x0) : min(w, x1 + 1)]
    if roi.shape[0] < 8 or roi.shape[1] < 8:
        return 0.0
    g = cv2.GaussianBlur(roi.astype(np.float32), (0, 0), 1.0)
    gx = np.abs(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)) / 8.0
    gy = np.abs(cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    contrast = float(np.percentile(g, 95) - np.percentile(g, 5))
    if contrast < 10:
        return 0.0
    return float(min(np.percentile(gx, 97), np.percentile(gy, 97)) / contrast)


def _angle(a: F64, b: F64, c: F64) -> float:
    """The angle at b of the corner a-b-c."""
    u, v = a - b, c - b
    cos = float(u @ v) / max(float(np.linalg.norm(u) * np.linalg.norm(v)), 1e-12)
    return math.acos(max(-1.0, min(1.0, cos)))


def view_features(det: ViewDetection, spec: BoardSpec, width_px: int, height_px: int) -> ViewFeatures | None:
    """The whole board's outline through the homography of the corners seen, turned into (x, y, size, skew)."""
    if det.n_corners < 4:
        return None
    Hm, _ = cv2.findHomography(det.obj_m[:, :2], det.corners_px, 0)
    if Hm is None:
        return None
    bw, bh = spec.size_m
    quad = cv2.perspectiveTransform(np.array([[[0, 0], [bw, 0], [bw, bh], [0, bh]]], dtype=float), Hm)[0]
    centre = det.corners_px.mean(axis=0)
    area = abs(float(cv2.contourArea(quad.astype(np.float32))))
    size = math.sqrt(area / (width_px * height_px))
    angles = [_angle(quad[i - 1], quad[i], quad[(i + 1) % 4]) for i in range(4)]
    skew = min(1.0, 2.0 * max(abs(math.pi / 2 - a) for a in angles))
    return ViewFeatures(float(centre[0] / width_px), float(centre[1] / height_px), size, skew)


# The image in 3 x 3 regions, as a hint names them.
_REGIONS = (
    ("top left", "top edge", "top right"),
    ("left edge", "centre", "right edge"),
    ("bottom left", "bottom edge", "bottom right"),
)


class CaptureSession:
    """Judges frames one at a time; keeps the good ones (the caller saves them)."""

    def __init__(self, spec: BoardSpec, params: CaptureParams | None = None) -> None:
        self.spec = spec
        self.params = params or CaptureParams()
        self._detector = make_detector(spec)
        self._board = spec.board()
        self.kept: list[ViewFeatures] = []
        self.size: tuple[int, int] | None = None
        gx, gy = self.params.grid
        self._cells = np.zeros((gy, gx), dtype=bool)
        self.counts: dict[Verdict, int] = dict.fromkeys(Verdict, 0)

    def offer(self, image: U8) -> Offer:
        h, w = image.shape[:2]
        if self.size is None:
            self.size = (w, h)
        elif self.size != (w, h):
            return self._count(Offer(Verdict.WRONG_SIZE))
        det = detect_view(self._detector, self._board, image)
        if det.n_corners == 0:
            return self._count(Offer(Verdict.NO_BOARD))
        if det.n_corners < self.params.min_corners:
            return self._count(Offer(Verdict.FEW_CORNERS, det.n_corners))
        sharp = edge_sharpness(image, det.corners_px)
        if sharp < self.params.min_sharpness:
            return self._count(Offer(Verdict.BLURRED, det.n_corners, sharp))
        feat = view_features(det, self.spec, w, h)
        if feat is None:
            return self._count(Offer(Verdict.FEW_CORNERS, det.n_corners, sharp))
        if self.kept and min(feat.distance(k) for k in self.kept) < self.params.novelty:
            return self._count(Offer(Verdict.NOT_NEW, det.n_corners, sharp, feat))
        self.kept.append(feat)
        gx, gy = self.params.grid
        cx = np.clip((det.corners_px[:, 0] / w * gx).astype(int), 0, gx - 1)
        cy = np.clip((det.corners_px[:, 1] / h * gy).astype(int), 0, gy - 1)
        self._cells[cy, cx] = True
        return self._count(Offer(Verdict.KEPT, det.n_corners, sharp, feat))

    def _count(self, offer: Offer) -> Offer:
        self.counts[offer.verdict] += 1
        return offer

    @property
    def coverage(self) -> float:
        return float(self._cells.mean())

    def progress(self) -> Progress:
        p = self.params
        n = len(self.kept)
        skew = max((k.skew for k in self.kept), default=0.0)
        sizes = [k.size for k in self.kept]
        span = (max(sizes) - min(sizes)) if sizes else 0.0
        done = n >= p.max_views or (
            n >= p.target_views
            and self.coverage >= p.coverage_goal
            and skew >= p.skew_goal
            and span >= p.size_span_goal
        )
        return Progress(n, self.coverage, skew, span, done, "" if done else self._hint(skew, span, sizes))

    def _hint(self, skew: float, span: float, sizes: list[float]) -> str:
        p = self.params
        if not self.kept:
            return "hold the whole board in view, still, face-on"
        if self.coverage < p.coverage_goal:
            gy, gx = self._cells.shape
            ys, xs = np.nonzero(~self._cells)
            # Name the region holding most of the missing cells (3 x 3 regions of the image).
            rx = np.clip((xs + 0.5) / gx * 3, 0, 2.999).astype(int)
            ry = np.clip((ys + 0.5) / gy * 3, 0, 2.999).astype(int)
            counts = np.zeros((3, 3), int)
            np.add.at(counts, (ry, rx), 1)
            iy, ix = np.unravel_index(int(np.argmax(counts)), counts.shape)
            return f"move the board towards the {_REGIONS[int(iy)][int(ix)]} of the image"
        if skew < p.skew_goal:
            return "tilt the board more (30-45 degrees) left, right, up and down"
        if span < p.size_span_goal:
            return "bring the board closer" if max(sizes) < 0.5 else "move the board farther away"
        return f"keep going: {len(self.kept)}/{p.target_views} views"

    def coverage_map(self) -> str:
        """The coverage grid as text: '#' a cell with corners, '.' one without."""
        return "\n".join("".join("#" if c else "." for c in row) for row in self._cells)


@dataclass(frozen=True)
class CaptureSummary:
    saved: tuple[Path, ...]
    progress: Progress
    frames: int
    counts: dict[Verdict, int]
    stopped_by: str  # "done", "end of source", "time limit", "interrupted"
    coverage_map: str


def run_capture(
    source: FrameSource,
    session: CaptureSession,
    out_dir: Path,
    *,
    max_time_s: float = math.inf,
    no_frame_timeout_s: float = 5.0,
    say: Callable[[str], None] = print,
    status_every_s: float = 3.0,
) -> CaptureSummary:
    """Read frames until the session is done, the source ends or max_time_s passes; save kept views as PNG.

    The source must be started. Ctrl-C stops the capture and keeps what was saved.
    """
    saved: list[Path] = []
    frames = 0
    t0 = time.monotonic()
    t_last_frame = t0
    t_status = t0
    stopped_by = "end of source"
    try:
        while True:
            now = time.monotonic()
            if now - t0 > max_time_s:
                stopped_by = "time limit"
                break
            frame = source.read(0.5)
            if frame is None:
                if source.stats().ended:
                    break
                if time.monotonic() - t_last_frame > no_frame_timeout_s:
                    raise TimeoutError(f"the camera delivered no frame for {no_frame_timeout_s:.0f} s")
                continue
            frames += 1
            t_last_frame = time.monotonic()
            offer = session.offer(frame.image)
            if offer.verdict is Verdict.WRONG_SIZE:
                raise ValueError(f"the camera changed resolution to {frame.image.shape[1]}x{frame.image.shape[0]}")
            if offer.verdict is Verdict.KEPT:
                path = out_dir / f"view_{len(saved):03d}.png"
                if not cv2.imwrite(str(path), frame.image):
                    raise OSError(f"cannot write {path}")
                saved.append(path)
                prog = session.progress()
                f = offer.features
                assert f is not None
                say(
                    f"kept {path.name}: {offer.n_corners} corners, sharpness {offer.sharpness:.2f}, "
                    f"size {f.size:.2f}, skew {f.skew:.2f} | {prog.views}/{session.params.target_views} views, "
                    f"coverage {prog.coverage:.0%}" + (f" | {prog.hint}" if prog.hint else "")
                )
                if prog.done:
                    stopped_by = "done"
                    break
            elif t_last_frame - t_status >= status_every_s:
                t_status = t_last_frame
                c = session.counts
                say(
                    f"  {frames} frames: {c[Verdict.NO_BOARD]} without board, {c[Verdict.BLURRED]} blurred, "
                    f"{c[Verdict.NOT_NEW]} not new, {c[Verdict.FEW_CORNERS]} with too few corners | "
                    f"{session.progress().hint}"
                )
    except KeyboardInterrupt:
        stopped_by = "interrupted"
    return CaptureSummary(
        tuple(saved), session.progress(), frames, dict(session.counts), stopped_by, session.coverage_map()
    )
