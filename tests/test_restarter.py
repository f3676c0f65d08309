"""The soak's restarter behaves as systemd does with the unit's Restart=, RestartSec=, start limit and watchdog."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from svt_sim.restarter import Restarter, UnitSettings, parse_timespan

pytestmark = pytest.mark.integration

# a child that speaks sd_notify through the service's own notifier
CHILD = """
import os, sys, time
from companion.adapters.sdnotify import NotifyEnv, SdNotifier
n = SdNotifier(NotifyEnv.from_environ(os.environ))
mode = sys.argv[1]
if mode == "exit":
    sys.exit(int(sys.argv[2]))
n.ready("up")
if mode == "feed":
    while True:
        n.watchdog(); time.sleep(0.05)
if mode == "hang":
    time.sleep(60)
"""


def fast(**kw: object) -> UnitSettings:
    base = dict(
        restart="on-failure",
        restart_s=0.2,
        restart_prevent_exit_status=frozenset({2}),
        start_limit_interval_s=120.0,
        start_limit_burst=5,
        watchdog_s=0.5,
        timeout_start_s=10.0,
        timeout_stop_s=5.0,
        notify_access_main=True,
    )
    base.update(kw)
    return UnitSettings(**base)  # type: ignore[arg-type]


def unit(tmp_path: Path, settings: UnitSettings, *args: str) -> Restarter:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    return Restarter([sys.executable, str(script), *args], tmp_path / "log", tmp_path, settings)


def wait(pred: object, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_the_units_own_settings_are_read() -> None:
    s = UnitSettings.from_unit()
    assert (s.restart, s.restart_s, s.watchdog_s) == ("on-failure", 2.0, 2.0)
    assert (s.start_limit_interval_s, s.start_limit_burst) == (120.0, 5)
    assert s.restart_prevent_exit_status == frozenset({2}) and s.notify_access_main
    assert (s.timeout_start_s, s.timeout_stop_s) == (90.0, 60.0)
    assert s.nice == -5
    assert parse_timespan("1min 30s") == 90.0 and parse_timespan("250ms") == 0.25
    with pytest.raises(ValueError):
        parse_timespan("soon")


def test_a_failure_is_restarted_until_the_start_limit(tmp_path: Path) -> None:
    r = unit(tmp_path, fast(start_limit_burst=3), "exit", "1")
    r.start()
    try:
        wait(lambda: r.failed, 10.0)
    finally:
        r.stop()
    assert [p.result for p in r.processes] == ["exit-code"] * 3
    gaps = [b.t_start_s - a.t_end_s for a, b in zip(r.processes, r.processes[1:], strict=False)]  # type: ignore[operator]
    assert all(g >= 0.2 for g in gaps), gaps


@pytest.mark.parametrize("code", [0, 2])
def test_success_and_a_prevented_exit_status_are_not_restarted(tmp_path: Path, code: int) -> None:
    r = unit(tmp_path, fast(), "exit", str(code))
    r.start()
    try:
        wait(lambda: r.processes[0].t_end_s is not None, 10.0)
        time.sleep(0.6)
    finally:
        r.stop()
    assert len(r.processes) == 1 and not r.failed


def test_the_watchdog_aborts_a_silent_process_and_restarts_it_but_spares_a_fed_one(tmp_path: Path) -> None:
    r = unit(tmp_path, fast(), "hang")
    r.start()
    try:
        wait(lambda: len(r.processes) >= 2, 15.0)
    finally:
        r.stop()
    first = r.processes[0]
    assert first.result == "watchdog" and first.returncode == -6 and first.restarted
    assert first.t_ready_s is not None and first.t_end_s is not None
    assert first.t_end_s - first.t_ready_s >= 0.5

    fed = unit(tmp_path, fast(), "feed")
    fed.start()
    try:
        time.sleep(2.0)
        assert len(fed.processes) == 1 and fed.processes[0].watchdog_pings > 10
    finally:
        code = fed.stop()
    assert code == -15 and fed.processes[0].result == "success"
