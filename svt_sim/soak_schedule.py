"""The soak's plan: runs (scenario, target speed) and a seeded schedule of faults in each, drawn up front.

The same (minutes, seed) gives the same plan, fault for fault: a failing soak can be flown again exactly.

Faults overlap on purpose (a loss burst during a camera stall, a kill while the ACKs are withheld), within a few
rules that keep each invariant meaningful rather than the faults gentle:
- one fault per resource at a time (the link's loss, its latency, its ACKs; the camera; the broker; the service
  process; the pilot's switch; the command topic);
- kill -9 and SIGSTOP at least PROCESS_GAP_S apart, so that the unit's start limit (5 starts in 120 s) is a
  property of the unit under test, not of the schedule;
- no kill while the broker is away or within BROKER_CLEAR_S of it: "back within 10 s" includes availability
  `online`, which needs a broker;
- every run but the last ends with low battery (the companion lands and starts no new flight), the last with a
  clean stop (SIGTERM: land).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = [
    "FAULT_KINDS",
    "Fault",
    "RunPlan",
    "make_schedule",
    "wall_trajectory_csv",
]

FAULT_KINDS = (
    "mavlink_loss",
    "latency_spike",
    "withheld_acks",
    "camera_stall",
    "corrupt_frames",
    "broker_stop",
    "broker_freeze",
    "broker_restart",
    "kill_9",
    "sigstop",
    "takeover",
    "low_battery",
    "malformed_commands",
    "command_flood",
)
# which resource each kind occupies while it lasts
_RESOURCE = {
    "mavlink_loss": "loss",
    "latency_spike": "latency",
    "withheld_acks": "acks",
    "camera_stall": "camera",
    "corrupt_frames": "camera",
    "broker_stop": "broker",
    "broker_freeze": "broker",
    "broker_restart": "broker",
    "kill_9": "process",
    "sigstop": "process",
    "takeover": "pilot",
    "malformed_commands": "cmd",
    "command_flood": "cmd",
}
_RANDOM_KINDS = tuple(_RESOURCE)
PROCESS_GAP_S = 30.0
BROKER_CLEAR_S = 12.0
MEAN_GAP_S = 12.0  # between fault starts
FIRST_FAULT_S = 8.0  # after the run's first OFFBOARD
QUIET_END_S = 12.0  # no new random fault this close to the run's end
PROCESS_QUIET_END_S = 25.0  # nor a kill or SIGSTOP: the run ends with the service back and tracking
RUN_OVERHEAD_S = 35.0  # start-up, take-off and the landing at the end of a run, roughly


@dataclass(frozen=True)
class Fault:
    t_s: float  # from the run's first OFFBOARD
    kind: str
    duration_s: float = 0.0
    value: float = 0.0  # loss fraction, latency s, battery fraction, number of commands

    def to_json(self) -> dict[str, object]:
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class RunPlan:
    index: int
    flight_s: float  # from the first OFFBOARD to the run's end fault
    scenario: str  # ellip, slem, or walls (a replayed trajectory pressing towards the walls)
    speed_scale: float
    trajectory_seed: int
    faults: tuple[Fault, ...] = field(default_factory=tuple)

    def to_json(self) -> dict[str, object]:
        return {
            "index": self.index,
            "flight_s": round(self.flight_s, 3),
            "scenario": self.scenario,
            "speed_scale": round(self.speed_scale, 3),
            "trajectory_seed": self.trajectory_seed,
            "faults": [f.to_json() for f in self.faults],
        }


def _duration(kind: str, rng: np.random.Generator) -> tuple[float, float]:
    """(duration s, value) of one fault of this kind."""
    u = rng.uniform
    if kind == "mavlink_loss":
        return u(2.0, 8.0), u(0.10, 0.50)
    if kind == "latency_spike":
        return u(1.0, 5.0), u(0.05, 0.30)
    if kind == "withheld_acks":
        return u(5.0, 15.0), 0.0
    if kind == "camera_stall":
        return u(1.0, 6.0), 0.0
    if kind == "corrupt_frames":
        return u(1.0, 4.0), 0.0
    if kind == "broker_stop":
        return u(2.0, 8.0), 0.0
    if kind == "broker_freeze":
        return u(2.0, 6.0), 0.0
    if kind == "broker_restart":
        return 0.0, 0.0
    if kind == "kill_9":
        return 0.0, 0.0
    if kind == "sigstop":
        return u(1.0, 3.0), 0.0
    if kind == "takeover":
        return u(3.0, 8.0), 0.0
    if kind == "malformed_commands":
        return 0.0, 12.0
    if kind == "command_flood":
        return 0.0, float(rng.integers(200, 500))
    raise ValueError(kind)


def _run_faults(flight_s: float, rng: np.random.Generator) -> list[Fault]:
    busy: dict[str, float] = {}  # resource -> free again at
    last_process = -math.inf
    broker_windows: list[tuple[float, float]] = []
    out: list[Fault] = []
    t = FIRST_FAULT_S
    while True:
        t += float(rng.exponential(MEAN_GAP_S)) if out else 0.0
        if t > flight_s - QUIET_END_S:
            break
        order = rng.permutation(len(_RANDOM_KINDS))
        for i in order:
            kind = _RANDOM_KINDS[int(i)]
            res = _RESOURCE[kind]
            if busy.get(res, -math.inf) > t:
                continue
            d, v = _duration(kind, rng)
            if res == "process":
                if t - last_process < PROCESS_GAP_S or t > flight_s - PROCESS_QUIET_END_S:
                    continue
                near_broker = any(a - BROKER_CLEAR_S < t < b + BROKER_CLEAR_S for a, b in broker_windows)
                if near_broker:
                    continue
                last_process = t + d
            if res == "broker":
                if t - last_process < BROKER_CLEAR_S:
                    continue
                broker_windows.append((t, t + d))
            busy[res] = t + d + 0.5
            out.append(Fault(round(t, 3), kind, round(d, 3), round(v, 4)))
            break
    return out


def make_schedule(minutes: float, seed: int) -> list[RunPlan]:
    """The runs of a soak of about `minutes` and their faults; a pure function of (minutes, seed)."""
    if not (math.isfinite(minutes) and minutes > 0):
        raise ValueError(f"minutes must be > 0, got {minutes}")
    rng = np.random.default_rng([seed, 14])
    total_s = minutes * 60.0
    # runs of 4-7 minutes' flight; a short soak has two short ones (both endings happen)
    n_runs = max(2, round(total_s / (330.0 + RUN_OVERHEAD_S)))
    flight_total = max(60.0 * n_runs, total_s - n_runs * RUN_OVERHEAD_S)
    weights = rng.uniform(0.8, 1.2, n_runs)
    flights = flight_total * weights / weights.sum()
    scenarios = ("ellip", "slem", "walls")
    first = int(rng.integers(len(scenarios)))
    runs = []
    for i in range(n_runs):
        faults = _run_faults(float(flights[i]), rng)
        if i < n_runs - 1:
            faults.append(Fault(round(float(flights[i]), 3), "low_battery", 0.0, 0.19))
        runs.append(
            RunPlan(
                index=i,
                flight_s=round(float(flights[i]), 3),
                scenario=scenarios[(first + i) % len(scenarios)],
                speed_scale=round(float(rng.uniform(1.5, 3.0)), 3),
                trajectory_seed=int(rng.integers(1 << 30)),
                faults=tuple(faults),
            )
        )
    return runs


def wall_trajectory_csv(seed: int, speed_scale: float, duration_s: float) -> str:
    """A target that flies from wall to wall and past them (the fence is +-2.8 / +-2.7 m; the target goes to 3.4 m),
    lingering at each: the pursuer following it presses against the geofence. t_s,north_m,east_m,down_m."""
    rng = np.random.default_rng([seed, 7])
    p = np.array([0.0, 0.0, -1.8])
    t = 0.0
    rows = [(t, *p)]
    speed = 0.45 * speed_scale
    while t < duration_s:
        axis = int(rng.integers(2))
        q = p.copy()
        q[axis] = float(rng.choice([-3.4, 3.4]))
        q[1 - axis] = float(rng.uniform(-2.0, 2.0))
        q[2] = -float(rng.uniform(1.2, 2.4))
        t += float(np.linalg.norm(q - p)) / speed
        rows.append((t, *q))
        t += float(rng.uniform(1.0, 4.0))  # linger at the wall
        rows.append((t, *q))
        p = q
    lines = ["t_s,north_m,east_m,down_m", *(f"{a:.3f},{b:.4f},{c:.4f},{d:.4f}" for a, b, c, d in rows)]
    return "\n".join(lines) + "\n"
