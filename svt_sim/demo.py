"""`make demo`: the main job. A 60 s SLem-1.0 flight of the full stack in real time -- the mock autopilot with its
world and rendered camera, the companion service against it over MAVLink, and a local Mosquitto if one is installed
-- with SVT+ and the target played 2.5x faster, so that it is lost and recovered (SVT+, turning its camera, no
longer loses the Ellip-1.0 target at 2.5x); then the same trajectory in the lockstep simulator with SVT+, the paper's
SVT and the Baseline, the metrics side by side, and the plot.

    python -m svt_sim.demo [--duration 60] [--scenario slem] [--offset 1.0] [--tracker svt-plus] [--speed-scale 2.5]
                           [--json] [--mcap]

With --json it prints one JSON object instead of the table: `fullstack` and `lockstep` (the lockstep flight with
the same tracker), each with the metrics (ae_m, ftv, loss_episodes, switches, tau_as_s, d_max_m), `lockstep_trackers`
(the metrics of the lockstep flight of each tracker), plus `setpoints` (rate and jitter at the autopilot),
`frame_to_setpoint_ms` and `log_path` (the full stack's CSV flight log).

--mcap records the full stack's flight and the lockstep flight with the same tracker as MCAP (docs/visualize.md):
the service's beside its flight log in OUT/fullstack, the simulator's as OUT/lockstep.mcap.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from companion.argtypes import DURATION_MAX_S, OneLineParser, add_version, positive_float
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
    p = OneLineParser(prog="svt-demo", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_version(p)
    p.add_argument("--duration", type=positive_float(DURATION_MAX_S), default=60.0)
    p.add_argument("--scenario", default="slem", choices=SCENARIOS)
    p.add_argument("--offset", type=positive_float(), default=1.0)
    p.add_argument("--tracker", default=TrackerKind.SVT_PLUS.value, choices=[k.value for k in TrackerKind])
    p.add_argument("--speed-scale", type=positive_float(), default=2.5)
    p.add_argument("--out", type=Path, default=Path("out"))
    p.add_argument("--json", action="store_true", help="print one JSON object (the metrics of both runs)")
    p.add_argument("--mcap", action="store_true", help="record both flights as MCAP")
    a = p.parse_args(argv)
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
    say("lockstep simulator, the same trajectory with each tracker ...")
    kinds = [TrackerKind(a.tracker)] + [k for k in TrackerKind if k.value != a.tracker]
    sims: dict[str, dict[str, Any]] = {}
    for k in kinds:
        sim_cfg = SimConfig(
            scenario=a.scenario,
            offset_m=a.offset,
            speed_scale=a.speed_scale,
            tracker=TrackerParams(kind=k, offset_m=a.offset),
            duration_s=a.duration,
        )
        recorder = None
        if a.mcap and k.value == a.tracker:
            recorder = open_recorder(sim_cfg, out / "lockstep.mcap")
        try:
            sims[k.value] = run_flight(sim_cfg, recorder).metrics
        finally:
            if recorder is not None:
                recorder.close()
    plot_path = out / "demo.png"
    plot_run(fs.ticks, plot_path, title=f"{name}: full stack (mock autopilot + svt-companion)")
    sp = fs.setpoints
    lat = fs.service_summary.get("frame_to_setpoint_ms", {})
    if a.json:
        doc = {
            "fullstack": {k: fs.metrics.get(k) for k in METRIC_KEYS},
            "lockstep": {k: sims[a.tracker].get(k) for k in METRIC_KEYS},
            "lockstep_trackers": {t: {k: m.get(k) for k in METRIC_KEYS} for t, m in sims.items()},
            "setpoints": sp,
            "frame_to_setpoint_ms": lat,
            "log_path": str(fs.log_path),
            "plot_path": str(plot_path),
            "service_exit": fs.service_exit,
        }
        print(json.dumps(doc, sort_keys=True, default=_json_safe))
        return 0 if fs.service_exit == 0 else 1
    cols = [("full stack", fs.metrics)] + [(f"svt-sim {k}", m) for k, m in sims.items()]

    def ftv(m: dict[str, Any]) -> str:
        return _f(100 * m["ftv"], ".1f") + " %" if m.get("ftv") is not None else "n/a"

    rows = [
        ("AE (m)", [_f(m.get("ae_m"), ".3f") for _, m in cols]),
        ("FTV", [ftv(m) for _, m in cols]),
        ("loss episodes", [str(m.get("loss_episodes")) for _, m in cols]),
        ("switches", [str(m.get("switches")) for _, m in cols]),
        ("tau_as (s)", [_f(m.get("tau_as_s"), ".2f") for _, m in cols]),
        ("d_max (m)", [_f(m.get("d_max_m"), ".2f") for _, m in cols]),
    ]
    print(f"\n{name}, {a.duration:g} s")
    print(f"{'':16s}" + "".join(f"{c:>20s}" for c, _ in cols))
    for label, vals in rows:
        print(f"{label:16s}" + "".join(f"{v:>20s}" for v in vals))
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
