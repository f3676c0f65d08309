"""Planted bugs in the pure core that the older tests let through (docs/testing.md): GIVEN / WHEN / THEN tests that
pin the behaviour each bug would break."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.geometry import default_camera
from companion.core.params import Geofence, SafetyParams, TargetModelParams, TrackerParams
from companion.core.safety import SafetyFilter, SafetyReason
from companion.core.tracker import Tracker
from companion.core.types import Mode, PursuerState, TargetEstimate

PURSUER = PursuerState(0.0, np.array([0.5, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
AHEAD = np.array([1.5, 0.0, -1.5])  # 1 m straight ahead of PURSUER: at the wanted offset


def tracker(**kw: float) -> Tracker:
    return Tracker(TrackerParams(**kw), TargetModelParams(), default_camera(), Geofence())


def estimate(t: float, p: np.ndarray, v: np.ndarray | None = None, t_upd: float | None = None) -> TargetEstimate:
    return TargetEstimate(t, p, np.zeros(3) if v is None else v, np.eye(6) * 1e-4, t if t_upd is None else t_upd)


# --- tracker: the vmax limit along the camera axis ---------------------------------------------------------------
@pytest.mark.parametrize("along_m", [-0.6, 0.6])
def test_vmax_limits_the_camera_axis_speed_both_towards_and_away_from_the_target(along_m: float) -> None:
    """GIVEN a target much closer (backing off) or farther (closing in) than the offset, and a low vmax
    WHEN the visual command is computed
    THEN its camera-axis part has the sign of the error and the size vmax: a fast back-off never turns into a
    command towards the target, and the side error is left alone."""
    tr = tracker(vmax_axis_m_s=0.2, gain_1_s=2.0)
    target = AHEAD + np.array([along_m, 0.3, 0.0])
    tr.notify_frame(0.0, True)
    v = tr.update(0.0, PURSUER, estimate(0.0, target)).v_cmd_ned_m_s
    assert v[0] == pytest.approx(math.copysign(0.2, along_m))
    assert v[1] == pytest.approx(2.0 * 0.3)
    assert v[2] == pytest.approx(0.0)


# --- tracker: the reach of a moving target since its last detection ----------------------------------------------
@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_a_moving_targets_reach_starts_where_it_was_last_seen(side: float) -> None:
    """GIVEN a target detected 0.1 s ago, predicted now straight ahead, having crossed the view sideways at 4 m/s
    WHEN an undetected frame arrives (past loss_confirm_s, within the detection timeout)
    THEN the tracker coasts in VISUAL: everywhere the target can have gone from where it was last seen, moving as it
    moved, is around the prediction, in the image. (Starting the reach ahead of the prediction puts it outside.)"""
    tr = tracker()
    tr.notify_frame(0.0, True)
    tr.update(0.0, PURSUER, estimate(0.0, AHEAD - np.array([0.0, side * 0.4, 0.0])))
    tr.notify_frame(0.1, False)
    out = tr.update(0.1, PURSUER, estimate(0.1, AHEAD, v=np.array([0.0, side * 4.0, 0.0]), t_upd=0.0))
    assert out.mode is Mode.VISUAL and out.switch is None


# --- safety filter: the telemetry's age ----------------------------------------------------------------------------
@pytest.mark.parametrize("t_now", [math.nan, -math.inf])
def test_a_non_finite_clock_holds_as_stale(t_now: float) -> None:
    """GIVEN a fresh, finite pursuer state and a sane command
    WHEN the filter is called with a NaN or -inf time (a broken clock)
    THEN it holds: the telemetry's age cannot be known, so it cannot be trusted."""
    pursuer = PursuerState(10.0, np.array([0.0, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
    out = SafetyFilter(SafetyParams()).apply(t_now, np.array([0.3, 0.0, 0.0]), pursuer)
    assert out.hold and out.reasons == {SafetyReason.STALE_PURSUER_STATE}
    np.testing.assert_array_equal(out.v_ned_m_s, 0.0)
