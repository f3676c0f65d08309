"""The soak's plan: a pure function of (minutes, seed), with the rules that keep its invariants meaningful."""

from __future__ import annotations

import collections
import io
import itertools
from typing import Any

import numpy as np
import pytest

from svt_sim.soak import first_in_mode
from svt_sim.soak_schedule import (
    BROKER_CLEAR_S,
    FAULT_KINDS,
    PROCESS_GAP_S,
    Fault,
    make_schedule,
    wall_trajectory_csv,
)
from svt_world.scenarios import CsvTrajectory


def test_the_same_seed_gives_the_same_schedule_and_another_seed_another() -> None:
    a = [r.to_json() for r in make_schedule(60, 7)]
    b = [r.to_json() for r in make_schedule(60, 7)]
    c = [r.to_json() for r in make_schedule(60, 8)]
    assert a == b
    assert a != c


def test_an_hour_has_over_a_hundred_faults_of_every_kind_and_runs_of_each_scenario() -> None:
    runs = make_schedule(60, 0)
    kinds = collections.Counter(f.kind for r in runs for f in r.faults)
    assert sum(kinds.values()) >= 100
    assert set(kinds) == set(FAULT_KINDS), set(FAULT_KINDS) - set(kinds)
    assert {r.scenario for r in runs} == {"ellip", "slem", "walls"}
    assert all(1.5 <= r.speed_scale <= 3.0 for r in runs)
    # every run but the last ends with low battery
    assert [r.faults[-1].kind == "low_battery" for r in runs] == [True] * (len(runs) - 1) + [False]


@pytest.mark.parametrize("seed", range(5))
def test_process_faults_are_spaced_and_never_near_a_broker_outage(seed: int) -> None:
    for r in make_schedule(60, seed):
        proc = [f for f in r.faults if f.kind in ("kill_9", "sigstop")]
        broker = [f for f in r.faults if f.kind.startswith("broker_")]
        for a, b in itertools.pairwise(proc):
            assert b.t_s - (a.t_s + a.duration_s) >= PROCESS_GAP_S
        for k in (f for f in proc if f.kind == "kill_9"):
            for w in broker:
                assert not (w.t_s - BROKER_CLEAR_S < k.t_s < w.t_s + w.duration_s + BROKER_CLEAR_S), (k, w)
        # one fault per resource at a time
        by_kind = collections.defaultdict(list)
        for f in r.faults:
            by_kind[f.kind].append(f)
        for fs in by_kind.values():
            for a, b in itertools.pairwise(fs):
                assert b.t_s >= a.t_s + a.duration_s


def test_fault_values_are_in_the_issues_ranges() -> None:
    faults = [f for r in make_schedule(60, 3) for f in r.faults]
    assert all(0.10 <= f.value <= 0.50 for f in faults if f.kind == "mavlink_loss")
    assert all(1.0 <= f.duration_s <= 3.0 for f in faults if f.kind == "sigstop")
    assert all(f.value >= 200 for f in faults if f.kind == "command_flood")


def test_a_bad_length_is_refused() -> None:
    with pytest.raises(ValueError, match="minutes"):
        make_schedule(0, 1)


def test_the_wall_trajectory_presses_past_the_fence_and_loads_as_a_target() -> None:
    text = wall_trajectory_csv(5, 2.0, 120.0)
    path = io.StringIO(text)
    rows = np.loadtxt(path, delimiter=",", skiprows=1)
    assert rows[-1, 0] >= 120.0
    assert np.max(np.abs(rows[:, 1:3])) > 3.0  # beyond the room's fence (2.8 / 2.7 m)
    traj = CsvTrajectory(rows[:, 0], rows[:, 1:])
    assert np.allclose(traj.position(0.0), [0.0, 0.0, -1.8])
    speeds = np.linalg.norm(traj.v_seg, axis=1)
    assert np.max(speeds) == pytest.approx(0.45 * 2.0, rel=1e-3)


def _takeover_checker(tmp_path: Any, starts: list[float]) -> tuple[Any, Any, Any]:
    from svt_sim.soak import Soak, _RunRecord, _Takeover

    soak = Soak(3, 0, tmp_path)
    run = _RunRecord(plan=soak.plan[0], out_dir=tmp_path, starts_sent=list(starts))
    tk = _Takeover(100.0)  # the pilot's mode confirmed at t = 100 s, not given back
    run.takeovers.append(tk)
    return soak, run, tk


@pytest.mark.parametrize(
    ("starts", "offboard_s", "violated", "crossed"),
    [
        ([], 0.5, True, 0),  # OFFBOARD in the pilot's time with no start anywhere near: always a violation
        ([80.0], 0.5, True, 0),  # a start long before the takeover is no excuse
        ([98.5], 1.0, False, 1),  # a start just before it, whose OFFBOARD landed after the pilot's mode: given back
        ([98.5], 6.0, True, 0),  # ... but not given back within GIVE_BACK_S
    ],
)
def test_the_takeover_check_allows_only_a_crossed_start_that_is_given_back(
    tmp_path: Any, starts: list[float], offboard_s: float, violated: bool, crossed: int
) -> None:
    soak, run, tk = _takeover_checker(tmp_path, starts)
    samples = [(100.2 + 0.05 * i, "POSCTL") for i in range(4)]
    t_off = 100.4
    samples += [(t_off + 0.05 * i, "OFFBOARD") for i in range(int(offboard_s / 0.05))]
    samples += [(t_off + offboard_s + 0.05 * i, "HOLD") for i in range(4)]
    for t, mode in samples:
        soak._check_takeover(t, t, mode, tk, run)
    assert [v.invariant for v in soak.violations] == (["takeover"] if violated else [])
    assert len(soak.crossed_starts) == crossed
    if crossed:
        assert soak.crossed_starts[0][1] == pytest.approx(offboard_s, abs=0.06)


def test_a_start_is_stamped_when_it_is_sent_not_when_the_monitors_poll_began(tmp_path: Any) -> None:
    """Found by the 3-minute soak: the pilot let go between the start of a monitor poll and the operator's check, the
    start was stamped with the poll's earlier time, before the give-back, and its OFFBOARD was taken for one without a
    start. GIVEN a takeover given back after the poll began, WHEN the operator sends `start` in that poll, THEN the
    start's time is after the give-back."""
    import time
    from types import SimpleNamespace

    soak, run, tk = _takeover_checker(tmp_path, [])
    now = time.monotonic()  # the poll begins ...
    tk.t_given_back_s = time.monotonic() + 1e-6  # ... the pilot lets go ...
    unit = SimpleNamespace(current=SimpleNamespace(t_ready_s=now - 10.0), pid=1234)
    soak.listener = SimpleNamespace(timed=lambda topic, since_s: [(now, {"state": "failsafe"})])
    sent: list[str] = []
    soak._spawn = lambda fn, name: sent.append(name)  # type: ignore[method-assign]
    while time.monotonic() <= tk.t_given_back_s:
        pass
    soak._operator(run, unit, {"mode": "POSCTL"}, now)  # ... and the operator sends `start` in the same poll
    assert sent == ["start"]
    assert run.starts_sent[-1] > tk.t_given_back_s


def test_a_takeover_waits_for_the_vehicle_to_leave_the_pilots_mode_and_starts_at_the_pilots_command(
    tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Found by the hour's soak: a takeover came 0.3 s after the last one was given back, while the vehicle was still
    in POSCTL and the operator's `start` was on its way. Selecting POSCTL again changed nothing the companion could
    see, the start then took the vehicle to OFFBOARD, and the check dated the takeover from the earlier one's
    POSCTL. GIVEN the vehicle still in the pilot's mode, WHEN a takeover is injected, THEN the pilot waits until the
    vehicle leaves it before selecting POSCTL, and the takeover counts from that command, not from the old spell."""
    import time
    from types import SimpleNamespace

    import svt_sim.soak as soak_mod

    soak, run, _ = _takeover_checker(tmp_path, [])
    run.takeovers.clear()
    modes = iter(["POSCTL"] * 5 + ["OFFBOARD"] * 2 + ["POSCTL"] * 100)  # still theirs, the start lands, theirs again
    sent: list[float] = []

    class Gcs:
        def __init__(self, port: int) -> None:
            pass

        def position_mode(self) -> None:
            sent.append(time.monotonic())

        def close(self) -> None:
            pass

    monkeypatch.setattr(soak_mod, "_Gcs", Gcs)
    mock = SimpleNamespace(mavlink_port=0, control=lambda what, timeout_s: {"mode": next(modes)})
    t0 = time.monotonic()
    soak.samples = [(t0 - 5.0 + 0.05 * i, "POSCTL", True, "in_air", [0.0, 0.0, -1.5]) for i in range(100)]
    soak._takeover(Fault(t_s=0.0, kind="takeover", duration_s=1.0, value=0.0), run, mock)
    assert sent and sent[0] > t0 + 0.4  # no POSCTL selected while the vehicle was still in it
    (tk,) = run.takeovers
    assert tk.t_confirmed_s >= sent[0] - 1e-3  # not the earlier spell's first POSCTL sample (t0 - 5 s)
    assert first_in_mode([(1.0, "OFFBOARD"), (2.0, "POSCTL"), (3.0, "POSCTL")], "POSCTL", since_s=0.0) == 2.0
    assert first_in_mode([(1.0, "POSCTL"), (2.0, "POSCTL")], "POSCTL", since_s=1.5) == 2.0
    assert first_in_mode([(1.0, "OFFBOARD")], "POSCTL", since_s=1.5) == 1.5
