"""`svt-sim table`: the paper's Tables I-IV in simulation, plus a stress table, run in parallel processes.

Every cell is the mean over `--runs` seeds. Runs shared between tables (for example Table II's vmax = 1.0 rows are
Table I's) are flown once. Output: `tables.md` (Markdown, with the paper's hardware numbers beside ours for
comparison only), `runs.json` (every run's metrics and the machine), and figures.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from tqdm import tqdm

from companion.core.observer import FullFrameSearch
from companion.core.params import TargetModelParams, TrackerKind, TrackerParams, VisualLaw
from companion.outputs import folder_problem
from svt_world.camera import CameraMode

from .lockstep import SimConfig, run_flight
from .machine import cpu_name

__all__ = ["Cell", "run_spawned", "run_tables"]

T = TypeVar("T")
R = TypeVar("R")

# Paper, Table I (hardware, vmax 1 m/s, 4 runs): AE SVT, AE base, FTV SVT, FTV base. For comparison only.
PAPER_T1 = {
    "Ellip-1.0": (0.54, 0.98, 85.8, 25.3),
    "Ellip-1.5": (0.42, 0.56, 93.9, 52.0),
    "Ellip-2.0": (0.36, 0.34, 98.7, 84.7),
    "SLem-1.0": (1.80, 1.29, 43.0, 5.2),
    "SLem-1.5": (0.80, 0.84, 65.5, 27.2),
    "SLem-2.0": (0.33, 0.33, 96.2, 88.3),
}
# Paper, Table II: (scenario, vmax) -> AE, FTV
PAPER_T2 = {
    ("Ellip-1.0", 0.1): (1.27, 88.3),
    ("Ellip-1.0", 0.5): (0.66, 84.4),
    ("Ellip-1.0", 1.0): (0.54, 85.8),
    ("SLem-1.5", 0.1): (1.25, 58.4),
    ("SLem-1.5", 0.5): (1.07, 47.7),
    ("SLem-1.5", 1.0): (0.81, 65.5),
}
SCEN = [("ellip", 1.0), ("ellip", 1.5), ("ellip", 2.0), ("slem", 1.0), ("slem", 1.5), ("slem", 2.0)]
STRESS_SCEN = [("ellip", 1.0), ("slem", 1.0), ("ellip", 1.5), ("slem", 1.5)]
STRESS_SPEEDS = (1.0, 2.0, 3.0)
T2_VMAX = (0.1, 0.5, 1.0)
TABLES = ("I", "II", "III", "IV", "stress", "arms", "ablation")
T3_TR = (0.75, 1.5, 2.5)
# At the paper's speed our simulated pursuer never loses the target (Table I), so vmax, t_R and the recovery have
# nothing to act on; Tables II-IV play the target faster, where recoveries happen.
# Table II's rows: (scenario, offset, speed); SLem-1.5 keeps the target in view at x2, so it runs at x3.
T2_ROWS = (("ellip", 1.0, 2.0), ("slem", 1.5, 3.0))
# Table III's rows: (scenario, offset, vmax, speed). Ellip-1.5 keeps the target in view at x2, so it runs at x3.
T3_ROWS = (("ellip", 1.5, 1.0, 3.0), ("ellip", 1.0, 0.5, 2.0), ("ellip", 1.0, 1.0, 2.0))


# The arms of the SVT+ comparison (docs/svt-plus.md): (tracker, visual law); and the ablation arms, each switching
# one of SVT+'s mechanisms on or off: "paper-no-yaw" is its loss decision alone, "paper" the decision and yaw on the
# paper's law, "paper-fixed-shaper" SVT without the envelope (the shaper at the former fixed 3 m/s^2 and 15 m/s^3),
# "lead-no-yaw" SVT+ with everything but yaw ("-no-yaw": tracker.yaw_max_deg = 0, the heading held).
ARMS = (("baseline", "paper"), ("baseline", "lead"), ("svt", "paper"), ("svt", "lead"), ("svt-plus", "lead"))
ABLATION_ARMS = (
    ("svt-plus", "paper-no-yaw"),
    ("svt-plus", "paper"),
    ("svt", "paper-fixed-shaper"),
    ("svt-plus", "lead-no-yaw"),
)
NO_YAW = "-no-yaw"
ARM_SPEEDS = (1.0, 2.0, 3.0)
ABLATION_SPEEDS = (3.0,)
FIXED_SHAPER = ((3.0, 3.0, 3.0), (15.0, 15.0, 15.0))


@dataclass(frozen=True)
class Cell:
    scenario: str
    offset_m: float
    tracker: str = "svt"
    speed_scale: float = 1.0
    vmax_m_s: float = 1.0
    t_recovery_s: float = 1.5
    law: str = "paper"  # or "lead"; "paper-fixed-shaper": the paper's law with the former fixed shaper limits

    @property
    def arm(self) -> str:
        return f"{self.tracker} ({self.law})"

    @property
    def name(self) -> str:
        return f"{'Ellip' if self.scenario == 'ellip' else 'SLem'}-{self.offset_m:.1f}"


Job = tuple["Cell", int, str, float, bool, str]


def _run_one(job: Job) -> dict[str, Any]:
    import cv2

    cv2.setNumThreads(1)  # one core per worker process
    cell, seed, camera, duration, use_roi, full_frame = job
    fixed = cell.law == "paper-fixed-shaper"
    no_yaw = cell.law.endswith(NO_YAW)
    law = VisualLaw.PAPER if fixed else VisualLaw(cell.law.removesuffix(NO_YAW))
    cfg = SimConfig(
        scenario=cell.scenario,
        offset_m=cell.offset_m,
        speed_scale=cell.speed_scale,
        tracker=TrackerParams(
            kind=TrackerKind(cell.tracker),
            offset_m=cell.offset_m,
            vmax_axis_m_s=cell.vmax_m_s,
            visual_law=law,
            **({"yaw_max_deg": 0.0} if no_yaw else {}),
        ),
        shaper_a_max_m_s2=FIXED_SHAPER[0] if fixed else None,
        shaper_j_max_m_s3=FIXED_SHAPER[1] if fixed else None,
        target_model=TargetModelParams(t_recovery_s=cell.t_recovery_s),
        camera_mode=CameraMode(camera),
        use_roi=use_roi,
        full_frame_search=FullFrameSearch[full_frame.upper()],
        duration_s=duration,
        seed=seed,
    )
    res = run_flight(cfg)
    out = res.summary()
    out["cell"] = cell.__dict__
    return out


def _cells(only: set[str]) -> list[Cell]:
    cells: list[Cell] = []
    if "I" in only or "IV" in only:
        cells += [Cell(s, o, tr) for s, o in SCEN for tr in ("svt", "baseline")]
    if "II" in only:
        cells += [Cell(s, o, vmax_m_s=v, speed_scale=x) for s, o, x in T2_ROWS for v in T2_VMAX]
    if "III" in only or "IV" in only:
        for s, o, v, x in T3_ROWS:
            cells += [Cell(s, o, vmax_m_s=v, t_recovery_s=tr, speed_scale=x) for tr in T3_TR]
    if "stress" in only:
        cells += [
            Cell(s, o, tr, speed_scale=x) for s, o in STRESS_SCEN for x in STRESS_SPEEDS for tr in ("svt", "baseline")
        ]
    if "arms" in only:
        cells += [Cell(s, o, tr, speed_scale=x, law=law) for s, o in SCEN for x in ARM_SPEEDS for tr, law in ARMS]
    if "ablation" in only:
        cells += [
            Cell(s, o, tr, speed_scale=x, law=law)
            for s, o in SCEN
            for x in ABLATION_SPEEDS
            for tr, law in ABLATION_ARMS
        ]
    seen: dict[Cell, None] = {}
    for c in cells:
        seen.setdefault(c, None)
    return list(seen)


def _mean(runs: list[dict[str, Any]], key: str) -> float:
    vals = [r[key] for r in runs if r.get(key) is not None and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else math.nan


def _f(v: float | None, fmt: str = ".2f") -> str:
    return "n/a" if v is None or not math.isfinite(v) else format(v, fmt)


def _machine() -> str:
    py, system = platform.python_version(), f"{platform.system()} {platform.release()}"
    return f"{cpu_name()}, {os.cpu_count()} cores, Python {py}, {system}"


def run_spawned(fn: Callable[[T], R], jobs: Iterable[T], n_workers: int) -> Iterator[R]:
    """fn over jobs in `n_workers` local processes, results in completion order (`svt-sim table` and `compare`)."""
    # Spawned, not forked: a fork of a process with threads (a test runner's, Dask's) can leave a worker waiting
    # forever on a lock that was held at the fork (seen: both workers of a table stuck on a futex)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
        futs = [pool.submit(fn, j) for j in jobs]
        for fut in as_completed(futs):
            yield fut.result()


def _run_dask(jobs: list[Job], address: str) -> Iterator[dict[str, Any]]:
    """The same jobs on a Dask distributed cluster; its workers need this package installed (pip install
    '.[cluster]'). Every job carries its own seed, so the results equal a local run's."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise TableError("--scheduler needs the 'distributed' package: pip install '.[cluster]'") from None
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError, ValueError) as e:
        raise TableError(f"cannot reach the Dask scheduler at {address!r}: {e}") from None
    try:
        futs = client.map(_run_one, jobs, pure=False)
        for fut in dask_completed(futs):
            yield fut.result()
    finally:
        client.close()


class TableError(Exception):
    """Bad input or an unreachable cluster: printed as one line, exit code 2."""


def run_tables(a: argparse.Namespace) -> int:
    if a.only is not None and not a.only.strip(","):
        print(f"svt-sim: error: --only names no table ({', '.join(TABLES)})", file=sys.stderr)
        return 2
    only = set((a.only or ",".join(TABLES)).split(",")) - {""}
    unknown = only - set(TABLES)
    if unknown:
        print(f"svt-sim: error: unknown table(s) {', '.join(sorted(unknown))} ({', '.join(TABLES)})", file=sys.stderr)
        return 2
    if a.runs < 1:
        print(f"svt-sim: error: --runs must be >= 1, got {a.runs}", file=sys.stderr)
        return 2
    if a.camera not in {m.value for m in CameraMode}:
        choices = " or ".join(m.value for m in CameraMode)
        print(f"svt-sim: error: unknown camera {a.camera!r} ({choices})", file=sys.stderr)
        return 2
    why = folder_problem(a.out)  # the results folder before the flights: found unwritable after them, they are lost
    if why is not None:
        print(f"svt-sim: error: --out {a.out}: cannot write there: {why}", file=sys.stderr)
        return 2
    cells = _cells(only)
    use_roi = not getattr(a, "no_roi", False)
    full_frame = getattr(a, "full_frame_search", "budgeted")
    jobs = [(c, seed, a.camera, a.duration, use_roi, full_frame) for c in cells for seed in range(a.runs)]
    n_workers = a.jobs or os.cpu_count() or 1
    scheduler = getattr(a, "scheduler", None)
    results: dict[Cell, list[dict[str, Any]]] = {c: [] for c in cells}
    t0 = time.monotonic()
    stream = _run_dask(jobs, scheduler) if scheduler else run_spawned(_run_one, jobs, n_workers)
    try:
        for r in tqdm(stream, total=len(jobs), unit="run", file=sys.stderr):
            results[Cell(**r["cell"])].append(r)
    except TableError as e:
        print(f"svt-sim: error: {e}", file=sys.stderr)
        return 2
    for rs in results.values():
        rs.sort(key=lambda r: r["seed"])  # completion order differs between runs; the stored order does not
    elapsed = time.monotonic() - t0
    where = f"on the Dask cluster at {scheduler}" if scheduler else f"with {n_workers} worker processes"
    a.out.mkdir(parents=True, exist_ok=True)
    cmd = "svt-sim table " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "svt-sim table"
    header = (
        f"Generated by `{cmd}` ({a.runs} seeds per cell, {a.camera} camera, "
        f"{f'ROI ({full_frame} fallback)' if use_roi else 'full-frame'} marker detection, {a.duration:g} s flights) "
        f"on {_machine()}, {elapsed / 60:.1f} min {where}.\n"
    )
    md = [header]
    md += _table_sections(results, only)
    (a.out / "tables.md").write_text("\n".join(md) + "\n")
    flat = [r for rs in results.values() for r in rs]
    (a.out / "runs.json").write_text(
        json.dumps({"machine": _machine(), "command": cmd, "runs": _clean(flat)}, indent=1)
    )
    _plots(results, a.out)
    print((a.out / "tables.md").read_text())
    return 0


def _clean(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


def _get(results: dict[Cell, list[dict[str, Any]]], cell: Cell) -> list[dict[str, Any]]:
    return results.get(cell, [])


def _table_sections(results: dict[Cell, list[dict[str, Any]]], only: set[str]) -> list[str]:
    out: list[str] = []
    if "I" in only:
        out += [
            "### Table I: SVT against the Baseline (vmax 1 m/s, target at the paper's speed)",
            "",
            "| scenario | AE SVT (m) | AE base (m) | FTV SVT | FTV base | switches SVT | paper AE SVT / base "
            "| paper FTV SVT / base |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for s, o in SCEN:
            sv, bl = _get(results, Cell(s, o, "svt")), _get(results, Cell(s, o, "baseline"))
            name = Cell(s, o).name
            p = PAPER_T1[name]
            out.append(
                f"| {name} | {_f(_mean(sv, 'ae_m'))} | {_f(_mean(bl, 'ae_m'))} | "
                f"{_f(100 * _mean(sv, 'ftv'), '.1f')}% | "
                f"{_f(100 * _mean(bl, 'ftv'), '.1f')}% | {_f(_mean(sv, 'switches'), '.1f')} | {p[0]} / {p[1]} | "
                f"{p[2]}% / {p[3]}% |"
            )
        out.append("")
    if "II" in only:
        out += [
            "### Table II: tracking rate vmax (SVT)",
            "",
            "| scenario | speed | vmax (m/s) | AE (m) | FTV | switches | paper AE (x1) | paper FTV (x1) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for s, o, x in T2_ROWS:
            for v in T2_VMAX:
                rs = _get(results, Cell(s, o, vmax_m_s=v, speed_scale=x))
                pa = PAPER_T2[(Cell(s, o).name, v)]
                out.append(
                    f"| {Cell(s, o).name} | x{x:g} | {v} | {_f(_mean(rs, 'ae_m'))} | "
                    f"{_f(100 * _mean(rs, 'ftv'), '.1f')}% | "
                    f"{_f(_mean(rs, 'switches'), '.1f')} | {pa[0]} | {pa[1]}% |"
                )
        out.append("")
    if "III" in only:
        out += [
            "### Table III: maximum recovery distance d_max, varied through t_R (SVT)",
            "",
            "| scenario | speed | vmax (m/s) | t_R (s) | d_max (m) | AE (m) | FTV | recoveries | reach misses |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for s, o, v, x in T3_ROWS:
            for tr in T3_TR:
                rs = _get(results, Cell(s, o, vmax_m_s=v, t_recovery_s=tr, speed_scale=x))
                out.append(
                    f"| {Cell(s, o).name} | x{x:g} | {v} | {tr} | {_f(_mean(rs, 'd_max_m'))} | "
                    f"{_f(_mean(rs, 'ae_m'))} | "
                    f"{_f(100 * _mean(rs, 'ftv'), '.1f')}% | {_f(_mean(rs, 'loss_episodes'), '.1f')} | "
                    f"{_f(_mean(rs, 'reach_misses'), '.1f')} |"
                )
        out.append("")
    if "IV" in only:
        out += [
            "### Table IV: average stable dwell time tau_as (every SVT run with k >= 2 recoveries, sorted)",
            "",
            "| scenario | speed | t_R (s) | d_max (m) | tau_as (s) | AE (m) | FTV | Theorem 1 condition |",
            "|---|---|---|---|---|---|---|---|",
        ]
        rows = [
            r
            for c, rs in results.items()
            if c.tracker == "svt"
            for r in rs
            if r.get("tau_as_s") not in (None,) and math.isfinite(r["tau_as_s"])
        ]
        rows.sort(key=lambda r: -r["tau_as_s"])
        for r in rows[:16]:
            c = r["cell"]
            cond = r.get("theorem_holds")
            out.append(
                f"| {Cell(c['scenario'], c['offset_m']).name} | x{c['speed_scale']:g} | {c['t_recovery_s']} | "
                f"{_f(r.get('d_max_m'))} | {_f(r['tau_as_s'])} | {_f(r['ae_m'], '.3f')} | {100 * r['ftv']:.1f}% | "
                f"{'holds' if cond else ('fails' if cond is not None else 'n/a')} |"
            )
        out.append("")
    if "stress" in only:
        out += [
            "### Stress: the target played faster (vmax 1 m/s)",
            "",
            "| scenario | speed | AE SVT (m) | AE base (m) | FTV SVT | FTV base | FTV gain (points) |",
            "|---|---|---|---|---|---|---|",
        ]
        for s, o in STRESS_SCEN:
            for x in STRESS_SPEEDS:
                sv = _get(results, Cell(s, o, "svt", speed_scale=x))
                bl = _get(results, Cell(s, o, "baseline", speed_scale=x))
                fs, fb = 100 * _mean(sv, "ftv"), 100 * _mean(bl, "ftv")
                out.append(
                    f"| {Cell(s, o).name} | x{x:g} | {_f(_mean(sv, 'ae_m'))} | {_f(_mean(bl, 'ae_m'))} | "
                    f"{_f(fs, '.1f')}% | {_f(fb, '.1f')}% | {_f(fs - fb, '+.1f')} |"
                )
        out.append("")
    if "arms" in only or "ablation" in only:
        out += _arms_section(results)
    viol = sum(r.get("geofence_violations", 0) for rs in results.values() for r in rs)
    out.append(f"Geofence violations over all {sum(len(v) for v in results.values())} runs: {viol}.")
    return out


def _arms_section(results: dict[Cell, list[dict[str, Any]]]) -> list[str]:
    """SVT+ against the four reference arms, per scenario and speed, with the issue's acceptance test per cell:
    FTV >= best of the others - 1 point and AE <= best of the others + 0.02 m."""
    others = [a for a in ARMS if a[0] != "svt-plus"]
    head = " | ".join(f"AE / FTV {tr} ({law})" for tr, law in ARMS)
    out = [
        "### SVT+ against the Baseline and SVT, each with the paper's and the lead law (vmax 1 m/s)",
        "",
        f"| scenario | speed | {head} | SVT+ wins the cell |",
        "|---|---|" + "---|" * len(ARMS) + "---|",
    ]
    for x in ARM_SPEEDS:
        for s, o in SCEN:
            cells = {arm: _get(results, Cell(s, o, arm[0], speed_scale=x, law=arm[1])) for arm in ARMS}
            if not all(cells.values()):
                continue
            ae = {arm: _mean(rs, "ae_m") for arm, rs in cells.items()}
            ftv = {arm: 100 * _mean(rs, "ftv") for arm, rs in cells.items()}
            plus = ARMS[-1]
            best_ae = min(ae[a] for a in others)
            best_ftv = max(ftv[a] for a in others)
            ok_ae, ok_ftv = ae[plus] <= best_ae + 0.02, ftv[plus] >= best_ftv - 1.0
            verdict = (
                "yes"
                if ok_ae and ok_ftv
                else (
                    "no: "
                    + ", ".join(
                        m
                        for m, ok in (
                            (f"AE {ae[plus] - best_ae:+.2f} m", ok_ae),
                            (f"FTV {ftv[plus] - best_ftv:+.1f} pt", ok_ftv),
                        )
                        if not ok
                    )
                )
            )
            row = " | ".join(f"{_f(ae[a])} / {_f(ftv[a], '.1f')}%" for a in ARMS)
            out.append(f"| {Cell(s, o).name} | x{x:g} | {row} | {verdict} |")
    out.append("")
    abl = [(s, o, x) for s, o in SCEN for x in ABLATION_SPEEDS]
    if any(_get(results, Cell(s, o, tr, speed_scale=x, law=law)) for s, o, x in abl for tr, law in ABLATION_ARMS):
        paper = [a for a in ABLATION_ARMS if not a[1].startswith("lead")]
        lead = [a for a in ABLATION_ARMS if a[1].startswith("lead")]
        arms = (("svt", "paper"), *paper, ("svt", "lead"), *lead, ("svt-plus", "lead"))
        out += [
            "### Ablation: each of SVT+'s mechanisms alone (AE / FTV)",
            "",
            "svt (paper): the reference; svt-plus (paper-no-yaw): the loss decision alone; svt-plus (paper): the "
            "decision and yaw; svt (paper-fixed-shaper): without the envelope (the shaper at 3 m/s^2, 15 m/s^3); svt "
            "(lead): the lead law alone; svt-plus (lead-no-yaw): all but yaw; svt-plus (lead): all.",
            "",
            "| scenario | speed | " + " | ".join(f"{tr} ({law})" for tr, law in arms) + " |",
            "|---|---|" + "---|" * len(arms),
        ]
        for s, o, x in abl:
            cols: list[str] = []
            for tr, law in arms:
                rs = _get(results, Cell(s, o, tr, speed_scale=x, law=law))
                cols.append(f"{_f(_mean(rs, 'ae_m'))} / {_f(100 * _mean(rs, 'ftv'), '.1f')}%")
            out.append(f"| {Cell(s, o).name} | x{x:g} | " + " | ".join(cols) + " |")
        out.append("")
    unrec = sum(r.get("unrecoverable_recoveries", 0) for rs in results.values() for r in rs)
    out.append(f"Recoveries flown to a pose reported unrecoverable within t_R (all arms): {unrec}.")
    out.append("")
    return out


def _arm_plots(results: dict[Cell, list[dict[str, Any]]], out_dir: Path) -> None:
    """One bar chart per speed: AE and FTV of every arm per scenario."""
    import matplotlib.pyplot as plt

    colours = ("tab:gray", "silver", "tab:green", "yellowgreen", "tab:blue")
    for x in ARM_SPEEDS:
        if not any(_get(results, Cell(s, o, "svt-plus", speed_scale=x, law="lead")) for s, o in SCEN):
            continue
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
        pos = np.arange(len(SCEN))
        w = 0.8 / len(ARMS)
        for k, (tr, law) in enumerate(ARMS):
            rs = [_get(results, Cell(s, o, tr, speed_scale=x, law=law)) for s, o in SCEN]
            dx = (k - (len(ARMS) - 1) / 2) * w
            axes[0].bar(pos + dx, [100 * _mean(r, "ftv") for r in rs], w, label=f"{tr} ({law})", color=colours[k])
            axes[1].bar(pos + dx, [_mean(r, "ae_m") for r in rs], w, label=f"{tr} ({law})", color=colours[k])
        for ax, lbl in zip(axes, ("FTV (%)", "AE (m)"), strict=True):
            ax.set_xticks(pos, [Cell(s, o).name for s, o in SCEN], fontsize=8)
            ax.set_ylabel(lbl)
        axes[0].set_title(f"fraction of time visible, target x{x:g}")
        axes[1].set_title(f"average tracking error, target x{x:g}")
        axes[1].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / f"arms_x{x:g}.png", dpi=110)
        plt.close(fig)


def _plots(results: dict[Cell, list[dict[str, Any]]], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _arm_plots(results, out_dir)

    t1 = [(s, o) for s, o in SCEN if _get(results, Cell(s, o, "svt")) and _get(results, Cell(s, o, "baseline"))]
    if t1:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        x = np.arange(len(t1))
        for k, (tr, dx) in enumerate((("svt", -0.2), ("baseline", 0.2))):
            ftv = [100 * _mean(_get(results, Cell(s, o, tr)), "ftv") for s, o in t1]
            ae = [_mean(_get(results, Cell(s, o, tr)), "ae_m") for s, o in t1]
            axes[0].bar(x + dx, ftv, 0.4, label=tr, color=("tab:green", "tab:gray")[k])
            axes[1].bar(x + dx, ae, 0.4, label=tr, color=("tab:green", "tab:gray")[k])
        for ax, lbl in zip(axes, ("FTV (%)", "AE (m)"), strict=True):
            ax.set_xticks(x, [Cell(s, o).name for s, o in t1], fontsize=8)
            ax.set_ylabel(lbl)
        axes[0].legend(fontsize=8)
        axes[0].set_title("Table I: fraction of time visible")
        axes[1].set_title("Table I: average tracking error")
        fig.tight_layout()
        fig.savefig(out_dir / "table1.png", dpi=110)
        plt.close(fig)
    stress = [
        (c, rs)
        for c, rs in results.items()
        if (c.scenario, c.offset_m) in STRESS_SCEN and c.vmax_m_s == 1.0 and c.t_recovery_s == 1.5
    ]
    if not stress:
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for s, o in STRESS_SCEN:
        for tr, ls in (("svt", "-"), ("baseline", "--")):
            xs = [x for x in STRESS_SPEEDS if _get(results, Cell(s, o, tr, speed_scale=x))]
            if not xs:
                continue
            ftv = [100 * _mean(_get(results, Cell(s, o, tr, speed_scale=x)), "ftv") for x in xs]
            ae = [_mean(_get(results, Cell(s, o, tr, speed_scale=x)), "ae_m") for x in xs]
            lbl = f"{Cell(s, o).name} {tr}"
            axes[0].plot(xs, ftv, ls, marker="o", label=lbl)
            axes[1].plot(xs, ae, ls, marker="o", label=lbl)
    axes[0].set(xlabel="target speed scale", ylabel="FTV (%)", title="fraction of time visible")
    axes[1].set(xlabel="target speed scale", ylabel="AE (m)", title="average tracking error")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "stress.png", dpi=110)
    plt.close(fig)


def cells_for(only: Iterable[str]) -> list[Cell]:
    return _cells(set(only))
