"""Per-tick flight log: a CSV file with a header, one row per TickRecord, and a JSON sidecar with the run's metadata.

Columns (docs/flight-log.md describes each with its unit): scalars by name, NED vectors as three columns with the
axis in place of `ned` (`p_pursuer_ned_m` -> `p_pursuer_n_m, p_pursuer_e_m, p_pursuer_d_m`), the attitude as roll,
pitch and yaw, the target's position covariance as its six upper-triangle entries, NaN for unknown, enums by their
value, booleans as 1 / 0 and an empty cell for None. Version 2 added the columns after `recoverable` (attitude,
covariance, reach box); a version-1 log without them reads with those fields None. The sidecar `<log>.meta.json`
next to `<log>.csv` holds the format name and version, the column list and whatever metadata the caller gives
(scenario, parameters, seed, software version).

A log written while flying stays readable if the process dies: rows are flushed every `flush_every` ticks (the
service writes each row in its tick with `direct=True`, one write() to the descriptor, so a kill -9 loses none,
and fsyncs once a second for a crash of the machine). A direct row the kernel does not take (a full disk) raises
OSError and leaves nothing of itself in the file: the rows on disk are exactly those whose write() returned.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import enum
import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from companion.core.types import Mode, SwitchReason, TickRecord

__all__ = [
    "COLUMNS",
    "FIELD_COLUMNS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FlightLog",
    "FlightLogError",
    "FlightLogWriter",
    "TornTail",
    "metadata_path",
    "read_flight_log",
    "write_flight_log",
]

FORMAT_NAME = "svt-flight-log"
FORMAT_VERSION = 2

# TickRecord fields in column order; vectors are expanded to n / e / d columns.
_SCALARS_HEAD = ("t_s", "mode", "switch_reason", "detected", "frames", "frames_detected")
_VECTORS = (
    "p_pursuer_ned_m",
    "v_pursuer_ned_m_s",
    "p_target_est_ned_m",
    "v_target_est_ned_m_s",
    "v_cmd_ned_m_s",
    "p_target_true_ned_m",
    "offset_ned_m",
    "recovery_pose_ned_m",
)
_SCALARS_TAIL = ("recoverable",)
# version 2: optional everywhere (a version-1 log lacks them)
_VECTORS_V2 = ("reach_lo_ned_m", "reach_hi_ned_m")
_RPY = ("roll_pursuer_rad", "pitch_pursuer_rad", "yaw_pursuer_rad")
_COV_IDX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_COV = tuple(f"p_target_cov_{'ned'[i]}{'ned'[j]}_m2" for i, j in _COV_IDX)
_OPTIONAL_VECTORS = frozenset({"recovery_pose_ned_m", *_VECTORS_V2})


def _vector_columns(field: str) -> tuple[str, str, str]:
    return (field.replace("_ned_", "_n_"), field.replace("_ned_", "_e_"), field.replace("_ned_", "_d_"))


_COLUMNS_V2: tuple[str, ...] = (*_RPY, *_COV, *(c for f in _VECTORS_V2 for c in _vector_columns(f)))
COLUMNS: tuple[str, ...] = (
    *_SCALARS_HEAD,
    *(c for f in _VECTORS for c in _vector_columns(f)),
    *_SCALARS_TAIL,
    *_COLUMNS_V2,
)
# each TickRecord field -> its columns
FIELD_COLUMNS: dict[str, tuple[str, ...]] = {
    **{f: (f,) for f in (*_SCALARS_HEAD, *_SCALARS_TAIL)},
    **{f: _vector_columns(f) for f in (*_VECTORS, *_VECTORS_V2)},
    "rpy_pursuer_rad": _RPY,
    "p_target_cov_ned_m2": _COV,
}


class FlightLogError(ValueError):
    """A flight log that cannot be read; the message is one line naming the file and the problem."""


@dataclass(frozen=True)
class TornTail:
    """What a crash left at a log's end, dropped when read: a row cut short and / or zero fill."""

    line: int  # the line it starts on
    dropped_bytes: int

    def describe(self) -> str:
        return f"the file ends in a torn row or zero fill ({self.dropped_bytes} bytes from this line on)"


@dataclass(frozen=True)
class FlightLog:
    ticks: list[TickRecord]
    metadata: dict[str, Any]
    torn_tail: TornTail | None = None  # read_flight_log(allow_torn_tail=True) only


def metadata_path(log_path: str | Path) -> Path:
    return Path(log_path).with_suffix(".meta.json")


def _fmt_float(x: float) -> str:
    return repr(float(x))


def _row(tick: TickRecord) -> list[str]:
    row = [
        _fmt_float(tick.t_s),
        tick.mode.value,
        "" if tick.switch_reason is None else tick.switch_reason.value,
        "1" if tick.detected else "0",
        str(int(tick.frames)),
        str(int(tick.frames_detected)),
    ]
    for f in _VECTORS:
        vec = getattr(tick, f)
        if vec is None:
            row.extend(("nan", "nan", "nan"))
        else:
            row.extend(_fmt_float(v) for v in np.asarray(vec, dtype=np.float64).reshape(3))
    row.append("" if tick.recoverable is None else ("1" if tick.recoverable else "0"))
    row.extend(_floats(tick.rpy_pursuer_rad, 3))
    cov = tick.p_target_cov_ned_m2
    row.extend(("nan",) * 6 if cov is None else (_fmt_float(cov[i, j]) for i, j in _COV_IDX))
    for f in _VECTORS_V2:
        row.extend(_floats(getattr(tick, f), 3))
    return row


def _floats(vec: np.ndarray | None, n: int) -> list[str]:
    if vec is None:
        return ["nan"] * n
    return [_fmt_float(v) for v in np.asarray(vec, dtype=np.float64).reshape(n)]


def _json_default(obj: object) -> object:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=str)
    raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON-serialisable")


def _sanitise(obj: object) -> object:
    """Non-finite floats become None so the sidecar is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _sanitise(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitise(v) for v in obj]
    return obj


def _write_metadata(path: Path, metadata: Mapping[str, Any] | None) -> None:
    meta: dict[str, Any] = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "columns": list(COLUMNS)}
    if metadata:
        # Round-trip through JSON first so dataclasses, enums and arrays become plain values.
        meta["run"] = _sanitise(json.loads(json.dumps(dict(metadata), default=_json_default)))
    metadata_path(path).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")


class FlightLogWriter:
    """Streams ticks to `path` (CSV) and writes the sidecar on open. Use as a context manager.

    `direct=True` bypasses the file object's buffer: each row is one os.write() of its whole line, so a row that
    fails is known at once and exactly (a buffered file keeps the bytes of a failed flush and writes them later, so
    which rows were lost could not be told). `flush_every` then does not apply."""

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        *,
        flush_every: int = 50,
        direct: bool = False,
    ) -> None:
        self.path = Path(path)
        self._flush_every = max(1, int(flush_every))
        self._direct = direct
        self._n = 0
        _write_metadata(self.path, metadata)
        self._fh: IO[str] | None = self.path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh, lineterminator="\n")
        self._csv.writerow(COLUMNS)
        self._fh.flush()  # a process killed before its first row leaves a log that parses (no rows), not an empty file
        self._line = io.StringIO()  # direct rows are formatted here, then written in one piece
        self._line_csv = csv.writer(self._line, lineterminator="\n")

    @property
    def rows(self) -> int:
        return self._n

    def write(self, tick: TickRecord) -> None:
        if self._fh is None:
            raise ValueError(f"flight log {self.path} is closed")
        if self._direct:
            self._write_direct(_row(tick))
        else:
            self._csv.writerow(_row(tick))
        self._n += 1
        if not self._direct and self._n % self._flush_every == 0:
            self._fh.flush()

    def _write_direct(self, row: list[str]) -> None:
        assert self._fh is not None
        self._line.seek(0)
        self._line.truncate()
        self._line_csv.writerow(row)
        data = self._line.getvalue().encode("utf-8")
        fd = self._fh.fileno()
        done = 0
        try:
            while done < len(data):  # a regular file may take part of a row when the disk fills
                done += os.write(fd, data[done:])
        except OSError:
            if done:  # cut the torn row off: a partial line would make the whole log unreadable
                with contextlib.suppress(OSError):
                    start = os.lseek(fd, 0, os.SEEK_CUR) - done
                    os.ftruncate(fd, start)
                    os.lseek(fd, start, os.SEEK_SET)
            raise

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def fileno(self) -> int:
        if self._fh is None:
            raise ValueError(f"flight log {self.path} is closed")
        return self._fh.fileno()

    def sync(self) -> None:
        """Flush and fsync: the rows so far are on the disk, not only in the kernel's cache."""
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def write_flight_log(path: str | Path, ticks: Iterable[TickRecord], metadata: Mapping[str, Any] | None = None) -> None:
    with FlightLogWriter(path, metadata, flush_every=1 << 30) as w:
        for tk in ticks:
            w.write(tk)


def read_flight_log(path: str | Path, *, allow_torn_tail: bool = False) -> FlightLog:
    """Read a log written by FlightLogWriter; the sidecar is optional (metadata {} without it).

    A crash of the machine may leave the last row torn (no end of line) or the file's tail zero-filled. That is an
    error naming the line, unless `allow_torn_tail`: then the log reads up to its last complete row and
    `FlightLog.torn_tail` says what was dropped. A damaged row before the tail is an error either way."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            keep, size = _complete_part(f)
            data = f.read(keep)
    except OSError as e:
        raise FlightLogError(f"cannot open flight log {p}: {e.strerror}") from None
    torn = None if keep == size else TornTail(line=data.count(b"\n") + 1, dropped_bytes=size - keep)
    if torn is not None and not allow_torn_tail:
        raise FlightLogError(f"flight log {p} line {torn.line}: {torn.describe()}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise FlightLogError(f"flight log {p} line {line}: not UTF-8 text") from None
    del data
    reader = csv.reader(io.StringIO(text, newline=""))
    line_no = 1  # where the next row starts: a quoted field may span lines
    try:
        header = next(reader, None)
        if header is None:
            raise FlightLogError(f"flight log {p} {'has no complete line' if torn else 'is empty'} (no header)")
        missing = [c for c in COLUMNS if c not in header and c not in _COLUMNS_V2]
        if missing:
            raise FlightLogError(f"flight log {p} lacks column(s) {', '.join(missing)}")
        idx = {c: header.index(c) for c in COLUMNS if c in header}
        ticks: list[TickRecord] = []
        line_no = reader.line_num + 1
        for row in reader:
            if row:
                ticks.append(_checked_tick(p, line_no, row, idx, ticks[-1] if ticks else None))
            line_no = reader.line_num + 1
    except csv.Error as e:  # a quote never closed swallows the lines after it into one field
        raise FlightLogError(f"flight log {p} line {line_no}: {e}") from None
    meta: dict[str, Any] = {}
    mp = metadata_path(p)
    if mp.exists():
        try:
            meta = json.loads(mp.read_text(encoding="utf-8"))
        except OSError as e:
            raise FlightLogError(f"cannot open flight log metadata {mp}: {e.strerror}") from None
        except ValueError as e:  # JSONDecodeError, or not UTF-8 text at all (an image written over it)
            raise FlightLogError(f"flight log metadata {mp} is not valid JSON: {e}") from None
        if not isinstance(meta, dict):
            raise FlightLogError(f"flight log metadata {mp} is not a JSON object")
    return FlightLog(ticks=ticks, metadata=meta, torn_tail=torn)


def _complete_part(f: IO[bytes]) -> tuple[int, int]:
    """(bytes up to the end of the last complete row, the file's size): what follows is zero fill (blocks a crash
    allocated but never wrote) and the row it cut short. The writer ends every row, the header too, in a newline."""
    size = f.seek(0, os.SEEK_END)
    end = size
    while end > 0:  # the zero fill, from the end back
        f.seek(max(0, end - (1 << 16)))
        block = f.read(end - f.tell())
        stripped = block.rstrip(b"\0")
        end -= len(block) - len(stripped)
        if stripped:
            break
    keep = end
    while keep > 0:  # back to the last newline
        f.seek(max(0, keep - (1 << 16)))
        block = f.read(keep - f.tell())
        nl = block.rfind(b"\n")
        if nl >= 0:
            keep -= len(block) - nl - 1
            break
        keep -= len(block)
    f.seek(0)
    return keep, size


def _checked_tick(p: Path, line_no: int, row: list[str], idx: Mapping[str, int], last: TickRecord | None) -> TickRecord:
    try:
        tick = _parse_row(row, idx)
    except (ValueError, IndexError) as e:
        why = str(e)  # it may quote a cell: a quote not closed makes one of many lines
        why = why if len(why) <= 200 else why[:200] + "..."
        raise FlightLogError(f"flight log {p} line {line_no}: {why}") from None
    # the tick's time orders everything the metrics compute: a NaN or a step back is a broken log
    if not math.isfinite(tick.t_s):
        raise FlightLogError(f"flight log {p} line {line_no}: t_s must be a finite number, got {tick.t_s}")
    if last is not None and tick.t_s < last.t_s:
        raise FlightLogError(f"flight log {p} line {line_no}: t_s goes back in time ({tick.t_s:g} after {last.t_s:g})")
    return tick


def _parse_row(row: list[str], idx: Mapping[str, int]) -> TickRecord:
    def cell(c: str) -> str:
        return row[idx[c]].strip()

    def vec(field: str) -> np.ndarray:
        return np.array([float(cell(c)) for c in _vector_columns(field)], dtype=np.float64)

    def flag(c: str) -> bool:
        s = cell(c)
        if s not in ("0", "1"):
            raise ValueError(f"{c} must be 0 or 1, got {s!r}")
        return s == "1"

    def optional(cols: Sequence[str]) -> np.ndarray | None:
        """None when the log lacks the columns (version 1) or every value is NaN."""
        if any(c not in idx for c in cols):
            return None
        a = np.array([float(cell(c)) for c in cols], dtype=np.float64)
        return a if np.any(np.isfinite(a)) else None

    vectors: dict[str, np.ndarray | None] = {f: vec(f) for f in _VECTORS}
    for f in _VECTORS_V2:
        vectors[f] = optional(_vector_columns(f))
    for f in _OPTIONAL_VECTORS:
        v = vectors[f]
        if v is None or not np.any(np.isfinite(v)):
            vectors[f] = None
    cov6 = optional(_COV)
    cov = None
    if cov6 is not None:
        cov = np.empty((3, 3))
        for (i, j), x in zip(_COV_IDX, cov6.tolist(), strict=True):
            cov[i, j] = cov[j, i] = x
    reason = cell("switch_reason")
    recoverable = cell("recoverable")
    return TickRecord(
        t_s=float(cell("t_s")),
        mode=Mode(cell("mode")),
        detected=flag("detected"),
        frames=int(cell("frames")),
        frames_detected=int(cell("frames_detected")),
        switch_reason=SwitchReason(reason) if reason else None,
        recoverable=None if recoverable == "" else flag("recoverable"),
        rpy_pursuer_rad=optional(_RPY),
        p_target_cov_ned_m2=cov,
        **vectors,  # type: ignore[arg-type]
    )
