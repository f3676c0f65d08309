"""`svt-sim`: bad input is one line and exit 2; a run prints the documented JSON; closed-loop behaviour."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from svt_sim.cli import main


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def write_csv(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["run", "--scenario", "circle"], "unknown scenario"),
        (["run", "--offset", "0"], "--offset"),
        (["run", "--offset", "-1"], "--offset"),
        (["run", "--offset", "nan"], "--offset"),
        (["run", "--vmax", "inf"], "--vmax"),
        (["run", "--tracker", "magic"], "unknown tracker"),
        (["run", "--camera", "lidar"], "unknown camera"),
        (["run", "--duration", "-5"], "--duration"),
        (["run", "--latency-s", "nan"], "--latency-s"),
        (["run", "--geofence", "1,2,3"], "geofence needs 6"),
        (["run", "--geofence", "a,b,c,d,e,f"], "numbers"),
        (["run", "--geofence", "1,2,-1,1,0.3,2.7"], "excludes the start"),  # start is north 0.5
        (["run", "--geofence", "2,1,-1,1,0.3,2.7"], "north_min"),
        (["run", "--offset"], "expected one argument"),
        (["bogus"], "invalid choice"),
        (["run", "--target-csv", "/nonexistent.csv"], "no such file"),
        (["run", "--yaw-max-deg", "120"], "yaw_max_deg"),
        (["run", "--yaw-max-deg", "-1"], "yaw_max_deg"),
        (["run", "--yaw-max-deg", "nan"], "yaw_max_deg"),
        (["run", "--tau-v", "50", "--camera", "geometric"], "--tau-v / --latency-s: the lead horizon"),
        (["run", "--log", "/proc/svt-x.csv"], "--log /proc/svt-x.csv: cannot write into /proc"),
        (["run", "--log", "/tmp"], "--log /tmp: is a folder"),
        (["run", "--seed", "-1"], "argument --seed: must be an integer >= 0"),
        (["run", "--duration", "1e9"], "argument --duration: must be a number > 0 and <= 3600, got 1e9"),
        (["run", "--fps", "5000"], "argument --fps: must be a number > 0 and <= 1000"),
        (["run", "--speed-scale", "inf"], "argument --speed-scale: must be a number > 0"),
        (["run", "--latency-s", "-0.1"], "argument --latency-s: must be a number >= 0"),
        (["compare", "--duration", "7200", "--arms", "svt,baseline"], "argument --duration: must be a number > 0"),
        (["compare", "--seed", "3", "--arms", "svt,baseline"], "unrecognized arguments: --seed"),  # not --seeds
        (["table", "--only", ""], "--only names no table"),
        (["table", "--duration", "nan"], "argument --duration: must be a number > 0"),
        (["table", "--jobs", "-1"], "argument --jobs: must be an integer >= 0"),
        (["table", "--out", "/proc/svt-x", "--only", "I"], "--out /proc/svt-x: cannot write there"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, needle, capsys):
    code, out, err = run_cli(args, capsys)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert needle in lines[0]
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("t_s,north_m,east_m\n0,1,2\n1,1,2\n", "missing column"),
        ("t_s,north_m,east_m,down_m\n0,1,2,-1\n", "at least two rows"),
        ("t_s,north_m,east_m,down_m\n0,1,2,-1\n1,nan,2,-1\n", "NaN"),
        ("t_s,north_m,east_m,down_m\n0,1,2,-1\n0,1,2,-1\n", "increase"),
        ("t_s,north_m,east_m,down_m\n0,1,2,-1\n1,x,2,-1\n", "not four numbers"),
        ("", "empty"),
        ("t_s,north_m,east_m,down_m\n1,1e300,0,-1.5\n2,-1e300,0,-1.5\n", "more than 1000 m from the origin"),
        ("t_s,north_m,east_m,down_m\n0,1,0,-1.5\n1e-300,101,0,-1.5\n", "m/s, above 100 m/s"),
    ],
)
def test_malformed_csv_is_rejected_in_one_line(tmp_path, text, needle, capsys):
    p = write_csv(tmp_path / "t.csv", text)
    code, _, err = run_cli(["run", "--target-csv", str(p), "--camera", "geometric", "--duration", "1"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_binary_garbage_csv_is_rejected(tmp_path, capsys):
    p = tmp_path / "t.csv"
    p.write_bytes(b"\xff\xfe\x00garbage\x81")
    code, _, err = run_cli(["run", "--target-csv", str(p), "--duration", "1"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_json_output_has_the_documented_fields(capsys):
    code, out, _ = run_cli(["run", "--camera", "geometric", "--duration", "3", "--json"], capsys)
    assert code == 0
    d = json.loads(out)
    for k in (
        "ae_m",
        "ftv",
        "tau_as_s",
        "d_max_m",
        "switches",
        "loss_episodes",
        "geofence_violations",
        "sim_time_s",
        "wall_time_s",
    ):
        assert k in d, k
    assert d["sim_time_s"] == 3 and 0 <= d["ftv"] <= 1 and d["geofence_violations"] == 0


def test_csv_replay_starts_behind_the_target(tmp_path, capsys):
    t = np.linspace(0, 5, 51)
    rows = "\n".join(f"{ti},{1.2},{0.3 * np.sin(ti)},{-1.6}" for ti in t)
    p = write_csv(tmp_path / "t.csv", "t_s,north_m,east_m,down_m\n" + rows + "\n")
    log = tmp_path / "log.csv"
    code, out, _ = run_cli(
        ["run", "--target-csv", str(p), "--camera", "geometric", "--duration", "4", "--json", "--log", str(log)], capsys
    )
    assert code == 0
    d = json.loads(out)
    assert d["ftv"] > 0.9  # a slow target straight ahead stays in view
    assert log.exists()


def _yaw_column(log: Path) -> np.ndarray:
    rows = log.read_text().splitlines()
    col = rows[0].split(",").index("yaw_pursuer_rad")
    return np.array([float(r.split(",")[col]) for r in rows[1:]])


def test_yaw_max_deg_bounds_how_far_svt_plus_turns_the_camera(tmp_path, capsys):
    # GIVEN SVT+ on a target that leaves sideways (Ellip-1.0 x3, where it turns the camera the most)
    args = ["run", "--tracker", "svt-plus", "--camera", "geometric", "--speed-scale", "3", "--duration", "6"]
    turns = {}
    for deg in ("0", "10", "30"):
        log = tmp_path / f"yaw{deg}.csv"
        # WHEN it flies with the camera's turn limited to deg
        assert run_cli([*args, "--yaw-max-deg", deg, "--log", str(log)], capsys)[0] == 0
        turns[deg] = float(np.max(np.abs(_yaw_column(log))))
    # THEN the heading stays within the limit (and the vehicle's heading loop does not overshoot it), and it turns
    # further when allowed to
    assert turns["0"] < 1e-6
    assert 0.5 * np.radians(10) < turns["10"] <= np.radians(10) + 1e-3
    assert np.radians(10) + 0.05 < turns["30"] <= np.radians(30) + 1e-3


def test_a_seeded_run_is_reproducible(capsys):
    args = ["run", "--camera", "rendered", "--duration", "2", "--speed-scale", "2", "--json", "--seed", "7"]
    a = json.loads(run_cli(args, capsys)[1])
    b = json.loads(run_cli(args, capsys)[1])
    for k in ("ae_m", "ftv", "switches"):
        assert a[k] == b[k]


def test_console_script_entry_point_works_from_a_subprocess():
    r = subprocess.run(
        [sys.executable, "-m", "svt_sim.cli", "run", "--offset", "-2"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "offset" in r.stderr


def test_no_output_overwrites_an_input_or_another_output(tmp_path, capsys):
    """GIVEN a replayed trajectory WHEN a run is asked to write its flight log over it, or its plot over its log
    THEN it refuses before flying (exit 2, one line) and the files are as they were."""
    csv = write_csv(tmp_path / "t.csv", "t_s,north_m,east_m,down_m\n0,1.5,0,-1.5\n10,1.5,1,-1.5\n")
    before = csv.read_text()
    base = ["run", "--camera", "geometric", "--duration", "1", "--target-csv", str(csv)]
    code, out, err = run_cli([*base, "--log", str(csv)], capsys)
    assert code == 2 and out == "" and "--log" in err and "would overwrite an input" in err
    code, out, err = run_cli([*base, "--log", str(tmp_path / "f.csv"), "--plot", str(tmp_path / "f.csv")], capsys)
    assert code == 2 and "--plot" in err and "also --log's output" in err
    assert csv.read_text() == before and not (tmp_path / "f.csv").exists()


def test_outputs_in_a_folder_not_made_yet_are_written(tmp_path, capsys):
    """The output checks accept a folder that can be made: the flight log's writer then died after the flight (no
    such file for its sidecar), the flight lost, and the recorder refused its file."""
    new = tmp_path / "new" / "run"
    args = ["--log", str(new / "f.csv"), "--mcap", str(new / "f.mcap"), "--plot", str(new / "f.png")]
    code, _, err = run_cli(["run", "--camera", "geometric", "--duration", "1", *args], capsys)
    assert code == 0, err
    assert sorted(p.name for p in new.iterdir()) == ["f.csv", "f.mcap", "f.meta.json", "f.png"]


def test_a_run_that_fails_leaves_an_earlier_recording_as_it_was(tmp_path, capsys):
    """GIVEN an MCAP recording from an earlier run WHEN a run of the same name fails (its start is outside the
    geofence) THEN the earlier file is untouched and no partial file is left; a run that flies replaces it."""
    mcap = tmp_path / "flight.mcap"
    mcap.write_bytes(b"an earlier recording")
    args = ["run", "--camera", "geometric", "--duration", "1", "--mcap", str(mcap)]
    code, _, err = run_cli([*args, "--geofence", "10,11,10,11,0,3"], capsys)
    assert code == 2 and "excludes the start" in err
    assert mcap.read_bytes() == b"an earlier recording" and sorted(tmp_path.iterdir()) == [mcap]
    code, _, _ = run_cli(args, capsys)
    assert code == 0 and mcap.read_bytes()[:5] == b"\x89MCAP" and sorted(tmp_path.iterdir()) == [mcap]


def test_a_flight_shorter_than_a_tick_prints_its_summary(capsys):
    code, out, err = run_cli(["run", "--camera", "geometric", "--duration", "0.01"], capsys)
    assert code == 0 and "Traceback" not in err and "FTV n/a %" in out


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["speed", "--duration", "nan"], "argument --duration: must be a number > 0"),
        (["latency", "--seed", "-1"], "argument --seed: must be an integer >= 0"),
        (["live", "--rounds", "0"], "argument --rounds: must be an integer >= 1"),
        (["soak", "--minutes", "1", "--out", "/proc/svt-x"], "--out /proc/svt-x: cannot write there"),
        (["soak", "--minutes", "1e9"], "argument --minutes: must be a number > 0 and <= 1440"),
    ],
)
def test_bench_bad_input_is_one_line_and_exit_2(args, needle, capsys):
    from svt_sim.bench import main as bench_main

    try:
        code = bench_main(args)
    except SystemExit as e:  # argparse's own errors
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_a_csv_saved_with_a_byte_order_mark_reads(tmp_path, capsys):
    """A spreadsheet's "CSV UTF-8" starts with a byte-order mark: it was refused as missing column t_s."""
    p = tmp_path / "t.csv"
    p.write_bytes("\ufefft_s,north_m,east_m,down_m\n0,1.5,0,-1.5\n10,1.5,1,-1.5\n".encode())
    code, _, err = run_cli(["run", "--target-csv", str(p), "--camera", "geometric", "--duration", "1"], capsys)
    assert code == 0, err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--duration", "inf"], "argument --duration: must be a number > 0 and <= 3600"),
        (["--offset", "0"], "argument --offset: must be a number > 0"),
        (["--speed-scale", "nan"], "argument --speed-scale: must be a number > 0"),
        (["--scenario", "circle"], "argument --scenario: invalid choice"),
    ],
)
def test_demo_bad_input_is_one_line_and_exit_2(args, needle, capsys):
    from svt_sim.demo import main as demo_main

    with pytest.raises(SystemExit) as e:
        demo_main(args)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


@pytest.mark.parametrize(
    ("module", "prog"),
    [
        ("companion.cli", "svt-companion"),
        ("svt_sim.cli", "svt-sim"),
        ("svt_sim.bench", "svt-bench"),
        ("svt_sim.demo", "svt-demo"),
        ("calibration.cli", "svt-calibrate"),
        ("px4_sitl_mock.cli", "px4-sitl-mock"),
    ],
)
def test_every_tool_names_its_version(module, prog, capsys):
    """What a bug report or a drone's log needs first: `--version` prints the installed package's version."""
    import importlib
    from importlib.metadata import version

    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out == f"{prog} {version('svt-companion')}\n"


@pytest.mark.parametrize(
    ("module", "want"),
    [
        ("svt_sim.cli", "svt-sim: error: the following arguments are required: command\n"),
        ("svt_sim.bench", "svt-bench: error: the following arguments are required: command (see svt-bench --help)\n"),
    ],
)
def test_no_subcommand_is_one_line_and_exit_2(module, want, capsys):
    """Without a subcommand both printed their whole help to stdout (exit 2), unlike every other bad input."""
    import importlib

    try:
        code = importlib.import_module(module).main([])
    except SystemExit as e:  # argparse's own errors
        code = e.code
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and err == want
