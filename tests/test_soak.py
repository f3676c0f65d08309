"""A short soak of the full stack (`svt-bench soak --minutes 3`): every fault kind it schedules is injected into
px4-sitl-mock + `svt-companion run` under the systemd-like restarter + Mosquitto, and no invariant is violated."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mosquitto import mosquitto_available

from svt_sim.soak_schedule import make_schedule

pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.soak,
    pytest.mark.timeout(900),
    pytest.mark.skipif(not mosquitto_available(), reason="mosquitto is not installed"),
]

KEYS = {"minutes", "faults", "fault_kinds", "violations", "restarts", "log_rows_lost", "events_lost", "rss_growth_mb"}


def test_a_three_minute_soak_holds_every_invariant(tmp_path: Path) -> None:
    seed = 3
    cmd = [sys.executable, "-m", "svt_sim.bench", "soak", "--minutes", "3", "--seed", str(seed), "--json"]
    r = subprocess.run(
        [*cmd, "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=850,
    )
    report = json.loads(r.stdout)
    assert set(report) >= KEYS, set(report)
    assert report["violations"] == [], json.dumps(report["violations"], indent=1)
    assert r.returncode == 0, r.stderr[-2000:]
    planned = [f.kind for run in make_schedule(3, seed) for f in run.faults]
    assert report["faults"] == len(planned), report["faults_not_injected"]
    assert report["fault_kinds"] == {k: planned.count(k) for k in set(planned)}
    assert report["log_rows"] > 1000 and report["events"] > 10
    assert (tmp_path / "timeline.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "report.json").read_text()) == report


def test_a_bad_length_is_one_line_and_exit_2() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "svt_sim.bench", "soak", "--minutes", "0"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--minutes" in r.stderr


def test_an_out_dir_with_an_earlier_soak_is_refused_and_left_alone(tmp_path: Path) -> None:
    """Found re-running a soak into its old directory: each run's service.log is appended to, so the earlier soak's
    events were checked as this one's (dozens of false 'out of order' violations). GIVEN an --out that holds files,
    WHEN a soak is asked for there, THEN one line names the problem, exit 2, and nothing there is touched."""
    old = tmp_path / "run-00" / "service.log"
    old.parent.mkdir()
    old.write_text("an earlier soak\n")
    r = subprocess.run(
        [sys.executable, "-m", "svt_sim.bench", "soak", "--minutes", "3", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--out" in r.stderr, r.stderr
    assert old.read_text() == "an earlier soak\n" and sorted(p.name for p in tmp_path.iterdir()) == ["run-00"]
