"""Target trajectories of other kinds than the paper's two smooth Lissajous curves, for `svt-sim run --target-csv`.

    python examples/trajectories/make.py   # rewrites the CSVs beside this file (deterministic)

- zigzag.csv: a triangle wave across the view (1.2 m/s, turning instantly every 2 s) with sudden 0.6 m altitude
  steps every 3 s: corners where the acceleration is unbounded, which no smooth model predicts.
- weave.csv: zigzag's pattern as a drone flies it: the same legs, turned at PX4's default MPC_ACC_HOR (3 m/s^2,
  what a PX4 target flying a mission accelerates at; the rounded turns leave it +-0.96 m wide), the altitude steps
  as cosine ramps over 1 s (at most 0.94 m/s and 3 m/s^2). Beside zigzag, it tells what the corners no vehicle
  can fly cost from what the pattern itself costs.
- depth.csv: the target comes towards the pursuer and goes away (north 0.9-2.3 m) while swaying sideways: range, not
  bearing, changes most, the opposite of the reference shapes.
- dash.csv: stop and go: it stands still for 1-2 s, then dashes 1-1.6 m at 2 m/s in a random direction (seeded).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DT = 0.02
T_END = 62.0


def _write(name: str, rows: list[tuple[float, float, float, float]]) -> None:
    with (HERE / name).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "north_m", "east_m", "down_m"])
        for r in rows:
            w.writerow([f"{x:.4f}" for x in r])


ZIGZAG_V_M_S = 1.2  # the triangle wave's speed: 1.2 m in 1 s
WEAVE_ACC_M_S2 = 3.0  # PX4's MPC_ACC_HOR default
WEAVE_RAMP_S = 1.0  # an altitude step of 0.6 m as a cosine over 1 s: at most 0.94 m/s and 2.96 m/s^2


def _zigzag_east(t: float) -> float:
    phase = (t % 4.0) / 4.0  # triangle wave, period 4 s, amplitude 1.2 m
    return 1.2 * (4.0 * phase - 1.0 if phase < 0.5 else 3.0 - 4.0 * phase)


def _zigzag_alt(t: float) -> float:
    return 1.2 + 0.6 * (int(t // 3.0) % 2)  # a 0.6 m step every 3 s


def zigzag() -> list[tuple[float, float, float, float]]:
    return [(t, 1.5, _zigzag_east(t), -_zigzag_alt(t)) for t in (k * DT for k in range(int(T_END / DT) + 1))]


def weave() -> list[tuple[float, float, float, float]]:
    # The triangle wave averaged over a window W: its velocity (+-v) then ramps across each turn in W, at 2 v / W.
    w = 2.0 * ZIGZAG_V_M_S / WEAVE_ACC_M_S2
    window = np.linspace(-w / 2.0, w / 2.0, 201)
    rows = []
    for k in range(int(T_END / DT) + 1):
        t = k * DT
        east = float(np.mean([_zigzag_east(t + u) for u in window]))
        since = t % 3.0
        alt = _zigzag_alt(t)
        if t >= 3.0 and since < WEAVE_RAMP_S:  # on its way from the other level (1.2 <-> 1.8 m)
            prev = 3.0 - alt
            alt = prev + (alt - prev) * 0.5 * (1.0 - math.cos(math.pi * since / WEAVE_RAMP_S))
        rows.append((t, 1.5, east, -alt))
    return rows


def depth() -> list[tuple[float, float, float, float]]:
    rows = []
    for k in range(int(T_END / DT) + 1):
        t = k * DT
        rows.append(
            (t, 1.6 + 0.7 * math.sin(0.9 * t), 0.5 * math.sin(0.45 * t + 0.3), -(1.5 + 0.2 * math.sin(0.7 * t)))
        )
    return rows


def dash() -> list[tuple[float, float, float, float]]:
    rng = np.random.default_rng(11)
    t, p = 0.0, np.array([1.5, 0.0, -1.5])
    rows = [(t, *p.tolist())]
    while t < T_END:
        t += float(rng.uniform(1.0, 2.0))  # stand still
        rows.append((t, *p.tolist()))
        ang = float(rng.uniform(0.0, 2.0 * math.pi))
        d = np.array([0.0, math.cos(ang), math.sin(ang)]) * float(rng.uniform(1.0, 1.6))
        q = p + d
        q[1] = min(max(q[1], -1.6), 1.6)
        q[2] = min(max(q[2], -2.2), -0.8)
        t += max(float(np.linalg.norm(q - p)) / 2.0, 0.1)  # a dash clamped at the walls to nothing still takes time
        p = q
        rows.append((t, *p.tolist()))
    return rows


if __name__ == "__main__":
    _write("zigzag.csv", zigzag())
    _write("weave.csv", weave())
    _write("depth.csv", depth())
    _write("dash.csv", dash())
