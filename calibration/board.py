"""The ChArUco board specification, and print-ready files of the board and of the target's marker.

The specification is printed on the sheet in words and as the exact `svt-calibrate solve` arguments, so the print and
the command line cannot silently disagree. The PDF is drawn as vector shapes at true scale (figure inches = mm / 25.4);
print it at 100 % ("actual size"), then measure a square with a ruler. The PNG is the same drawing rasterized at a
given DPI, with the DPI recorded in the file.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.aruco import aruco_dictionary

__all__ = [
    "PAGE_SIZES_MM",
    "BoardSpec",
    "aruco_dictionary",
    "board_texture",
    "marker_cells",
    "write_board",
    "write_marker",
]

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]

PAGE_SIZES_MM: dict[str, tuple[float, float]] = {
    "A4": (210.0, 297.0),
    "A3": (297.0, 420.0),
    "letter": (215.9, 279.4),
}


def _dictionary_size(name: str) -> int:
    m = re.search(r"_(\d+)$", name)
    return int(m.group(1)) if m else 1024


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares across x down, square and marker edge in metres, dictionary, legacy pattern.

    `legacy` reproduces boards made by OpenCV before 4.6 (and many web generators): with an even number of rows they
    start with a white square top-left. It makes no difference for an odd number of rows.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"a ChArUco board needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not (math.isfinite(self.square_m) and 0.002 <= self.square_m <= 1.0):
            raise ValueError(f"square size must be within 2 mm .. 1 m, got {self.square_m} m")
        if not (math.isfinite(self.marker_m) and 0 < self.marker_m < self.square_m):
            raise ValueError(f"marker size must be > 0 and smaller than the square, got {self.marker_m} m")
        aruco_dictionary(self.dictionary)
        need = self.squares_x * self.squares_y // 2
        if need > _dictionary_size(self.dictionary):
            raise ValueError(
                f"a {self.squares_x}x{self.squares_y} board needs {need} markers, {self.dictionary} has only "
                f"{_dictionary_size(self.dictionary)}"
            )

    @staticmethod
    def parse_squares(text: str) -> tuple[int, int]:
        """'7x5' -> (7, 5): squares across, squares down."""
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
        if not m:
            raise ValueError(f"board squares must look like 7x5 (across x down), got {text!r}")
        return int(m.group(1)), int(m.group(2))

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def board(self) -> cv2.aruco.CharucoBoard:
        b = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, aruco_dictionary(self.dictionary)
        )
        b.setLegacyPattern(self.legacy)
        return b

    def with_legacy(self, legacy: bool) -> BoardSpec:
        return BoardSpec(self.squares_x, self.squares_y, self.square_m, self.marker_m, self.dictionary, legacy)

    def describe(self) -> str:
        return (
            f"ChArUco {self.squares_x}x{self.squares_y} squares, square {self.square_m * 1000:.1f} mm, "
            f"marker {self.marker_m * 1000:.1f} mm, {self.dictionary}, legacy pattern {'yes' if self.legacy else 'no'}"
        )

    def cli_args(self) -> str:
        """The exact `svt-calibrate solve/capture` arguments for this board."""
        return (
            f"--board-squares {self.squares_x}x{self.squares_y} --square-m {self.square_m:g} "
            f"--marker-m {self.marker_m:g} --dict {self.dictionary}" + (" --legacy" if self.legacy else "")
        )


# --- the board and marker as shapes ---------------------------------------------------------------------------------


def marker_cells(dictionary: str, marker_id: int) -> U8:
    """The marker's cells including its one-cell black border: (bits+2)^2, 0 = black, 255 = white."""
    d = aruco_dictionary(dictionary)
    n_markers = int(d.bytesList.shape[0])
    if not 0 <= marker_id < n_markers:
        raise ValueError(f"marker id {marker_id} is not in {dictionary} (ids 0..{n_markers - 1})")
    cells = int(d.markerSize) + 2
    return np.asarray(cv2.aruco.generateImageMarker(d, marker_id, cells, borderBits=1), dtype=np.uint8)


def _board_rects_m(spec: BoardSpec) -> list[tuple[float, float, float, float]]:
    """Black rectangles (x, y, w, h) in board metres (origin top-left, x right, y down): squares and marker cells."""
    board = spec.board()
    s = spec.square_m
    # Which squares are black: sample OpenCV's own rendering just inside each square's corner, where no marker is.
    ppsq = 40
    img = board.generateImage((spec.squares_x * ppsq, spec.squares_y * ppsq), marginSize=0, borderBits=1)
    rects: list[tuple[float, float, float, float]] = []
    for j in range(spec.squares_y):
        for i in range(spec.squares_x):
            if img[j * ppsq + 1, i * ppsq + 1] < 128:
                rects.append((i * s, j * s, s, s))
    for corners, marker_id in zip(board.getObjPoints(), np.asarray(board.getIds()).ravel(), strict=True):
        c = np.asarray(corners, dtype=float).reshape(4, 3)
        x0, y0 = float(c[:, 0].min()), float(c[:, 1].min())
        cells = marker_cells(spec.dictionary, int(marker_id))
        n = cells.shape[0]
        cell = spec.marker_m / n
        for r in range(n):
            for col in range(n):
                if cells[r, col] < 128:
                    rects.append((x0 + col * cell, y0 + r * cell, cell, cell))
    return rects


def board_texture(spec: BoardSpec, px_per_m: float, margin_m: float = 0.0) -> U8:
    """The board as an image at px_per_m, with a white margin: what a printed sheet looks like (renderer's texture).

    Pixel centres follow OpenCV: board point (x, y) metres is at pixel ((x + margin) * px_per_m - 0.5, ...).
    """
    w = round((spec.size_m[0] + 2 * margin_m) * px_per_m)
    h = round((spec.size_m[1] + 2 * margin_m) * px_per_m)
    m = round(margin_m * px_per_m)
    img = np.full((h, w), 255, np.uint8)
    inner = spec.board().generateImage((w - 2 * m, h - 2 * m), marginSize=0, borderBits=1)
    img[m : h - m, m : w - m] = inner
    return img


# --- the printed sheet ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Sheet:
    width_mm: float
    height_mm: float
    rects_mm: list[tuple[float, float, float, float]]  # black rectangles, origin top-left
    text: list[tuple[float, float, str, float]]  # x, y (baseline, mm), text, font size (pt)
    lines_mm: list[tuple[float, float, float, float, str]]  # x0, y0, x1, y1, style ("-" solid, "--" dashed)


def _page(page: str, need_w_mm: float, need_h_mm: float, margin_mm: float) -> tuple[float, float]:
    if page == "fit":
        return need_w_mm + 2 * margin_mm, need_h_mm + 2 * margin_mm
    if page not in PAGE_SIZES_MM:
        raise ValueError(f"unknown page size {page!r} (fit, {', '.join(PAGE_SIZES_MM)})")
    pw, ph = PAGE_SIZES_MM[page]
    if need_w_mm > need_h_mm:
        pw, ph = ph, pw  # landscape for a wide board
    if need_w_mm + 2 * margin_mm > pw or need_h_mm + 2 * margin_mm > ph:
        raise ValueError(
            f"{need_w_mm:.0f}x{need_h_mm:.0f} mm plus {margin_mm:.0f} mm margins does not fit on {page}; "
            "use a larger page, smaller squares or --page fit"
        )
    return pw, ph


def _scale_bar(x: float, y: float, length_mm: float) -> tuple[list[tuple[float, float, float, float, str]], str]:
    ticks = [(x + i * 10.0, y - 1.5, x + i * 10.0, y + 1.5, "-") for i in range(int(length_mm // 10) + 1)]
    return [(x, y, x + length_mm, y, "-"), *ticks], f"{length_mm:.0f} mm: check this with a ruler"


def _board_sheet(spec: BoardSpec, page: str, margin_mm: float) -> _Sheet:
    bw, bh = spec.size_m[0] * 1000, spec.size_m[1] * 1000
    text_h = 26.0
    pw, ph = _page(page, max(bw, 120.0), bh + text_h, margin_mm)
    x0 = (pw - bw) / 2
    y0 = max(margin_mm, (ph - bh - text_h) / 2)
    rects = [(x0 + x * 1000, y0 + y * 1000, w * 1000, h * 1000) for x, y, w, h in _board_rects_m(spec)]
    ty = y0 + bh + 6.0
    lines, bar_label = _scale_bar(x0, ty + 14.0, min(100.0, math.floor(bw / 10) * 10))
    text = [
        (x0, ty, spec.describe(), 8.0),
        (x0, ty + 5.0, f"svt-calibrate solve IMAGES... {spec.cli_args()}", 7.0),
        (
            x0,
            ty + 10.0,
            f"Measure a square: it must be {spec.square_m * 1000:.1f} mm. If not, pass the measured "
            "size as --square-m and scale --marker-m by the same factor.",
            6.5,
        ),
        (x0, ty + 19.0, bar_label, 6.5),
    ]
    return _Sheet(pw, ph, rects, text, lines)


def _marker_sheet(
    dictionary: str, marker_id: int, size_mm: float, quiet_mm: float, page: str, margin_mm: float
) -> _Sheet:
    cells = marker_cells(dictionary, marker_id)
    n = cells.shape[0]
    cell = size_mm / n
    text_h = 22.0
    outer = size_mm + 2 * quiet_mm
    pw, ph = _page(page, max(outer, 110.0), outer + text_h, margin_mm)
    qx = (pw - outer) / 2
    qy = max(margin_mm, (ph - outer - text_h) / 2)
    x0, y0 = qx + quiet_mm, qy + quiet_mm
    rects = [(x0 + c * cell, y0 + r * cell, cell, cell) for r in range(n) for c in range(n) if cells[r, c] < 128]
    # A dashed cut line around the quiet zone: cutting there keeps the white border the detector needs.
    cut = [
        (qx, qy, qx + outer, qy, "--"),
        (qx + outer, qy, qx + outer, qy + outer, "--"),
        (qx + outer, qy + outer, qx, qy + outer, "--"),
        (qx, qy + outer, qx, qy, "--"),
    ]
    ty = qy + outer + 6.0
    bar, bar_label = _scale_bar(qx, ty + 10.0, min(100.0, max(10.0, math.floor(outer / 10) * 10)))
    text = [
        (qx, ty, f"ArUco {dictionary} id {marker_id}, {size_mm:.1f} mm black edge, quiet zone {quiet_mm:.1f} mm", 8.0),
        (
            qx,
            ty + 4.5,
            f"companion marker: dictionary {dictionary}, marker_id {marker_id}, size_m {size_mm / 1000:g}",
            7.0,
        ),
        (qx, ty + 15.0, bar_label, 6.5),
    ]
    return _Sheet(pw, ph, rects, text, cut + bar)


def _save_sheet(sheet: _Sheet, path: Path, dpi: float) -> None:
    """Draw the sheet with matplotlib in millimetres on a figure of the true size; PDF vector, PNG at dpi."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(sheet.width_mm / 25.4, sheet.height_mm / 25.4))
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0, sheet.width_mm)
    ax.set_ylim(sheet.height_mm, 0)
    ax.set_axis_off()
    for x, y, w, h in sheet.rects_mm:
        # A hair of overlap so neighbouring cells print as one black area without seams.
        ax.add_patch(Rectangle((x - 0.01, y - 0.01), w + 0.02, h + 0.02, facecolor="black", edgecolor="none", lw=0))
    for x0, y0, x1, y1, style in sheet.lines_mm:
        ax.plot([x0, x1], [y0, y1], color="0.4" if style == "--" else "black", lw=0.5, linestyle=style)
    for x, y, s, size in sheet.text:
        ax.text(x, y, s, fontsize=size, family="DejaVu Sans", va="baseline", ha="left")
    fmt = path.suffix.lower().lstrip(".")
    fig.savefig(
        path, format=fmt, dpi=dpi, facecolor="white", metadata=None if fmt == "png" else {"Creator": "svt-calibrate"}
    )


def _check_out(path: str | os.PathLike[str], suffixes: tuple[str, ...]) -> Path:
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ValueError(f"output {p} must end in {' or '.join(suffixes)}")
    if not p.parent.is_dir():
        raise ValueError(f"output folder {p.parent} does not exist")
    return p


def write_board(
    spec: BoardSpec, out: str | os.PathLike[str], *, dpi: float = 300.0, page: str = "fit", margin_mm: float = 10.0
) -> Path:
    """Write the board sheet to out (.pdf at true scale, or .png at dpi). Validates everything before writing."""
    p = _check_out(out, (".pdf", ".png"))
    if not (math.isfinite(dpi) and 72 <= dpi <= 2400):
        raise ValueError(f"dpi must be within 72..2400, got {dpi}")
    if p.suffix.lower() == ".png":
        px_per_marker_cell = spec.marker_m / (aruco_dictionary(spec.dictionary).markerSize + 2) * dpi / 0.0254
        if px_per_marker_cell < 3:
            raise ValueError(f"at {dpi:g} dpi a marker cell is {px_per_marker_cell:.1f} px: raise --dpi")
    _save_sheet(_board_sheet(spec, page, margin_mm), p, dpi)
    return p


def write_marker(
    dictionary: str,
    marker_id: int,
    size_mm: float,
    out: str | os.PathLike[str],
    *,
    quiet_mm: float | None = None,
    dpi: float = 300.0,
    page: str = "fit",
    margin_mm: float = 10.0,
) -> Path:
    """The target's marker (black edge size_mm) with a white quiet zone (default: two marker cells) to cut along."""
    p = _check_out(out, (".pdf", ".png"))
    if not (math.isfinite(size_mm) and 5.0 <= size_mm <= 1000.0):
        raise ValueError(f"marker size must be within 5..1000 mm, got {size_mm}")
    if not (math.isfinite(dpi) and 72 <= dpi <= 2400):
        raise ValueError(f"dpi must be within 72..2400, got {dpi}")
    n = marker_cells(dictionary, marker_id).shape[0]
    q = 2 * size_mm / n if quiet_mm is None else quiet_mm
    if not (math.isfinite(q) and size_mm / n <= q <= 500.0):
        raise ValueError(f"quiet zone must be {size_mm / n:.1f} (one marker cell) to 500 mm, got {q:g} mm")
    _save_sheet(_marker_sheet(dictionary, marker_id, size_mm, q, page, margin_mm), p, dpi)
    return p
