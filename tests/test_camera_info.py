"""ROS camera_info YAML: round trip, the ROS layout, and one-line errors for broken files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from companion.adapters.camera_info import load_camera_info, read_camera_info, write_camera_info
from companion.core.geometry import R_BODY_FROM_CAM_FORWARD, CameraModel, rot_y

PLUMB = CameraModel(640, 480, 461.5, 459.25, 321.0, 238.5, (-0.28, 0.09, 0.001, -0.0005, 0.0))
FISHEYE = CameraModel(1280, 800, 400.0, 401.0, 640.5, 399.0, (0.05, -0.01, 0.002, -0.0004), "fisheye")

# A file as ROS's camera_calibration writes it (values from its documentation's example).
ROS_FILE = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [423.3, 0, 325.2, 0, 421.1, 243.6, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.33, 0.11, 0.0006, 0.0003, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [316.5, 0, 327.1, 0, 0, 363.3, 246.3, 0, 0, 0, 1, 0]
"""


@pytest.mark.parametrize("camera", [PLUMB, FISHEYE], ids=["plumb_bob", "fisheye"])
def test_round_trip(tmp_path: Path, camera: CameraModel) -> None:
    path = tmp_path / "camera.yaml"
    write_camera_info(path, camera, "pursuer_front", comment="board 7x5\nrms 0.12 px")
    back = read_camera_info(path)
    assert (back.width_px, back.height_px, back.distortion_model) == (
        camera.width_px,
        camera.height_px,
        camera.distortion_model,
    )
    np.testing.assert_allclose(back.K, camera.K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.dist, camera.dist, rtol=0, atol=1e-15)
    np.testing.assert_allclose(back.R_body_cam, R_BODY_FROM_CAM_FORWARD)
    info = load_camera_info(path)
    assert info.camera_name == "pursuer_front"
    assert path.read_text().startswith("# board 7x5\n# rms 0.12 px\n")


def test_layout_is_ros_camera_info(tmp_path: Path) -> None:
    path = tmp_path / "camera.yaml"
    write_camera_info(path, FISHEYE, "cam")
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == [
        "image_width",
        "image_height",
        "camera_name",
        "camera_matrix",
        "distortion_model",
        "distortion_coefficients",
        "rectification_matrix",
        "projection_matrix",
    ]
    assert doc["distortion_model"] == "equidistant"  # ROS's name for OpenCV's fisheye model
    assert doc["camera_matrix"] == {"rows": 3, "cols": 3, "data": [400.0, 0.0, 640.5, 0.0, 401.0, 399.0, 0, 0, 1]}
    assert doc["distortion_coefficients"]["cols"] == 4
    assert doc["rectification_matrix"]["data"] == [1, 0, 0, 0, 1, 0, 0, 0, 1]
    p = np.array(doc["projection_matrix"]["data"]).reshape(3, 4)
    assert p[2].tolist() == [0, 0, 1, 0] and p[0, 0] > 0 and np.all(p[:, 3] == 0)


def test_projection_keeps_every_undistorted_pixel_valid(tmp_path: Path) -> None:
    # alpha = 0 as ROS's monocular calibrator: undistorting with P leaves no pixel outside the source image.
    path = tmp_path / "c.yaml"
    write_camera_info(path, PLUMB, "cam")
    p = load_camera_info(path).projection
    white = np.full((480, 640), 255, np.uint8)
    und = cv2.undistort(white, PLUMB.K, PLUMB.dist_coeffs, newCameraMatrix=p[:, :3])
    assert np.count_nonzero(und[1:-1, 1:-1] < 128) == 0
    # ... whereas keeping the focal length would not show the whole field: P differs from K for a distorted lens.
    assert abs(p[0, 0] - PLUMB.fx_px) > 5


def test_reads_a_file_written_by_ros(tmp_path: Path) -> None:
    path = tmp_path / "ost.yaml"
    path.write_text(ROS_FILE)
    cam = read_camera_info(path, R_body_cam=rot_y(0.1) @ R_BODY_FROM_CAM_FORWARD, t_body_cam_m=np.array([0.1, 0, 0]))
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px) == (423.3, 421.1, 325.2, 243.6)
    assert cam.dist == (-0.33, 0.11, 0.0006, 0.0003, 0.0)
    assert cam.t_body_cam_m.tolist() == [0.1, 0.0, 0.0]
    np.testing.assert_allclose(cam.R_body_cam, rot_y(0.1) @ R_BODY_FROM_CAM_FORWARD)


def _broken(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("image_width: 640\n", "", "missing key 'image_width'"),
        ("image_height: 480", "image_height: -1", "must be positive integers"),
        ("distortion_model: plumb_bob", "distortion_model: rational_polynomial", "unsupported distortion_model"),
        ("  data: [423.3, 0, 325.2, 0, 421.1, 243.6, 0, 0, 1]", "  data: [423.3, 0, 325.2]", "has 3 values"),
        ("  rows: 1\n  cols: 5", "  rows: 1\n  cols: 7", "must be 1x4 or 1x5"),
        ("[-0.33, 0.11, 0.0006, 0.0003, 0]", "[-0.33, .nan, 0.0006, 0.0003, 0]", "non-finite"),
        ("[-0.33, 0.11, 0.0006, 0.0003, 0]", "[-0.33, abc, 0.0006, 0.0003, 0]", "must be numbers"),
        ("423.3, 0, 325.2", "-423.3, 0, 325.2", "focal lengths must be > 0"),
        ("423.3, 0, 325.2", "423.3, 5, 325.2", "no skew"),
        ("projection_matrix:\n  rows: 3\n  cols: 4", "projection_matrix:\n  rows: 3\n  cols: 3", "must be 3x4"),
        (
            "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [423.3, 0, 325.2, 0, 421.1, 243.6, 0, 0, 1]",
            "camera_matrix: 7",
            "must be a mapping",
        ),
        ("image_width: 640", "image_width: true", "must be positive integers"),
        ("image_width: 640", "image_width: [640", "not valid YAML"),
    ],
)
def test_broken_files_raise_one_line(tmp_path: Path, old: str, new: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(_broken(ROS_FILE, old, new))
    with pytest.raises(ValueError, match=message) as exc:
        read_camera_info(path)
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)


def test_missing_file_and_non_mapping(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot read camera_info"):
        read_camera_info(tmp_path / "nope.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="expected a YAML mapping"):
        read_camera_info(tmp_path / "list.yaml")


def test_bad_mounting_rejected(tmp_path: Path) -> None:
    path = tmp_path / "ost.yaml"
    path.write_text(ROS_FILE)
    with pytest.raises(ValueError, match="not a rotation"):
        read_camera_info(path, R_body_cam=2 * np.eye(3))
    with pytest.raises(ValueError, match="three finite numbers"):
        read_camera_info(path, t_body_cam_m=np.array([0.0, np.nan, 0.0]))


def test_write_is_atomic_and_leaves_no_temp_files(tmp_path: Path) -> None:
    path = tmp_path / "camera.yaml"
    write_camera_info(path, PLUMB, "a")
    write_camera_info(path, FISHEYE, "b")
    assert [p.name for p in tmp_path.iterdir()] == ["camera.yaml"]
    assert load_camera_info(path).camera_name == "b"


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "distortion_model: plumb_bob",
            "distortion_model: [plumb_bob]",
            "unsupported distortion_model ['plumb_bob'] (plumb_bob or equidistant)",
        ),
        ("[423.3, 0, 325.2,", f"[{'9' * 400}, 0, 325.2,", "camera_matrix has non-finite values"),
        ("image_width: 640", f"image_width: {'9' * 400}", "image_width and image_height must be at most 65535 px"),
        ("image_width: 640", "image_width: [" * 5000, "not a camera_info file (nested too deeply)"),
    ],
    ids=["model_list", "huge_int", "huge_width", "deep"],
)
def test_values_of_the_wrong_kind_are_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, message: str
) -> None:
    """A list for distortion_model was TypeError (unhashable), a 400-digit integer OverflowError, deep nesting
    PyYAML's RecursionError: tracebacks of svt-calibrate check and of the service's start."""
    from calibration.cli import main as calibrate_main

    path = tmp_path / "bad.yaml"
    path.write_text(_broken(ROS_FILE, old, new))
    before = path.read_bytes()
    assert calibrate_main(["check", "--calibration", str(path), str(tmp_path / "m.png")]) == 2
    assert capsys.readouterr().err == f"svt-calibrate check: error: {path}: {message}\n"
    assert path.read_bytes() == before
