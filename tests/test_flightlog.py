"""Flight log: exact round trip of every TickRecord field, metadata sidecar, streaming, malformed files."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.core.params import SafetyParams, TrackerParams
from companion.core.types import Mode, SwitchReason, TickRecord
from companion.flightlog import (
    COLUMNS,
    FIELD_COLUMNS,
    FlightLogError,
    FlightLogWriter,
    metadata_path,
    read_flight_log,
    write_flight_log,
)


def random_ticks(rng: np.random.Generator, n: int) -> list[TickRecord]:
    modes = list(Mode)
    reasons: list[SwitchReason | None] = [None, *SwitchReason]
    out = []
    for i in range(n):
        est = rng.normal(size=3) if rng.random() < 0.7 else np.full(3, math.nan)
        out.append(
            TickRecord(
                t_s=1000.0 + i * 0.02 + float(rng.random()) * 1e-7,
                mode=modes[int(rng.integers(len(modes)))],
                detected=bool(rng.random() < 0.5),
                p_pursuer_ned_m=rng.normal(size=3),
                v_pursuer_ned_m_s=rng.normal(size=3),
                p_target_est_ned_m=est,
                v_target_est_ned_m_s=rng.normal(size=3) * 1e-9,
                v_cmd_ned_m_s=np.array([math.inf, -0.0, 1e300]) if i == 3 else rng.normal(size=3),
                p_target_true_ned_m=rng.normal(size=3),
                offset_ned_m=np.array([1.0, 0.0, 0.0]),
                frames=int(rng.integers(0, 4)),
                frames_detected=int(rng.integers(0, 2)),
                switch_reason=reasons[int(rng.integers(len(reasons)))],
                recovery_pose_ned_m=rng.normal(size=3) if rng.random() < 0.3 else None,
                recoverable=[None, True, False][int(rng.integers(3))],
                rpy_pursuer_rad=rng.normal(size=3) if rng.random() < 0.8 else None,
                p_target_cov_ned_m2=(lambda a: a @ a.T)(rng.normal(size=(3, 3))) if rng.random() < 0.7 else None,
                reach_lo_ned_m=(lo := rng.normal(size=3)) if (box := rng.random() < 0.3) else None,
                reach_hi_ned_m=lo + 1.0 if box else None,
            )
        )
    return out


def assert_same(a: TickRecord, b: TickRecord) -> None:
    for f in dataclasses.fields(TickRecord):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray), f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)  # NaN == NaN here; floats must be bit-exact
        else:
            assert x == y, f.name


def test_every_tick_record_field_has_columns() -> None:
    """If TickRecord grows a field, this fails until the log (and docs/flight-log.md) carry it."""
    assert {f.name for f in dataclasses.fields(TickRecord)} == set(FIELD_COLUMNS)
    mapped = [c for cols in FIELD_COLUMNS.values() for c in cols]
    assert sorted(mapped) == sorted(COLUMNS)
    doc = (Path(__file__).parent.parent / "docs" / "flight-log.md").read_text(encoding="utf-8")
    for c in COLUMNS:
        assert f"`{c}`" in doc, c


def test_a_version_1_log_reads_without_the_version_2_columns(tmp_path: Path) -> None:
    ticks = random_ticks(np.random.default_rng(3), 20)
    path = tmp_path / "v2.csv"
    write_flight_log(path, ticks)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    keep = [i for i, c in enumerate(header) if not c.startswith(("roll_", "pitch_", "yaw_", "p_target_cov_", "reach_"))]
    assert len(header) - len(keep) == 3 + 6 + 6
    v1 = tmp_path / "v1.csv"
    v1.write_text("\n".join(",".join(row.split(",")[i] for i in keep) for row in lines) + "\n")
    back = read_flight_log(v1).ticks
    assert len(back) == 20
    for a, b in zip(back, ticks, strict=True):
        assert a.rpy_pursuer_rad is None and a.p_target_cov_ned_m2 is None and a.reach_lo_ned_m is None
        np.testing.assert_array_equal(a.p_pursuer_ned_m, b.p_pursuer_ned_m)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    ticks = random_ticks(np.random.default_rng(7), 200)
    path = tmp_path / "flight.csv"
    write_flight_log(path, ticks, {"scenario": "Ellip-1.0", "seed": 3})
    log = read_flight_log(path)
    assert len(log.ticks) == len(ticks)
    for a, b in zip(ticks, log.ticks, strict=True):
        assert_same(a, b)
    assert log.metadata["format"] == "svt-flight-log"
    assert log.metadata["columns"] == list(COLUMNS)
    assert log.metadata["run"] == {"scenario": "Ellip-1.0", "seed": 3}


def test_csv_is_plain_with_units_in_the_header(tmp_path: Path) -> None:
    path = tmp_path / "f.csv"
    write_flight_log(path, random_ticks(np.random.default_rng(1), 3))
    header, *rows = path.read_text(encoding="utf-8").splitlines()
    assert header.split(",")[:8] == [
        "t_s",
        "mode",
        "switch_reason",
        "detected",
        "frames",
        "frames_detected",
        "p_pursuer_n_m",
        "p_pursuer_e_m",
    ]
    assert len(rows) == 3 and all(len(r.split(",")) == len(COLUMNS) for r in rows)


def test_metadata_takes_parameter_dataclasses_and_stays_strict_json(tmp_path: Path) -> None:
    path = tmp_path / "f.csv"
    meta = {"tracker": TrackerParams(), "safety": SafetyParams(), "mode": Mode.VISUAL, "x": math.nan}
    write_flight_log(path, [], meta)
    raw = json.loads(metadata_path(path).read_text(encoding="utf-8"))
    assert raw["run"]["tracker"]["vmax_axis_m_s"] == 1.0
    assert raw["run"]["safety"]["geofence"]["north_max_m"] == 2.5
    assert raw["run"]["mode"] == "visual" and raw["run"]["x"] is None
    assert read_flight_log(path).ticks == []


def test_streaming_writer_is_readable_before_close(tmp_path: Path) -> None:
    path = tmp_path / "live.csv"
    ticks = random_ticks(np.random.default_rng(2), 12)
    with FlightLogWriter(path, flush_every=5) as w:
        for tk in ticks:
            w.write(tk)
        assert len(read_flight_log(path).ticks) == 10  # two flushes so far
    assert len(read_flight_log(path).ticks) == 12
    with pytest.raises(ValueError, match="closed"):
        w.write(ticks[0])


def test_malformed_logs_give_one_line_errors(tmp_path: Path) -> None:
    good = tmp_path / "good.csv"
    write_flight_log(good, random_ticks(np.random.default_rng(3), 2))
    header, row1, _row2 = good.read_text(encoding="utf-8").splitlines()

    cases = {
        "empty.csv": ("", "empty"),
        "cols.csv": ("t_s,mode\n1.0,visual\n", "lacks column"),
        "mode.csv": (header + "\n" + row1.replace(row1.split(",")[1], "cruising", 1) + "\n", "line 2"),
        "num.csv": (header + "\n" + row1.replace(row1.split(",")[0], "soon", 1) + "\n", "line 2"),
    }
    for name, (text, msg) in cases.items():
        p = tmp_path / name
        p.write_text(text, encoding="utf-8")
        with pytest.raises(FlightLogError, match=msg) as ei:
            read_flight_log(p)
        assert "\n" not in str(ei.value)
    with pytest.raises(FlightLogError, match="cannot open"):
        read_flight_log(tmp_path / "absent.csv")


@pytest.mark.parametrize("where", ["in a quote never closed", "in a cell quoted whole"])
def test_a_stray_quote_is_one_short_line_naming_the_file_and_line(tmp_path: Path, capsys, where: str) -> None:
    """A quote not closed makes the rest of the log one field: csv's field limit was a _csv.Error traceback, and a
    quote closed further on made a cell of many lines that the error quoted whole."""
    from companion.cli import main as companion_main

    p = tmp_path / "f.csv"
    write_flight_log(p, random_ticks(np.random.default_rng(5), 400))  # > 128 KiB after line 3
    lines = p.read_text(encoding="utf-8").splitlines(keepends=True)
    lines[2] = '"' + lines[2]
    if where == "in a cell quoted whole":
        lines[4] = lines[4].replace(",", '",', 1)
    p.write_text("".join(lines), encoding="utf-8")
    before = p.read_bytes()
    assert companion_main(["log-report", str(p)]) == 2
    err = capsys.readouterr().err
    if where == "in a quote never closed":
        assert err == f"svt-companion: error: flight log {p} line 3: field larger than field limit (131072)\n"
    else:
        assert err.startswith(f"svt-companion: error: flight log {p} line 3: could not convert string to float")
        assert err.endswith("...\n") and err.count("\n") == 1 and len(err) < 400 + len(str(p))
    assert p.read_bytes() == before


@pytest.mark.parametrize(("sidecar", "why"), [(b"\x89PNG\r\n", "is not valid JSON"), (b"[1]", "is not a JSON object")])
def test_a_sidecar_that_is_no_json_object_is_one_line(tmp_path: Path, sidecar: bytes, why: str) -> None:
    """A sidecar that is not UTF-8 (a plot written over it) was UnicodeDecodeError's message, naming no file."""
    p = tmp_path / "f.csv"
    write_flight_log(p, random_ticks(np.random.default_rng(6), 2))
    metadata_path(p).write_bytes(sidecar)
    with pytest.raises(FlightLogError) as ei:
        read_flight_log(p)
    assert str(ei.value).startswith(f"flight log metadata {metadata_path(p)} {why}") and "\n" not in str(ei.value)


def _log_with_tail(tmp_path: Path, tail: str) -> tuple[Path, int, int]:
    """A 20-row log whose end a crash damaged: (path, rows intact, bytes dropped)."""
    p = tmp_path / "f.csv"
    write_flight_log(p, random_ticks(np.random.default_rng(7), 20))
    data = p.read_bytes()
    last = data.rstrip(b"\n").rfind(b"\n") + 1  # where the last row starts
    if tail == "torn":
        data = data[: last + 40]
    elif tail == "zeros after a torn row":
        data = data[: last + 40] + bytes(4096)
    else:  # zero fill after a complete row
        data += bytes(4096)
    p.write_bytes(data)
    return p, 20 if tail == "zeros" else 19, len(data) - (len(data) - 4096 if tail == "zeros" else last)


@pytest.mark.parametrize("tail", ["torn", "zeros after a torn row", "zeros"])
def test_log_report_reads_a_log_with_a_torn_tail_up_to_its_last_complete_row(tmp_path: Path, capsys, tail: str) -> None:
    """A power loss leaves the last row cut short or the tail zero-filled: the whole log was refused ("line 22:
    list index out of range")."""
    from companion.cli import main as companion_main

    p, rows, dropped = _log_with_tail(tmp_path, tail)
    before = p.read_bytes()
    assert companion_main(["log-report", str(p), "--json"]) == 0
    out, err = capsys.readouterr()
    line = 22 if tail == "zeros" else 21
    assert err == (
        f"svt-companion: warning: {p} ends in a torn row or zero fill: dropped its last {dropped} bytes (line {line} "
        "on); read up to its last complete row\n"
    )
    assert json.loads(out)["switches"] >= 0  # the report of the rows kept
    log = read_flight_log(p, allow_torn_tail=True)
    assert len(log.ticks) == rows and log.torn_tail is not None and log.torn_tail.dropped_bytes == dropped
    assert p.read_bytes() == before


def test_a_torn_tail_is_an_error_unless_allowed(tmp_path: Path) -> None:
    """By default the reader refuses it: the soak's flight_log invariant reads so, and counts a torn row (the
    service's one write per row should leave none) as a violation."""
    p, _, dropped = _log_with_tail(tmp_path, "torn")
    with pytest.raises(FlightLogError) as ei:
        read_flight_log(p)
    assert str(ei.value) == (
        f"flight log {p} line 21: the file ends in a torn row or zero fill ({dropped} bytes from this line on)"
    )


def test_a_damaged_row_before_the_last_is_still_an_error(tmp_path: Path, capsys) -> None:
    from companion.cli import main as companion_main

    p = tmp_path / "f.csv"
    write_flight_log(p, random_ticks(np.random.default_rng(8), 20))
    lines = p.read_bytes().split(b"\n")
    lines[10] = lines[10][:30]  # line 11 torn, the rows after it whole
    p.write_bytes(b"\n".join(lines))
    assert companion_main(["log-report", str(p)]) == 2
    assert capsys.readouterr().err == f"svt-companion: error: flight log {p} line 11: list index out of range\n"


def test_plot_of_a_logged_run(tmp_path: Path) -> None:
    """A logged run read back and plotted: a PNG showing both visible (green) and hidden (red) path colours."""
    from matplotlib.image import imread

    from companion.core.params import Geofence
    from companion.evaluation.plot import plot_log, plot_run

    ticks = []
    for i in range(300):
        t = i * 0.02
        visible = not (100 <= i < 160)
        target = np.array([1.5, 1.5 * math.sin(t), -1.5 - 0.5 * math.cos(t)])
        pursuer = target - np.array([1.0, 0.0, 0.0]) + 0.2 * np.array([0.0, math.sin(3 * t), 0.0])
        ticks.append(
            TickRecord(
                t_s=t,
                mode=Mode.VISUAL if visible else Mode.RECOVERY,
                detected=visible,
                p_pursuer_ned_m=pursuer,
                v_pursuer_ned_m_s=np.zeros(3),
                p_target_est_ned_m=target,
                v_target_est_ned_m_s=np.zeros(3),
                v_cmd_ned_m_s=np.zeros(3),
                p_target_true_ned_m=target,
                offset_ned_m=np.array([1.0, 0.0, 0.0]),
                frames=2,
                frames_detected=2 if visible else 0,
                switch_reason=SwitchReason.TARGET_LEFT_VIEW if i == 100 else None,
                recovery_pose_ned_m=np.array([-0.5, 0.5, -1.5]) if i == 100 else None,
            )
        )
    log = tmp_path / "run.csv"
    write_flight_log(log, ticks)
    png = plot_log(log, tmp_path / "fig" / "run.png", "Ellip-1.0, SVT")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(png)[..., :3]
    green = np.all(np.abs(img - np.array([0x1A, 0x98, 0x50]) / 255) < 0.02, axis=-1).sum()
    red = np.all(np.abs(img - np.array([0xD7, 0x30, 0x27]) / 255) < 0.02, axis=-1).sum()
    assert green > 200 and red > 50
    # Degenerate input still gives a figure, not an exception.
    assert plot_run([], tmp_path / "empty.png", "empty", geofence=Geofence()).exists()
    assert plot_run(ticks[:1], tmp_path / "one.png", "one").exists()


KILLED_WRITER = """
import sys, time
import numpy as np
from pathlib import Path
from companion.core.types import Mode, TickRecord
from companion.service import LogThread
log = LogThread(Path(sys.argv[1]), {})
z = np.zeros(3)
for i in range(int(sys.argv[2])):
    log.put(TickRecord(t_s=float(i), mode=Mode.VISUAL, detected=True, frames=i, frames_detected=i,
                       p_pursuer_ned_m=z, v_pursuer_ned_m_s=z, p_target_est_ned_m=z, v_target_est_ned_m_s=z,
                       v_cmd_ned_m_s=z, p_target_true_ned_m=z, offset_ned_m=z))
print("logged", flush=True)
time.sleep(60)
"""


@pytest.mark.integration
def test_the_services_log_keeps_every_row_through_a_kill_9(tmp_path: Path) -> None:
    """Found by the soak: rows were flushed every 50 ticks, so a kill -9 lost up to a second of them and could leave
    a torn last line; then, written by a thread of their own, a starved thread lost 63 rows to the watchdog's abort.
    Each row now reaches the kernel in the call that logs it: killed at once after the last call, none is lost."""
    import signal
    import subprocess
    import sys

    path = tmp_path / "flight.csv"
    n = 123  # not a multiple of the old flush period
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path), str(n)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "logged\n"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()
    ticks = read_flight_log(path).ticks
    assert [tk.frames for tk in ticks] == list(range(n))


def test_a_log_with_no_row_yet_already_parses(tmp_path: Path) -> None:
    """Found by the soak: a service killed between opening its log and its first row left an empty file, which does
    not parse ("no header"). The header reaches the kernel when the log is opened."""
    path = tmp_path / "flight.csv"
    w = FlightLogWriter(path, {"vehicle": "t"})
    try:
        assert read_flight_log(path).ticks == []  # read while the writer still has it open
    finally:
        w.close()


def _tick(i: int) -> TickRecord:
    z = np.zeros(3)
    return TickRecord(
        t_s=float(i),
        mode=Mode.VISUAL,
        detected=True,
        frames=i,
        frames_detected=i,
        p_pursuer_ned_m=z,
        v_pursuer_ned_m_s=z,
        p_target_est_ned_m=z,
        v_target_est_ned_m_s=z,
        v_cmd_ned_m_s=z,
        p_target_true_ned_m=z,
        offset_ned_m=z,
    )


def test_the_services_log_counts_exactly_the_rows_a_full_disk_lost(tmp_path: Path) -> None:
    """Found with the log's descriptor on /dev/full: the file's buffer kept the rows whose flush failed and wrote
    them once space came back, so 50 rows were counted dropped while 27 were missing. Each row is now one write()
    that either lands whole or leaves nothing: the rows on disk and `dropped` add up to the rows put, and the ones
    missing are those put while the disk was full."""
    import os

    from companion.service import LogThread

    path = tmp_path / "flight.csv"
    log = LogThread(path, {})
    try:
        for i in range(10):
            log.put(_tick(i))
        saved = os.dup(log._fd)
        full = os.open("/dev/full", os.O_WRONLY)
        try:
            os.dup2(full, log._fd)
            for i in range(10, 60):
                log.put(_tick(i))
            assert log.dropped == 50
        finally:
            os.dup2(saved, log._fd)
            os.close(full)
            os.close(saved)
        for i in range(60, 70):
            log.put(_tick(i))
    finally:
        log.close()
    frames = [tk.frames for tk in read_flight_log(path).ticks]
    assert len(frames) + log.dropped == 70
    assert frames == [*range(10), *range(60, 70)]


def test_a_row_the_disk_took_only_part_of_leaves_no_torn_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A regular file on a filling disk may take the first bytes of a row and refuse the rest. The torn part is cut
    off again, the row is dropped as a whole, and the log still reads."""
    import errno
    import os

    import companion.flightlog as flightlog

    path = tmp_path / "flight.csv"
    w = FlightLogWriter(path, {}, direct=True)
    real_write = os.write
    calls = {"n": 0}

    def write(fd: int, data: bytes) -> int:
        """As the kernel does at the last free block: a short write, then ENOSPC for the rest."""
        if fd != w.fileno():
            return real_write(fd, data)
        calls["n"] += 1
        if calls["n"] == 1:
            return real_write(fd, data[: len(data) // 2])
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    try:
        w.write(_tick(0))
        monkeypatch.setattr(flightlog.os, "write", write)
        with pytest.raises(OSError, match="No space"):
            w.write(_tick(1))
        w.write(_tick(2))
    finally:
        w.close()
    assert [tk.frames for tk in read_flight_log(path).ticks] == [0, 2]
