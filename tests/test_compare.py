"""`svt-sim compare`: the paired difference and its interval; each flight is `svt-sim run`'s; bad input is one line."""

from __future__ import annotations

import json
import math

import pytest

from companion.evaluation.paired import paired_difference
from svt_sim.cli import main


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_paired_difference_is_student_t_on_the_differences():
    # differences 1, 2, 3: mean 2, sd 1; t(0.975, 2 dof) = 4.302653 -> half-width 4.302653 / sqrt(3)
    p = paired_difference([1.5, 2.5, 3.5], [0.5, 0.5, 0.5])
    assert (p.n, p.mean_a, p.mean_b, p.diff, p.sd) == (3, 2.5, 0.5, 2.0, 1.0)
    half = 4.302653 / math.sqrt(3.0)
    assert p.lo == pytest.approx(2.0 - half, abs=1e-6) and p.hi == pytest.approx(2.0 + half, abs=1e-6)


def test_pairing_removes_what_the_seeds_share():
    # each arm spreads by 10 over the seeds, their difference by nothing: the interval has no width
    p = paired_difference([10.0, 20.0, 30.0], [9.0, 19.0, 29.0])
    assert p.diff == pytest.approx(1.0) and p.lo == pytest.approx(1.0) and p.hi == pytest.approx(1.0)


def test_one_seed_has_no_interval():
    p = paired_difference([1.0], [0.25])
    assert p.diff == 0.75 and p.sd is None and p.lo is None and p.hi is None


@pytest.mark.parametrize(("a", "b"), [([1.0, 2.0], [1.0]), ([], []), ([1.0, math.nan], [1.0, 2.0])])
def test_paired_difference_refuses_what_does_not_pair(a, b):
    with pytest.raises(ValueError, match="paired values"):
        paired_difference(a, b)


def test_compare_flies_each_arm_as_svt_sim_run_does(capsys):
    """GIVEN two arms and two seeds WHEN compared THEN every flight equals `svt-sim run` with that arm and seed, and
    the difference is the mean of the per-seed differences."""
    flight = ["--scenario", "slem", "--speed-scale", "2", "--camera", "geometric", "--duration", "3"]
    code, out, _ = run_cli(["compare", *flight, "--arms", "svt-plus,baseline:lead", "--seeds", "2", "--json"], capsys)
    assert code == 0
    d = json.loads(out)
    assert d["arms"] == ["svt-plus (lead)", "baseline (lead)"]
    for i, (tracker, law) in enumerate((("svt-plus", "lead"), ("baseline", "lead"))):
        for seed in (0, 1):
            args = ["run", *flight, "--tracker", tracker, "--visual-law", law, "--seed", str(seed), "--json"]
            alone = json.loads(run_cli(args, capsys)[1])
            got = d["runs"][i][seed]
            assert (got["ae_m"], got["ftv"], got["seed"], got["tracker"]) == (
                alone["ae_m"],
                alone["ftv"],
                seed,
                tracker,
            )
    diffs = [d["runs"][0][s]["ae_m"] - d["runs"][1][s]["ae_m"] for s in (0, 1)]
    assert d["ae_m"]["diff"] == pytest.approx(sum(diffs) / 2) and d["ae_m"]["n"] == 2
    assert d["ae_m"]["lo"] <= d["ae_m"]["diff"] <= d["ae_m"]["hi"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--arms", "svt"], "two arms"),
        (["--arms", "svt,baseline,svt-plus"], "two arms"),
        (["--arms", "magic,svt"], "unknown tracker"),
        (["--arms", "svt,baseline:fast"], "unknown visual law"),
        (["--arms", ":lead,svt"], "TRACKER[:LAW]"),
        (["--arms", "svt,baseline", "--seeds", "0"], "--seeds"),
        (["--arms", "svt,baseline", "--jobs", "-1"], "--jobs"),
        (["--arms", "svt,baseline", "--offset", "0"], "--offset"),
        (["--arms", "svt,baseline", "--target-csv", "/nonexistent.csv"], "no such file"),
        (["--seeds", "2"], "--arms"),
    ],
)
def test_bad_compare_input_is_one_line_and_exit_2(args, needle, capsys):
    code, out, err = run_cli(["compare", *args], capsys)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
