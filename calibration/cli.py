"""svt-calibrate: print a board and the target's marker, capture views, solve for the camera, check the result.

    svt-calibrate board   --board-squares 7x5 --square-m 0.04 --marker-m 0.03 --dict DICT_5X5_100 --out board
    svt-calibrate marker  --dict DICT_4X4_50 --id 0 --size-mm 160 --out marker
    svt-calibrate capture --source v4l2:/dev/video0 --width 640 --height 480 --fps 100 <board> --out-dir views
    svt-calibrate solve   views/*.png <board> --out camera.yaml
    svt-calibrate check   --calibration camera.yaml --source v4l2:/dev/video0 --expect-m 1.0 --undistorted und.png

Bad input ends with one line on stderr and exit code 2, and nothing is written.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from calibration.board import PAGE_SIZES_MM, BoardSpec, write_board, write_marker
from calibration.solve import CalibrationError, SolveParams, calibrate, detect_views, load_images
from companion.argtypes import OneLineParser, add_version
from companion.core.geometry import DistortionModel

if TYPE_CHECKING:
    from companion.adapters.frames import FrameSource

__all__ = ["build_parser", "main"]

PROG = "svt-calibrate"


class UserError(Exception):
    """Bad input: one line on stderr, exit code 2."""


def _positive(kind: Callable[[str], float], name: str) -> Callable[[str], float]:
    """An argparse type: a finite number > 0 (int or float, as `kind` parses it)."""

    def parse(text: str) -> float:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text!r}")
        return v

    return parse


def _board_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("board (as printed on the sheet)")
    g.add_argument("--board-squares", default="7x5", help="squares across x down (default 7x5)")
    g.add_argument("--square-m", type=_positive(float, "--square-m"), default=0.04, help="square edge, m (measured)")
    g.add_argument("--marker-m", type=_positive(float, "--marker-m"), default=0.03, help="marker edge, m")
    g.add_argument("--dict", dest="dictionary", default="DICT_5X5_100", help="ArUco dictionary (default DICT_5X5_100)")
    g.add_argument("--legacy", action="store_true", help="board in the pre-OpenCV-4.6 pattern (even row counts only)")


def _spec(a: argparse.Namespace) -> BoardSpec:
    sx, sy = BoardSpec.parse_squares(a.board_squares)
    return BoardSpec(sx, sy, a.square_m, a.marker_m, a.dictionary, a.legacy)


def _camera_args(p: argparse.ArgumentParser, required: bool) -> None:
    g = p.add_argument_group("camera")
    g.add_argument(
        "--source",
        required=required,
        help="v4l2:/dev/video0, file:video.mp4, gst:PIPELINE, images:DIR/*.png or tcp://HOST:PORT",
    )
    g.add_argument("--width", type=int, default=0, help="requested width, px (0: device default)")
    g.add_argument("--height", type=int, default=0, help="requested height, px")
    g.add_argument("--fps", type=float, default=0.0, help="requested frame rate")
    g.add_argument("--fourcc", default="MJPG", help="pixel format, four characters (default MJPG; '' for default)")


def _open(a: argparse.Namespace, realtime: bool) -> FrameSource:
    from companion.adapters.frames import CameraSourceParams, open_source

    params = CameraSourceParams(a.width, a.height, a.fps, a.fourcc, realtime=realtime)
    return open_source(a.source, params)


def _out_file(text: str, suffixes: tuple[str, ...]) -> list[Path]:
    """An output name with a suffix, or a stem that gets every suffix."""
    p = Path(text)
    outs = [p] if p.suffix.lower() in suffixes else [p.with_name(p.name + s) for s in suffixes]
    for o in outs:
        if not o.parent.is_dir():
            raise UserError(f"output folder {o.parent} does not exist")
    return outs


def _check_outputs(
    inputs: Sequence[str | Path], outputs: dict[str, Path | None], suffixes: dict[str, tuple[str, ...]]
) -> None:
    """The checks every tool makes of its outputs, before any work: the first problem is the error."""
    from companion.outputs import output_path_problems

    problems = output_path_problems(inputs, outputs, suffixes)
    if problems:
        raise UserError(problems[0])


def _files_read(src: FrameSource) -> list[Path]:
    """The files a camera source reads: its images, or its video file (none for a device or a pipeline)."""
    from companion.adapters.frames import ImageFolderSource, OpenCVSource

    if isinstance(src, ImageFolderSource):
        return list(src.paths)
    if isinstance(src, OpenCVSource) and src.kind == "file":
        return [Path(str(src.target))]
    return []


# --- subcommands --------------------------------------------------------------------------------------------------


def _write_all(outs: list[Path], write: Callable[[Path], object]) -> None:
    """Write every output beside its name first and move them into place only once all are written: a failure
    leaves no file, and an earlier one of that name as it was."""
    partial = [o.with_name(f".{o.stem}.partial{o.suffix}") for o in outs]
    try:
        for p in partial:
            write(p)
    except BaseException:
        for p in partial:
            p.unlink(missing_ok=True)
        raise
    for p, o in zip(partial, outs, strict=True):
        os.replace(p, o)


def cmd_board(a: argparse.Namespace) -> int:
    spec = _spec(a)
    outs = _out_file(a.out, (".pdf", ".png"))
    _write_all(outs, lambda o: write_board(spec, o, dpi=a.dpi, page=a.page))
    for o in outs:
        print(f"wrote {o}" + (f" ({a.dpi:g} dpi)" if o.suffix.lower() == ".png" else " (print at 100 %, actual size)"))
    print(f"board: {spec.describe()}")
    print(f"after printing, measure a square; solve with: {spec.cli_args()}")
    return 0


def cmd_marker(a: argparse.Namespace) -> int:
    outs = _out_file(a.out, (".pdf", ".png"))
    _write_all(
        outs, lambda o: write_marker(a.dictionary, a.id, a.size_mm, o, quiet_mm=a.quiet_mm, dpi=a.dpi, page=a.page)
    )
    for o in outs:
        print(f"wrote {o}")
    print(f"companion [marker]: dictionary = {a.dictionary!r}, marker_id = {a.id}, size_m = {a.size_mm / 1000:g}")
    return 0


def cmd_capture(a: argparse.Namespace) -> int:
    from calibration.capture import CaptureParams, CaptureSession, run_capture

    spec = _spec(a)
    params = CaptureParams(
        target_views=a.views,
        max_views=max(a.views, a.max_views),
        coverage_goal=a.coverage,
        min_sharpness=a.min_sharpness,
    )
    out_dir = Path(a.out_dir)
    if out_dir.exists() and any(out_dir.glob("view_*.png")):
        raise UserError(f"{out_dir} already holds views from an earlier capture: choose a new folder")
    source = _open(a, realtime=not a.every_frame)
    source.start()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        print(f"capturing {spec.describe()} from {a.source} into {out_dir} (Ctrl-C stops, keeping the views)")
        print("hold the board still in each new place; vary position, distance and tilt")
        summary = run_capture(source, CaptureSession(spec, params), out_dir, max_time_s=a.max_time_s)
    finally:
        source.close()
    prog = summary.progress
    print(f"coverage of the image ({prog.coverage:.0%}, '#' = corners seen):")
    print(summary.coverage_map)
    print(
        f"{summary.stopped_by}: {prog.views} views kept of {summary.frames} frames, coverage {prog.coverage:.0%}, "
        f"max skew {prog.max_skew:.2f}, size span {prog.size_span:.2f}"
    )
    if not prog.done:
        print(f"not complete yet: {prog.hint}")
    if summary.saved:
        print(f"next: {PROG} solve {out_dir}/view_*.png {spec.cli_args()} --out camera.yaml")
    return 0 if summary.saved else 1


def cmd_solve(a: argparse.Namespace) -> int:
    from companion.adapters.camera_info import write_camera_info

    spec = _spec(a)
    out = Path(a.out)
    params = SolveParams(model=a.model, k_coefficients=a.k_coefficients, min_views=a.min_views)
    paths = _expand(a.images)
    _check_outputs(paths, {"--out": out}, {"--out": (".yaml", ".yml")})
    images = load_images(paths)
    size = (images[0][1].shape[1], images[0][1].shape[0])
    print(f"{len(images)} images, {size[0]}x{size[1]}; board {spec.describe()}")
    views = detect_views(spec, images)
    cal = calibrate(views, size, params)
    for name, why in cal.skipped:
        print(f"  skipped {Path(name).name}: {why}")
    for v in cal.views:
        mark = "  REJECTED (far above the others)" if v.rejected else ""
        print(f"  {Path(v.name).name}: {v.n_corners} corners, {v.rms_px:.3f} px{mark}")
    if cal.rejected:
        print(f"rejected {len(cal.rejected)} view(s) whose error is far above the rest; solved again without them")
    c = cal.camera
    print(
        f"RMS reprojection error {cal.rms_px:.3f} px over {len(cal.used)} views; "
        f"fx {c.fx_px:.2f} fy {c.fy_px:.2f} cx {c.cx_px:.2f} cy {c.cy_px:.2f} px, {c.distortion_model} "
        + " ".join(f"{d:+.5f}" for d in c.dist)
    )
    if cal.intrinsics_std_px is not None:
        sfx, sfy, scx, scy = cal.intrinsics_std_px
        print(
            f"standard deviations: fx {sfx:.2f} fy {sfy:.2f} cx {scx:.2f} cy {scy:.2f} px "
            f"(a focal error of {100 * sfx / c.fx_px:.2f} % is a range error of {sfx / c.fx_px * 1000:.1f} mm at 1 m)"
        )
    if cal.rms_px > 1.0:
        print("warning: RMS above 1 px: check the square size, the flatness of the board and the focus")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    comment = (
        f"svt-calibrate solve, {stamp}\n{spec.describe()}\n"
        f"RMS reprojection error {cal.rms_px:.3f} px over {len(cal.used)} views"
    )
    write_camera_info(out, c, a.camera_name, comment=comment)
    print(f"wrote {out}")
    return 0


def cmd_check(a: argparse.Namespace) -> int:
    from calibration.check import reference_accuracy_m, run_check
    from companion.adapters.camera_info import load_camera_info
    from companion.adapters.frames import ImageFolderSource
    from companion.core.params import MarkerParams
    from companion.core.validation import one_line
    from companion.outputs import IMAGE_OUTPUTS

    try:  # by keyword, so that a problem names the field; then the field is named as its flag
        marker = MarkerParams(dictionary=a.dictionary, marker_id=a.id, size_m=a.size_m)
    except ValueError as e:
        why = one_line(e)
        for field, flag in (("dictionary", "--dict"), ("marker_id", "--id"), ("size_m", "--size-m")):
            why = why.replace(f"{field}: ", f"{flag}: ")
        raise UserError(why) from None
    load_camera_info(a.calibration)  # a broken file fails here, before the camera is opened
    undistorted = Path(a.undistorted) if a.undistorted else None
    if bool(a.images) == bool(a.source):
        raise UserError("give either images or --source, not both and not neither")
    names: list[str] | None = None
    src: FrameSource
    if a.images:
        folder = ImageFolderSource(_expand(a.images))
        names = [p.name for p in folder.paths]
        src = folder
    else:
        src = _open(a, realtime=True)  # made, not started: nothing is read yet
    # the image written may not replace one that is read (a view, a video, or the calibration itself)
    _check_outputs([a.calibration, *_files_read(src)], {"--undistorted": undistorted}, {"--undistorted": IMAGE_OUTPUTS})
    src.start()
    try:
        result = run_check(a.calibration, src, marker, names=names, max_frames=a.frames, undistorted_out=undistorted)
    finally:
        src.close()
    if result.undistorted is not None:
        print(f"wrote {result.undistorted} (undistorted: straight edges in the world should look straight)")
    if not result.sightings:
        print(f"marker {a.id} ({a.dictionary}) not found in {result.frames} frames", file=sys.stderr)
        return 1
    med = result.median_range_m
    spread = result.spread_m
    line = f"distance to the marker: {med:.3f} m (median of {len(result.sightings)} frames"
    line += f", spread {spread * 1000:.1f} mm)" if math.isfinite(spread) else ")"
    print(line)
    if a.expect_m is not None:
        err = med - a.expect_m
        ref = reference_accuracy_m(a.expect_m, load_camera_info(a.calibration).camera.fx_px, a.size_m)
        print(
            f"measured range {a.expect_m:.3f} m: error {err * 1000:+.1f} mm "
            f"(expected accuracy at this range ~{ref * 1000:.0f} mm)"
        )
        tol = a.tolerance_m if a.tolerance_m is not None else max(3 * ref, 0.005)
        if abs(err) > tol:
            print(
                f"error above {tol * 1000:.0f} mm: re-measure the range and the marker, or recalibrate",
                file=sys.stderr,
            )
            return 1
    return 0


def _expand(items: Sequence[str]) -> list[str]:
    """Image arguments: files, folders or globs (quoted globs too, for shells that pass them through)."""
    from companion.adapters.frames import FrameSourceError, expand_images

    try:
        paths = expand_images(list(items))
    except FrameSourceError as exc:
        raise UserError(str(exc)) from None
    if not paths:
        raise UserError(f"no images match {' '.join(items)}")
    return [str(p) for p in paths]


# --- the parser ---------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    pages = ["fit", *PAGE_SIZES_MM]

    b = sub.add_parser("board", help="a print-ready ChArUco board (PDF at true scale, PNG at a DPI)")
    _board_args(b)
    b.add_argument("--out", default="board", help="board.pdf, board.png, or a stem for both (default: board)")
    b.add_argument("--dpi", type=_positive(float, "--dpi"), default=300.0, help="PNG resolution (default 300)")
    b.add_argument("--page", choices=pages, default="fit", help="paper size (default: fit the board)")
    b.set_defaults(func=cmd_board)

    m = sub.add_parser("marker", help="the target's ArUco marker, print-ready with a quiet zone")
    m.add_argument("--dict", dest="dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    m.add_argument("--id", type=int, default=0, help="marker id (default 0)")
    m.add_argument("--size-mm", type=_positive(float, "--size-mm"), default=160.0, help="black edge, mm (default 160)")
    m.add_argument("--quiet-mm", type=_positive(float, "--quiet-mm"), default=None, help="white border (2 cells)")
    m.add_argument("--out", default="marker", help="marker.pdf, marker.png, or a stem for both (default: marker)")
    m.add_argument("--dpi", type=_positive(float, "--dpi"), default=300.0, help="PNG resolution (default 300)")
    m.add_argument("--page", choices=pages, default="fit", help="paper size (default: fit the marker)")
    m.set_defaults(func=cmd_marker)

    c = sub.add_parser("capture", help="keep sharp, new views of the board from a camera until the image is covered")
    _camera_args(c, required=True)
    _board_args(c)
    c.add_argument("--out-dir", required=True, help="a new folder for the views (view_000.png, ...)")
    c.add_argument("--views", type=_positive(int, "--views"), default=20, help="views to keep (default 20)")
    c.add_argument("--max-views", type=_positive(int, "--max-views"), default=60, help="stop here regardless")
    c.add_argument("--coverage", type=float, default=0.8, help="fraction of the image to cover (default 0.8)")
    c.add_argument("--min-sharpness", type=float, default=0.2, help="edge sharpness to keep a frame (default 0.2)")
    c.add_argument("--max-time-s", type=_positive(float, "--max-time-s"), default=math.inf, help="give up after")
    c.add_argument("--every-frame", action="store_true", help="video files: read every frame, not in real time")
    c.set_defaults(func=cmd_capture)

    s = sub.add_parser("solve", help="calibrate from images of the board; write ROS camera_info YAML")
    s.add_argument("images", nargs="+", help="image files, folders or globs")
    _board_args(s)
    s.add_argument("--out", required=True, help="camera_info YAML to write, e.g. camera.yaml")
    s.add_argument(
        "--model",
        choices=[m.value for m in DistortionModel],
        default=DistortionModel.PLUMB_BOB.value,
        help="distortion model",
    )
    s.add_argument("--k-coefficients", type=int, choices=(2, 3), default=2, help="plumb_bob radial terms (2)")
    s.add_argument("--min-views", type=_positive(int, "--min-views"), default=10, help="usable views needed (10)")
    s.add_argument("--camera-name", default="pursuer_camera", help="camera_name in the file")
    s.set_defaults(func=cmd_solve)

    k = sub.add_parser("check", help="distance to the target marker with a calibration, and an undistorted image")
    k.add_argument("images", nargs="*", help="image files, folders or globs (or use --source)")
    k.add_argument("--calibration", required=True, help="camera_info YAML from solve")
    _camera_args(k, required=False)
    k.add_argument("--dict", dest="dictionary", default="DICT_4X4_50", help="the target marker's dictionary")
    k.add_argument("--id", type=int, default=0, help="the target marker's id")
    k.add_argument("--size-m", type=_positive(float, "--size-m"), default=0.16, help="marker black edge, m (0.16)")
    k.add_argument("--expect-m", type=_positive(float, "--expect-m"), default=None, help="the measured range, m")
    k.add_argument("--tolerance-m", type=_positive(float, "--tolerance-m"), default=None, help="allowed error, m")
    k.add_argument("--frames", type=_positive(int, "--frames"), default=30, help="frames to measure (default 30)")
    k.add_argument("--undistorted", default=None, help="write the undistorted view here (e.g. undistorted.png)")
    k.set_defaults(func=cmd_check)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from companion.adapters.frames import FrameSourceError
    from companion.core.validation import one_line

    try:
        return int(args.func(args))
    except (UserError, CalibrationError, FrameSourceError, ValueError, TimeoutError, OSError) as exc:
        print(f"{PROG} {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
