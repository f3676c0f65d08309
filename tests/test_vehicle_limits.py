"""The limits flown: the configuration's, lowered to the vehicle's envelope (companion/core/vehicle_limits.py), and the
pipeline flying them (companion/core/pipeline.py `Pipeline.set_limits`)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.envelope import ENVELOPE_PARAMS, PX4_DEFAULTS, envelope_from_params, envelope_read
from companion.core.geometry import CameraModel
from companion.core.params import SafetyParams, ShaperParams, TrackerParams
from companion.core.pipeline import Pipeline, PipelineParams
from companion.core.vehicle_limits import within_envelope
from px4_sitl_mock.autopilot import PX4_PARAM_BY_NAME, AutopilotParams, param_value

PX4 = envelope_from_params()


def test_a_vehicle_lower_than_the_config_sets_the_limit_and_says_so() -> None:
    # GIVEN the default config and a vehicle whose tilt limit and horizontal speed limit are lowered
    env = envelope_from_params({"MPC_TILTMAX_AIR": 15.0, "MPC_XY_VEL_MAX": 2.0})
    # WHEN the limits are merged
    flown = within_envelope(ShaperParams(), SafetyParams(), env)
    # THEN the shaper's horizontal axes and the safety filter's horizontal speed are the vehicle's ...
    a_axis = env.a_max_h_m_s2 / math.sqrt(2.0)
    assert flown.shaper.a_max_m_s2[:2] == pytest.approx((a_axis, a_axis))
    assert flown.safety.v_max_h_m_s == 2.0
    # ... the geofence brake counts on no more than the vehicle can decelerate along one axis
    assert flown.safety.brake_accel_m_s2 == pytest.approx(min(env.shaper_a_max_m_s2))
    # ... and the rest is the config's, the jerk (the companion's own choice) included
    assert flown.shaper.a_max_m_s2[2] == ShaperParams().a_max_m_s2[2]
    assert flown.shaper.j_max_m_s3 == ShaperParams().j_max_m_s3
    assert (flown.safety.v_max_up_m_s, flown.safety.v_max_down_m_s) == (1.5, 1.0)
    assert {x.key for x in flown.lowered} == {
        "shaper.a_max_m_s2[0]",
        "shaper.a_max_m_s2[1]",
        "safety.v_max_h_m_s",
        "safety.brake_accel_m_s2",
    }
    line = flown.describe()
    assert "\n" not in line and "safety.v_max_h_m_s 3 -> 2 (MPC_XY_VEL_MAX)" in line and "MPC_TILTMAX_AIR" in line


def test_a_config_lower_than_the_vehicle_is_kept() -> None:
    # GIVEN a config below PX4's default envelope on every limit
    shaper = ShaperParams(a_max_m_s2=(2.0, 2.0, 1.0), j_max_m_s3=(5.0, 5.0, 5.0))
    safety = SafetyParams(v_max_h_m_s=1.0, v_max_up_m_s=0.5, v_max_down_m_s=0.5, brake_accel_m_s2=1.0)
    # WHEN merged with the default vehicle
    flown = within_envelope(shaper, safety, PX4)
    # THEN nothing changes and nothing is said to come from the vehicle
    assert flown.shaper == shaper and flown.safety == safety and flown.lowered == ()
    assert flown.describe().startswith("vehicle envelope: no limit below the config's")


def test_the_default_config_on_a_default_vehicle_is_unchanged() -> None:
    # GIVEN PX4's default parameters as read from a vehicle, WHEN merged with the default config, THEN nothing moves
    flown = within_envelope(ShaperParams(), SafetyParams(), envelope_read(PX4_DEFAULTS))
    assert flown.shaper == ShaperParams() and flown.safety == SafetyParams() and flown.lowered == ()


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"MPC_XY_VEL_MAX": 50.0, "MPC_Z_VEL_MAX_UP": 20.0, "MPC_Z_VEL_MAX_DN": 20.0, "MPC_TILTMAX_AIR": 85.0},
        {"MPC_XY_VEL_MAX": 0.5, "MPC_TILTMAX_AIR": 5.0, "MPC_THR_HOVER": 0.8, "MPC_THR_MIN": 0.6},
        {"MPC_Z_VEL_MAX_DN": 0.2, "MPC_THR_MAX": 0.55},
    ],
)
def test_no_limit_is_ever_raised(params: dict[str, float]) -> None:
    # GIVEN any vehicle, higher or lower than the config; WHEN merged; THEN each limit is the smaller of the two
    env = envelope_from_params(params)
    sh, sf = ShaperParams(), SafetyParams()
    flown = within_envelope(sh, sf, env)
    for got, conf, veh in zip(flown.shaper.a_max_m_s2, sh.a_max_m_s2, env.shaper_a_max_m_s2, strict=True):
        assert got == min(conf, veh)
    assert flown.safety.v_max_h_m_s == min(sf.v_max_h_m_s, env.v_max_h_m_s)
    assert flown.safety.v_max_up_m_s == min(sf.v_max_up_m_s, env.v_max_up_m_s)
    assert flown.safety.v_max_down_m_s == min(sf.v_max_down_m_s, env.v_max_down_m_s)
    assert flown.safety.brake_accel_m_s2 == min(sf.brake_accel_m_s2, *env.shaper_a_max_m_s2)
    assert all(x.flown < x.configured for x in flown.lowered)


def test_a_config_equal_to_the_vehicle_is_not_lowered_by_the_float32_read() -> None:
    # GIVEN a config whose speed limit is the vehicle's MPC_XY_VEL_MAX 3.1, read back as MAVLink carries it (float32,
    # 3.0999999)
    read = {k: float(np.float32(v)) for k, v in (PX4_DEFAULTS | {"MPC_XY_VEL_MAX": 3.1}).items()}
    assert read["MPC_XY_VEL_MAX"] < 3.1
    # WHEN merged, THEN no limit is said to be the vehicle's
    assert within_envelope(ShaperParams(), SafetyParams(v_max_h_m_s=3.1), envelope_read(read)).lowered == ()


def test_the_mock_serves_the_cores_px4_defaults() -> None:
    ap = AutopilotParams()
    served = {n: param_value(ap, PX4_PARAM_BY_NAME[n]) for n in ENVELOPE_PARAMS}
    assert served == pytest.approx(dict(PX4_DEFAULTS))


def test_a_parameter_the_vehicle_did_not_answer_is_not_filled_with_a_default() -> None:
    # GIVEN a read that left MPC_TILTMAX_AIR out, WHEN the envelope is taken from it, THEN it is refused, named
    partial = {k: v for k, v in PX4_DEFAULTS.items() if k != "MPC_TILTMAX_AIR"}
    with pytest.raises(ValueError, match="did not answer MPC_TILTMAX_AIR"):
        envelope_read(partial)
    with pytest.raises(ValueError, match="MPC_TILTMAX_AIR must be within"):
        envelope_read({**PX4_DEFAULTS, "MPC_TILTMAX_AIR": 90.0})


def _camera() -> CameraModel:
    return CameraModel(640, 480, 457.0, 457.0, 320.0, 240.0)


def test_the_pipeline_flies_new_limits_and_a_set_command_keeps_them() -> None:
    # GIVEN a pipeline on the config's limits, its tracker changed by a `set` command
    pl = Pipeline(PipelineParams(), _camera())
    pl.set_tracker_params(replace(pl.tracker.p, offset_m=1.5))
    # WHEN it is given the limits of a vehicle with a low tilt limit and a low speed limit
    flown = within_envelope(pl.params.shaper, pl.params.safety, envelope_from_params({"MPC_TILTMAX_AIR": 10.0}))
    pl.set_limits(flown.shaper, flown.safety)
    # THEN the shaper, the safety filter and the tracker's own model use them, and the set command stands ...
    a = flown.shaper.a_max_m_s2
    assert pl.params.shaper == flown.shaper and pl.params.safety == flown.safety
    assert pl.safety._a_brake == flown.safety.brake_accel_m_s2 < SafetyParams().brake_accel_m_s2
    assert pl.tracker.p.pursuer_a_max_m_s2 == min(a) and pl.tracker.p.offset_m == 1.5
    # ... and a later `set` command does not bring the config's limits back
    pl.set_tracker_params(replace(pl.tracker.p, offset_m=1.2))
    assert pl.tracker.p.pursuer_a_max_m_s2 == min(a) and pl.tracker.p.offset_m == 1.2
    # the shaped command ramps no faster than the vehicle's per-axis acceleration
    pl.engage(0.0)
    v = np.array([pl.shaper.step(np.array([3.0, 0.0, 0.0])).v_ned_m_s[0] for _ in range(50)])
    assert float(np.max(np.diff(v))) / flown.shaper.dt_s <= a[0] + 1e-6


def test_svt_plus_predicts_the_pursuer_under_the_lowered_speed_limit() -> None:
    pl = Pipeline(PipelineParams(tracker=TrackerParams(kind="svt-plus")), _camera())  # type: ignore[arg-type]
    flown = within_envelope(pl.params.shaper, pl.params.safety, envelope_from_params({"MPC_XY_VEL_MAX": 1.2}))
    pl.set_limits(flown.shaper, flown.safety)
    assert pl._plus.v_max_h_m_s == 1.2 and pl.params.safety.v_max_h_m_s == 1.2
