"""Events: what happened, for the operator (MQTT), the service log and recordings. Pure records, no I/O."""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["Event", "EventKind", "Scalar"]

Scalar = str | int | float | bool | None


class EventKind(str, enum.Enum):
    """The `kind` of an MQTT event (companion/schemas: EventMessage)."""

    MODE_SWITCH = "mode_switch"  # data: from, to, reason (companion.core.types Mode / SwitchReason values)
    STATE_CHANGE = "state_change"  # data: trigger, detail (supervisor states)
    FAILSAFE = "failsafe"
    ERROR = "error"
    WARNING = "warning"
    INFO = "info"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Event:
    t_s: float  # monotonic seconds
    kind: EventKind
    message: str
    data: tuple[tuple[str, Scalar], ...] = ()

    @staticmethod
    def make(t_s: float, kind: EventKind, message: str, **data: Scalar | enum.Enum) -> Event:
        items = tuple((k, v.value if isinstance(v, enum.Enum) else v) for k, v in sorted(data.items()))
        return Event(t_s, kind, message, items)
