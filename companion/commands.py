"""Commands from the ground (MQTT `cmd` topic), validated before anything acts on them. Pure: no I/O.

A command is ``{"id": "...", "command": "start" | "stop" | "hold" | "land" | "set", "params": {...}}``. Anything else
-- not JSON, unknown fields, wrong types, a `set` of an unknown key or out of its bounds, a command that is disabled or
not allowed -- becomes a `CommandError` whose message goes back in the error ack. A `set` changes tracker parameters
only within the `SETTABLE` bounds, and `apply_set` applies all of its changes or none.
"""

from __future__ import annotations

import asyncio
import dataclasses
import inspect
import json
import logging
import typing
from collections.abc import Awaitable, Callable, Collection, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import annotated_types as at
from pydantic import ValidationError

from companion.core.params import TargetModelParams, TrackerParams
from companion.core.validation import one_line, problems, type_name, validate_document
from companion.schemas import ID_PATTERN, CommandKind, CommandMessage, SetParams

__all__ = [
    "ID_PATTERN",
    "MAX_PAYLOAD_BYTES",
    "SETTABLE",
    "Command",
    "CommandDesk",
    "CommandError",
    "CommandHandler",
    "CommandKind",
    "Settable",
    "ack_json",
    "ack_payload",
    "apply_set",
    "parse_command",
]

log = logging.getLogger("svt.commands")

MAX_PAYLOAD_BYTES = 4096


@dataclass(frozen=True)
class Settable:
    """A parameter a `set` command may change (a key of companion.schemas.SetParams), and its bounds (inclusive)."""

    section: str  # "tracker" (TrackerParams) or "target_model" (TargetModelParams)
    lo: float
    hi: float
    doc: str


def _settable() -> dict[str, Settable]:
    out = {}
    for key, hint in typing.get_type_hints(SetParams, include_extras=True).items():
        (info,) = typing.get_args(hint)[1:]
        lo = next(m.ge for m in info.metadata if isinstance(m, at.Ge))
        hi = next(m.le for m in info.metadata if isinstance(m, at.Le))
        section = "tracker" if key in {f.name for f in dataclasses.fields(TrackerParams)} else "target_model"
        out[key] = Settable(section, typing.cast(float, lo), typing.cast(float, hi), info.description or "")
    return out


SETTABLE: Mapping[str, Settable] = MappingProxyType(_settable())


@dataclass(frozen=True)
class Command:
    id: str
    kind: CommandKind
    changes: tuple[tuple[str, float], ...] = ()  # SET only: (key, value), sorted by key

    def changes_dict(self) -> dict[str, float]:
        return dict(self.changes)


class CommandError(ValueError):
    """A rejected command; `command_id` is the id if one could be read (for the ack), else None."""

    def __init__(self, message: str, command_id: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.command_id = command_id


def _reject_constant(c: str) -> float:
    raise ValueError(f"{c} is not allowed")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    # json keeps the last of two equal keys: {"command": "start", "command": "land"} would land
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


# Which problem a command's ack reports first: the id (so that the ack can carry it), unknown fields, the command,
# and the params only after the command itself is known to be allowed.
def _rank(error: Any) -> int:
    loc = error["loc"]
    head = loc[0] if loc else ""
    if head == "id":
        return 0
    if head == "params":
        return 3
    return 2 if head == "command" else 1


def parse_command(
    payload: bytes | str,
    *,
    enabled: bool = True,
    allowed: Collection[CommandKind] = tuple(CommandKind),
) -> Command:
    """A validated Command from a raw MQTT payload; raises CommandError with a one-line message."""
    raw = payload.encode("utf-8", "replace") if isinstance(payload, str) else bytes(payload)
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise CommandError(f"payload too large: {len(raw)} bytes (at most {MAX_PAYLOAD_BYTES})")
    try:
        # NaN / Infinity are not JSON; Python's json would accept them.
        doc = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant, object_pairs_hook=_unique_keys)
    except (UnicodeDecodeError, ValueError) as e:
        raise CommandError(f"not valid JSON: {str(e).splitlines()[0]}") from None
    except RecursionError:  # a few KB of brackets exhaust the decoder's stack: one rejected command, nothing more
        raise CommandError("not valid JSON: nested too deeply") from None
    if not isinstance(doc, dict):
        raise CommandError(f"expected a JSON object, got {type_name(doc, 'object')}")
    try:
        msg: CommandMessage | None = validate_document(CommandMessage, doc)
        errors: list[Any] = []
    except ValidationError as e:
        msg, errors = None, sorted(e.errors(include_url=False), key=_rank)
    cid = doc["id"] if not errors or _rank(errors[0]) > 0 else None

    def fail(rank_below: int) -> None:
        first = [x for x in errors if _rank(x) < rank_below][:1]
        if first:
            raise CommandError(problems(first, CommandMessage, table="object", key="field")[0], cid)

    fail(3)
    kind = CommandKind(doc["command"])
    if not enabled:
        raise CommandError("commands are disabled on this vehicle (mqtt.commands_enabled = false)", cid)
    if kind not in allowed:
        raise CommandError(f"command {kind.value!r} is not allowed on this vehicle (mqtt.allowed_commands)", cid)
    raw_params = doc.get("params")
    if kind is not CommandKind.SET and isinstance(raw_params, dict) and raw_params:
        raise CommandError(f"command {kind.value!r} takes no params, got {', '.join(sorted(raw_params))}", cid)
    fail(4)
    assert msg is not None
    if kind is not CommandKind.SET:
        return Command(msg.id, kind)
    params = {k: float(typing.cast(float, v)) for k, v in msg.params.items()}
    if not params:
        raise CommandError(f"'set' needs params, one or more of {', '.join(SETTABLE)}", cid)
    return Command(msg.id, kind, tuple(sorted(params.items())))


def apply_set(
    cmd: Command, tracker: TrackerParams, target_model: TargetModelParams
) -> tuple[TrackerParams, TargetModelParams]:
    """New parameter objects with every change of a SET command, or CommandError and no change at all."""
    if cmd.kind is not CommandKind.SET:
        raise CommandError(f"not a 'set' command: {cmd.kind.value}", cmd.id)
    per_section: dict[str, dict[str, float]] = {"tracker": {}, "target_model": {}}
    for key, value in cmd.changes:
        spec = SETTABLE.get(key)
        if spec is None:
            raise CommandError(f"params.{key}: not settable", cmd.id)
        per_section[spec.section][key] = value
    try:
        new_tracker = dataclasses.replace(tracker, **per_section["tracker"])  # type: ignore[arg-type]
        new_model = dataclasses.replace(target_model, **per_section["target_model"])  # type: ignore[arg-type]
    except (ValueError, TypeError) as e:
        raise CommandError(f"rejected by the tracker: {one_line(e)}", cmd.id) from None
    return new_tracker, new_model


def ack_payload(command_id: str | None, error: str | None = None) -> dict[str, object]:
    """The `cmd/ack` payload: {"id": ..., "ok": error is None, "error": error}."""
    return {"id": command_id, "ok": error is None, "error": error}


def ack_json(command_id: str | None, error: str | None = None) -> bytes:
    return json.dumps(ack_payload(command_id, error), separators=(",", ":")).encode()


# Returns None when the command was accepted, else the error for the ack; may be a coroutine function.
CommandHandler = Callable[[Command], "str | Awaitable[str | None] | None"]


@dataclass(frozen=True)
class CommandDesk:
    """Answers the MQTT bridge's raw command payloads: validation, the retain rule, then the service's handler
    within `timeout_s`. Every outcome is an (id, error) pair for the ack; nothing raises."""

    handler: CommandHandler | None
    enabled: bool = True
    allowed: Collection[CommandKind] = tuple(CommandKind)
    timeout_s: float = 2.0

    async def answer(self, payload: bytes, retained: bool) -> tuple[str | None, str | None]:
        try:
            cmd = parse_command(payload, enabled=self.enabled, allowed=self.allowed)
        except CommandError as e:
            return e.command_id, e.message
        if retained:
            # A retained command would be replayed on every reconnect.
            return cmd.id, "retained commands are rejected; publish commands with retain = false"
        if self.handler is None:
            return cmd.id, "this vehicle has no command handler"
        try:
            result = self.handler(cmd)
            if inspect.isawaitable(result):
                result = await asyncio.wait_for(result, self.timeout_s)
        except CommandError as e:
            return cmd.id, e.message
        except asyncio.TimeoutError:
            return cmd.id, f"the vehicle did not answer within {self.timeout_s:g} s"
        except Exception as e:
            log.exception("command handler failed on %s", cmd)
            return cmd.id, f"internal error: {type(e).__name__}"
        return cmd.id, result

    def ack(self, command_id: str | None, error: str | None) -> bytes:
        return ack_json(command_id, error)
