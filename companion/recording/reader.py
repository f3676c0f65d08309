"""Read a recording back with the `mcap` library: the tick records, the events, the images and their annotations.

Reads the file front to back (mcap's NonSeekingReader), so a recording whose writer was killed reads up to its last
complete chunk: what a SIGKILL loses is the chunk being filled (at most `RecorderParams.chunk_size_bytes` of
messages, under a second at the defaults) and the summary section (index and statistics), which only speeds up
seeking. A power loss may instead leave the file's tail zero-filled (the blocks allocated, their data never
written): read the same way. `Recording.truncated` says whether the file ended early. Damage before the tail (a
chunk whose bytes changed) is an error: what follows it cannot be trusted.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.reader import NonSeekingReader
from mcap.stream_reader import CRCValidationError
from mcap_protobuf.decoder import DecoderFactory
from zstandard import ZstdError

from companion.core.types import TickRecord

from .recorder import CLOCK_METADATA, TOPIC_EVENTS, TOPIC_FENCE, TOPIC_TICK
from .ticks import tick_from_json

__all__ = ["Message", "Recording", "RecordingError", "is_mcap", "iter_messages", "read_recording"]

MAGIC = b"\x89MCAP0\r\n"
_UNFINISHED = (1 << 64) - 1  # the length the writer puts in a chunk's header until the chunk is finished


class RecordingError(ValueError):
    """A recording that cannot be read; the message is one line naming the file and the problem."""


def is_mcap(path: str | Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


@dataclass(frozen=True)
class Message:
    topic: str
    schema_name: str
    log_time_ns: int
    data: bytes
    decoded: Any  # the protobuf message, the JSON document, or None for other encodings


@dataclass
class Recording:
    path: Path
    ticks: list[TickRecord]
    tick_docs: list[dict[str, Any]]  # the JSON records as written (with the metrics so far)
    events: list[dict[str, Any]]  # {t_ns, level, name, message}
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]  # messages per topic
    fence_ned_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None  # (lo, hi)
    truncated: bool = False
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    time_offset_ns: int = 0  # recording clock (message timestamps) = the pipeline's t_s + this

    def tick_time_ns(self, i: int) -> int:
        return round(self.ticks[i].t_s * 1e9) + self.time_offset_ns


def iter_messages(
    path: str | Path, topics: Sequence[str] | None = None, *, on_truncated: Callable[[], None] | None = None
) -> Iterator[Message]:
    """Every message (of `topics`, if given) in file order, decoded. Raises RecordingError if the file is no MCAP;
    a file that ends early ends the iteration (and calls `on_truncated`)."""
    p = Path(path)
    try:
        f = p.open("rb")
    except OSError as e:
        raise RecordingError(f"cannot open recording {p}: {e.strerror}") from None
    factory = DecoderFactory()
    decoders: dict[int, Callable[[bytes], Any] | None] = {}
    with f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for schema, channel, msg in reader.iter_messages(topics=topics, log_time_order=False):
                if channel.id not in decoders:
                    if channel.message_encoding == "json":
                        decoders[channel.id] = json.loads
                    else:
                        decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                dec = decoders[channel.id]
                yield Message(
                    channel.topic,
                    schema.name if schema is not None else "",
                    msg.log_time,
                    msg.data,
                    dec(msg.data) if dec is not None else None,
                )
        except (EndOfFile, RecordLengthLimitExceeded, CRCValidationError, ZstdError, struct.error) as e:
            # mcap's reader raises struct.error for a record that ends early, ZstdError for a chunk that does not
            # decompress. A cut file (or its zero-filled tail) reads up to here; so does the chunk being written,
            # its length still the writer's placeholder (filled in when the chunk is finished)
            unfinished = isinstance(e, RecordLengthLimitExceeded) and f"length {_UNFINISHED} " in str(e)
            if not (unfinished or _in_tail(f)):
                why = str(e) or type(e).__name__
                raise RecordingError(f"recording {p} is damaged before byte {f.tell()}: {why}") from None
            if on_truncated is not None:
                on_truncated()
        except McapError as e:
            raise RecordingError(f"recording {p} is not a readable MCAP file: {e or type(e).__name__}") from None


def _in_tail(f: IO[bytes]) -> bool:
    """Whether a read that failed reached the end of the file or its zero-filled tail (what a cut or a power loss
    leaves; a finished recording ends in the MCAP magic, never in a zero byte)."""
    pos = f.tell()
    if pos >= os.fstat(f.fileno()).st_size:
        return True
    f.seek(pos - 1)  # the failed record's last byte on: all zero if it ran into the tail
    try:
        while block := f.read(1 << 16):
            if block.count(0) != len(block):
                return False
        return True
    finally:
        f.seek(pos)


def read_recording(path: str | Path) -> Recording:
    """Everything but the images (stream those with `iter_messages`)."""
    p = Path(path)
    if not is_mcap(p):
        if not p.exists():
            raise RecordingError(f"cannot open recording {p}: no such file")
        raise RecordingError(f"{p} is not an MCAP file (no MCAP magic at its start)")
    ticks: list[TickRecord] = []
    docs: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    fence = None
    truncated = [False]

    def cut() -> None:
        truncated[0] = True

    for m in iter_messages(p, on_truncated=cut):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        schemas.setdefault(m.topic, m.schema_name)
        if m.topic == TOPIC_TICK:
            try:
                ticks.append(tick_from_json(m.decoded))
            except ValueError as e:
                raise RecordingError(f"recording {p}: {e}") from None
            docs.append(m.decoded)
        elif m.topic == TOPIC_EVENTS and m.decoded is not None:
            d = m.decoded
            events.append(
                {
                    "t_ns": d.timestamp.seconds * 1_000_000_000 + d.timestamp.nanos,
                    "level": int(d.level),
                    "name": d.name,
                    "message": d.message,
                }
            )
        elif m.topic == TOPIC_FENCE and fence is None and m.decoded is not None:
            pts = [(q.x, q.y, q.z) for e in m.decoded.entities for ln in e.lines for q in ln.points]
            if pts:
                fence = (
                    (min(q[0] for q in pts), min(q[1] for q in pts), min(q[2] for q in pts)),
                    (max(q[0] for q in pts), max(q[1] for q in pts), max(q[2] for q in pts)),
                )
    meta = _metadata(p)
    try:
        offset = int(meta.get(CLOCK_METADATA, {}).get("time_offset_ns", "0"))
    except ValueError:
        raise RecordingError(f"recording {p}: bad {CLOCK_METADATA} metadata") from None
    return Recording(p, ticks, docs, events, meta, counts, fence, truncated[0], schemas, offset)


def _metadata(p: Path) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    with p.open("rb") as f:
        try:
            for rec in NonSeekingReader(f).iter_metadata():
                out[rec.name] = dict(rec.metadata)
        except (McapError, struct.error, ZstdError):
            pass  # metadata after the cut of a truncated file (iter_messages said whether it was damaged)
    return out
