"""The example-run figure (after the paper's): the pursuer's path coloured by whether the target is visible, with the
target's path, in the camera's plane (east vs altitude) and from above (north vs east), and the tracking error over
time with the tracker's modes shaded.

Uses matplotlib's object API on the Agg canvas, never pyplot: no global figure state, safe in worker processes and
threads, no display needed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

try:
    from matplotlib.axes import Axes
except ImportError:  # pragma: no cover - the drone installs without the [plot] extra
    raise ImportError("plots need matplotlib: pip install 'svt-companion[plot]'") from None
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from numpy.typing import NDArray

from companion.core.params import Geofence
from companion.core.types import Mode, TickRecord
from companion.evaluation.metrics import tracking_error_m

__all__ = ["HIDDEN_COLOUR", "MODE_COLOURS", "VISIBLE_COLOUR", "plot_log", "plot_run"]

F64 = NDArray[np.float64]

VISIBLE_COLOUR = "#1a9850"  # target detected (green, as in the paper)
HIDDEN_COLOUR = "#d73027"  # target not detected (red)
TARGET_COLOUR = "#f28e2b"  # orange, as in the paper's example-run figure
MODE_COLOURS: dict[Mode, str] = {
    Mode.IDLE: "#dddddd",
    Mode.VISUAL: "#c7e9c0",
    Mode.RECOVERY: "#fdd0a2",
    Mode.SEARCH: "#fcbba1",
    Mode.LOST: "#bcbddc",
    Mode.HOLD: "#fee391",
    Mode.PREDICT: "#d9f0a3",
}


def plot_run(
    ticks: Sequence[TickRecord],
    path: str | Path,
    title: str,
    *,
    geofence: Geofence | None = None,
    dpi: int = 120,
) -> Path:
    """Write the figure for one run as a PNG and return its path."""
    out = Path(path)
    fig = Figure(figsize=(11.0, 8.0), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, height_ratios=(1.3, 1.0))
    ax_side = fig.add_subplot(grid[0, 0])
    ax_top = fig.add_subplot(grid[0, 1])
    ax_err = fig.add_subplot(grid[1, :])
    fig.suptitle(title)
    present = {tk.mode for tk in ticks}

    if ticks:
        p = np.array([tk.p_pursuer_ned_m for tk in ticks], dtype=np.float64)
        seen = np.array([tk.detected or tk.frames_detected > 0 for tk in ticks], dtype=bool)
        target = np.array([_target_of(tk) for tk in ticks], dtype=np.float64)
        t = np.array([tk.t_s for tk in ticks], dtype=np.float64)
        t = t - t[0]
        poses = [
            np.asarray(tk.recovery_pose_ned_m, dtype=np.float64)
            for tk in ticks
            if tk.switch_reason is not None and tk.recovery_pose_ned_m is not None
        ]

        # Camera plane (looking north): east to the right, altitude up.
        _path_panel(ax_side, p[:, 1], -p[:, 2], seen, target[:, 1], -target[:, 2], poses, (1, 2))
        ax_side.set_xlabel("east (m)")
        ax_side.set_ylabel("altitude (m)")
        ax_side.set_title("camera plane (looking north)")
        # From above: east to the right, north up.
        _path_panel(ax_top, p[:, 1], p[:, 0], seen, target[:, 1], target[:, 0], poses, (1, 0))
        ax_top.set_xlabel("east (m)")
        ax_top.set_ylabel("north (m)")
        ax_top.set_title("from above")
        if geofence is not None:
            _fence(ax_side, geofence.east_min_m, geofence.east_max_m, geofence.alt_min_m, geofence.alt_max_m)
            _fence(ax_top, geofence.east_min_m, geofence.east_max_m, geofence.north_min_m, geofence.north_max_m)

        err = np.array([tracking_error_m(tk) for tk in ticks], dtype=np.float64)
        _mode_shading(ax_err, t, [tk.mode for tk in ticks])
        ax_err.plot(t, err, color="black", linewidth=1.0)
        finite = err[np.isfinite(err)]
        # Headroom above the curve for the legend.
        ax_err.set_ylim(0.0, max(0.1, 1.35 * float(finite.max())) if finite.size else 1.0)
        ax_err.set_xlim(0.0, max(float(t[-1]), 1e-3))
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("|e| (m)")
    ax_err.set_title("tracking error |(p_target - p_pursuer) - offset|, modes shaded")
    ax_err.legend(
        handles=[Patch(facecolor=c, label=m.value) for m, c in MODE_COLOURS.items() if m in present],
        loc="upper right",
        ncol=len(MODE_COLOURS),
        fontsize="small",
    )
    ax_side.legend(
        handles=[
            Line2D([], [], color=VISIBLE_COLOUR, linewidth=2, label="pursuer, target visible"),
            Line2D([], [], color=HIDDEN_COLOUR, linewidth=2, label="pursuer, target not visible"),
            Line2D([], [], color=TARGET_COLOUR, linestyle="--", label="target"),
            Line2D([], [], color="#2166ac", marker="x", linestyle="", label="recovery pose"),
        ],
        loc="upper right",
        fontsize="small",
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out


def plot_log(log_path: str | Path, png_path: str | Path, title: str | None = None) -> Path:
    """Plot a flight log written by companion.flightlog."""
    from companion.flightlog import read_flight_log

    log = read_flight_log(log_path)
    return plot_run(log.ticks, png_path, title or Path(log_path).stem)


def _target_of(tk: TickRecord) -> F64:
    p = np.asarray(tk.p_target_true_ned_m, dtype=np.float64)
    if np.all(np.isfinite(p)):
        return p
    return np.asarray(tk.p_target_est_ned_m, dtype=np.float64)


def _path_panel(
    ax: Axes,
    x: F64,
    y: F64,
    seen: NDArray[np.bool_],
    tx: F64,
    ty: F64,
    poses: list[F64],
    axes_idx: tuple[int, int],
) -> None:
    ok = np.isfinite(tx) & np.isfinite(ty)
    if ok.any():
        ax.plot(tx[ok], ty[ok], color=TARGET_COLOUR, linestyle="--", linewidth=1.0)
    if x.size >= 2:
        pts = np.column_stack([x, y])
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        colours = [VISIBLE_COLOUR if s else HIDDEN_COLOUR for s in seen[:-1]]
        ax.add_collection(LineCollection(list(segs), colors=colours, linewidths=2.0))
    elif x.size == 1:
        ax.plot(x, y, "o", color=VISIBLE_COLOUR if seen[0] else HIDDEN_COLOUR)
    for pose in poses:
        px, py = pose[axes_idx[0]], pose[axes_idx[1]]
        if axes_idx[1] == 2:
            py = -py  # down -> altitude
        if math.isfinite(px) and math.isfinite(py):
            ax.plot([px], [py], marker="x", color="#2166ac", markersize=6)
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.3)


def _fence(ax: Axes, x0: float, x1: float, y0: float, y1: float) -> None:
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, linestyle=":", edgecolor="grey"))
    ax.autoscale_view()


def _mode_shading(ax: Axes, t: F64, modes: Sequence[Mode]) -> None:
    if not modes:
        return
    end_t = float(t[-1]) + (float(np.median(np.diff(t))) if t.size > 1 else 0.0)
    start = 0
    for i in range(1, len(modes) + 1):
        if i == len(modes) or modes[i] is not modes[start]:
            t1 = float(t[i]) if i < len(modes) else end_t
            ax.axvspan(float(t[start]), t1, color=MODE_COLOURS.get(modes[start], "#ffffff"), linewidth=0)
            start = i
