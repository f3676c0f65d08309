"""svt-calibrate check, and the companion's observer reading the written file: distance at a known range.

The chain under test is the field one: rendered board views -> `svt-calibrate solve` -> camera.yaml ->
read_camera_info (as the service reads it) -> MarkerObserver on a rendered marker at a known range.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec
from calibration.check import reference_accuracy_m, undistort
from calibration.cli import main
from calibration.synth import (
    LensRenderer,
    PlanePose,
    SensorModel,
    clutter_background,
    marker_texture,
    render_board_views,
)
from companion.adapters.camera_info import load_camera_info, read_camera_info
from companion.core.geometry import CameraModel, rot_x, rot_y
from companion.core.observer import MarkerObserver
from companion.core.params import MarkerParams

TRUE_CAMERA = CameraModel(640, 480, 460.0, 455.0, 322.5, 236.0, (-0.30, 0.10, 0.001, -0.0005, 0.0))
SPEC = BoardSpec()
BOARD_ARGS = ["--board-squares", "7x5", "--square-m", "0.04", "--marker-m", "0.03", "--dict", "DICT_5X5_100"]
MARKER = MarkerParams("DICT_4X4_50", 0, 0.16)
PX_PER_M = 3000.0

# The rendered views are cached per process: keep this module's tests on one xdist worker (make test: loadgroup).
pytestmark = pytest.mark.xdist_group("calibration_check")


@functools.cache
def _renderer() -> LensRenderer:
    return LensRenderer(TRUE_CAMERA, supersample=3)


@functools.cache
def _calibration_file(folder: str) -> Path:
    images, _ = render_board_views(TRUE_CAMERA, SPEC, np.random.default_rng(21), 20, renderer=_renderer())
    paths = []
    for i, img in enumerate(images):
        p = Path(folder) / f"view_{i:03d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    out = Path(folder) / "camera.yaml"
    assert main(["solve", *paths, *BOARD_ARGS, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def camera_yaml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _calibration_file(str(tmp_path_factory.mktemp("cal")))


def _marker_view(p_cam_m: np.ndarray, R: np.ndarray, seed: int, sensor: SensorModel | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = marker_texture(MARKER.dictionary, MARKER.marker_id, MARKER.size_m, 0.04, PX_PER_M)
    bg = clutter_background(rng, TRUE_CAMERA.width_px, TRUE_CAMERA.height_px)
    origin = (tex.shape[1] / 2, tex.shape[0] / 2)
    return _renderer().render(tex, PX_PER_M, origin, PlanePose(R, p_cam_m), bg, rng, sensor)


@functools.cache
def _check_views(range_m: float, psf_px: float, n: int = 8) -> tuple[tuple[np.ndarray, float], ...]:
    """A check at a measured range: the marker near the image centre, nearly face-on; (image, true range)."""
    out = []
    for seed in range(n):
        rng = np.random.default_rng(100 + seed)
        p = np.array([rng.uniform(-0.05, 0.05) * range_m, rng.uniform(-0.05, 0.05) * range_m, 0.0])
        p[2] = np.sqrt(range_m**2 - p[0] ** 2 - p[1] ** 2)
        R = rot_x(rng.uniform(-0.1, 0.1)) @ rot_y(rng.uniform(-0.1, 0.1))
        out.append((_marker_view(p, R, seed, SensorModel(blur_sigma_px=psf_px)), range_m))
    return tuple(out)


def _range_errors_m(camera: CameraModel, range_m: float, psf_px: float) -> np.ndarray:
    """Observer range minus true range over the check views."""
    obs = MarkerObserver(camera, MARKER)
    errs = []
    for image, true_range in _check_views(range_m, psf_px):
        det = obs.detect(image)
        assert det is not None
        errs.append(float(np.linalg.norm(det.p_cam_m)) - true_range)
    return np.array(errs)


# What a good calibration may cost in range: the range scales with the focal length, and test_calibration holds the
# focal length to well within this (the solver's own 1-sigma here is ~0.14 %).
FOCAL_REL_ERR = 0.0025
IDEAL_LENS_PSF = 0.0  # pixel-area sampling only: the conditions under which the renders give the reference figures


@pytest.mark.parametrize("range_m", [1.0, 2.0])
def test_observer_with_the_written_file_measures_range(camera_yaml: Path, range_m: float) -> None:
    camera = read_camera_info(camera_yaml)
    ref = reference_accuracy_m(range_m)  # ~3 mm at 1 m, ~14 mm at 2 m (shared/reference/vision-and-libs.md)
    # The observer with the TRUE camera measures 1.1 mm at 1 m, 7.3 mm at 2 m (reference: ~3 / ~14 mm).
    err_true = _range_errors_m(TRUE_CAMERA, range_m, IDEAL_LENS_PSF)
    assert np.abs(err_true).mean() < 1.25 * ref  # "~": the reference figures are rounded
    # With the written file the observer is within that accuracy plus what the calibration's focal error costs
    # (measured: 2.0 mm at 1 m, 9.9 mm at 2 m; the file's fx is 0.14 % long).
    err_file = _range_errors_m(camera, range_m, IDEAL_LENS_PSF)
    assert np.abs(err_file).mean() < ref + FOCAL_REL_ERR * range_m
    # The same holds through a softer lens (0.5 px PSF): the file adds only its focal error to the observer's own.
    soft = SensorModel().blur_sigma_px
    delta = _range_errors_m(camera, range_m, soft).mean() - _range_errors_m(TRUE_CAMERA, range_m, soft).mean()
    assert abs(delta) < FOCAL_REL_ERR * range_m
    # Without the distortion the same camera measures far worse off-centre: the file's distortion matters.
    no_dist = CameraModel(640, 480, camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px)
    p_off = np.array([0.3, 0.2, 0.9]) * range_m
    off = MarkerObserver(no_dist, MARKER).detect(_marker_view(p_off, np.eye(3), 7))
    assert off is not None
    assert abs(float(np.linalg.norm(off.p_cam_m)) - float(np.linalg.norm(p_off))) > 3 * ref


def test_undistorted_image_has_straight_lines(camera_yaml: Path) -> None:
    info = load_camera_info(camera_yaml)
    images, _ = render_board_views(TRUE_CAMERA, SPEC, np.random.default_rng(33), 9, renderer=_renderer())
    det = cv2.aruco.CharucoDetector(SPEC.board())
    raw_dev: list[float] = []
    und_dev: list[float] = []
    for img in images:
        for image, devs in ((img, raw_dev), (undistort(img, info.camera, info.projection), und_dev)):
            cc, ci, _, _ = det.detectBoard(image)
            if ci is None or len(ci) < SPEC.n_corners:
                continue
            pts = cc.reshape(-1, 2)[np.argsort(ci.ravel())].reshape(SPEC.squares_y - 1, SPEC.squares_x - 1, 2)
            devs.append(max(_line_residual(row) for row in pts))
    assert len(und_dev) >= 4 and len(raw_dev) >= 4
    assert max(und_dev) < 0.3  # px: the board's rows are straight lines once undistorted
    assert max(raw_dev) > 1.0  # ... and visibly bent before


def _line_residual(points: np.ndarray) -> float:
    c = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(c)
    return float(np.max(np.abs(c @ vt[1])))


def test_cli_check_reports_distance_and_writes_undistorted(
    camera_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = []
    for seed in range(3):
        p = tmp_path / f"marker_{seed}.png"
        cv2.imwrite(str(p), _marker_view(np.array([0.02 * seed, -0.01, 1.0]), rot_y(0.1 * seed), seed))
        paths.append(str(p))
    und = tmp_path / "undistorted.png"
    rc = main(["check", *paths, "--calibration", str(camera_yaml), "--expect-m", "1.0", "--undistorted", str(und)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "distance to the marker: 1.00" in out
    assert out.count("marker_") == 3
    assert "error +" in out or "error -" in out
    img = cv2.imread(str(und))
    assert img is not None and img.shape == (480, 640, 3)


def test_cli_check_flags_a_wrong_range(camera_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "m.png"
    cv2.imwrite(str(p), _marker_view(np.array([0.0, 0.0, 1.0]), np.eye(3), 1))
    # Measured with a tape as 1.05 m, but the camera says 1.00 m: flagged with exit code 1.
    assert main(["check", str(p), "--calibration", str(camera_yaml), "--expect-m", "1.05"]) == 1
    assert "re-measure" in capsys.readouterr().err


def test_cli_check_without_a_marker(camera_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "empty.png"
    cv2.imwrite(str(p), clutter_background(np.random.default_rng(0), 640, 480))
    und = tmp_path / "u.png"
    assert main(["check", str(p), "--calibration", str(camera_yaml), "--undistorted", str(und)]) == 1
    assert "not found" in capsys.readouterr().err
    assert und.is_file()  # still worth a look: straight lines in the scene


@pytest.mark.parametrize("problem", ["broken_file", "resolution", "both_sources", "bad_out", "bad_id", "unknown_id"])
def test_cli_check_bad_input(
    camera_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], problem: str
) -> None:
    img = tmp_path / "m.png"
    cv2.imwrite(str(img), _marker_view(np.array([0.0, 0.0, 1.0]), np.eye(3), 1))
    cal = str(camera_yaml)
    und = tmp_path / "u.png"
    extra: list[str] = ["--undistorted", str(und)]
    if problem == "broken_file":
        bad = tmp_path / "bad.yaml"
        bad.write_text(camera_yaml.read_text().replace("image_width: 640\n", ""))
        cal, needle = str(bad), "missing key 'image_width'"
    elif problem == "resolution":
        cv2.imwrite(str(img), np.zeros((600, 800), np.uint8))
        needle = "is 800x600 but the calibration is for 640x480"
    elif problem == "both_sources":
        extra += ["--source", "file:x.mp4"]
        needle = "either images or --source"
    elif problem == "bad_id":  # the marker's problems name their flag
        extra += ["--id", "-1"]
        needle = "--id: must be >= 0, got -1"
    elif problem == "unknown_id":
        extra += ["--id", "99"]
        needle = "--id: must be < 50 (DICT_4X4_50 has ids 0..49), got 99"
    else:  # a file where its folder would be
        extra = ["--undistorted", str(img / "u.png")]
        needle = f"--undistorted {img / 'u.png'}: cannot write into {img}"
    assert main(["check", str(img), "--calibration", cal, *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert not und.exists()


@pytest.mark.parametrize("which", ["image", "calibration", "--source image", "--source folder"])
def test_cli_check_never_writes_over_what_it_reads(
    camera_yaml: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], which: str
) -> None:
    """--undistorted naming the input image used to replace it with the undistorted view."""
    img = tmp_path / "m.png"
    cv2.imwrite(str(img), _marker_view(np.array([0.0, 0.0, 1.0]), np.eye(3), 1))
    cal = tmp_path / "cal.png"  # a calibration under an image's name: read, so not to be written over either
    cal.write_bytes(camera_yaml.read_bytes())
    target = cal if which == "calibration" else img
    before = {p: p.read_bytes() for p in (img, cal)}
    source = {"--source image": [f"--source={img}"], "--source folder": [f"--source=images:{tmp_path}"]}
    images = source.get(which, [str(img)])
    assert main(["check", *images, "--calibration", str(cal), "--undistorted", str(target)]) == 2
    assert capsys.readouterr().err == f"svt-calibrate check: error: --undistorted {target}: would overwrite an input\n"
    assert {p: p.read_bytes() for p in (img, cal)} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.png", "m.png"]


def test_cli_check_makes_the_folder_of_its_output(camera_yaml: Path, tmp_path: Path) -> None:
    img = tmp_path / "m.png"
    cv2.imwrite(str(img), _marker_view(np.array([0.0, 0.0, 1.0]), np.eye(3), 1))
    und = tmp_path / "new" / "u.png"
    assert main(["check", str(img), "--calibration", str(camera_yaml), "--undistorted", str(und)]) == 0
    assert cv2.imread(str(und)) is not None


def test_reference_accuracy_scales() -> None:
    assert reference_accuracy_m(1.0) == pytest.approx(0.003)
    assert reference_accuracy_m(2.0) == pytest.approx(0.014)
    assert reference_accuracy_m(2.0, fx_px=914.0) == pytest.approx(0.007)
    assert reference_accuracy_m(4.0) > reference_accuracy_m(3.0) == pytest.approx(0.054)


def test_cli_check_a_camera_that_is_not_there_is_one_line(camera_yaml: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """OpenCV printed its own '[ WARN:0@...] ... can't be used to capture by name' on the terminal (its C++ logger,
    past Python's stderr) before the tool's one-line error."""
    assert main(["check", "--calibration", str(camera_yaml), "--source", "v4l2:/dev/video99"]) == 2
    err = capfd.readouterr().err
    assert err == "svt-calibrate check: error: cannot open v4l2 source /dev/video99\n", err
