"""`svt-companion`: check a config, or run the service.

    svt-companion check-config FILE [--set section.key=value ...]
    svt-companion preflight --config FILE [--set section.key=value ...]
    svt-companion run --config FILE [--set section.key=value ...]

A bad config prints one line per problem (``config: tracker.offset_m: must be > 0 ...``) and exits with 2, before
anything connects. Exit codes: 0 ok, 1 the service failed (preflight: the check failed, or no autopilot), 2 bad
input.
"""

from __future__ import annotations

import argparse
import asyncio
import inspect
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from companion.argtypes import OneLineParser, add_version
from companion.config import CompanionConfig, ConfigError, load_config

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILED", "build_parser", "main"]

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


def _add_overrides(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config key (value in TOML syntax, or a bare string); repeatable",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="svt-companion", description="Switched Visual Tracker companion service")
    add_version(parser)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    check = sub.add_parser("check-config", help="validate a config file and print a summary")
    check.add_argument("file", metavar="FILE")
    check.add_argument(
        "--no-files", action="store_true", help="skip checking the files it names (calibration, MQTT secrets)"
    )
    _add_overrides(check)
    pre = sub.add_parser(
        "preflight", help="read the autopilot's parameters the companion relies on and check them (a table)"
    )
    pre.add_argument("--config", required=True, metavar="FILE")
    _add_overrides(pre)
    run = sub.add_parser("run", help="run the service")
    run.add_argument("--config", required=True, metavar="FILE")
    _add_overrides(run)
    rep = sub.add_parser("log-report", help="a flight log's metrics (as svt-sim prints them), its plot and video")
    rep.add_argument(
        "log", metavar="LOG", help="a flight log CSV or an MCAP recording written by the service or svt-sim"
    )
    rep.add_argument("--plot", metavar="PNG", help="write the figure here")
    rep.add_argument("--json", action="store_true", help="print one JSON object")
    rep.add_argument("--video", metavar="MP4", help="MCAP only: render the camera frames with overlays and a map")
    rep.add_argument("--still", metavar="PNG", help="MCAP only: write one frame of that video here")
    rep.add_argument("--still-at", metavar="S", type=float, help="the still's time after the first tick (s)")
    return parser


def _read_ticks(path: str) -> tuple[list[Any], str | None]:
    """The ticks of a flight log (CSV) or a recording (MCAP), and a warning if the file was cut; raises ValueError
    (one line)."""
    from companion.flightlog import read_flight_log

    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(b"\x89MCAP"):
        from companion.recording.reader import read_recording

        rec = read_recording(path)
        return rec.ticks, f"{path} ends early (cut off); read up to its last chunk" if rec.truncated else None
    log = read_flight_log(path, allow_torn_tail=True)  # what a crash of the machine leaves is read up to it
    torn = log.torn_tail
    if torn is None:
        return log.ticks, None
    return log.ticks, (
        f"{path} ends in a torn row or zero fill: dropped its last {torn.dropped_bytes} bytes (line {torn.line} on); "
        "read up to its last complete row"
    )


def _log_report(
    path: str,
    plot: str | None,
    as_json: bool,
    video: str | None = None,
    still: str | None = None,
    still_at: float | None = None,
) -> int:
    import json

    from companion.evaluation.metrics import compute_metrics
    from companion.outputs import IMAGE_OUTPUTS, output_path_problems

    if still_at is not None and not math.isfinite(still_at):
        print(f"svt-companion: error: --still-at must be a number of seconds, got {still_at}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from companion.flightlog import metadata_path
    from companion.recording.reader import is_mcap

    # a CSV log is read with its sidecar: a plot written over that would lose the run's metadata
    inputs: list[str | Path] = [path] if is_mcap(path) else [path, metadata_path(path)]
    problems = output_path_problems(
        inputs, {"--plot": plot, "--video": video, "--still": still}, {"--still": IMAGE_OUTPUTS, "--video": (".mp4",)}
    )
    if problems:  # before any work, and before anything is written
        print(f"svt-companion: error: {problems[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        ticks, cut = _read_ticks(path)
    except OSError as e:
        print(f"svt-companion: error: cannot open {path}: {e.strerror}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as e:  # FlightLogError, RecordingError
        print(f"svt-companion: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not ticks:  # one line, the cut said in it
        print(f"svt-companion: error: {path}: the log has no ticks{' (it ends early)' if cut else ''}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if cut:
        print(f"svt-companion: warning: {cut}", file=sys.stderr)
    if video or still:
        from companion.recording.reader import RecordingError, is_mcap
        from companion.recording.video import render_video

        if not is_mcap(path):
            print(f"svt-companion: error: {path}: --video and --still need an MCAP recording", file=sys.stderr)
            return EXIT_BAD_INPUT
        try:
            vid = render_video(path, video, still=still, still_at_s=still_at)
        except RecordingError as e:
            print(f"svt-companion: error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
    m = compute_metrics(ticks).to_dict()
    if plot:
        try:
            from companion.evaluation.plot import plot_run
        except ImportError as e:
            print(f"svt-companion: error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        plot_run(ticks, plot, Path(path).stem)
    if as_json:
        print(json.dumps(m, sort_keys=True))
    else:

        def f(k: str, fmt: str, scale: float = 1.0) -> str:
            v = m.get(k)
            return "n/a" if not isinstance(v, int | float) else format(scale * v, fmt)

        print(f"{path}: {len(ticks)} ticks, {ticks[-1].t_s - ticks[0].t_s:.1f} s")
        print(
            f"  AE {f('ae_m', '.3f')} m   FTV {f('ftv', '.1f', 100)} %   tau_as {f('tau_as_s', '.2f')} s   "
            f"d_max {f('d_max_m', '.2f')} m"
        )
        print(f"  switches {m.get('switches')}   loss episodes {m.get('loss_episodes')}")
        if plot:
            print(f"  plot: {plot}")
        if video:
            print(f"  video: {video} ({vid.frames} frames at {vid.fps:g} fps, {vid.size_bytes / 1e6:.1f} MB)")
        if still:
            print(f"  still: {still}")
    return 0


def _preflight(cfg: CompanionConfig) -> int:
    """Connect to the autopilot named in the config, read the parameters, print the table; 1 if any is wrong."""
    from companion.adapters.mavsdk_link import LinkError, LinkParams, MavsdkLink, route_mavsdk_logs
    from companion.core.envelope import envelope_read
    from companion.core.vehicle_limits import within_envelope
    from companion.preflight import PREFLIGHT_PARAMS, evaluate, failures, format_table, limits_from_config

    # MAVSDK's chatter (connection, components) goes to logging: warnings and worse reach stderr, the rest not
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    route_mavsdk_logs()

    async def read() -> dict[str, float]:
        link = MavsdkLink(
            LinkParams(
                url=cfg.autopilot.url,
                connect_timeout_s=cfg.autopilot.connect_timeout_s,
                command_timeout_s=cfg.autopilot.command_timeout_s,
            )
        )
        try:
            await link.connect()
            return await link.get_params(PREFLIGHT_PARAMS)
        finally:
            await link.close()

    try:
        params = asyncio.run(read())
    except LinkError as e:
        print(f"svt-companion: error: {e}", file=sys.stderr)
        return EXIT_FAILED
    verdicts = evaluate(params, limits_from_config(cfg))
    print(f"autopilot {cfg.autopilot.url}")
    try:  # what the service would fly on this vehicle
        print(within_envelope(cfg.shaper, cfg.safety, envelope_read(params)).describe())
        unknown = False
    except ValueError as e:
        print(f"vehicle envelope unknown: {e} (the service would not fly)")
        unknown = True
    print(format_table(verdicts))
    return EXIT_FAILED if failures(verdicts) or unknown else 0


def _load(path: str, overrides: Sequence[str], check_files: bool = True) -> CompanionConfig | None:
    try:
        return load_config(path, overrides, check_files_exist=check_files)
    except ConfigError as e:
        for line in e.problems:
            print(line, file=sys.stderr)
        return None


def _run(cfg: CompanionConfig) -> int:
    logging.basicConfig(
        level=getattr(logging, cfg.log.level.name), format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    # Lazily: the service pulls in MAVSDK, OpenCV and aiomqtt, which check-config does not need.
    try:
        from companion.service import run_service
    except ModuleNotFoundError as e:
        if e.name != "companion.service":
            raise
        print("svt-companion: this build has no service (companion.service is missing)", file=sys.stderr)
        return EXIT_FAILED
    try:
        result = run_service(cfg)
        if inspect.iscoroutine(result):
            result = asyncio.run(result)
    except ConfigError as e:  # problems found while opening what the config names (password file, TLS files)
        for line in e.problems:
            print(line, file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130
    return int(result) if isinstance(result, int) else 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "check-config":
        cfg = _load(args.file, args.overrides, check_files=not args.no_files)
        if cfg is None:
            return EXIT_BAD_INPUT
        print(f"OK {args.file}")
        print(cfg.summary())
        return 0
    if args.command == "preflight":
        # the camera calibration and MQTT secrets do not matter to this check (and may not exist yet)
        cfg = _load(args.config, args.overrides, check_files=False)
        if cfg is None:
            return EXIT_BAD_INPUT
        return _preflight(cfg)
    if args.command == "run":
        cfg = _load(args.config, args.overrides)
        if cfg is None:
            return EXIT_BAD_INPUT
        return _run(cfg)
    if args.command == "log-report":
        return _log_report(args.log, args.plot, args.json, args.video, args.still, args.still_at)
    raise AssertionError(args.command)  # argparse allows only the commands above


if __name__ == "__main__":
    sys.exit(main())
