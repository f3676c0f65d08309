"""The replayed target trajectories (examples/trajectories): the committed CSVs are what make.py writes, and each has
the shape its description (and the README's results) claims."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from svt_world.scenarios import CsvTrajectory

HERE = Path(__file__).resolve().parents[1] / "examples" / "trajectories"


def _make():
    spec = importlib.util.spec_from_file_location("trajectories_make", HERE / "make.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(name: str) -> np.ndarray:
    return np.loadtxt(HERE / f"{name}.csv", delimiter=",", skiprows=1)


@pytest.mark.parametrize("name", ["zigzag", "weave", "depth", "dash"])
def test_the_committed_csv_is_what_make_py_writes(name, tmp_path, monkeypatch):
    make = _make()
    monkeypatch.setattr(make, "HERE", tmp_path)
    make._write(f"{name}.csv", getattr(make, name)())
    assert (tmp_path / f"{name}.csv").read_text() == (HERE / f"{name}.csv").read_text()
    assert CsvTrajectory.load(HERE / f"{name}.csv").duration_s >= 60.0  # and the replay reads it, 60 s and more


def _derivatives(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.diff(x) / dt
    return v, np.diff(v) / dt


def test_weave_is_zigzags_pattern_at_a_drones_acceleration():
    t, north, east, down = _rows("weave").T
    dt = float(t[1] - t[0])
    zt, _, zeast, zdown = _rows("zigzag").T
    assert np.array_equal(t, zt) and np.all(north == 1.5)
    v_e, a_e = _derivatives(east, dt)
    v_d, a_d = _derivatives(down, dt)
    # the CSV's 0.1 mm rounding makes up to 0.25 m/s^2 of a second difference at 20 ms
    assert np.max(np.abs(a_e)) <= 3.0 + 0.3
    assert np.max(np.abs(a_d)) <= 3.0 + 0.3
    assert np.max(np.abs(v_d)) <= 0.95
    # the same legs: mid-leg at zigzag's 1.2 m/s, and between its climbs and descents zigzag's two altitudes
    assert np.max(np.abs(v_e)) == pytest.approx(1.2, abs=0.01)
    assert set(np.round(-down[1:][np.abs(v_d) < 1e-9], 4).tolist()) == {1.2, 1.8}
    assert np.max(np.abs(east - zeast)) < 0.25  # its turns are rounded, 0.24 m inside zigzag's corners
    # zigzag itself turns and steps instantly: accelerations no vehicle flies
    _, za_e = _derivatives(zeast, dt)
    zv_d, _ = _derivatives(zdown, dt)
    assert np.max(np.abs(za_e)) > 100.0 and np.max(np.abs(zv_d)) > 25.0
    assert math.isclose(float(np.max(np.abs(east))), 0.96, abs_tol=0.005)


@pytest.mark.parametrize("line3", ['"0.02,1.5,0,-1.5', "1" * 200_000])
def test_a_stray_quote_or_a_huge_field_is_one_line_naming_the_line(tmp_path, capsys, line3):
    """A quote never closed makes the rest of the file one field: csv's field limit raised _csv.Error as a
    traceback."""
    from svt_sim.cli import main as sim_main

    p = tmp_path / "t.csv"
    rows = "".join(f"{0.04 * i:.2f},1.5,0,-1.5\n" for i in range(1, 12_000))  # more than the 128 KiB limit
    p.write_text(f"t_s,north_m,east_m,down_m\n0,1.5,0,-1.5\n{line3}\n{rows}")
    before = p.read_bytes()
    assert sim_main(["run", "--camera", "geometric", "--duration", "1", "--target-csv", str(p)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err == f"svt-sim: error: {p}: line 3: field larger than field limit (131072)\n"
    assert p.read_bytes() == before
