"""The simulated world: the pursuer's dynamics against closed forms, and the target's trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest

from svt_world.dynamics import GRAVITY_M_S2, PursuerParams, PursuerSim
from svt_world.scenarios import MEAN_SPEED_M_S, CsvTrajectory, make_scenario

IDEAL = PursuerParams(
    tau_v_s=0.3,
    tau_att_s=1e-4,
    cmd_delay_s=0.0,
    a_max_h_m_s2=1e3,
    a_max_up_m_s2=1e3,
    a_max_down_m_s2=1e3,
    max_step_s=1e-4,
)


def test_velocity_step_follows_the_first_order_closed_form():
    sim = PursuerSim(IDEAL, np.zeros(3))
    sim.command_velocity(0.0, np.array([1.0, -0.5, 0.2]))
    for t in (0.1, 0.3, 0.9):
        sim.advance(t)
        k = 1 - math.exp(-t / 0.3)
        assert sim.v == pytest.approx(np.array([1.0, -0.5, 0.2]) * k, abs=2e-3)
        # position: integral of v: v_cmd (t - tau (1 - e^{-t/tau}))
        assert sim.p == pytest.approx(np.array([1.0, -0.5, 0.2]) * (t - 0.3 * k), abs=2e-3)


def test_acceleration_limit_gives_the_double_integrator_ramp():
    params = PursuerParams(tau_v_s=0.01, tau_att_s=1e-4, cmd_delay_s=0.0, a_max_h_m_s2=2.0, max_step_s=1e-4)
    sim = PursuerSim(params, np.zeros(3))
    sim.command_velocity(0.0, np.array([10.0, 0.0, 0.0]))
    sim.advance(1.0)
    assert sim.v[0] == pytest.approx(2.0, abs=1e-2)  # a = 2 m/s^2 for 1 s
    assert sim.p[0] == pytest.approx(1.0, abs=1e-2)  # p = a t^2 / 2


def test_transport_delay_holds_the_old_setpoint():
    sim = PursuerSim(PursuerParams(cmd_delay_s=0.05), np.zeros(3))
    sim.command_velocity(0.0, np.array([1.0, 0.0, 0.0]))
    sim.advance(0.049)
    assert np.all(sim.v == 0)
    sim.advance(0.1)
    assert sim.v[0] > 0


def test_forward_acceleration_pitches_the_nose_down():
    sim = PursuerSim(PursuerParams(), np.zeros(3))
    sim.command_velocity(0.0, np.array([2.0, 0.0, 0.0]))
    sim.advance(0.2)
    roll, pitch, _ = sim.attitude()
    assert pitch == pytest.approx(-math.atan2(sim.a[0], GRAVITY_M_S2), abs=1e-9)
    assert pitch < -math.radians(5) and abs(roll) < 1e-9


def test_non_finite_setpoints_are_ignored():
    sim = PursuerSim(PursuerParams(cmd_delay_s=0.0), np.zeros(3))
    sim.command_velocity(0.0, np.array([1.0, 0.0, 0.0]))
    sim.command_velocity(0.01, np.array([np.nan, 0.0, 0.0]))
    sim.advance(1.0)
    assert np.all(np.isfinite(sim.p)) and sim.v[0] > 0.9


def test_deterministic_given_its_inputs():
    def fly() -> np.ndarray:
        sim = PursuerSim(PursuerParams(), np.zeros(3))
        for i in range(100):
            sim.command_velocity(0.02 * i, np.array([math.sin(i / 7), math.cos(i / 5), 0.1]))
            sim.advance(0.02 * (i + 1))
        return sim.p

    assert np.array_equal(fly(), fly())


@pytest.mark.parametrize("kind", ["ellip", "slem"])
def test_reference_scenarios_have_the_papers_mean_speed(kind):
    traj = make_scenario(kind)
    period = 2 * math.pi / traj.w_rad_s
    t = np.linspace(0, period, 20001)
    speeds = [float(np.linalg.norm(traj.velocity(float(x)))) for x in t]
    assert float(np.trapezoid(speeds, t) / period) == pytest.approx(MEAN_SPEED_M_S[kind], rel=1e-3)
    # velocity is the derivative of position
    h = 1e-5
    for x in (0.3, 2.0, 5.1):
        fd = (traj.position(x + h) - traj.position(x - h)) / (2 * h)
        assert fd == pytest.approx(traj.velocity(x), abs=1e-6)
    assert all(traj.position(float(x))[0] == 1.5 for x in t[::1000])  # the plane north = 1.5 m


def test_speed_scale_plays_faster():
    a, b = make_scenario("ellip"), make_scenario("ellip", 3.0)
    assert b.position(1.0) == pytest.approx(a.position(3.0))


def test_csv_trajectory_interpolates_and_differentiates():
    tr = CsvTrajectory(np.array([10.0, 11.0, 13.0]), np.array([[0, 0, -1], [1, 2, -1], [1, 6, -2]], dtype=float))
    assert tr.position(0.5) == pytest.approx([0.5, 1.0, -1.0])  # times are relative to the first row
    assert tr.velocity(0.5) == pytest.approx([1.0, 2.0, 0.0])
    assert tr.velocity(2.0) == pytest.approx([0.0, 2.0, -0.5])
    assert tr.position(99.0) == pytest.approx([1, 6, -2]) and np.all(tr.velocity(99.0) == 0)


def test_the_dynamics_own_the_floor_and_a_vehicle_on_it_does_not_slide() -> None:
    """GIVEN a pursuer 0.2 m above a floor WHEN it is commanded down and sideways THEN it stops on the floor (never
    below it, no downward speed left) and, once on it, a sideways command does not move it; without a floor the same
    command takes it below."""
    sim = PursuerSim(PursuerParams(), np.array([0.0, 0.0, -0.2]), floor_down_m=0.0)
    sim.command_velocity(0.0, np.array([0.0, 0.0, 1.0]))
    sim.advance(2.0)
    assert sim.p[2] == 0.0 and sim.v[2] <= 0.0
    p_on_floor = sim.p.copy()
    sim.command_velocity(2.0, np.array([0.5, 0.5, 0.5]))
    sim.advance(3.0, on_ground=True)
    np.testing.assert_array_equal(sim.p, p_on_floor)
    free = PursuerSim(PursuerParams(), np.array([0.0, 0.0, -0.2]))
    free.command_velocity(0.0, np.array([0.0, 0.0, 1.0]))
    free.advance(2.0)
    assert free.p[2] > 0.5
