"""The mock's world in-process: the speed factor, the floor, and the start pose."""

from __future__ import annotations

import numpy as np

from px4_sitl_mock.autopilot import CommandResult, FlightMode
from px4_sitl_mock.world import World, WorldParams
from svt_world.scenarios import make_scenario


def _fly(world: World, t0: float, dur: float, dt: float = 0.005) -> float:
    t = t0
    while t < t0 + dur:
        t += dt
        world.step(t)
    return t


def test_start_on_the_floor_south_of_the_target() -> None:
    traj = make_scenario("slem")
    w = World(WorldParams(offset_m=1.5), traj, t0_mono_s=50.0)
    s = w.snapshot(50.0)
    np.testing.assert_allclose(s.pursuer.p_ned_m, traj.position(0.0) - np.array([1.5, 0.0, traj.position(0.0)[2]]))
    assert s.mode is FlightMode.HOLD and not s.armed


def test_speed_factor_runs_world_time_faster() -> None:
    w = World(WorldParams(speed=4.0), make_scenario("ellip"), t0_mono_s=0.0)
    assert w.arm(0.0, True) is CommandResult.ACCEPTED
    assert w.takeoff(0.0, None) is CommandResult.ACCEPTED
    t = _fly(w, 0.0, 1.0)  # 1 s of monotonic time = 4 s of world time: the 1.5 m climb is done
    s = w.snapshot(t)
    assert abs(s.t_world_s - 4.0) < 0.01
    assert s.mode is FlightMode.HOLD and s.pursuer.p_ned_m[2] < -1.3


def test_floor_stops_the_vehicle_and_landing_disarms() -> None:
    w = World(WorldParams(), make_scenario("ellip"), t0_mono_s=0.0)
    w.arm(0.0, True)
    w.takeoff(0.0, None)
    t = _fly(w, 0.0, 4.0)
    assert w.land(t) is CommandResult.ACCEPTED
    t = _fly(w, t, 6.0)
    s = w.snapshot(t)
    assert s.pursuer.p_ned_m[2] == 0.0 and s.landed.name == "ON_GROUND"
    t = _fly(w, t, 2.5)
    assert not w.snapshot(t).armed


def test_the_dynamics_obey_the_mpc_velocity_and_tilt_limits_set_by_parameter() -> None:
    """MPC_XY_VEL_MAX caps the speed an offboard velocity setpoint reaches; MPC_TILTMAX_AIR caps the horizontal
    acceleration at g tan(tilt) (PX4 limits the thrust vector's tilt; in level flight that is the same bound)."""
    import math

    from px4_sitl_mock.autopilot import Setpoint, SetpointFrame
    from svt_world.dynamics import GRAVITY_M_S2

    w = World(WorldParams(), make_scenario("ellip"), t0_mono_s=0.0)
    w.set_autopilot_param("MPC_XY_VEL_MAX", 0.8)
    w.set_autopilot_param("MPC_TILTMAX_AIR", 8.0)
    w.arm(0.0, True)
    w.takeoff(0.0, None)
    t = _fly(w, 0.0, 4.0)
    sp = Setpoint(SetpointFrame.LOCAL_NED, None, (3.0, 0.0, 0.0), 0.0, None)
    w.setpoint(t, sp)
    assert w.set_mode(t, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    a_max = GRAVITY_M_S2 * math.tan(math.radians(8.0))
    speeds, accels = [], []
    for _ in range(400):  # 2 s
        w.setpoint(t, sp)
        t = _fly(w, t, 0.005)
        s = w.snapshot(t).pursuer
        speeds.append(float(np.hypot(*s.v_ned_m_s[:2])))
        accels.append(float(np.hypot(*w.sim.a[:2])))
    assert max(speeds) <= 0.8 + 1e-6 and speeds[-1] > 0.75
    assert max(accels) <= a_max + 1e-9 and max(accels) > 0.9 * a_max  # at the limit while accelerating
    assert w.sim.params.a_max_h_m_s2 == a_max


def test_motors_off_in_the_air_drops_the_vehicle_to_the_floor() -> None:
    """COM_OBL_RC_ACT 7 (Disarm) on an offboard loss: the motors stop and the vehicle falls to the floor."""
    from px4_sitl_mock.autopilot import LandedState, Setpoint, SetpointFrame

    w = World(WorldParams(), make_scenario("ellip"), t0_mono_s=0.0)
    w.set_autopilot_param("COM_OBL_RC_ACT", 7)
    w.arm(0.0, True)
    w.takeoff(0.0, None)
    t = _fly(w, 0.0, 4.0)
    w.setpoint(t, Setpoint(SetpointFrame.LOCAL_NED, None, (0.0, 0.0, 0.0), 0.0, None))
    assert w.set_mode(t, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
    p_air = w.snapshot(t).pursuer.p_ned_m.copy()
    t = _fly(w, t, 1.2)  # no setpoint for COM_OF_LOSS_T: disarmed
    assert not w.snapshot(t).armed
    t = _fly(w, t, 3.0)
    s = w.snapshot(t)
    assert s.pursuer.p_ned_m[2] == 0.0 and s.landed is LandedState.ON_GROUND
    np.testing.assert_allclose(s.pursuer.p_ned_m[:2], p_air[:2], atol=0.05)  # straight down
