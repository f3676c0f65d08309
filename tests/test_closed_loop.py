"""Short closed-loop flights in the lockstep simulator with the rendered camera and the real observer."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.params import TrackerParams
from companion.core.types import Mode
from svt_sim.lockstep import SimConfig, run_flight

pytestmark = pytest.mark.slow


def fly(tracker: str, speed: float, seed: int, camera: str = "rendered", duration: float = 20.0):
    return run_flight(
        SimConfig(
            scenario="ellip",
            offset_m=1.0,
            speed_scale=speed,
            tracker=TrackerParams(kind=tracker),
            camera_mode=camera,
            duration_s=duration,
            seed=seed,
        )
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_svt_beats_the_baseline_in_ftv_at_three_times_the_speed(seed):
    svt, base = fly("svt", 3.0, seed), fly("baseline", 3.0, seed)
    assert svt.metrics["ftv"] > base.metrics["ftv"] + 0.15, (svt.metrics["ftv"], base.metrics["ftv"])
    # SVT actually recovered: it left VISUAL and came back, more than once
    assert svt.metrics["k_reacquisitions"] >= 2
    modes = {t.mode for t in svt.ticks}
    assert Mode.RECOVERY in modes and Mode.HOLD not in modes
    assert Mode.HOLD in {t.mode for t in base.ticks} and Mode.RECOVERY not in {t.mode for t in base.ticks}
    for r in (svt, base):
        assert r.metrics["geofence_violations"] == 0
        # every setpoint flown keeps the safety filter's speed limits, recoveries towards the fence included
        lim = r.config.safety
        v = np.array([t.v_cmd_ned_m_s for t in r.ticks])
        assert np.hypot(v[:, 0], v[:, 1]).max() <= lim.v_max_h_m_s + 1e-9
        assert -lim.v_max_up_m_s - 1e-9 <= v[:, 2].min() and v[:, 2].max() <= lim.v_max_down_m_s + 1e-9


def test_svt_and_the_baseline_tie_at_the_papers_speed():
    svt, base = fly("svt", 1.0, 0), fly("baseline", 1.0, 0)
    assert abs(svt.metrics["ftv"] - base.metrics["ftv"]) <= 0.01
    assert svt.metrics["ae_m"] <= 1.1 * base.metrics["ae_m"]
    assert svt.metrics["loss_episodes"] == 0  # no needless backing away
    assert svt.metrics["ftv"] > 0.95


def test_the_geometric_camera_agrees_with_the_rendered_one():
    """The fast camera's fitted model: closed-loop FTV within 10 points of the rendered camera's, same seeds."""
    for speed in (1.0, 3.0):
        r = np.mean([fly("svt", speed, s, "rendered").metrics["ftv"] for s in (0, 1)])
        g = np.mean([fly("svt", speed, s, "geometric").metrics["ftv"] for s in (0, 1)])
        assert abs(r - g) < 0.10, (speed, r, g)


def test_recoveries_report_the_reach_box_check():
    """Definition 1 (1): the target's true position t_R after each loss lies in the box computed at the loss."""
    r = fly("svt", 2.0, 0)
    assert r.counters["recoveries_checked"] >= 1  # at least one recovery was checked (PX4's envelope: few losses at x2)
    assert r.counters["reach_misses"] == 0
