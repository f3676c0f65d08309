"""Small pieces of the lockstep simulator checked against what they stand for."""

from __future__ import annotations

import numpy as np

from companion.core.geometry import Pose, rot_ned_from_body
from svt_sim.lockstep import _body_rates


def test_body_rates_recover_a_known_rotation_rate() -> None:
    """From attitudes dt apart: yawing at 0.8 rad/s reads (0, 0, 0.8); rolling at -0.5 rad/s while pitched and
    yawed reads (-0.5, 0, 0) in the body frame; the first frame (no previous attitude) reads zero."""
    dt = 0.01
    p = np.zeros(3)
    w = _body_rates(Pose(p, rot_ned_from_body(0.0, 0.0, 1.0)), Pose(p, rot_ned_from_body(0.0, 0.0, 1.0 + 0.8 * dt)), dt)
    np.testing.assert_allclose(w, [0.0, 0.0, 0.8], atol=1e-4)  # small-angle map: sin(theta) / dt
    w = _body_rates(Pose(p, rot_ned_from_body(0.2, 0.1, 0.4)), Pose(p, rot_ned_from_body(0.2 - 0.5 * dt, 0.1, 0.4)), dt)
    np.testing.assert_allclose(w, [-0.5, 0.0, 0.0], atol=1e-4)
    np.testing.assert_array_equal(_body_rates(None, Pose(p, np.eye(3)), dt), np.zeros(3))
