"""`svt-sim`: closed-loop flights in the lockstep simulator (`run`), two trackers on the same seeds (`compare`) and
the paper's tables (`table`)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.argtypes import (
    DURATION_MAX_S,
    FPS_MAX,
    add_version,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    seed,
)
from companion.core.observer import FullFrameSearch
from companion.core.params import Geofence, SafetyParams, TargetModelParams, TrackerKind, TrackerParams, VisualLaw
from companion.core.validation import one_line
from svt_world.camera import CameraMode, CameraSimParams
from svt_world.dynamics import PursuerParams
from svt_world.scenarios import SCENARIOS

from .lockstep import SimConfig, run_flight

__all__ = ["UsageError", "add_flight_args", "build_config", "check_target_csv", "main"]


class UsageError(Exception):
    """Bad input: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one line, exit 2, like every other bad input
        raise UsageError(message)


def add_flight_args(p: argparse.ArgumentParser, *, one_arm: bool = True) -> None:
    """The flight's arguments; `one_arm`: also the tracker, its law and the seed (`compare` takes several)."""
    p.add_argument("--scenario", default="ellip", help=f"reference trajectory: {', '.join(SCENARIOS)}")
    p.add_argument("--offset", type=positive_float(), default=1.0, help="tracking offset along the camera axis, m")
    p.add_argument("--target-csv", type=Path, help="replay a trajectory: header t_s,north_m,east_m,down_m")
    if one_arm:
        p.add_argument("--tracker", default=TrackerKind.SVT.value, help=" or ".join(k.value for k in TrackerKind))
        p.add_argument(
            "--visual-law",
            default=None,
            help=" or ".join(v.value for v in VisualLaw)
            + " (default: lead for svt-plus, else paper; docs/svt-plus.md)",
        )
    p.add_argument(
        "--vmax",
        type=positive_float(),
        default=TrackerParams().vmax_axis_m_s,
        help="speed limit along the camera axis in visual mode, m/s",
    )
    p.add_argument("--t-recovery", type=positive_float(), default=TargetModelParams().t_recovery_s, help="t_R, s")
    p.add_argument(
        "--yaw-max-deg",
        type=float,
        default=TrackerParams().yaw_max_deg,
        help="svt-plus turns the camera this far from the engaged heading at most, deg (0 holds it; "
        "tracker.yaw_max_deg)",
    )
    p.add_argument("--camera", default=CameraMode.RENDERED.value, help=" or ".join(m.value for m in CameraMode))
    p.add_argument("--fps", type=positive_float(FPS_MAX), default=CameraSimParams().fps)
    p.add_argument("--duration", type=positive_float(DURATION_MAX_S), default=60.0, help="simulated seconds")
    if one_arm:
        p.add_argument("--seed", type=seed, default=0)
    p.add_argument(
        "--speed-scale", type=positive_float(), default=1.0, help="play the target's trajectory X times faster"
    )
    p.add_argument(
        "--latency-s", type=nonnegative_float(), default=CameraSimParams().latency_s, help="exposure -> estimate, s"
    )
    p.add_argument(
        "--tau-v",
        type=positive_float(),
        default=PursuerParams().tau_v_s,
        help="the pursuer's velocity response time constant, s",
    )
    p.add_argument(
        "--geofence", help="N_MIN,N_MAX,E_MIN,E_MAX,ALT_MIN,ALT_MAX in metres (default: the room less 0.3 m)"
    )
    p.add_argument("--no-roi", action="store_true", help="full-frame marker detection on every frame")
    p.add_argument(
        "--full-frame-search",
        default="budgeted",
        choices=[m.name.lower() for m in FullFrameSearch],
        help="when the ROI misses: budgeted (default, as the service), full, coarse, coarse_then_full",
    )


def build_config(a: argparse.Namespace) -> SimConfig:
    if a.scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario {a.scenario!r} (choose from {', '.join(SCENARIOS)})")
    if a.tracker not in {k.value for k in TrackerKind}:
        raise UsageError(f"unknown tracker {a.tracker!r} ({' or '.join(k.value for k in TrackerKind)})")
    if a.visual_law is not None and a.visual_law not in {v.value for v in VisualLaw}:
        raise UsageError(f"unknown visual law {a.visual_law!r} ({' or '.join(v.value for v in VisualLaw)})")
    if a.camera not in {m.value for m in CameraMode}:
        raise UsageError(f"unknown camera {a.camera!r} ({' or '.join(m.value for m in CameraMode)})")
    if a.target_csv is not None and not a.target_csv.is_file():
        raise UsageError(f"--target-csv: no such file {a.target_csv}")
    try:
        fence = Geofence.parse(a.geofence) if a.geofence else Geofence()
        cam_sim = replace(
            CameraSimParams(),
            fps=a.fps,
            latency_s=a.latency_s,
            exposure_s=min(CameraSimParams().exposure_s, 1.0 / a.fps),
        )
        return SimConfig(
            scenario=a.scenario,
            offset_m=a.offset,
            target_csv=a.target_csv,
            speed_scale=a.speed_scale,
            tracker=TrackerParams(
                kind=TrackerKind(a.tracker),
                offset_m=a.offset,
                vmax_axis_m_s=a.vmax,
                visual_law=None if a.visual_law is None else VisualLaw(a.visual_law),
                yaw_max_deg=a.yaw_max_deg,
            ),
            target_model=TargetModelParams(t_recovery_s=a.t_recovery),
            safety=SafetyParams(geofence=fence),
            camera_mode=CameraMode(a.camera),
            camera_sim=cam_sim,
            use_roi=not a.no_roi,
            full_frame_search=FullFrameSearch[a.full_frame_search.upper()],
            pursuer=replace(PursuerParams(), tau_v_s=a.tau_v),
            duration_s=a.duration,
            seed=a.seed,
        )
    except ValueError as e:
        raise UsageError(one_line(e)) from None


def check_target_csv(a: argparse.Namespace) -> None:
    """Read the replayed trajectory once before flying, so that a bad file is one line, not a worker's traceback."""
    if a.target_csv is not None:
        from svt_world.scenarios import CsvTrajectory

        try:
            CsvTrajectory.load(a.target_csv)
        except ValueError as e:
            raise UsageError(str(e)) from None


def _cmd_run(a: argparse.Namespace) -> int:
    from companion.outputs import output_path_problems

    cfg = build_config(a)
    check_target_csv(a)
    problems = output_path_problems(
        [a.target_csv], {"--log": a.log, "--plot": a.plot, "--mcap": a.mcap, "--log's metadata": _meta_path(a.log)}
    )
    if problems:  # before flying, and before anything is written
        raise UsageError(problems[0])
    if a.mcap:
        # the flight's set-up (its trajectory, the limits it derives, the start inside the fence) tried first, in a
        # flight of one tick: a run that cannot fly fails before the recorder replaces an earlier file of that name
        try:
            run_flight(replace(cfg, duration_s=1.0 / cfg.control_rate_hz))
        except ValueError as e:
            raise UsageError(_flag_named(one_line(e))) from None
    recorder = _recorder(a, cfg) if a.mcap else None
    try:
        res = run_flight(cfg, recorder)
    except ValueError as e:
        raise UsageError(_flag_named(one_line(e))) from None
    finally:
        if recorder is not None:
            recorder.close()
    if a.log:
        from companion.flightlog import write_flight_log

        write_flight_log(a.log, res.ticks, metadata=res.summary())
    if a.plot:
        from companion.evaluation.plot import plot_run

        title = f"{cfg.name} {cfg.tracker.kind} ({cfg.tracker.law} law) x{cfg.speed_scale:g} seed {cfg.seed}"
        plot_run(res.ticks, a.plot, title=title)
    s = res.summary()
    if a.json:
        print(json.dumps(_jsonable(s), sort_keys=True))
    else:
        print(_human(s))
    return 0


def _meta_path(log: Path | None) -> Path | None:
    from companion.flightlog import metadata_path

    return metadata_path(log) if log is not None else None


def _flag_named(why: str) -> str:
    """A flight's parameter problem with the flag it comes from (the lead horizon is --tau-v's and --latency-s's)."""
    return f"--tau-v / --latency-s: the lead horizon {why}" if why.startswith("lead_tau_s") else why


def _recorder(a: argparse.Namespace, cfg: SimConfig) -> Any:
    from companion.recording import RecorderError

    from .lockstep import open_recorder

    try:
        return open_recorder(cfg, a.mcap, a.mcap_image_hz)
    except (ValueError, RecorderError) as e:
        raise UsageError(str(e)) from None


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def _human(s: dict[str, Any]) -> str:
    def f(v: Any, fmt: str) -> str:
        return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)

    return (
        f"{s['scenario']} {s['tracker']} ({s['visual_law']} law) x{s['speed_scale']:g} seed {s['seed']} "
        f"({s['camera']} camera)\n"
        f"  AE {f(s.get('ae_m'), '.3f')} m (depth {f(s.get('ae_depth_m'), '.3f')}, "
        f"across {f(s.get('ae_across_m'), '.3f')})"
        f"   FTV {f(s.get('ftv') and 100 * s['ftv'], '.1f')} %   tau_as {f(s.get('tau_as_s'), '.2f')} s   "
        f"d_max {f(s.get('d_max_m'), '.2f')} m\n"
        f"  switches {s['switches']}   loss episodes {s['loss_episodes']}   geofence violations "
        f"{s['geofence_violations']}\n"
        f"  {f(s.get('sim_time_s'), '.0f')} s simulated in {f(s.get('wall_time_s'), '.1f')} s "
        f"({f(s.get('realtime_factor'), '.1f')}x real time)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="svt-sim", description=__doc__, allow_abbrev=False)
    add_version(parser)
    sub = parser.add_subparsers(dest="cmd", metavar="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", allow_abbrev=False, help="one closed-loop flight")
    add_flight_args(run)
    run.add_argument("--log", type=Path, help="per-tick flight log (CSV)")
    run.add_argument("--plot", type=Path, help="figure of the run (PNG)")
    run.add_argument("--json", action="store_true", help="print one JSON object")
    run.add_argument("--mcap", type=Path, help="record the flight as MCAP (docs/visualize.md)")
    run.add_argument("--mcap-image-hz", type=float, default=10.0, help="camera frames recorded per second (default 10)")
    table = sub.add_parser("table", allow_abbrev=False, help="reproduce the paper's Tables I-IV and a stress table")
    table.add_argument("--runs", type=int, default=4, help="seeds per cell")
    table.add_argument("--out", type=Path, default=Path("results"))
    table.add_argument("--camera", default=CameraMode.RENDERED.value, help=" or ".join(m.value for m in CameraMode))
    table.add_argument("--duration", type=positive_float(DURATION_MAX_S), default=60.0)
    table.add_argument("--jobs", type=nonnegative_int, default=0, help="worker processes (default: all cores)")
    table.add_argument("--only", help="comma-separated subset: I,II,III,IV,stress,arms,ablation")
    table.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the flights on a Dask distributed cluster (e.g. tcp://host:8786) instead of local processes",
    )
    table.add_argument("--no-roi", action="store_true", help="full-frame marker detection on every frame")
    table.add_argument(
        "--full-frame-search",
        default="budgeted",
        choices=[m.name.lower() for m in FullFrameSearch],
        help="when the ROI misses: budgeted (default, as the service), full, coarse, coarse_then_full",
    )
    compare = sub.add_parser(
        "compare", allow_abbrev=False, help="two trackers flown on the same seeds: the paired difference"
    )
    add_flight_args(compare, one_arm=False)
    compare.add_argument(
        "--arms",
        required=True,
        help="two arms, TRACKER[:LAW],TRACKER[:LAW] (e.g. svt-plus,svt:lead); the difference is the first's less "
        "the second's",
    )
    compare.add_argument("--seeds", type=int, default=4, help="seeds 0..N-1 (default 4, as svt-sim table)")
    compare.add_argument("--jobs", type=nonnegative_int, default=0, help="worker processes (default: all cores)")
    compare.add_argument("--json", action="store_true", help="print one JSON object")
    try:
        a = parser.parse_args(argv)
        if a.cmd == "run":
            return _cmd_run(a)
        if a.cmd == "compare":
            from .compare import run_compare

            return run_compare(a)
        if a.cmd == "table":
            from .table import run_tables

            return run_tables(a)
        parser.print_help()
        return 2
    except UsageError as e:
        print(f"svt-sim: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("svt-sim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
