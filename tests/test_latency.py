"""The latency bench: its recording replays the same pixels, its report says what it measured, and the newest-frame
accounting counts drops as companion.adapters.frames does. No speed is asserted (benchmarks report speed)."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace

import pytest

from svt_sim.bench import main as bench_main
from svt_sim.latency import bench_config, newest_frame_wins, record_flight, replay_frames, run_latency_bench


def test_newest_frame_wins_counts_the_frames_a_slow_consumer_never_sees() -> None:
    period = 0.010
    # Every frame processed within its period: nothing dropped.
    assert newest_frame_wins([0.004] * 50, period) == 0
    # One 35 ms frame at 0 s: frames 1, 2 arrive and are overwritten by frame 3 (at 30 ms) before it is done.
    assert newest_frame_wins([0.035] + [0.001] * 9, period) == 2
    # Always 25 ms: the consumer takes frames 0, 2, 5, 7, 10, ... 30 (two of every five), the other 18 are dropped.
    assert newest_frame_wins([0.025] * 31, period) == 18
    # A frame finishing exactly when the next arrives drops none.
    assert newest_frame_wins([0.010] * 20, period) == 0
    assert newest_frame_wins([], period) == 0


def test_bench_config_flies_long_enough_for_the_frames() -> None:
    cfg = bench_config(300, 4)
    assert cfg.seed == 4 and cfg.speed_scale > 1.0 and cfg.tracker.kind == "svt" and cfg.use_roi
    rec = record_flight(replace(cfg, duration_s=0.3))
    assert len(rec.frames) >= 25
    assert rec.frames[1].t_capture_s == pytest.approx(cfg.camera_sim.frame_period_s)


def test_replay_renders_the_recorded_pixels_and_the_report_is_complete() -> None:
    # GIVEN a short bench (the flight's start: the target in view and tracked)
    res = run_latency_bench(60, seed=3)
    # THEN it measured every frame both ways and reports what the issue asks for
    assert res["frames"] == 60
    assert res["full_frame_detect_ms"]["n"] == res["pipeline_ms"]["n"] == 60
    for k in ("full_frame_detect_ms", "pipeline_ms"):
        assert 0.0 < res[k]["median"] <= res[k]["p99"] <= res[k]["max"]
    assert 0 < res["frames_with_marker"] <= 60
    assert 0.9 <= res["detection_agreement"] <= 1.0
    assert 0.0 <= res["roi_hit_rate"] <= 1.0 and res["observer"]["roi_hits"] >= res["frames_with_marker"] - 3
    assert res["machine"] and res["flight"]["seed"] == 3
    assert math.isfinite(res["pipeline_over_full_median"])


def test_record_and_replay_are_deterministic() -> None:
    cfg = replace(bench_config(40, 1), duration_s=0.25)
    a, b = record_flight(cfg), record_flight(cfg)
    assert [f.crc32 for f in a.frames] == [f.crc32 for f in b.frames]
    # replay_frames raises if a re-rendered frame differs from the recorded one
    assert sum(1 for _ in replay_frames(a)) == len(a.frames)


def test_bench_cli_rejects_too_few_frames(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:  # argparse's own error, as for every flag's number
        bench_main(["latency", "--frames", "5"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--frames" in err and "Traceback" not in err


def test_speed_bench_reports_every_configuration_with_the_machine(capsys: pytest.CaptureFixture[str]) -> None:
    """A tiny speed bench: both cameras for both scenarios, each with its spread, and what it ran on."""
    assert bench_main(["speed", "--duration", "0.2", "--repeats", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    runs = {(r["speed_scale"], r["camera"]): r for r in res["runs"]}
    assert set(runs) == {(1.0, "rendered"), (1.0, "geometric"), (3.0, "rendered"), (3.0, "geometric")}
    for r in runs.values():
        assert 0 < r["realtime_factor_min"] <= r["realtime_factor_median"] <= r["realtime_factor_max"]
    assert res["machine_before"]["cores"] >= 1 and res["machine_before"]["python"]
    with pytest.raises(SystemExit) as bad:  # argparse's one-line error
        bench_main(["speed", "--repeats", "0"])
    assert bad.value.code == 2


def test_instructions_bench_rejects_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:  # argparse's own error, as for every flag's number
        bench_main(["instructions", "--speed-scale", "0"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--speed-scale" in err and "Traceback" not in err


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind is not installed")
def test_instructions_bench_counts_a_positive_rate_that_grows_with_the_work(capsys: pytest.CaptureFixture[str]) -> None:
    """Under valgrind (about a minute): a flight three times longer counts more instructions (the difference is the
    per-second figure `svt-bench instructions` reports; the numbers themselves are reported, not asserted)."""
    from svt_sim.bench import _count_instructions

    geo = _count_instructions(0.5, 1.0, "geometric", 0)
    geo_longer = _count_instructions(1.5, 1.0, "geometric", 0)
    assert geo_longer > geo > 0
    assert (
        bench_main(["_flight", "--duration", "0.2", "--speed-scale", "1", "--camera", "geometric", "--seed", "0"]) == 0
    )
