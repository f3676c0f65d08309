"""Jerk-limited velocity shaping with Ruckig's velocity interface (3 DOFs, NED).

Each `step` re-plans from the last commanded velocity and acceleration to the new target velocity and advances one
control period, so a mode switch in the tracker changes only the target and never makes the setpoint jump (the state
hand-over of PX4's `FlightTask.activate(last_setpoint)` and Ruckig's `pass_to_input`).

Ruckig raises on invalid or numerically hopeless input (NaN, enormous targets), and its time synchronisation can fail
on near-degenerate input; a tick whose synchronised plan fails is planned again unsynchronised. A failure of that
never escapes `step` either: the shaper then takes one jerk- and acceleration-limited step of its own towards the
target (towards zero for a non-finite target), counts it in `fallbacks`, and tells the caller through
`ShaperOutput.fallback`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, Synchronization

from companion.core.params import ShaperParams

__all__ = ["ShaperOutput", "VelocityShaper"]

F64 = NDArray[np.float64]

_OK = (Result.Working, Result.Finished)
_ZERO3 = [0.0, 0.0, 0.0]


@dataclass(frozen=True, slots=True)
class ShaperOutput:
    v_ned_m_s: F64  # the velocity setpoint for this tick
    a_ned_m_s2: F64  # the acceleration that goes with it (the autopilot's feed-forward)
    fallback: bool  # Ruckig failed on this tick and the shaper's own limited step was used


class VelocityShaper:
    def __init__(self, params: ShaperParams) -> None:
        self._params = params
        self._a_max = np.asarray(params.a_max_m_s2, dtype=np.float64)
        self._j_max = np.asarray(params.j_max_m_s3, dtype=np.float64)
        self._otg = Ruckig(3, params.dt_s)
        self._inp = InputParameter(3)
        self._out = OutputParameter(3)
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.max_acceleration = list(params.a_max_m_s2)
        self._inp.max_jerk = list(params.j_max_m_s3)
        self._inp.target_acceleration = [0.0, 0.0, 0.0]
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._synced = False  # Ruckig's input already holds self._v / self._a (pass_to_input after a good step)
        self.fallbacks = 0

    @property
    def v_ned_m_s(self) -> F64:
        return self._v.copy()

    @property
    def a_ned_m_s2(self) -> F64:
        return self._a.copy()

    def reset(self, v_ned_m_s: F64 | None = None, a_ned_m_s2: F64 | None = None) -> None:
        """Continue from the given state (e.g. the vehicle's when offboard starts); zero if not given or not finite."""
        v = np.zeros(3) if v_ned_m_s is None else np.asarray(v_ned_m_s, dtype=np.float64).reshape(3)
        a = np.zeros(3) if a_ned_m_s2 is None else np.asarray(a_ned_m_s2, dtype=np.float64).reshape(3)
        self._v = v.copy() if np.all(np.isfinite(v)) else np.zeros(3)
        # An acceleration beyond the limits would make Ruckig's first step infeasible: start inside them.
        self._a = np.clip(a, -self._a_max, self._a_max) if np.all(np.isfinite(a)) else np.zeros(3)
        self._synced = False

    def step(self, v_target_ned_m_s: F64) -> ShaperOutput:
        tgt = v_target_ned_m_s
        target = [float(tgt[0]), float(tgt[1]), float(tgt[2])]
        finite = math.isfinite(target[0]) and math.isfinite(target[1]) and math.isfinite(target[2])
        if finite:
            try:
                ok = self._ruckig_step(target)
            except Exception:  # Ruckig raises RuckigError and ValueError; none may escape a control tick
                ok = False
            if ok:
                # Fresh arrays each tick: the caller may keep or modify them.
                return ShaperOutput(self._v.copy(), self._a.copy(), False)
        self.fallbacks += 1
        self._v, self._a = self._fallback_step(np.array(target) if finite else np.zeros(3))
        self._synced = False
        return ShaperOutput(self._v.copy(), self._a.copy(), True)

    def _ruckig_step(self, target: list[float]) -> bool:
        inp, out = self._inp, self._out
        if not self._synced:
            # After a reset or a fallback the state is ours, not Ruckig's output: hand it over.
            inp.current_velocity = self._v.tolist()
            inp.current_acceleration = self._a.tolist()
        inp.current_position = _ZERO3  # position is not shaped; keep it from growing without bound
        inp.target_velocity = target
        if not self._update():
            self._synced = False
            return False
        v = out.new_velocity
        a = out.new_acceleration
        if not (all(map(math.isfinite, v)) and all(map(math.isfinite, a))):
            self._synced = False
            return False
        out.pass_to_input(inp)
        self._synced = True
        self._v = np.array(v, dtype=np.float64)
        self._a = np.array(a, dtype=np.float64)
        return True

    def _update(self) -> bool:
        """Ruckig's step, time-synchronised (the axes reach the target velocity together). Its synchronisation can fail
        numerically on near-degenerate input (Ruckig issues #24, #60, #108: "error in step 2 ... for t sync"); the
        tick is then planned again with the axes unsynchronised, still jerk-limited, before the own fallback."""
        inp, out = self._inp, self._out
        try:
            if self._otg.update(inp, out) in _OK:
                return True
        except Exception:  # RuckigError, ValueError
            pass
        inp.synchronization = Synchronization.No
        try:
            return self._otg.update(inp, out) in _OK
        finally:
            inp.synchronization = Synchronization.Time

    def _fallback_step(self, target: F64) -> tuple[F64, F64]:
        """One step per axis of a jerk- and acceleration-limited approach to the target velocity.

        The wanted acceleration is the largest from which the acceleration can still be ramped to zero at j_max by
        the time the velocity error closes (a = sqrt(2 j |dv|)); it is reached at no more than j_max.
        """
        dt = self._params.dt_s
        dv = target - self._v
        a_want = np.sign(dv) * np.minimum(np.sqrt(2.0 * self._j_max * np.abs(dv)), self._a_max)
        da = np.clip(a_want - self._a, -self._j_max * dt, self._j_max * dt)
        a_new = np.clip(self._a + da, -self._a_max, self._a_max)
        v_new = self._v + 0.5 * (self._a + a_new) * dt
        # Never overshoot the target within one step: land on it (the acceleration then ramps down next ticks).
        crossed = np.sign(target - v_new) != np.sign(dv)
        v_new = np.where(crossed & (dv != 0.0), target, v_new)
        if not (np.all(np.isfinite(v_new)) and np.all(np.isfinite(a_new))):
            return np.zeros(3), np.zeros(3)
        return v_new, a_new
