"""`svt-sim table --scheduler ADDRESS`: the grid on a Dask cluster (a local one with 2 worker processes) gives
exactly the local run's results for the same seeds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from svt_sim.cli import main


def _runs(out: Path) -> dict[tuple[str, int], dict]:
    data = json.loads((out / "runs.json").read_text())
    keep = ("ae_m", "ftv", "switches", "loss_episodes", "frames", "frames_detected", "fused")
    return {(json.dumps(r["cell"], sort_keys=True), r["seed"]): {k: r[k] for k in keep} for r in data["runs"]}


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(900)
def test_the_dask_path_equals_the_local_run(tmp_path: Path):
    import distributed

    args = ["table", "--only", "I", "--runs", "2", "--camera", "geometric", "--duration", "1"]
    assert main([*args, "--out", str(tmp_path / "local"), "--jobs", "2"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        assert main([*args, "--out", str(tmp_path / "dask"), "--scheduler", c.scheduler_address]) == 0
    local, dask = _runs(tmp_path / "local"), _runs(tmp_path / "dask")
    assert len(local) == 24 and local == dask
    assert "Dask cluster" in (tmp_path / "dask" / "tables.md").read_text()


@pytest.mark.slow
def test_an_unreachable_scheduler_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    args = ["table", "--only", "I", "--runs", "1", "--camera", "geometric", "--duration", "1"]
    assert main([*args, "--out", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("svt-sim: error: cannot reach the Dask scheduler")
