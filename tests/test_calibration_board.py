"""svt-calibrate board / marker: true scale, detectable prints, the specification on the sheet, clean errors."""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from calibration.board import BoardSpec, _board_sheet, write_board
from calibration.cli import main

MM_PER_PT = 25.4 / 72.0


def _imread(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return np.asarray(img, dtype=np.uint8)


def _pdf_fills_mm(path: Path) -> tuple[tuple[float, float], list[tuple[float, float, float, float]]]:
    """Page size and the filled axis-aligned rectangles (x, y, w, h) of a matplotlib PDF, in mm."""
    data = path.read_bytes()
    box = re.search(rb"/MediaBox \[ *0 0 ([\d.]+) ([\d.]+) *\]", data)
    assert box is not None
    page = (float(box.group(1)) * MM_PER_PT, float(box.group(2)) * MM_PER_PT)
    rects = []
    for m in re.finditer(rb"stream\r?\n(.*?)\r?\nendstream", data, re.S):
        try:
            text = zlib.decompress(m.group(1)).decode("latin-1")
        except zlib.error:
            continue
        num = r"(-?[\d.]+)"
        quad = rf"{num} {num} m\s+{num} {num} l\s+{num} {num} l\s+{num} {num} l\s+h\s+f"
        for q in re.finditer(quad, text):
            v = [float(x) for x in q.groups()]
            xs, ys = v[0::2], v[1::2]
            rects.append(
                (
                    min(xs) * MM_PER_PT,
                    min(ys) * MM_PER_PT,
                    (max(xs) - min(xs)) * MM_PER_PT,
                    (max(ys) - min(ys)) * MM_PER_PT,
                )
            )
    return page, rects


def test_pdf_is_at_true_scale(tmp_path: Path) -> None:
    out = tmp_path / "board.pdf"
    assert main(["board", "--board-squares", "7x5", "--square-m", "0.04", "--marker-m", "0.03", "--out", str(out)]) == 0
    page, rects = _pdf_fills_mm(out)
    # The page fits the 280 x 200 mm board plus margins and the text.
    assert page[0] == pytest.approx(280 + 20, abs=0.01)
    squares = [r for r in rects if 39 < r[2] < 41 and 39 < r[3] < 41]
    assert len(squares) == 18  # the black chessboard squares of a 7x5 board
    for _x, _y, w, h in squares:
        # 40 mm plus the 0.01 mm overlap on each side that keeps neighbouring cells seamless
        assert w == pytest.approx(40.02, abs=0.005) and h == pytest.approx(40.02, abs=0.005)
    xs = sorted({round(r[0], 3) for r in squares})
    assert np.diff(xs) == pytest.approx(40.0, abs=0.005)  # square pitch


def test_png_at_dpi_is_detectable_at_the_right_scale(tmp_path: Path) -> None:
    spec = BoardSpec(7, 5, 0.04, 0.03, "DICT_5X5_100")
    out = write_board(spec, tmp_path / "board.png", dpi=200)
    with Image.open(out) as im:
        assert im.info["dpi"] == pytest.approx((200, 200), abs=0.01)
    img = _imread(out)
    cc, ci, _, _ = cv2.aruco.CharucoDetector(spec.board()).detectBoard(img)
    assert ci is not None and len(ci) == spec.n_corners
    pts = cc.reshape(-1, 2)[np.argsort(ci.ravel())]
    pitch_px = np.diff(pts[:6, 0]).mean()
    assert pitch_px == pytest.approx(0.04 / 0.0254 * 200, rel=0.002)


def test_legacy_flag_is_what_gets_printed(tmp_path: Path) -> None:
    legacy = BoardSpec(8, 6, 0.025, 0.018, "DICT_5X5_100", legacy=True)
    out = write_board(legacy, tmp_path / "legacy.png", dpi=150)
    img = _imread(out)
    for spec, want in ((legacy, legacy.n_corners), (legacy.with_legacy(False), 0)):
        _, ci, _, mi = cv2.aruco.CharucoDetector(spec.board()).detectBoard(img)
        assert (0 if ci is None else len(ci)) == want
        assert mi is not None and len(mi) == 24  # the markers are found either way: the trap


def test_specification_is_printed_on_the_sheet() -> None:
    spec = BoardSpec(8, 6, 0.03, 0.022, "DICT_6X6_250", legacy=True)
    text = " | ".join(t[2] for t in _board_sheet(spec, "fit", 10.0).text)
    assert "ChArUco 8x6 squares, square 30.0 mm, marker 22.0 mm, DICT_6X6_250, legacy pattern yes" in text
    assert "--board-squares 8x6 --square-m 0.03 --marker-m 0.022 --dict DICT_6X6_250 --legacy" in text
    assert "30.0 mm" in text and "ruler" in text


def test_board_writes_pdf_and_png_for_a_stem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["board", "--out", str(tmp_path / "b"), "--dpi", "150", "--page", "A3"]) == 0
    assert (tmp_path / "b.pdf").is_file() and (tmp_path / "b.png").is_file()
    out = capsys.readouterr().out
    assert "--board-squares 7x5 --square-m 0.04 --marker-m 0.03 --dict DICT_5X5_100" in out
    page, _ = _pdf_fills_mm(tmp_path / "b.pdf")
    assert page == pytest.approx((420.0, 297.0), abs=0.01)  # A3 landscape for a wide board


def test_marker_png_has_size_and_quiet_zone(tmp_path: Path) -> None:
    out = tmp_path / "marker.png"
    assert (
        main(["marker", "--dict", "DICT_4X4_50", "--id", "7", "--size-mm", "100", "--dpi", "200", "--out", str(out)])
        == 0
    )
    img = _imread(out)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [7]
    c = corners[0].reshape(4, 2)
    side_px = np.mean(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1))
    assert side_px == pytest.approx(100 / 25.4 * 200, rel=0.01)
    # Quiet zone: two cells (2 x 100 / 6 mm) of white paper all round the black edge.
    q = round(2 * 100 / 6 / 25.4 * 200) - 3
    x0, y0 = np.floor(c.min(axis=0)).astype(int)
    x1, y1 = np.ceil(c.max(axis=0)).astype(int)
    ring = img[y0 - q : y1 + q + 1, x0 - q : x1 + q + 1].copy()
    ring[q - 2 : -(q - 2), q - 2 : -(q - 2)] = 255  # blank the marker (and the anti-aliased pixels of its edge)
    assert ring.min() > 200


def test_marker_pdf_true_scale(tmp_path: Path) -> None:
    out = tmp_path / "marker.pdf"
    assert main(["marker", "--size-mm", "160", "--out", str(out)]) == 0
    page, rects = _pdf_fills_mm(out)
    rects = [r for r in rects if r[2] < page[0] - 1]  # not the white page itself
    xs = [r[0] for r in rects] + [r[0] + r[2] for r in rects]
    assert max(xs) - min(xs) == pytest.approx(160.0 + 0.02, abs=0.01)  # the black edge, DICT_4X4_50 id 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["marker", "--id", "50"], "not in DICT_4X4_50"),
        (["marker", "--dict", "DICT_7X7"], "unknown ArUco dictionary"),
        (["board", "--board-squares", "12x9", "--square-m", "0.03", "--marker-m", "0.02", "--page", "A4"], "not fit"),
        (["board", "--board-squares", "20x20", "--dict", "DICT_4X4_50"], "has only 50"),
        (["board", "--out", "nodir/board.pdf"], "does not exist"),
        (["board", "--out", "board.svg.pdf", "--dpi", "30"], "dpi must be within"),
    ],
)
def test_bad_input_one_line_exit_2_nothing_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    monkeypatch.chdir(tmp_path)
    if "--out" not in args:
        args = [*args, "--out", "out"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


def test_a_marker_that_cannot_be_made_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """GIVEN a good marker.pdf from before WHEN a new marker cannot be made (a 1 km quiet zone: the PNG would be
    gigapixels) THEN exit 2 with one line, the earlier file as it was, and no new or partial file beside it."""
    old = tmp_path / "marker.pdf"
    old.write_bytes(b"the marker printed last week")
    assert main(["marker", "--quiet-mm", "1e6", "--out", str(tmp_path / "marker")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "quiet zone must be" in err[0]
    assert old.read_bytes() == b"the marker printed last week" and sorted(tmp_path.iterdir()) == [old]
    assert main(["marker", "--out", str(tmp_path / "marker")]) == 0  # both written, none left partial
    assert sorted(p.name for p in tmp_path.iterdir()) == ["marker.pdf", "marker.png"]
