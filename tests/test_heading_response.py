"""The simulated heading turns as PX4's attitude controller turns it (v1.15 AttitudeControl::update): a yaw rate of
MC_YAW_P times the heading error plus the setpoint's yaw-rate feed-forward, capped at MC_YAWRATE_MAX. The lockstep
simulator and the mock autopilot share this vehicle; the mock takes both gains from its PX4 parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.svt_plus import heading_error_after
from px4_sitl_mock.autopilot import CommandResult, FlightMode, Setpoint, SetpointFrame
from px4_sitl_mock.world import World, WorldParams
from svt_world.dynamics import PursuerParams, PursuerSim
from svt_world.scenarios import make_scenario

_STILL = np.zeros(3)


def _turn(sim: PursuerSim, yaw_rad: float, seconds: float, ff: float = 0.0) -> None:
    t = sim.t_s
    for _ in range(round(seconds / 0.02)):
        sim.command_velocity(t, _STILL, yaw_rad, ff)
        t += 0.02
        sim.advance(t)


def test_a_small_heading_step_settles_as_a_first_order_loop_of_gain_mc_yaw_p() -> None:
    """GIVEN a hovering vehicle WHEN told to turn 10 deg THEN after 1 / MC_YAW_P it has gone 1 - 1/e of the way, not
    the whole way as a pure rate limit would have it."""
    sim = PursuerSim(PursuerParams(), np.zeros(3))
    step = math.radians(10.0)
    _turn(sim, step, 1.0 / 2.8)
    assert sim.yaw / step == pytest.approx(1.0 - math.exp(-1.0), abs=0.01)
    _turn(sim, step, 2.0)
    assert sim.yaw == pytest.approx(step, abs=math.radians(0.05))


def test_a_large_heading_step_turns_at_mc_yawrate_max() -> None:
    """GIVEN a 90 deg step (MC_YAW_P x error = 252 deg/s) THEN the first 0.1 s turns at the 200 deg/s cap."""
    sim = PursuerSim(PursuerParams(), np.zeros(3))
    _turn(sim, math.radians(90.0), 0.1)
    assert math.degrees(sim.yaw) == pytest.approx(20.0, abs=0.2)


def test_the_turn_takes_the_short_way_across_180_deg() -> None:
    sim = PursuerSim(PursuerParams(), np.zeros(3), yaw_rad=math.radians(-170.0))
    _turn(sim, math.radians(170.0), 0.1)
    assert math.degrees(sim.yaw) < -170.0  # turning west through -180, not 340 deg east


def test_a_yaw_rate_setpoint_is_fed_forward_so_a_steady_turn_has_no_lag() -> None:
    """GIVEN a heading reference turning at 0.5 rad/s WHEN it comes with its rate THEN the vehicle keeps up; without
    the feed-forward it lags by rate / MC_YAW_P (0.18 rad)."""
    rate = 0.5
    with_ff, without = PursuerSim(PursuerParams(), np.zeros(3)), PursuerSim(PursuerParams(), np.zeros(3))
    t = 0.0
    for k in range(100):  # 2 s
        ref = rate * k * 0.02
        with_ff.command_velocity(t, _STILL, ref, rate)
        without.command_velocity(t, _STILL, ref)
        t += 0.02
        with_ff.advance(t)
        without.advance(t)
    ref = rate * 99 * 0.02
    assert abs(ref - with_ff.yaw) < 0.02
    assert ref - without.yaw == pytest.approx(rate / 2.8, abs=0.02)


@pytest.mark.parametrize("field", ["yaw_p_1_s", "yaw_rate_max_rad_s"])
def test_a_non_positive_heading_gain_or_cap_is_refused(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        PursuerParams(**{field: 0.0})


def _offboard_turn(w: World, yaw_rad: float, seconds: float) -> float:
    w.arm(0.0, True)
    w.takeoff(0.0, None)
    t = 0.0
    while t < 4.0:
        t += 0.005
        w.step(t)
    sp = Setpoint(SetpointFrame.LOCAL_NED, None, (0.0, 0.0, 0.0), yaw_rad, None)
    w.setpoint(t, sp)
    assert w.set_mode(t, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    yaw0 = w.sim.yaw
    for _ in range(round(seconds / 0.005)):
        w.setpoint(t, sp)
        t += 0.005
        w.step(t)
    return w.sim.yaw - yaw0


def test_the_mock_turns_as_its_mc_yaw_p_and_mc_yawrate_max_parameters_say() -> None:
    """GIVEN the mock with PX4's defaults, and one with MC_YAW_P and MC_YAWRATE_MAX lowered by PARAM_SET's path,
    WHEN both are told to turn 90 deg in offboard THEN the default turns at 200 deg/s and the other as set."""
    default = World(WorldParams(), make_scenario("ellip"), t0_mono_s=0.0)
    slow = World(WorldParams(), make_scenario("ellip"), t0_mono_s=0.0)
    slow.set_autopilot_param("MC_YAWRATE_MAX", 30.0)
    slow.set_autopilot_param("MC_YAW_P", 1.0)
    assert slow.sim.params.yaw_p_1_s == 1.0
    assert math.degrees(_offboard_turn(default, math.radians(90.0), 0.1)) == pytest.approx(20.0, abs=0.5)
    assert math.degrees(_offboard_turn(slow, math.radians(90.0), 0.1)) == pytest.approx(3.0, abs=0.2)


@pytest.mark.parametrize(
    ("step_deg", "p_1_s", "cap_deg_s"), [(10.0, 2.8, 200.0), (90.0, 2.8, 200.0), (30.0, 1.5, 20.0)]
)
def test_svt_plus_models_the_heading_as_the_simulated_vehicle_turns_it(
    step_deg: float, p_1_s: float, cap_deg_s: float
) -> None:
    """GIVEN heading steps below and beyond the rate cap WHEN SVT+'s camera model (`heading_error_after`, a closed
    form) and the simulated vehicle (PX4's loop, stepped) turn THEN they agree within 0.3 deg at every 0.1 s."""
    cap = math.radians(cap_deg_s)
    sim = PursuerSim(PursuerParams(yaw_p_1_s=p_1_s, yaw_rate_max_rad_s=cap), np.zeros(3))
    step = math.radians(step_deg)
    for k in range(1, 16):
        _turn(sim, step, 0.1)
        model = step - heading_error_after(step, 0.1 * k, p_1_s, cap)
        assert math.degrees(abs(sim.yaw - model)) < 0.3, k
