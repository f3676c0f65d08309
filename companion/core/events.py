"""Events: what happened, for the operator (MQTT), the service log and recordings. Pure records, no I/O."""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["Event", "EventKind", "Scalar"]

Scalar = str | int | float | bool | None


class EventKind(enum.Enum):
    MODE_SWITCH = "mode_switch"  # data: from, to, reason (companion.core.types Mode / SwitchReason values)
    STATE_CHANGE = "state_change"  # data: from, to, reason (supervisor states)
    FAILSAFE = "failsafe"
    ERROR = "error"
    WARNING = "warning"
    COMMAND = "command"  # data: id, command, ok
    INFO = "info"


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
