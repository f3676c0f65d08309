"""The MQTT payloads (status, event, cmd, ack; docs/mqtt.md) as pydantic models, and their JSON schemas.

The models are the one definition: companion/commands.py validates incoming commands with `CommandMessage`, the
tests check every payload the service publishes with `validate`, and the JSON schema files beside this module (for
ground tools) are generated from them by ``python -m companion.schemas`` (a test checks the committed files are
current).
"""

from __future__ import annotations

import enum
import json
from functools import cache
from importlib import resources
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, with_config
from typing_extensions import TypedDict

from companion.core.events import EventKind
from companion.core.types import Mode
from companion.core.validation import MODEL_CONFIG, Matches, problems, validate_document
from companion.supervisor import State

__all__ = [
    "ID_PATTERN",
    "MODELS",
    "SCHEMA_NAMES",
    "AckMessage",
    "CommandKind",
    "CommandMessage",
    "EventKind",
    "EventMessage",
    "SetParams",
    "StatusMessage",
    "json_schema",
    "load_schema",
    "validate",
]

ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"


class CommandKind(str, enum.Enum):
    START = "start"  # arm / take off if needed, then track
    STOP = "stop"  # stop tracking with the configured supervisor.on_stop action
    HOLD = "hold"  # stop tracking and hold position
    LAND = "land"
    SET = "set"  # change tracker parameters (see SetParams)

    def __str__(self) -> str:
        return self.value


def _message(title: str, name: str) -> ConfigDict:
    return ConfigDict(
        **MODEL_CONFIG,
        frozen=True,
        title=title,
        json_schema_extra={"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"svt-companion/{name}"},
    )


CommandId = Annotated[str, Field(pattern=ID_PATTERN), Matches("1-64 letters, digits or '_.:-'")]
Vec3 = tuple[float, float, float]


# Bounds are narrower than the config's: a value sent over the air mid-flight must keep the vehicle in a sane regime.
# Each key is a field of TrackerParams or TargetModelParams (companion.commands.SETTABLE says which).
@with_config(MODEL_CONFIG)
class SetParams(TypedDict, total=False):
    """One or more settable tracker parameters, for `set` only."""

    offset_m: Annotated[
        float, Field(ge=0.5, le=3.0, description="wanted distance to the target along the camera axis, m")
    ]
    vmax_axis_m_s: Annotated[
        float, Field(ge=0.1, le=2.0, description="speed limit along the camera axis in visual mode, m/s")
    ]
    gain_1_s: Annotated[float, Field(ge=0.2, le=3.0, description="proportional gain on the position error, 1/s")]
    feedforward: Annotated[float, Field(ge=0.0, le=1.0, description="fraction of the target's velocity fed forward")]
    detection_timeout_s: Annotated[float, Field(ge=0.05, le=2.0, description="undetected this long -> recovery, s")]
    search_timeout_s: Annotated[float, Field(ge=0.0, le=60.0, description="search this long before holding, s")]
    t_recovery_s: Annotated[float, Field(ge=0.5, le=3.0, description="t_R, the recovery horizon, s")]


class CommandMessage(BaseModel):
    """A command: {prefix}/{vehicle_id}/cmd, QoS 1, never retained (a retained command is rejected)."""

    model_config = _message("command", "cmd.json")

    id: CommandId
    command: CommandKind
    params: SetParams = Field(
        default_factory=lambda: SetParams(), description="empty except for set; set: one or more settable keys"
    )


class AckMessage(BaseModel):
    """The answer to every command: {prefix}/{vehicle_id}/cmd/ack, QoS 1, not retained."""

    model_config = _message("command ack", "ack.json")

    id: str | None = Field(description="the command's id; null when it could not be read")
    ok: bool
    error: str | None = Field(description="null when ok, else why the command was rejected")


Scalar = str | float | bool | None


class EventMessage(BaseModel):
    """An event: {prefix}/{vehicle_id}/event, QoS 1, not retained."""

    model_config = _message("event", "event.json")

    t_s: float = Field(description="CLOCK_MONOTONIC time of the event, s")
    kind: EventKind
    message: str = Field(max_length=1024)
    data: dict[str, Scalar] = Field(description="kind-specific fields, e.g. mode_switch: from, to, reason; scalars")
    dropped_before: int = Field(
        0, ge=0, description="events dropped (queue full) since the previous event was published; absent when 0"
    )


class StatusMessage(BaseModel):
    """The vehicle's status: {prefix}/{vehicle_id}/status, QoS 0, not retained, at mqtt.status_rate_hz."""

    model_config = _message("status", "status.json")

    t_s: float = Field(description="the service's CLOCK_MONOTONIC time of the snapshot, s")
    state: State = Field(description="the supervisor's state")
    mode: Mode = Field(description="the tracker's mode (companion.core.types.Mode)")
    visible: bool = Field(description="a detection was fused in the last control tick")
    target_ned_m: Vec3 | None = Field(description="estimated target position, local NED, m; null when unknown")
    pursuer_ned_m: Vec3 | None = Field(description="the vehicle's position, local NED, m; null before telemetry")
    setpoint_ned_m_s: Vec3 | None = Field(description="the last velocity setpoint sent, NED, m/s; null when none")
    ftv: float | None = Field(
        ge=0.0, le=1.0, description="fraction of frames with the target detected since tracking started; null before"
    )
    armed: bool | None = None
    flight_mode: str | None = Field(default=None, max_length=64, description="the autopilot's flight mode")
    frame_rate_hz: float | None = Field(default=None, ge=0.0, description="measured camera frame rate")
    tick_rate_hz: float | None = Field(default=None, ge=0.0, description="measured control-tick rate")
    battery_fraction: float | None = Field(default=None, ge=0.0, le=1.0)


MODELS: dict[str, type[BaseModel]] = {
    "status": StatusMessage,
    "event": EventMessage,
    "cmd": CommandMessage,
    "ack": AckMessage,
}
SCHEMA_NAMES = tuple(MODELS)


def json_schema(name: str) -> dict[str, Any]:
    """The JSON schema of a payload, generated from its model."""
    return MODELS[name].model_json_schema()


def schema_text(name: str) -> str:
    """The text of companion/schemas/{name}.json as `python -m companion.schemas` writes it."""
    return json.dumps(json_schema(name), indent=2) + "\n"


@cache
def load_schema(name: str) -> dict[str, Any]:
    """The committed schema file (what ground tools read)."""
    if name not in MODELS:
        raise KeyError(f"no schema {name!r} (one of {', '.join(SCHEMA_NAMES)})")
    doc: dict[str, Any] = json.loads(resources.files(__name__).joinpath(f"{name}.json").read_text(encoding="utf-8"))
    return doc


def validate(instance: object, name: str) -> list[str]:
    """Every problem of a payload (a parsed JSON document) against its model, one line each; empty when valid."""
    model = MODELS[name]
    try:
        validate_document(model, instance)
    except ValidationError as e:
        return problems(e, model, table="object", key="field")
    return []
