"""`make demo`: the main job. A 60 s Ellip-1.0 flight of the full stack in real time -- the mock autopilot with its
world and rendered camera, the companion service against it over MAVLink, and a local Mosquitto if one is installed
-- then the same flight in the lockstep simulator, the metrics of both side by side, and the plot.

    python -m svt_sim.demo [--duration 60] [--scenario ellip] [--offset 1.0] [--tracker svt] [--speed-scale 1]
                           [--json] [--mcap]

With --json it prints one JSON object instead of the table: `fullstack` and `lockstep`, each with the metrics
(ae_m, ftv, loss_episodes, switches, tau_as_s, d_max_m), plus `setpoints` (rate and jitter at the autopilot),
`frame_to_setpoint_ms` and `log_path` (the full stack's CSV flight log).

--mcap records both flights as MCAP (docs/visualize.md): the service's beside its flight log in OUT/fullstack, the
simulator's as OUT/lockstep.mcap.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from companion.core.params import TrackerKind, TrackerParams
from companion.evaluation.plot import plot_run
from svt_world.scenarios import SCENARIOS

from .fullstack import FullStackConfig, run_fullstack
from .lockstep import SimConfig, open_recorder, run_flight

METRIC_KEYS = ("ae_m", "ftv", "loss_episodes", "switches", "tau_as_s", "d_max_m")


def _json_safe(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else str(v)


def _f(v: Any, fmt: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="svt-demo", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--scenario", default="ellip", choices=SCENARIOS)
    p.add_argument("--offset", type=float, default=1.0)
    p.add_argument("--tracker", default=TrackerKind.SVT.value, choices=[k.value for k in TrackerKind])
    p.add_argument("--speed-scale", type=float, default=1.0)
    p.add_argument("--out", type=Path, default=Path("out"))
    p.add_argument("--json", action="store_true", help="print one JSON object (the metrics of both runs)")
    p.add_argument("--mcap", action="store_true", help="record both flights as MCAP")
    a = p.parse_args(argv)
    if not (a.duration > 0 and a.offset > 0 and a.speed_scale > 0):
        print("svt-demo: error: --duration, --offset and --speed-scale must be > 0", file=sys.stderr)
        return 2
    out: Path = a.out
    name = f"{'Ellip' if a.scenario == 'ellip' else 'SLem'}-{a.offset:.1f} {a.tracker} x{a.speed_scale:g}"

    def say(msg: str) -> None:  # progress lines, kept off stdout's one JSON object
        print(msg, file=sys.stderr if a.json else sys.stdout, flush=True)

    say(f"full stack: mock autopilot + svt-companion, {name}, {a.duration:g} s of tracking in real time ...")
    try:
        fs = run_fullstack(
            FullStackConfig(
                scenario=a.scenario,
                offset_m=a.offset,
                tracker=a.tracker,
                speed_scale=a.speed_scale,
                duration_s=a.duration,
                out_dir=out / "fullstack",
                extra_sets=("log.mcap=true",) if a.mcap else (),
            )
        )
    except (RuntimeError, TimeoutError) as e:
        print(f"svt-demo: error: {e}", file=sys.stderr)
        return 1
    say("lockstep simulator, same flight ...")
    sim_cfg = SimConfig(
        scenario=a.scenario,
        offset_m=a.offset,
        speed_scale=a.speed_scale,
        tracker=TrackerParams(kind=TrackerKind(a.tracker), offset_m=a.offset),
        duration_s=a.duration,
    )
    recorder = None
    if a.mcap:
        recorder = open_recorder(sim_cfg, out / "lockstep.mcap")
    try:
        ls = run_flight(sim_cfg, recorder)
    finally:
        if recorder is not None:
            recorder.close()
    plot_path = out / "demo.png"
    plot_run(fs.ticks, plot_path, title=f"{name}: full stack (mock autopilot + svt-companion)")
    m, s = fs.metrics, ls.metrics
    sp = fs.setpoints
    lat = fs.service_summary.get("frame_to_setpoint_ms", {})
    if a.json:
        doc = {
            "fullstack": {k: m.get(k) for k in METRIC_KEYS},
            "lockstep": {k: s.get(k) for k in METRIC_KEYS},
            "setpoints": sp,
            "frame_to_setpoint_ms": lat,
            "log_path": str(fs.log_path),
            "plot_path": str(plot_path),
            "service_exit": fs.service_exit,
        }
        print(json.dumps(doc, sort_keys=True, default=_json_safe))
        return 0 if fs.service_exit == 0 else 1
    rows = [
        ("AE (m)", _f(m.get("ae_m"), ".3f"), _f(s.get("ae_m"), ".3f")),
        (
            "FTV",
            _f(100 * m["ftv"], ".1f") + " %" if m.get("ftv") is not None else "n/a",
            _f(100 * s["ftv"], ".1f") + " %" if s.get("ftv") is not None else "n/a",
        ),
        ("loss episodes", str(m.get("loss_episodes")), str(s.get("loss_episodes"))),
        ("switches", str(m.get("switches")), str(s.get("switches"))),
        ("tau_as (s)", _f(m.get("tau_as_s"), ".2f"), _f(s.get("tau_as_s"), ".2f")),
        ("d_max (m)", _f(m.get("d_max_m"), ".2f"), _f(s.get("d_max_m"), ".2f")),
    ]
    print(f"\n{name}, {a.duration:g} s")
    print(f"{'':16s}{'full stack':>14s}{'svt-sim':>14s}")
    for r in rows:
        print(f"{r[0]:16s}{r[1]:>14s}{r[2]:>14s}")
    print(
        f"\nsetpoints at the autopilot: {_f(sp.get('rate_hz'), '.1f')} Hz, interval median "
        f"{_f(sp.get('interval_median_ms'), '.1f')} ms, jitter (std) {_f(sp.get('jitter_std_ms'), '.1f')} ms, "
        f"p99 {_f(sp.get('interval_p99_ms'), '.1f')} ms"
    )
    print(f"frame capture -> setpoint: median {_f(lat.get('median'), '.1f')} ms, p99 {_f(lat.get('p99'), '.1f')} ms")
    print(
        f"MQTT: {len(fs.status)} status messages, {len(fs.events)} events"
        if fs.extra["mqtt"]
        else "MQTT: no mosquitto installed, ran without a broker"
    )
    final = fs.extra["mock_final"]
    print(f"service exit code {fs.service_exit}; vehicle {final['mode']}, armed {final['armed']}, {final['landed']}")
    print(f"plot: {plot_path}   flight log: {fs.log_path}")
    if a.mcap:
        print(f"recordings: {fs.log_path.with_suffix('.mcap')}, {out / 'lockstep.mcap'}")
    return 0 if fs.service_exit == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
