"""`svt-bench`: how fast the lockstep simulator runs (`speed`, and `instructions` for a count that does not drift with
the machine's load) and what perception costs per frame (`latency`).

Timings are wall-clock on a shared machine: each figure is a median over repeats, and the two camera modes are
measured side by side in one run. OpenCV is held to one thread and the process to one core (where the OS allows),
so "x real time" means on one core.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from companion.argtypes import DURATION_MAX_S, OneLineParser, add_version, integer, positive_float, positive_int
from companion.argtypes import seed as seed_arg
from companion.outputs import folder_problem

from .machine import cpu_name

__all__ = ["main"]


def _one_core() -> None:
    import cv2

    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        with contextlib.suppress(OSError):
            # The last core: the first one takes most of a VM's device interrupts.
            os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})


def _machine() -> dict[str, Any]:
    """What the figures were measured on: they mean nothing without it."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "load_avg_1_5_15": [round(x, 2) for x in load],
    }


def bench_speed(duration_s: float, repeats: int, scenarios: list[tuple[str, float, float]]) -> dict[str, Any]:
    """Real-time factor (simulated s / wall s of `run_flight`, imports excluded) per scenario and camera mode.

    The repeats are interleaved (each round runs every configuration once, seed = round) so that a slow spell of a
    shared machine falls on all configurations alike rather than on one.
    """
    from svt_world.camera import CameraMode

    from .lockstep import SimConfig, run_flight

    configs = [(scen, offset, speed, mode) for scen, offset, speed in scenarios for mode in CameraMode]
    factors: dict[tuple[str, float, float, str], list[float]] = {c: [] for c in configs}
    out: dict[str, Any] = {"duration_s": duration_s, "repeats": repeats, "fps": 100, "machine_before": _machine()}
    for seed in range(repeats):
        for scen, offset, speed, mode in configs:
            cfg = SimConfig(
                scenario=scen, offset_m=offset, speed_scale=speed, camera_mode=mode, duration_s=duration_s, seed=seed
            )
            t0 = time.perf_counter()
            run_flight(cfg)
            factors[(scen, offset, speed, mode)].append(duration_s / (time.perf_counter() - t0))
    out["machine_after"] = _machine()
    out["runs"] = [
        {
            "scenario": scen,
            "offset_m": offset,
            "speed_scale": speed,
            "camera": mode,
            "realtime_factor_median": statistics.median(f),
            "realtime_factor_min": min(f),
            "realtime_factor_max": max(f),
        }
        for (scen, offset, speed, mode), f in factors.items()
    ]
    return out


def _count_instructions(duration_s: float, scale: float, camera: str, seed: int) -> int:
    """Instructions valgrind's callgrind counts for one `svt-bench _flight` process (imports included)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "callgrind.out")
        cmd = [
            "valgrind",
            "--tool=callgrind",
            f"--callgrind-out-file={out}",
            sys.executable,
            "-m",
            "svt_sim.bench",
            "_flight",
            f"--duration={duration_s}",
            f"--speed-scale={scale}",
            f"--camera={camera}",
            f"--seed={seed}",
        ]
        # One BLAS thread: idle OpenBLAS workers spin for a while after each call, and valgrind counts the spinning.
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        subprocess.run(cmd, check=True, capture_output=True, timeout=1800, env=env)
        with open(out, encoding="utf-8") as f:
            for line in f:
                if line.startswith(("summary:", "totals:")):
                    return int(line.split()[1])
    raise RuntimeError("callgrind wrote no instruction total")


def bench_instructions(scale: float, camera: str, seed: int) -> dict[str, Any]:
    """Instructions per simulated second: a 12 s flight less a 2 s one, so that start-up cancels. Unlike wall time
    this does not drift with what else the machine runs: the figure to compare two versions of the code by."""
    short, long = 2.0, 12.0
    n_short = _count_instructions(short, scale, camera, seed)
    n_long = _count_instructions(long, scale, camera, seed)
    return {
        "camera": camera,
        "speed_scale": scale,
        "seed": seed,
        "instructions_per_sim_s": (n_long - n_short) / (long - short),
        "flights_s": [short, long],
        "machine": _machine(),
    }


SOAK_MINUTES_MAX = 24 * 60.0  # a soak runs in real time: a day at the most
LIVE_CONFIGS = ("no recorder", "no client", "reading client", "stalled client")


def _live_flight(config: str, duration_s: float, out_dir: Path) -> dict[str, Any]:
    """One real-time flight of the full stack (mock + service) with the recorder and live view as `config` says;
    the setpoint intervals at the autopilot over `duration_s` of tracking, and the service's capture -> setpoint."""
    from companion.recording import TOPICS

    from .fullstack import fly, interval_stats
    from .live_client import ReadingClient, live_client
    from .mosquitto import free_port

    port = free_port()
    sets = [] if config == "no recorder" else ["log.mcap=true", f"foxglove.port={port}"]
    with fly(out_dir, sets, mqtt=False) as f, contextlib.ExitStack() as clients:
        counts: dict[str, int] = {}
        if config == "reading client":
            counts = clients.enter_context(ReadingClient(port, list(TOPICS))).counts
        elif config == "stalled client":  # subscribes to everything, then never reads
            c = clients.enter_context(live_client(port, rcvbuf_bytes=4096))
            c.handshake(set(TOPICS))
            c.subscribe(list(TOPICS))
        t0 = time.monotonic()
        time.sleep(duration_s)
        t1 = time.monotonic()
        sp = interval_stats([t for t in f.mock.control(f"setpoint_times {t0}")["t_mono_s"] if t <= t1])
        received = dict(counts)
    log_text = (out_dir / "service.log").read_text(errors="replace") if (out_dir / "service.log").exists() else ""
    summaries = sorted(out_dir.glob("flight-*.summary.json"))
    summ = json.loads(summaries[-1].read_text(encoding="utf-8")) if summaries else {}
    return {
        "config": config,
        "setpoints": sp,
        "frame_to_setpoint_ms": summ.get("frame_to_setpoint_ms"),
        "tick_interval_ms": summ.get("tick_interval_ms"),
        "process_cpu_s": summ.get("process_cpu_s"),
        "ticks": summ.get("ticks"),
        "recording": summ.get("recording"),
        "received": received,
        "client_backed_up": "outbox for client" in log_text,  # the SDK's note that a client's backlog was full
        "client_let_go": "took nothing for" in log_text,  # the relay's, after relay.stall_s without progress
    }


def bench_live(duration_s: float, rounds: int) -> dict[str, Any]:
    """Tick jitter and capture -> setpoint latency with the live view: no recorder, the recorder and server with no
    client, a client reading everything, a client that subscribes to everything and never reads. Rounds interleave
    the configurations (as `speed` does) so that a slow spell of the machine falls on all of them alike."""
    out: dict[str, Any] = {"duration_s": duration_s, "rounds": rounds, "machine_before": _machine()}
    runs: dict[str, list[dict[str, Any]]] = {c: [] for c in LIVE_CONFIGS}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for c in LIVE_CONFIGS:
                try:
                    runs[c].append(_live_flight(c, duration_s, Path(tmp) / f"{r}-{c.replace(' ', '-')}"))
                except (RuntimeError, TimeoutError) as e:  # a flight that never started tracking: say so, go on
                    runs[c].append({"config": c, "error": str(e)})
    out["machine_after"] = _machine()

    def med(c: str, get: Any) -> float | None:
        vals = [v for v in (get(x) for x in runs[c] if "error" not in x) if v is not None]
        return statistics.median(vals) if vals else None

    out["summary"] = {
        c: {
            "jitter_std_ms": med(c, lambda x: x["setpoints"]["jitter_std_ms"]),
            "interval_p99_ms": med(c, lambda x: x["setpoints"]["interval_p99_ms"]),
            "rate_hz": med(c, lambda x: x["setpoints"]["rate_hz"]),
            "latency_median_ms": med(c, lambda x: (x["frame_to_setpoint_ms"] or {}).get("median")),
            "latency_p99_ms": med(c, lambda x: (x["frame_to_setpoint_ms"] or {}).get("p99")),
            # the service's CPU time per tick over its whole run (all its threads), ms
            "cpu_ms_per_tick": med(c, lambda x: 1000 * x["process_cpu_s"] / x["ticks"] if x.get("ticks") else None),
            "flights": sum("error" not in x for x in runs[c]),
            "failed": sum("error" in x for x in runs[c]),
        }
        for c in LIVE_CONFIGS
    }
    out["runs"] = runs
    return out


def _machine_line(res: dict[str, Any], tail: str, used: str = "") -> str:
    m0, m1 = res["machine_before"], res["machine_after"]
    return (
        f"{m0['cpu']}, {m0['cores']} cores, Python {m0['python']}{', ' + used if used else ''}; load average "
        f"{m0['load_avg_1_5_15'][0]} before, {m1['load_avg_1_5_15'][0]} after{tail}"
    )


def main(argv: list[str] | None = None) -> int:
    from svt_world.camera import CameraMode

    p = OneLineParser(prog="svt-bench", description=__doc__, allow_abbrev=False)
    add_version(p)
    sub = p.add_subparsers(dest="cmd", metavar="command", required=True, parser_class=OneLineParser)
    sp = sub.add_parser("speed", help="lockstep simulator speed, rendered and geometric camera, one core")
    sp.add_argument("--duration", type=positive_float(DURATION_MAX_S), default=20.0)
    sp.add_argument("--repeats", type=positive_int, default=5)
    sp.add_argument("--json", action="store_true")
    ins = sub.add_parser("instructions", help="instructions per simulated second under valgrind (noise-free)")
    ins.add_argument("--speed-scale", type=positive_float(), default=1.0)
    ins.add_argument("--camera", default=CameraMode.GEOMETRIC.value, choices=[m.value for m in CameraMode])
    ins.add_argument("--seed", type=seed_arg, default=0)
    ins.add_argument("--json", action="store_true")
    fl = sub.add_parser("_flight")  # one flight and nothing else: what `instructions` runs under valgrind
    fl.add_argument("--duration", type=positive_float(DURATION_MAX_S), required=True)
    fl.add_argument("--speed-scale", type=positive_float(), required=True)
    fl.add_argument("--camera", required=True, choices=[m.value for m in CameraMode])
    fl.add_argument("--seed", type=seed_arg, required=True)
    lat = sub.add_parser("latency", help="per-frame perception cost: full-frame detectMarkers vs the pipeline")
    lat.add_argument("--frames", type=integer(10), default=2000)
    lat.add_argument("--json", action="store_true")
    lat.add_argument("--seed", type=seed_arg, default=0)
    lv = sub.add_parser("live", help="tick jitter and capture -> setpoint latency with Foxglove clients (real time)")
    lv.add_argument("--duration", type=positive_float(DURATION_MAX_S), default=30.0, help="s of tracking per flight")
    lv.add_argument("--rounds", type=positive_int, default=2)
    lv.add_argument("--json", action="store_true")
    so = sub.add_parser("soak", help="the full stack under a seeded schedule of combined faults; invariants checked")
    so.add_argument("--minutes", type=positive_float(SOAK_MINUTES_MAX), default=60.0)
    so.add_argument("--seed", type=seed_arg, default=0)
    so.add_argument("--out", default="out/soak", help="directory for the runs' logs, the report and the timeline")
    so.add_argument("--json", action="store_true", help="print the report as one JSON object")
    a = p.parse_args(argv)
    if a.cmd == "live":
        if a.duration <= 0 or a.rounds < 1:
            print("svt-bench: error: --duration must be > 0 and --rounds >= 1", file=sys.stderr)
            return 2
        try:
            res = bench_live(a.duration, a.rounds)
        except (RuntimeError, TimeoutError, OSError) as e:
            print(f"svt-bench: error: {e}", file=sys.stderr)
            return 1
        if a.json:
            print(json.dumps(res))
        else:
            print(_machine_line(res, f"; {a.rounds} rounds of {a.duration:g} s flights, medians"))

            def f(v: Any) -> str:
                return "n/a" if v is None else f"{v:.2f}"

            print(
                f"{'':16s}{'jitter (std)':>14s}{'interval p99':>14s}{'latency med':>13s}{'latency p99':>13s}"
                f"{'CPU/tick':>12s}"
            )
            for c, r in res["summary"].items():
                print(
                    f"{c:16s}{f(r['jitter_std_ms']):>11s} ms{f(r['interval_p99_ms']):>11s} ms"
                    f"{f(r['latency_median_ms']):>10s} ms{f(r['latency_p99_ms']):>10s} ms"
                    f"{f(r['cpu_ms_per_tick']):>9s} ms  ({r['flights']} flights"
                    + (f", {r['failed']} failed to start tracking)" if r["failed"] else ")")
                )
        return 0
    if a.cmd == "speed":
        if a.duration <= 0 or a.repeats < 1:
            print("svt-bench: error: --duration must be > 0 and --repeats >= 1", file=sys.stderr)
            return 2
        _one_core()
        res = bench_speed(a.duration, a.repeats, [("ellip", 1.0, 1.0), ("ellip", 1.0, 3.0)])
        if a.json:
            print(json.dumps(res))
        else:
            print(_machine_line(res, "", "one core used"))
            for r in res["runs"]:
                print(
                    f"{r['scenario']}-{r['offset_m']:.1f} x{r['speed_scale']:g} {r['camera']:9s} "
                    f"{r['realtime_factor_median']:6.1f}x real time (median of {a.repeats}, "
                    f"{r['realtime_factor_min']:.1f}-{r['realtime_factor_max']:.1f}x)"
                )
        return 0
    if a.cmd == "instructions":
        if shutil.which("valgrind") is None:
            print("svt-bench: error: valgrind is not installed (Debian: apt install valgrind)", file=sys.stderr)
            return 2
        try:
            res = bench_instructions(a.speed_scale, a.camera, a.seed)
        except (subprocess.SubprocessError, RuntimeError, OSError) as e:
            print(f"svt-bench: error: the flight under valgrind failed: {e}", file=sys.stderr)
            return 1
        if a.json:
            print(json.dumps(res))
        else:
            print(
                f"ellip-1.0 x{a.speed_scale:g} {a.camera}: {res['instructions_per_sim_s'] / 1e6:.1f} M instructions "
                f"per simulated second (seed {a.seed}; 12 s flight less 2 s)"
            )
        return 0
    if a.cmd == "_flight":
        from .lockstep import SimConfig, run_flight

        run_flight(SimConfig(camera_mode=a.camera, duration_s=a.duration, speed_scale=a.speed_scale, seed=a.seed))
        return 0
    if a.cmd == "latency":
        from .latency import run_latency_bench

        _one_core()
        res = run_latency_bench(a.frames, a.seed)
        print(json.dumps(res) if a.json else json.dumps(res, indent=1))
        return 0
    if a.cmd == "soak":
        return _soak(a.minutes, a.seed, a.out, a.json)
    p.print_help()
    return 2


def _soak(minutes: float, seed: int, out: str, as_json: bool) -> int:
    from pathlib import Path

    from .mosquitto import mosquitto_available
    from .soak import plot_timeline, run_soak, table

    if not (math.isfinite(minutes) and 0.5 <= minutes <= 24 * 60):
        print("svt-bench: error: --minutes must be within [0.5, 1440]", file=sys.stderr)
        return 2
    if not mosquitto_available():
        print("svt-bench: error: mosquitto is not installed (Debian: apt install mosquitto)", file=sys.stderr)
        return 2
    out_dir = Path(out)
    if out_dir.is_dir() and any(out_dir.iterdir()):
        # the restarter appends to each run's service.log: an earlier soak's lines would be checked as this one's
        print(
            f"svt-bench: error: --out {out} already holds files (an earlier soak?): remove it or choose another",
            file=sys.stderr,
        )
        return 2
    why = folder_problem(out_dir)
    if why is not None:
        print(f"svt-bench: error: --out {out}: cannot write there: {why}", file=sys.stderr)
        return 2
    progress = open(out_dir / "soak.log", "a", buffering=1)  # noqa: SIM115 (closed below)
    try:
        res = run_soak(minutes, seed, out_dir, log=lambda s: print(s, file=progress))
    except (RuntimeError, OSError, TimeoutError) as e:  # a broker or mock that cannot start, a full disk
        print(f"svt-bench: error: the soak could not run: {e}", file=sys.stderr)
        return 1
    finally:
        progress.close()
    report = res.report
    png = out_dir / "timeline.png"
    with contextlib.suppress(ImportError):
        plot_timeline(res.timeline, png)
        report["timeline_png"] = str(png)
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    (out_dir / "timeline.json").write_text(json.dumps(res.timeline))
    print(json.dumps(report) if as_json else table(report))
    return 1 if report["violations"] else 0


if __name__ == "__main__":
    sys.exit(main())
