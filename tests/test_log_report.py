"""`svt-companion log-report`: a flight log gives back the metrics and the plot of the run that wrote it."""

from __future__ import annotations

import json

import pytest

from companion.cli import main as companion_main
from svt_sim.cli import main as sim_main


def test_log_report_reproduces_the_simulators_metrics(tmp_path, capsys):
    log = tmp_path / "run.csv"
    assert (
        sim_main(["run", "--camera", "geometric", "--duration", "8", "--speed-scale", "3", "--json", "--log", str(log)])
        == 0
    )
    sim = json.loads(capsys.readouterr().out)
    png = tmp_path / "run.png"
    assert companion_main(["log-report", str(log), "--json", "--plot", str(png)]) == 0
    rep = json.loads(capsys.readouterr().out)
    for k in ("ae_m", "ftv", "switches", "loss_episodes", "d_max_m"):
        assert rep[k] == pytest.approx(sim[k], rel=1e-9, abs=1e-12), k
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("content", [None, "garbage\n", "t_s,mode\n1,visual\n"])
def test_a_bad_log_is_one_line_and_exit_2(tmp_path, capsys, content):
    p = tmp_path / "bad.csv"
    if content is not None:
        p.write_text(content)
    assert companion_main(["log-report", str(p)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.parametrize(
    ("flag", "name", "needle"),
    [
        ("--plot", "SELF", "would overwrite an input"),  # the flight log itself: it used to become a PNG
        ("--plot", "SIDECAR", "would overwrite an input"),  # its metadata, read with it: that too became a PNG
        ("--plot", "/proc/svt-x.png", "cannot write into /proc"),
        ("--still", "still.txt", "must end in .png or .jpg or .jpeg"),
        ("--still-at", "nan", "--still-at must be a number"),
    ],
)
def test_a_bad_output_is_refused_before_anything_is_written(tmp_path, capsys, flag, name, needle):
    log = tmp_path / "f.csv"
    assert sim_main(["run", "--camera", "geometric", "--duration", "2", "--log", str(log)]) == 0
    meta = tmp_path / "f.meta.json"
    before, meta_before = log.read_bytes(), meta.read_bytes()
    capsys.readouterr()
    named = {"SELF": str(log), "SIDECAR": str(meta)}
    value = named.get(name) or (name if name.startswith(("/", "nan")) else str(tmp_path / name))
    extra = ["--still", str(tmp_path / "s.png")] if flag == "--still-at" else []
    assert companion_main(["log-report", str(log), flag, value, *extra]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err
    if name in named:
        assert err == f"svt-companion: error: {flag} {value}: would overwrite an input\n"
    assert log.read_bytes() == before and meta.read_bytes() == meta_before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.csv", "f.meta.json"]


@pytest.mark.parametrize(("edit", "needle"), [("nan", "t_s must be a finite number"), ("back", "goes back in time")])
def test_a_log_whose_time_is_broken_is_refused(tmp_path, capsys, edit, needle):
    """A NaN or a step back in t_s used to report '101 ticks, nan s' or '-2.0 s' with exit 0."""
    log = tmp_path / "f.csv"
    assert sim_main(["run", "--camera", "geometric", "--duration", "2", "--log", str(log)]) == 0
    lines = log.read_text().splitlines()
    cells = lines[5].split(",")
    cells[0] = "nan" if edit == "nan" else "-1"
    lines[5] = ",".join(cells)
    log.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert companion_main(["log-report", str(log)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err and "line 6" in err, err
