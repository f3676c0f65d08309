"""The vehicle envelope from PX4's parameters (companion/core/envelope.py): the limits follow the parameters, the
configuration can lower them and never raise them, and the lockstep simulator's shaper uses them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.envelope import GRAVITY_M_S2, PX4_DEFAULTS, envelope_from_params
from svt_sim.lockstep import SimConfig, run_flight


def test_px4_defaults_give_the_tilt_limited_envelope():
    env = envelope_from_params()
    g = GRAVITY_M_S2
    assert env.v_max_h_m_s == 12.0 and env.v_max_up_m_s == 3.0 and env.v_max_down_m_s == 1.5
    # tilt 45 deg: g tan 45 = g; thrust allows g sqrt(1 - 0.25) / 0.5 = 1.73 g, so the tilt binds
    assert env.a_max_h_m_s2 == pytest.approx(g)
    assert env.a_max_up_m_s2 == pytest.approx(g * (1.0 / 0.5 - 1.0))
    assert env.a_max_down_m_s2 == pytest.approx(g * (1.0 - 0.12 / 0.5))
    ax, ay, az = env.shaper_a_max_m_s2
    assert math.hypot(ax, ay) == pytest.approx(env.a_max_h_m_s2)  # any horizontal direction stays inside
    assert az == pytest.approx(min(env.a_max_up_m_s2, env.a_max_down_m_s2))
    assert env.yaw_p_1_s == 2.8 and env.yaw_rate_max_rad_s == pytest.approx(math.radians(200.0))


@pytest.mark.parametrize(
    ("name", "value", "field"),
    [
        ("MPC_TILTMAX_AIR", 30.0, "a_max_h_m_s2"),
        ("MPC_THR_MAX", 0.6, "a_max_h_m_s2"),  # thrust-limited: sqrt(0.36 - 0.25) / 0.5 g < g tan 45
        ("MPC_THR_HOVER", 0.7, "a_max_up_m_s2"),
        ("MPC_THR_MIN", 0.3, "a_max_down_m_s2"),
        ("MPC_XY_VEL_MAX", 5.0, "v_max_h_m_s"),
        ("MPC_Z_VEL_MAX_UP", 1.0, "v_max_up_m_s"),
        ("MPC_Z_VEL_MAX_DN", 0.7, "v_max_down_m_s"),
        ("MC_YAW_P", 1.5, "yaw_p_1_s"),
        ("MC_YAWRATE_MAX", 60.0, "yaw_rate_max_rad_s"),
    ],
)
def test_changing_a_parameter_changes_the_limit(name: str, value: float, field: str):
    before = envelope_from_params()
    after = envelope_from_params({name: value})
    assert getattr(after, field) < getattr(before, field)
    if field.startswith("a_max"):
        assert after.shaper_a_max_m_s2 != before.shaper_a_max_m_s2


def test_tilt_30_deg_gives_g_tan_30():
    assert envelope_from_params({"MPC_TILTMAX_AIR": 30.0}).a_max_h_m_s2 == pytest.approx(
        GRAVITY_M_S2 * math.tan(math.radians(30.0))
    )


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="MPC_TILTMAX_AIR"):
        envelope_from_params({"MPC_TILTMAX_AIR": 95.0})
    with pytest.raises(ValueError, match="MPC_THR_MIN"):
        envelope_from_params({"MPC_THR_MIN": 0.9, "MPC_THR_MAX": 0.5})
    with pytest.raises(ValueError, match="MPC_XY_VEL_MAX"):
        envelope_from_params({"MPC_XY_VEL_MAX": 0.0})
    with pytest.raises(ValueError, match=r"MC_YAW_P must be > 0 1/s"):
        envelope_from_params({"MC_YAW_P": 0.0})
    with pytest.raises(ValueError, match=r"MC_YAWRATE_MAX must be > 0 deg/s"):
        envelope_from_params({"MC_YAWRATE_MAX": -5.0})
    assert set(PX4_DEFAULTS) >= {"MPC_XY_VEL_MAX", "MPC_TILTMAX_AIR", "MPC_THR_HOVER"}


def test_the_configuration_may_lower_a_limit_but_not_raise_it():
    env = envelope_from_params()
    assert env.lowered(a_max_h_m_s2=3.0).a_max_h_m_s2 == 3.0
    with pytest.raises(ValueError, match="may only be lowered"):
        env.lowered(a_max_h_m_s2=20.0)
    with pytest.raises(ValueError, match="exceeds the vehicle's envelope"):
        run_flight(SimConfig(camera_mode="geometric", duration_s=0.1, shaper_a_max_m_s2=(20.0, 20.0, 20.0)))


def _peak_command_accel(cfg: SimConfig) -> float:
    res = run_flight(cfg)
    v = np.array([tk.v_cmd_ned_m_s for tk in res.ticks])
    return float(np.max(np.abs(np.diff(v[:, 1])) / (1.0 / cfg.control_rate_hz)))


@pytest.mark.slow
def test_the_simulators_shaper_follows_the_envelope():
    # GIVEN a stressed flight, WHEN the tilt limit is lowered, THEN the shaped command accelerates less, and never
    # beyond the per-axis limit the envelope gives
    base = SimConfig(camera_mode="geometric", duration_s=8.0, speed_scale=3.0)
    a_default = _peak_command_accel(base)
    low = envelope_from_params({"MPC_TILTMAX_AIR": 15.0})
    from dataclasses import replace

    a_low = _peak_command_accel(replace(base, envelope=low))
    assert a_low <= low.shaper_a_max_m_s2[1] + 1e-6
    assert a_low < a_default


def test_the_simulator_flies_the_envelopes_heading_loop_and_svt_plus_models_it():
    # GIVEN an envelope with a slow heading loop, THEN the lockstep vehicle turns and SVT+'s decision models the
    # camera turning with that loop, not PX4's defaults
    from dataclasses import replace

    from svt_sim.lockstep import pipeline_params, vehicle_params

    slow = envelope_from_params({"MC_YAW_P": 1.5, "MC_YAWRATE_MAX": 60.0})
    cfg = replace(SimConfig(camera_mode="geometric"), envelope=slow)
    veh, plus = vehicle_params(cfg), pipeline_params(cfg).svt_plus
    assert veh.yaw_p_1_s == plus.yaw_p_1_s == 1.5
    assert veh.yaw_rate_max_rad_s == plus.yaw_rate_max_rad_s == pytest.approx(math.radians(60.0))
