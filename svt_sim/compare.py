"""`svt-sim compare`: two trackers flown on the same seeds of one flight, and the paired difference of AE and FTV.

A table's cell is the mean of four seeds; whether one arm beats another there can be the seeds' luck. This flies
both arms on seeds 0..N-1 (each flight exactly `svt-sim run --seed S` with that arm) and reports the mean paired
difference with its 95 % confidence interval (companion/evaluation/paired.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from typing import Any

from companion.evaluation.paired import PairedDifference, paired_difference

from .cli import UsageError, _jsonable, build_config, check_target_csv
from .lockstep import SimConfig, run_flight
from .machine import cpu_name
from .table import run_spawned

__all__ = ["parse_arm", "run_compare"]


def parse_arm(spec: str) -> tuple[str, str | None]:
    """'svt-plus' or 'svt:lead' -> (tracker, law or None for the tracker's default)."""
    tracker, _, law = spec.strip().partition(":")
    if not tracker:
        raise UsageError(f"--arms: an arm is TRACKER[:LAW], got {spec!r}")
    return tracker, law or None


def _fly(job: tuple[int, int, SimConfig]) -> tuple[int, int, dict[str, Any]]:
    import cv2

    cv2.setNumThreads(1)  # one core per worker process
    arm, seed, cfg = job
    return arm, seed, run_flight(cfg).summary()


def _interval(p: PairedDifference, scale: float, fmt: str) -> str:
    if p.lo is None or p.hi is None:
        return "no interval from one seed"
    return f"95 % CI [{scale * p.lo:{fmt}}, {scale * p.hi:{fmt}}], sd {scale * (p.sd or 0.0):{fmt.lstrip('+')}}"


def run_compare(a: argparse.Namespace) -> int:
    specs = [s for s in a.arms.split(",") if s.strip()]
    if len(specs) != 2:
        raise UsageError(f"--arms takes two arms, TRACKER[:LAW],TRACKER[:LAW]; got {a.arms!r}")
    if a.seeds < 1:
        raise UsageError(f"--seeds must be >= 1, got {a.seeds}")
    if a.jobs < 0:
        raise UsageError(f"--jobs must be >= 0, got {a.jobs}")
    arms: list[SimConfig] = []
    for spec in specs:
        tracker, law = parse_arm(spec)
        arms.append(build_config(argparse.Namespace(**{**vars(a), "tracker": tracker, "visual_law": law, "seed": 0})))
    check_target_csv(a)
    jobs = [(i, seed, replace(cfg, seed=seed)) for seed in range(a.seeds) for i, cfg in enumerate(arms)]
    t0 = time.monotonic()
    runs: dict[tuple[int, int], dict[str, Any]] = {}
    try:
        for arm, seed, summary in run_spawned(_fly, jobs, a.jobs or os.cpu_count() or 1):
            runs[(arm, seed)] = summary
    except ValueError as e:  # a flight refused its configuration
        raise UsageError(str(e)) from None
    elapsed = time.monotonic() - t0
    seeds = list(range(a.seeds))
    names = [f"{c.tracker.kind.value} ({c.tracker.law.value})" for c in arms]
    ae = paired_difference([runs[(0, s)]["ae_m"] for s in seeds], [runs[(1, s)]["ae_m"] for s in seeds])
    ftv = paired_difference([runs[(0, s)]["ftv"] for s in seeds], [runs[(1, s)]["ftv"] for s in seeds])
    cfg = arms[0]
    what = f"{cfg.name} x{cfg.speed_scale:g}, {cfg.camera_mode.value} camera, {cfg.duration_s:g} s, seeds 0-{seeds[-1]}"
    if a.json:
        out = {
            "flight": what,
            "arms": names,
            "runs": [[runs[(i, s)] for s in seeds] for i in range(2)],
            "ae_m": vars(ae),
            "ftv": vars(ftv),
            "machine": cpu_name(),
            "wall_time_s": elapsed,
        }
        print(json.dumps(_jsonable(out), sort_keys=True))
        return 0
    print(what)
    print(f"seed  {names[0]:>24s}  {names[1]:>24s}")
    for seed in seeds:
        r0, r1 = runs[(0, seed)], runs[(1, seed)]
        cols = "  ".join(f"{r['ae_m']:12.3f} m {100 * r['ftv']:6.1f} %" for r in (r0, r1))
        print(f"{seed:4d}  {cols}")
    print(
        f"AE:  {ae.mean_a:.3f} against {ae.mean_b:.3f} m, paired difference {ae.diff:+.3f} m "
        f"({_interval(ae, 1.0, '+.3f')})"
    )
    print(
        f"FTV: {100 * ftv.mean_a:.1f} against {100 * ftv.mean_b:.1f} %, paired difference {100 * ftv.diff:+.1f} "
        f"points ({_interval(ftv, 100.0, '+.1f')})"
    )
    print(f"{len(jobs)} flights in {elapsed:.0f} s on {cpu_name()}", file=sys.stderr)
    return 0
