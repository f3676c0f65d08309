"""The lead visual law: a constant-acceleration target is followed with no steady-state lag (closed form), where the
paper's law trails it by the loop's delay times the acceleration over the gain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.envelope import envelope_from_params
from companion.core.estimator_ca import SingerParams, SingerTargetEstimator
from companion.core.geometry import default_camera
from companion.core.params import EstimatorParams, Geofence, ShaperParams, TargetModelParams, TrackerParams
from companion.core.shaper import VelocityShaper
from companion.core.tracker import Tracker
from companion.core.types import Detection, Mode, TargetEstimate, TargetObservation
from svt_world.dynamics import PursuerParams, PursuerSim

A_EAST = 1.0  # m/s^2
V0_EAST = -2.0  # m/s: the target slows, stops, turns (the tracker's speed limits stay out of play)
P0 = np.array([1.5, 0.0, -1.5])
DT = 0.02


def target(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.array([0.0, A_EAST, 0.0])
    v0 = np.array([0.0, V0_EAST, 0.0])
    return P0 + v0 * t + 0.5 * a * t * t, v0 + a * t, a


def follow(law: str, t_end_s: float = 5.0) -> tuple[float, TrackerParams, PursuerParams, float]:
    """East error p_T - offset - p at t_end, flying the real tracker, shaper and simulated vehicle, with an exact
    estimate (the law alone is under test)."""
    pp = PursuerParams()
    env = envelope_from_params()
    j = min(env.shaper_j_max_m_s3)
    params = TrackerParams(visual_law=law, lead_tau_s=pp.tau_v_s + pp.cmd_delay_s, lead_jerk_m_s3=j, vmax_axis_m_s=3.0)
    tr = Tracker(params, TargetModelParams(), default_camera(), Geofence(-50, 50, -50, 50, 0.1, 50))
    veh = PursuerSim(pp, P0 - np.array([1.0, 0.0, 0.0]))
    sh = VelocityShaper(ShaperParams(DT, env.shaper_a_max_m_s2, env.shaper_j_max_m_s3))
    e = math.nan
    for k in range(int(t_end_s / DT) + 1):
        t = k * DT
        veh.advance(t)
        p, v, a = target(t)
        tr.notify_frame(t, True)
        out = tr.update(t, veh.state(), TargetEstimate(t, p, v, np.eye(6) * 1e-6, t, a_ned_m_s2=a))
        assert out.mode is Mode.VISUAL
        veh.command_velocity(t, sh.step(out.v_cmd_ned_m_s).v_ned_m_s)
        e = float(p[1] - veh.p[1])
    return e, params, pp, j


def test_the_lead_law_follows_a_constant_acceleration_target_without_lag():
    # GIVEN a target accelerating at 1 m/s^2, WHEN the lead law follows it for 5 s, THEN no steady error is left
    e_lead, *_ = follow("lead")
    assert abs(e_lead) < 0.01


def test_the_paper_law_trails_it_by_the_closed_form():
    # tau v' + v = u with u = v_T + k e: e_ss = (tau + d) a / k; the shaper's ramp adds a^2/(2j k). (The attitude
    # lag sits inside the velocity loop: it shapes the transient, not a ramp's steady lag.)
    e_paper, params, pp, j = follow("paper")
    lag_s = pp.tau_v_s + pp.cmd_delay_s
    closed = (lag_s * A_EAST + A_EAST * A_EAST / (2 * j)) / params.gain_1_s
    assert e_paper == pytest.approx(closed, abs=0.01)
    assert closed > 0.2  # the lag the lead law removes is not small


def test_the_singer_filter_estimates_a_constant_acceleration():
    # GIVEN noiseless positions of a constant-acceleration target at 100 Hz, THEN the filter finds the acceleration
    f = SingerTargetEstimator(EstimatorParams(), SingerParams(maneuver_tau_s=50.0))
    det = Detection(0, np.zeros((4, 2)), np.zeros(3), 0.0)
    for k in range(400):
        t = 0.01 * k
        p, _, _ = target(t)
        f.update(TargetObservation(t, p, 1.0, det))
    est = f.estimate(4.0)
    assert est is not None and est.a_ned_m_s2 is not None
    _, v, _ = target(4.0)
    assert est.a_ned_m_s2[1] == pytest.approx(A_EAST, abs=0.05)
    assert est.v_ned_m_s[1] == pytest.approx(v[1], abs=0.02)
    assert est.P_a is not None and est.P.shape == (6, 6)


def test_a_filter_without_acceleration_makes_the_lead_law_the_papers():
    tr_lead = Tracker(TrackerParams(visual_law="lead"), TargetModelParams(), default_camera(), Geofence())
    tr_paper = Tracker(TrackerParams(visual_law="paper"), TargetModelParams(), default_camera(), Geofence())
    from companion.core.types import PursuerState

    st = PursuerState(0.0, np.array([0.5, 0.0, -1.5]), np.zeros(3), 0.0, 0.0, 0.0)
    e = TargetEstimate(0.0, P0, np.array([0.0, 1.0, 0.0]), np.eye(6) * 1e-4, 0.0)
    for tr in (tr_lead, tr_paper):
        tr.notify_frame(0.0, True)
    v1 = tr_lead.update(0.0, st, e).v_cmd_ned_m_s
    v2 = tr_paper.update(0.0, st, e).v_cmd_ned_m_s
    assert np.array_equal(v1, v2)


def test_the_kind_chooses_the_default_law_and_a_bad_law_is_refused():
    assert TrackerParams(kind="svt").law == "paper" and TrackerParams(kind="baseline").law == "paper"
    assert TrackerParams(kind="svt-plus").law == "lead"
    assert TrackerParams(kind="svt", visual_law="lead").law == "lead"
    with pytest.raises(ValueError, match="visual_law"):
        TrackerParams(visual_law="fast")


@pytest.mark.parametrize("dt", [0.001, 0.01, 0.05, 0.5])
def test_the_singer_discretisation_matches_van_loan(dt: float):
    from scipy.linalg import expm

    from companion.core.estimator_ca import singer_fq

    tau, a_max = 0.7, 3.0
    F, Q = singer_fq(dt, (a_max, a_max, a_max), tau)
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    Qc = np.zeros((3, 3))
    Qc[2, 2] = 2.0 * a_max * a_max / 3.0 / tau
    M = np.zeros((6, 6))
    M[:3, :3], M[:3, 3:], M[3:, 3:] = -A, Qc, A.T
    E = expm(M * dt)
    F1 = E[3:, 3:].T
    Q1 = F1 @ E[:3, 3:]
    idx = [1, 4, 7]  # the east axis
    np.testing.assert_allclose(F[np.ix_(idx, idx)], F1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Q[np.ix_(idx, idx)], Q1, rtol=1e-6, atol=1e-15)
