"""The per-tick record on the recording's JSON channel: TickRecord <-> JSON, its JSON Schema, the metrics so far.

A vector is `[n, e, d]` with `null` for an unknown (NaN) component, or `null` as a whole when the record has none;
enums by their value. Plain JSON, so that Foxglove's plot panel reads `/svt/tick.v_cmd_ned_m_s[0]` directly, and
`tick_from_json` gives back the TickRecord the flight log and the metrics use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.core.types import Mode, SwitchReason, TickRecord
from companion.evaluation.metrics import LOSS_MODES, STABLE_MODES, tracking_error_m

__all__ = ["TICK_SCHEMA", "TICK_SCHEMA_NAME", "RunningMetrics", "tick_from_json", "tick_to_json"]

TICK_SCHEMA_NAME = "svt.TickRecord"

# TickRecord's vector fields: (name, always present, length)
_VECTORS: tuple[tuple[str, bool, int], ...] = (
    ("p_pursuer_ned_m", True, 3),
    ("v_pursuer_ned_m_s", True, 3),
    ("p_target_est_ned_m", True, 3),
    ("v_target_est_ned_m_s", True, 3),
    ("v_cmd_ned_m_s", True, 3),
    ("p_target_true_ned_m", True, 3),
    ("offset_ned_m", True, 3),
    ("recovery_pose_ned_m", False, 3),
    ("rpy_pursuer_rad", False, 3),
    ("p_target_cov_ned_m2", False, 9),
    ("reach_lo_ned_m", False, 3),
    ("reach_hi_ned_m", False, 3),
)
_NAN3 = (math.nan, math.nan, math.nan)


def _vec_schema(n: int, nullable: bool) -> dict[str, Any]:
    arr = {"type": "array", "items": {"type": ["number", "null"]}, "minItems": n, "maxItems": n}
    return {"anyOf": [arr, {"type": "null"}]} if nullable else arr


_METRICS_SCHEMA = {
    "type": "object",
    "description": "the run's metrics over the ticks so far (companion/evaluation/metrics.py definitions)",
    "properties": {
        "ticks": {"type": "integer"},
        "ae_m": {"type": ["number", "null"]},
        "ftv": {"type": ["number", "null"]},
        "frames": {"type": "integer"},
        "frames_detected": {"type": "integer"},
        "switches": {"type": "integer"},
        "loss_episodes": {"type": "integer"},
    },
}

TICK_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": TICK_SCHEMA_NAME,
    "description": "one control tick (companion/core/types.py TickRecord; units and frames in the names)",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "monotonic (or simulated) seconds"},
        "mode": {"type": "string", "enum": [m.value for m in Mode]},
        "switch_reason": {"type": ["string", "null"], "enum": [*(r.value for r in SwitchReason), None]},
        "detected": {"type": "boolean"},
        "frames": {"type": "integer"},
        "frames_detected": {"type": "integer"},
        "recoverable": {"type": ["boolean", "null"]},
        **{name: _vec_schema(n, not always) for name, always, n in _VECTORS},
        "metrics": _METRICS_SCHEMA,
    },
    "required": ["t_s", "mode", "detected", "frames", "frames_detected", *(n for n, a, _ in _VECTORS if a)],
}


def _floats(v: Any) -> list[float | None]:
    return [x if math.isfinite(x) else None for x in np.asarray(v, dtype=np.float64).reshape(-1).tolist()]


def tick_to_json(rec: TickRecord, metrics: dict[str, Any] | None = None) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "t_s": rec.t_s,
        "mode": rec.mode.value,
        "switch_reason": None if rec.switch_reason is None else rec.switch_reason.value,
        "detected": bool(rec.detected),
        "frames": int(rec.frames),
        "frames_detected": int(rec.frames_detected),
        "recoverable": rec.recoverable,
    }
    for name, _, _ in _VECTORS:
        v = getattr(rec, name)
        doc[name] = None if v is None else _floats(v)
    if metrics is not None:
        doc["metrics"] = metrics
    return doc


def _array(v: Any, n: int, name: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) != n:
        raise ValueError(f"{name}: expected {n} numbers, got {v!r}")
    return np.array([math.nan if x is None else float(x) for x in v], dtype=np.float64)


def tick_from_json(doc: dict[str, Any]) -> TickRecord:
    """Raises ValueError (one line) for a record that is not a tick."""
    try:
        vectors: dict[str, Any] = {}
        for name, always, n in _VECTORS:
            v = doc.get(name)
            if v is None:
                vectors[name] = np.array(_NAN3) if always else None
            else:
                a = _array(v, n, name)
                vectors[name] = a.reshape(3, 3) if n == 9 else a
        reason = doc.get("switch_reason")
        return TickRecord(
            t_s=float(doc["t_s"]),
            mode=Mode(doc["mode"]),
            detected=bool(doc["detected"]),
            frames=int(doc["frames"]),
            frames_detected=int(doc["frames_detected"]),
            switch_reason=None if reason is None else SwitchReason(reason),
            recoverable=doc.get("recoverable"),
            **vectors,
        )
    except KeyError as e:
        raise ValueError(f"tick record lacks {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise ValueError(f"bad tick record: {e}") from None


@dataclass
class RunningMetrics:
    """The metrics a viewer plots over time: AE and FTV so far, switches and loss episodes. Same definitions as
    companion/evaluation/metrics.py (each tick stands for the time until the next one)."""

    ticks: int = 0
    frames: int = 0
    frames_detected: int = 0
    switches: int = 0
    loss_episodes: int = 0
    _ae_sum: float = 0.0
    _ae_w: float = 0.0
    _prev_t: float = math.nan
    _prev_v: float = math.nan
    _prev_mode: Mode | None = None

    def update(self, rec: TickRecord) -> dict[str, Any]:
        self.ticks += 1
        self.frames += rec.frames
        self.frames_detected += rec.frames_detected
        if self._prev_mode is not None and rec.mode is not self._prev_mode:
            self.switches += 1
            self.loss_episodes += self._prev_mode in STABLE_MODES and rec.mode in LOSS_MODES
        if math.isfinite(self._prev_v) and rec.t_s > self._prev_t:
            self._ae_sum += self._prev_v * (rec.t_s - self._prev_t)
            self._ae_w += rec.t_s - self._prev_t
        self._prev_t, self._prev_v, self._prev_mode = rec.t_s, tracking_error_m(rec), rec.mode
        return {
            "ticks": self.ticks,
            "ae_m": self._ae_sum / self._ae_w if self._ae_w > 0 else None,
            "ftv": self.frames_detected / self.frames if self.frames else None,
            "frames": self.frames,
            "frames_detected": self.frames_detected,
            "switches": self.switches,
            "loss_episodes": self.loss_episodes,
        }
