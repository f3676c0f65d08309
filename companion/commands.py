"""Commands from the ground (MQTT `cmd` topic), validated before anything acts on them. Pure: no I/O.

A command is ``{"id": "...", "command": "start" | "stop" | "hold" | "land" | "set", "params": {...}}``. Anything else
-- not JSON, unknown fields, wrong types, a `set` of an unknown key or out of its bounds, a command that is disabled or
not allowed -- becomes a `CommandError` whose message goes back in the error ack. A `set` changes tracker parameters
only within the `SETTABLE` bounds, and `apply_set` applies all of its changes or none.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import re
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from companion.core.params import TargetModelParams, TrackerParams

__all__ = [
    "ID_PATTERN",
    "MAX_PAYLOAD_BYTES",
    "SETTABLE",
    "Command",
    "CommandError",
    "CommandKind",
    "Settable",
    "ack_json",
    "ack_payload",
    "apply_set",
    "parse_command",
]

MAX_PAYLOAD_BYTES = 4096
ID_PATTERN = r"[A-Za-z0-9_.:-]{1,64}"
_ID_RE = re.compile(ID_PATTERN)
_FIELDS = frozenset({"id", "command", "params"})


class CommandKind(enum.Enum):
    START = "start"  # arm / take off if needed, then track
    STOP = "stop"  # stop tracking with the configured supervisor.on_stop action
    HOLD = "hold"  # stop tracking and hold position
    LAND = "land"
    SET = "set"  # change tracker parameters (see SETTABLE)


@dataclass(frozen=True)
class Settable:
    """A parameter a `set` command may change, and the bounds it must stay within (inclusive)."""

    section: str  # "tracker" (TrackerParams) or "target_model" (TargetModelParams)
    lo: float
    hi: float
    unit: str
    doc: str


# Bounds are narrower than the config's: a value sent over the air mid-flight must keep the vehicle in a sane regime.
SETTABLE: Mapping[str, Settable] = MappingProxyType(
    {
        "offset_m": Settable("tracker", 0.5, 3.0, "m", "wanted distance to the target along the camera axis"),
        "vmax_axis_m_s": Settable("tracker", 0.1, 2.0, "m/s", "speed limit along the camera axis in visual mode"),
        "gain_1_s": Settable("tracker", 0.2, 3.0, "1/s", "proportional gain on the position error"),
        "feedforward": Settable("tracker", 0.0, 1.0, "", "fraction of the target's velocity fed forward"),
        "detection_timeout_s": Settable("tracker", 0.05, 2.0, "s", "undetected this long -> recovery"),
        "search_timeout_s": Settable("tracker", 0.0, 60.0, "s", "search this long before holding"),
        "t_recovery_s": Settable("target_model", 0.5, 3.0, "s", "t_R, the recovery horizon"),
    }
)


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


def _json_type(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    return "object"


def _reject_constant(c: str) -> float:
    raise ValueError(f"{c} is not allowed")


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
        doc = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as e:
        raise CommandError(f"not valid JSON: {str(e).splitlines()[0]}") from None
    if not isinstance(doc, dict):
        raise CommandError(f"expected a JSON object, got {_json_type(doc)}")
    cid = doc.get("id")
    if not isinstance(cid, str) or not _ID_RE.fullmatch(cid):
        if "id" not in doc:
            raise CommandError("missing field 'id'")
        raise CommandError(f"'id' must be a string of 1-64 letters, digits or '_.:-', got {_json_type(cid)}")
    unknown = sorted(set(doc) - _FIELDS)
    if unknown:
        raise CommandError(f"unknown field(s): {', '.join(unknown)}", cid)
    name = doc.get("command")
    if not isinstance(name, str):
        if "command" not in doc:
            raise CommandError("missing field 'command'", cid)
        raise CommandError(f"'command' must be a string, got {_json_type(name)}", cid)
    try:
        kind = CommandKind(name)
    except ValueError:
        raise CommandError(
            f"unknown command {name[:32]!r} (one of {', '.join(k.value for k in CommandKind)})", cid
        ) from None
    if not enabled:
        raise CommandError("commands are disabled on this vehicle (mqtt.commands_enabled = false)", cid)
    if kind not in allowed:
        raise CommandError(f"command {kind.value!r} is not allowed on this vehicle (mqtt.allowed_commands)", cid)
    params = doc.get("params", {})
    if not isinstance(params, dict):
        raise CommandError(f"'params' must be an object, got {_json_type(params)}", cid)
    if kind is not CommandKind.SET:
        if params:
            raise CommandError(f"command {kind.value!r} takes no params, got {', '.join(sorted(params))}", cid)
        return Command(cid, kind)
    if not params:
        raise CommandError(f"'set' needs params, one or more of {', '.join(SETTABLE)}", cid)
    changes: list[tuple[str, float]] = []
    for key in sorted(params):
        value = params[key]
        spec = SETTABLE.get(key)
        if spec is None:
            raise CommandError(f"params.{key[:32]}: not settable (settable: {', '.join(SETTABLE)})", cid)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CommandError(f"params.{key}: expected a number, got {_json_type(value)}", cid)
        x = float(value)
        if not (math.isfinite(x) and spec.lo <= x <= spec.hi):
            unit = f" {spec.unit}" if spec.unit else ""
            raise CommandError(f"params.{key}: must be within [{spec.lo:g}, {spec.hi:g}]{unit}, got {x:g}", cid)
        changes.append((key, x))
    return Command(cid, kind, tuple(changes))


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
        raise CommandError(f"rejected by the tracker: {e}", cmd.id) from None
    return new_tracker, new_model


def ack_payload(command_id: str | None, error: str | None = None) -> dict[str, object]:
    """The `cmd/ack` payload: {"id": ..., "ok": error is None, "error": error}."""
    return {"id": command_id, "ok": error is None, "error": error}


def ack_json(command_id: str | None, error: str | None = None) -> bytes:
    return json.dumps(ack_payload(command_id, error), separators=(",", ":")).encode()
