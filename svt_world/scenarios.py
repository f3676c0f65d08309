"""The target's trajectories: the paper's reference scenarios (Ellip, SLem) and replay of a CSV trajectory.

Reference scenarios (our reading of the paper's set-up, ../shared/design.md): the target moves in the vertical
plane north = +1.5 m, across the pursuer's view; Ellip: east = 1.5 sin(w t), altitude = 1.5 + 0.5 cos(w t), mean
speed 0.572 m/s; SLem: east = 1.5 sin(w t), altitude = 1.5 + 0.5 sin(2 w t), mean speed 0.600 m/s. w is solved
for the mean speed. `speed_scale` plays the trajectory that many times faster.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SCENARIOS",
    "CsvTrajectory",
    "LissajousTrajectory",
    "ScaledTrajectory",
    "TargetTrajectory",
    "make_scenario",
    "scenario_name",
    "target_trajectory",
]

F64 = NDArray[np.float64]

MAX_ABS_POSITION_M = 1000.0  # a replayed position beyond this is refused
MAX_SPEED_M_S = 100.0  # ... and so is a segment faster than this

PLANE_NORTH_M = 1.5
AMP_EAST_M = 1.5
ALT_MEAN_M = 1.5
AMP_ALT_M = 0.5


class TargetTrajectory(Protocol):
    def position(self, t_s: float) -> F64: ...

    def velocity(self, t_s: float) -> F64: ...


def _mean_speed_per_unit_w(shape: Callable[[F64], tuple[F64, F64]]) -> float:
    """Mean speed for w = 1 over one period, by dense quadrature of the velocity's magnitude."""
    th = np.linspace(0.0, 2 * math.pi, 20001)
    de, dalt = shape(th)
    return float(np.trapezoid(np.hypot(de, dalt), th) / (2 * math.pi))


@dataclass(frozen=True)
class LissajousTrajectory:
    """east = A sin(w t), alt = mean + B f(w t) in the plane north = const."""

    kind: str  # "ellip" or "slem"
    w_rad_s: float
    north_m: float = PLANE_NORTH_M

    def _alt_terms(self, th: float) -> tuple[float, float, float]:
        """altitude offset, its d/dth and d2/dth2."""
        if self.kind == "ellip":
            return AMP_ALT_M * math.cos(th), -AMP_ALT_M * math.sin(th), -AMP_ALT_M * math.cos(th)
        return AMP_ALT_M * math.sin(2 * th), 2 * AMP_ALT_M * math.cos(2 * th), -4 * AMP_ALT_M * math.sin(2 * th)

    def position(self, t_s: float) -> F64:
        th = self.w_rad_s * t_s
        alt, _, _ = self._alt_terms(th)
        return np.array([self.north_m, AMP_EAST_M * math.sin(th), -(ALT_MEAN_M + alt)])

    def velocity(self, t_s: float) -> F64:
        th = self.w_rad_s * t_s
        _, dalt, _ = self._alt_terms(th)
        w = self.w_rad_s
        return np.array([0.0, AMP_EAST_M * w * math.cos(th), -dalt * w])

    def acceleration(self, t_s: float) -> F64:
        th = self.w_rad_s * t_s
        _, _, d2alt = self._alt_terms(th)
        w2 = self.w_rad_s**2
        return np.array([0.0, -AMP_EAST_M * w2 * math.sin(th), -d2alt * w2])


def _ellip_shape(th: F64) -> tuple[F64, F64]:
    return AMP_EAST_M * np.cos(th), -AMP_ALT_M * np.sin(th)


def _slem_shape(th: F64) -> tuple[F64, F64]:
    return AMP_EAST_M * np.cos(th), 2 * AMP_ALT_M * np.cos(2 * th)


MEAN_SPEED_M_S = {"ellip": 0.572, "slem": 0.600}
_SHAPES = {"ellip": _ellip_shape, "slem": _slem_shape}
SCENARIOS = tuple(MEAN_SPEED_M_S)


def make_scenario(kind: str, speed_scale: float = 1.0) -> LissajousTrajectory:
    if kind not in MEAN_SPEED_M_S:
        raise ValueError(f"unknown scenario {kind!r} (choose from {', '.join(SCENARIOS)})")
    if not (math.isfinite(speed_scale) and speed_scale > 0):
        raise ValueError(f"speed scale must be > 0, got {speed_scale}")
    w = MEAN_SPEED_M_S[kind] / _mean_speed_per_unit_w(_SHAPES[kind])
    return LissajousTrajectory(kind, w * speed_scale)


def scenario_name(kind: str, offset_m: float) -> str:
    return f"{'Ellip' if kind == 'ellip' else 'SLem'}-{offset_m:.1f}"


class CsvTrajectory:
    """A recorded trajectory, header `t_s,north_m,east_m,down_m`; linear interpolation, velocity by differences.

    Before the first row the target sits at the first position; after the last, at the last (velocity zero).
    """

    COLUMNS = ("t_s", "north_m", "east_m", "down_m")

    def __init__(self, t_s: F64, p_ned_m: F64, *, source: str = "trajectory") -> None:
        self.t = np.asarray(t_s, dtype=float)
        self.p = np.asarray(p_ned_m, dtype=float)
        if self.t.ndim != 1 or self.p.shape != (len(self.t), 3):
            raise ValueError(f"{source}: times and positions do not line up")
        if len(self.t) < 2:
            raise ValueError(f"{source}: needs at least two rows, got {len(self.t)}")
        if not (np.all(np.isfinite(self.t)) and np.all(np.isfinite(self.p))):
            raise ValueError(f"{source}: contains NaN or infinite values")
        if np.any(np.diff(self.t) <= 0):
            i = int(np.argmax(np.diff(self.t) <= 0)) + 2
            raise ValueError(f"{source}: t_s must increase strictly (row {i} does not)")
        # a target drone near its pursuer: kilometres or a jump faster than any multirotor is a unit or export error
        if np.any(np.abs(self.p) > MAX_ABS_POSITION_M):
            i = int(np.argmax(np.any(np.abs(self.p) > MAX_ABS_POSITION_M, axis=1))) + 2
            raise ValueError(f"{source}: row {i} is more than {MAX_ABS_POSITION_M:g} m from the origin (units?)")
        speed = np.linalg.norm(np.diff(self.p, axis=0), axis=1) / np.diff(self.t)
        if np.any(speed > MAX_SPEED_M_S):
            i = int(np.argmax(speed > MAX_SPEED_M_S)) + 3
            raise ValueError(f"{source}: row {i} implies {float(np.max(speed)):.3g} m/s, above {MAX_SPEED_M_S:g} m/s")
        # velocity on each segment, evaluated piecewise-constant (the derivative of the linear interpolant)
        self.v_seg = np.diff(self.p, axis=0) / np.diff(self.t)[:, None]
        self.t0 = float(self.t[0])

    @staticmethod
    def load(path: str | Path) -> CsvTrajectory:
        path = Path(path)
        try:
            with path.open(newline="", encoding="utf-8-sig") as f:  # -sig: a spreadsheet's byte-order mark
                reader = csv.reader(f)
                lineno = 1  # where the next row starts: a quoted field may span lines
                try:
                    header = next(reader, None)
                    if header is None:
                        raise ValueError(f"{path}: empty file")
                    header = [h.strip() for h in header]
                    missing = [c for c in CsvTrajectory.COLUMNS if c not in header]
                    if missing:
                        need = "need t_s,north_m,east_m,down_m"
                        raise ValueError(f"{path}: missing column(s) {', '.join(missing)} ({need})")
                    idx = [header.index(c) for c in CsvTrajectory.COLUMNS]
                    rows = []
                    lineno = reader.line_num + 1
                    for row in reader:
                        if row and any(c.strip() for c in row):
                            try:
                                rows.append([float(row[i]) for i in idx])
                            except (ValueError, IndexError):
                                raise ValueError(f"{path}: line {lineno}: not four numbers") from None
                        lineno = reader.line_num + 1
                except csv.Error as e:  # a quote never closed swallows the lines after it into one field
                    raise ValueError(f"{path}: line {lineno}: {e}") from None
        except OSError as e:
            raise ValueError(f"{path}: cannot read ({e.strerror})") from None
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a text CSV file") from None
        arr = np.array(rows, dtype=float).reshape(-1, 4)
        return CsvTrajectory(arr[:, 0], arr[:, 1:], source=str(path))

    def position(self, t_s: float) -> F64:
        t = t_s + self.t0
        return np.array([np.interp(t, self.t, self.p[:, k]) for k in range(3)])

    def velocity(self, t_s: float) -> F64:
        t = t_s + self.t0
        if t <= self.t[0] or t >= self.t[-1]:
            return np.zeros(3)
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        return self.v_seg[min(i, len(self.v_seg) - 1)].copy()

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])


@dataclass(frozen=True)
class ScaledTrajectory:
    """Plays a trajectory `scale` times faster."""

    inner: TargetTrajectory
    scale: float

    def position(self, t_s: float) -> F64:
        return self.inner.position(self.scale * t_s)

    def velocity(self, t_s: float) -> F64:
        return self.scale * self.inner.velocity(self.scale * t_s)


def target_trajectory(scenario: str, target_csv: str | Path | None, speed_scale: float) -> TargetTrajectory:
    """The target's trajectory as the simulator and the mock fly it: the replayed CSV if given, else the reference
    scenario, played speed_scale times faster. ValueError (one line) for a bad file or scale."""
    if target_csv is None:
        return make_scenario(scenario, speed_scale)
    if not (math.isfinite(speed_scale) and speed_scale > 0):  # as make_scenario checks it
        raise ValueError(f"speed scale must be > 0, got {speed_scale}")
    inner = CsvTrajectory.load(target_csv)
    return inner if speed_scale == 1.0 else ScaledTrajectory(inner, speed_scale)
