"""svt-calibrate solve: recovers a known camera from rendered board views, and fails cleanly on bad input.

The views are rendered by calibration.synth: rays cast through the known lens (plumb-bob distortion) onto the board
plane, sub-pixel area sampling, optical blur, vignetting, uneven light, shot and read noise, cluttered background.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.cli import main
from calibration.solve import CalibrationError, SolveParams, ViewDetection, calibrate, detect_views, load_images
from calibration.synth import LensRenderer, render_board_views
from companion.adapters.camera_info import load_camera_info, read_camera_info
from companion.core.geometry import CameraModel

# A wide-angle camera like the reference one (70 deg), slightly non-square pixels, off-centre principal point and a
# typical barrel distortion of a small M12 lens.
TRUE_CAMERA = CameraModel(640, 480, 460.0, 455.0, 322.5, 236.0, (-0.30, 0.10, 0.001, -0.0005, 0.0))
SPEC = BoardSpec(7, 5, 0.04, 0.03, "DICT_5X5_100")
BOARD_ARGS = ["--board-squares", "7x5", "--square-m", "0.04", "--marker-m", "0.03", "--dict", "DICT_5X5_100"]

# The rendered views are cached per process: keep this module's tests on one xdist worker (make test: loadgroup).
pytestmark = pytest.mark.xdist_group("calibration_solve")


@functools.cache
def _views(n: int = 20, seed: int = 2) -> tuple[np.ndarray, ...]:
    images, _ = render_board_views(TRUE_CAMERA, SPEC, np.random.default_rng(seed), n, renderer=_renderer())
    return tuple(images)


@functools.cache
def _renderer() -> LensRenderer:
    return LensRenderer(TRUE_CAMERA, supersample=3)


def _write(images: tuple[np.ndarray, ...] | list[np.ndarray], folder: Path) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, img in enumerate(images):
        p = folder / f"view_{i:03d}.png"
        assert cv2.imwrite(str(p), img)
        paths.append(str(p))
    return paths


def _assert_recovered(cam: CameraModel) -> None:
    assert cam.fx_px == pytest.approx(TRUE_CAMERA.fx_px, rel=0.005)
    assert cam.fy_px == pytest.approx(TRUE_CAMERA.fy_px, rel=0.005)
    assert abs(cam.cx_px - TRUE_CAMERA.cx_px) < 2.0
    assert abs(cam.cy_px - TRUE_CAMERA.cy_px) < 2.0


def test_renderer_inverts_the_lens_exactly() -> None:
    # The ray casting must not itself bias the calibration: sub-pixel rays re-project to where they came from.
    assert _renderer().max_inversion_error_px() < 1e-6


def test_recovers_the_known_camera() -> None:
    images = [(f"v{i}", img) for i, img in enumerate(_views())]
    cal = calibrate(detect_views(SPEC, images), (640, 480), SolveParams())
    _assert_recovered(cal.camera)
    assert cal.rms_px < 0.5
    assert not cal.rejected
    assert len(cal.used) >= 18
    # The distortion itself comes back: the corner of the image maps within a pixel of where the true lens puts it.
    corner = np.array([[-320 / 460.0, -240 / 455.0, 1.0]])
    uv_true, _ = TRUE_CAMERA.project_cam(corner)
    uv_est, _ = cal.camera.project_cam(corner)
    assert float(np.linalg.norm(uv_true - uv_est)) < 1.0


def test_cli_solve_writes_ros_camera_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = _write(_views(), tmp_path / "views")
    out = tmp_path / "camera.yaml"
    assert main(["solve", *paths, *BOARD_ARGS, "--out", str(out), "--camera-name", "front"]) == 0
    text = capsys.readouterr().out
    assert "RMS reprojection error" in text
    assert text.count(" px\n") >= 18  # one line per view with its error
    cam = read_camera_info(out)
    _assert_recovered(cam)
    info = load_camera_info(out)
    assert info.camera_name == "front"
    assert out.read_text().startswith("# svt-calibrate solve")


def test_folder_argument_and_three_radial_terms(tmp_path: Path) -> None:
    _write(_views(), tmp_path / "views")
    out = tmp_path / "camera.yaml"
    assert main(["solve", str(tmp_path / "views"), *BOARD_ARGS, "--k-coefficients", "3", "--out", str(out)]) == 0
    _assert_recovered(read_camera_info(out))


def test_a_view_far_above_the_rest_is_rejected_and_said() -> None:
    images = [(f"v{i}", img) for i, img in enumerate(_views())]
    views = detect_views(SPEC, images)
    bad = views[4]
    rng = np.random.default_rng(0)
    # A wrong detection / bent board: corners off by ~3 px.
    views[4] = ViewDetection(
        bad.name, bad.n_markers, bad.ids, bad.corners_px + rng.normal(0, 3.0, bad.corners_px.shape), bad.obj_m
    )
    cal = calibrate(views, (640, 480))
    assert [v.name for v in cal.rejected] == ["v4"]
    assert cal.rejected[0].rms_px > 2.0
    assert cal.rms_px < 0.5
    _assert_recovered(cal.camera)


def test_cli_reports_rejected_views(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    images = list(_views())
    # One view through a different lens state (someone turned the focus ring): it cannot fit the others.
    other = CameraModel(640, 480, 470.0, 465.0, 322.5, 236.0, (-0.15, 0.05, 0.001, -0.0005, 0.0))
    odd, _ = render_board_views(other, SPEC, np.random.default_rng(9), 1, renderer=LensRenderer(other, 2))
    images[7] = odd[0]
    paths = _write(images, tmp_path / "views")
    out = tmp_path / "c.yaml"
    assert main(["solve", *paths, *BOARD_ARGS, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    lines = [line for line in text.splitlines() if "REJECTED" in line]
    assert len(lines) == 1 and "view_007.png" in lines[0]
    _assert_recovered(read_camera_info(out))


def _expect_error(args: list[str], capsys: pytest.CaptureFixture[str], needle: str) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert err.count("\n") == 1, err  # one line
    return err


def test_too_few_views(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = _write(_views()[:6], tmp_path / "views")
    out = tmp_path / "c.yaml"
    _expect_error(["solve", *paths, *BOARD_ARGS, "--out", str(out)], capsys, "only 6 usable views")
    assert not out.exists()


def test_the_same_view_over_and_over_is_not_a_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Found by an audit: 12 copies of one view solved (exit 0, RMS 0.14 px) to fx 712 where the lens has 461, and a
    marker at 1.0 m then measured 1.62 m. A copy (or a camera that did not move) is not another view."""
    one = _write(_views()[:1], tmp_path / "one")[0]
    out = tmp_path / "c.yaml"
    _expect_error(["solve", *([one] * 12), *BOARD_ARGS, "--out", str(out)], capsys, "only 1 usable views")
    assert not out.exists()
    # beside distinct views the copies are left out and said, and the lens is still recovered
    views = detect_views(SPEC, [(f"v{i}", img) for i, img in enumerate(_views())] + [("copy", _views()[0])])
    cal = calibrate(views, (640, 480), SolveParams())
    assert ("copy", "the same view as v0 (the board did not move)") in cal.skipped
    _assert_recovered(cal.camera)


def test_mixed_resolution(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    images = list(_views()[:12])
    images[5] = cv2.resize(images[5], (800, 600))
    paths = _write(images, tmp_path / "views")
    out = tmp_path / "c.yaml"
    err = _expect_error(["solve", *paths, *BOARD_ARGS, "--out", str(out)], capsys, "view_005.png is 800x600")
    assert "640x480" in err
    assert not out.exists()


def test_unreadable_image(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = _write(_views()[:12], tmp_path / "views")
    Path(paths[3]).write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    out = tmp_path / "c.yaml"
    _expect_error(["solve", *paths, *BOARD_ARGS, "--out", str(out)], capsys, "cannot read image")
    assert not out.exists()
    _expect_error(["solve", str(tmp_path / "nope.png"), *BOARD_ARGS, "--out", str(out)], capsys, "does not exist")


def test_wrong_dictionary_finds_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = _write(_views()[:3], tmp_path / "views")
    args = ["solve", *paths, "--board-squares", "7x5", "--dict", "DICT_6X6_250", "--out", str(tmp_path / "c.yaml")]
    _expect_error(args, capsys, "no DICT_6X6_250 marker found")


LEGACY_SPEC = BoardSpec(8, 6, 0.03, 0.022, "DICT_5X5_100", legacy=True)  # an even row count: the pattern matters


def test_legacy_pattern_trap_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    images, _ = render_board_views(TRUE_CAMERA, LEGACY_SPEC, np.random.default_rng(3), 3, renderer=_renderer())
    paths = _write(images, tmp_path / "views")
    out = tmp_path / "c.yaml"
    board = ["--board-squares", "8x6", "--square-m", "0.03", "--marker-m", "0.022", "--dict", "DICT_5X5_100"]
    # Every marker is found, yet not one corner: the user is told to add --legacy.
    _expect_error(["solve", *paths, *board, "--out", str(out)], capsys, "run again with --legacy")
    assert not out.exists()
    # With the right flag the corners are there (and now the only problem is the number of views).
    _expect_error(["solve", *paths, *board, "--legacy", "--out", str(out)], capsys, "only 3 usable views")
    # ... and the other way round: a new-pattern print solved with --legacy.
    new_images, _ = render_board_views(
        TRUE_CAMERA, LEGACY_SPEC.with_legacy(False), np.random.default_rng(4), 2, renderer=_renderer()
    )
    new_paths = _write(new_images, tmp_path / "new")
    _expect_error(["solve", *new_paths, *board, "--legacy", "--out", str(out)], capsys, "run again without --legacy")


def test_load_images_checks_in_order(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no images"):
        load_images([])


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--board-squares", "7by5"], "must look like 7x5"),
        (["--marker-m", "0.05"], "smaller than the square"),
        (["--square-m", "-1"], "must be > 0"),
        (["--dict", "DICT_NOPE"], "unknown ArUco dictionary"),
        (["--model", "pinhole"], "invalid choice"),
    ],
)
def test_bad_arguments_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((48, 64), np.uint8))
    out = tmp_path / "c.yaml"
    try:
        rc = main(["solve", str(img), *args, "--out", str(out)])
    except SystemExit as exc:  # argparse's own errors
        rc = int(exc.code or 0)
    assert rc == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert not out.exists()


def test_out_must_be_yaml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = _write(_views()[:1], tmp_path / "views")
    _expect_error(["solve", *paths, *BOARD_ARGS, "--out", str(tmp_path / "c.txt")], capsys, "must end in .yaml")


def test_solve_never_writes_over_a_view(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    views = tmp_path / "views"
    paths = _write(_views()[:1], views)
    cal = views / "c.yaml"  # named as a view: read, so not to be written over
    cal.write_text("kept\n")
    assert main(["solve", str(cal), *paths, *BOARD_ARGS, "--out", str(cal)]) == 2
    assert capsys.readouterr().err == f"svt-calibrate solve: error: --out {cal}: would overwrite an input\n"
    assert cal.read_text() == "kept\n"


FISHEYE_CAMERA = CameraModel(640, 480, 300.0, 301.0, 318.0, 243.0, (0.02, -0.01, 0.004, -0.001), "fisheye")


def test_fisheye_model_recovers_a_fisheye_lens(tmp_path: Path) -> None:
    renderer = LensRenderer(FISHEYE_CAMERA, supersample=2)
    images, _ = render_board_views(FISHEYE_CAMERA, SPEC, np.random.default_rng(5), 20, renderer=renderer)
    paths = _write(images, tmp_path / "views")
    out = tmp_path / "fisheye.yaml"
    assert main(["solve", *paths, *BOARD_ARGS, "--model", "fisheye", "--out", str(out)]) == 0
    cam = read_camera_info(out)
    assert cam.distortion_model == "fisheye"
    assert "equidistant" in out.read_text()
    assert cam.fx_px == pytest.approx(FISHEYE_CAMERA.fx_px, rel=0.005)
    assert cam.fy_px == pytest.approx(FISHEYE_CAMERA.fy_px, rel=0.005)
    assert abs(cam.cx_px - FISHEYE_CAMERA.cx_px) < 2.0 and abs(cam.cy_px - FISHEYE_CAMERA.cy_px) < 2.0
