"""Parameters of the pure core: frozen, validated at construction, with units in the names.

Defaults follow the paper's set-up (section 4) and PX4's defaults where the paper is silent; each says where it
comes from. The service builds these from its TOML config; the lockstep simulator from its flags.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "TRACKER_KINDS",
    "VISUAL_LAWS",
    "EstimatorParams",
    "Geofence",
    "MarkerParams",
    "SafetyParams",
    "ShaperParams",
    "TargetModelParams",
    "TrackerParams",
]

TRACKER_KINDS = ("svt", "baseline", "svt-plus")
VISUAL_LAWS = ("paper", "lead")


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


@dataclass(frozen=True)
class Geofence:
    """An axis-aligned box in local NED, given as north/east limits and altitude (= -down) limits, metres.

    Default: the paper's 5.6 x 5.4 x 3 m room shrunk by 0.3 m on every side.
    """

    north_min_m: float = -2.5
    north_max_m: float = 2.5
    east_min_m: float = -2.4
    east_max_m: float = 2.4
    alt_min_m: float = 0.3
    alt_max_m: float = 2.7

    def __post_init__(self) -> None:
        _require(
            _finite(
                self.north_min_m, self.north_max_m, self.east_min_m, self.east_max_m, self.alt_min_m, self.alt_max_m
            ),
            "geofence limits must be finite numbers",
        )
        _require(self.north_min_m < self.north_max_m, "geofence north_min must be below north_max")
        _require(self.east_min_m < self.east_max_m, "geofence east_min must be below east_max")
        _require(self.alt_min_m < self.alt_max_m, "geofence alt_min must be below alt_max")

    @staticmethod
    def parse(text: str) -> Geofence:
        """'N_MIN,N_MAX,E_MIN,E_MAX,ALT_MIN,ALT_MAX' (metres)."""
        parts = [p.strip() for p in text.split(",")]
        _require(
            len(parts) == 6,
            f"geofence needs 6 comma-separated numbers N_MIN,N_MAX,E_MIN,E_MAX,ALT_MIN,ALT_MAX, got {text!r}",
        )
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"geofence values must be numbers, got {text!r}") from None
        return Geofence(*vals)

    def contains(self, p_ned_m: Sequence[float] | NDArray[np.float64], tol_m: float = 0.0) -> bool:
        n, e, d = p_ned_m.tolist() if isinstance(p_ned_m, np.ndarray) else (float(v) for v in p_ned_m)
        alt = -d
        return (
            self.north_min_m - tol_m <= n <= self.north_max_m + tol_m
            and self.east_min_m - tol_m <= e <= self.east_max_m + tol_m
            and self.alt_min_m - tol_m <= alt <= self.alt_max_m + tol_m
        )

    @property
    def lo_ned_m(self) -> tuple[float, float, float]:
        return (self.north_min_m, self.east_min_m, -self.alt_max_m)

    @property
    def hi_ned_m(self) -> tuple[float, float, float]:
        return (self.north_max_m, self.east_max_m, -self.alt_min_m)


@dataclass(frozen=True)
class MarkerParams:
    """The ArUco marker on the target's back. Reference: DICT_4X4_50, id 0, 0.16 m."""

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 0
    size_m: float = 0.16

    def __post_init__(self) -> None:
        _require(self.dictionary.startswith("DICT_"), f"unknown ArUco dictionary {self.dictionary!r}")
        _require(self.marker_id >= 0, f"marker id must be >= 0, got {self.marker_id}")
        _require(_finite(self.size_m) and self.size_m > 0, f"marker size must be > 0 m, got {self.size_m}")


@dataclass(frozen=True)
class EstimatorParams:
    """Kalman filter on target [p, v] in NED (constant-velocity model driven by white acceleration noise)."""

    accel_noise_m_s2: float = 2.0  # process noise: the target model's acceleration bound
    meas_sigma_m: float = 0.01  # position noise at 1 m range; grows with range squared (PnP depth error)
    meas_sigma_min_m: float = 0.005
    gate_chi2: float = 16.27  # chi-square 3 dof at p = 0.999: a detection outside is rejected and counted
    init_vel_sigma_m_s: float = 1.0
    max_gate_rejections: int = 5  # after this many rejections in a row, re-initialise on the detection
    reset_after_s: float = 5.0  # an estimate older than this is re-initialised by the next detection

    def __post_init__(self) -> None:
        _require(_finite(self.accel_noise_m_s2) and self.accel_noise_m_s2 > 0, "estimator accel noise must be > 0")
        _require(_finite(self.meas_sigma_m) and self.meas_sigma_m > 0, "estimator meas sigma must be > 0")
        _require(self.gate_chi2 > 0, "estimator gate must be > 0")


@dataclass(frozen=True)
class TargetModelParams:
    """What the pursuer assumes the target can do (paper section 4): a double integrator, |a| <= a_max per axis."""

    a_max_m_s2: tuple[float, float, float] = (2.0, 2.0, 2.0)
    t_recovery_s: float = 1.5  # t_R
    sigma_widen: float = 2.0  # the reach box is widened by this many standard deviations of the estimate
    # Where the target can be at all (the reach box is clipped to it): the paper's 5.6 x 5.4 x 3 m room. None: nowhere
    # known (outdoors), only the ground (altitude >= 0) clips.
    arena: Geofence | None = field(default_factory=lambda: Geofence(-2.8, 2.8, -2.7, 2.7, 0.0, 3.0))

    def __post_init__(self) -> None:
        _require(
            len(self.a_max_m_s2) == 3 and all(_finite(a) and a >= 0 for a in self.a_max_m_s2),
            "target a_max must be three numbers >= 0 (m/s^2)",
        )
        _require(
            _finite(self.t_recovery_s) and self.t_recovery_s > 0, f"t_recovery must be > 0 s, got {self.t_recovery_s}"
        )


@dataclass(frozen=True)
class TrackerParams:
    """The SVT mode machine and the visual-mode tracking controller."""

    kind: str = "svt"  # "svt", "baseline" or "svt-plus" (TRACKER_KINDS)
    # The visual law (companion/core/lead.py): "paper" feeds the target's velocity forward; "lead" also feeds its
    # acceleration over the loop's delay. None: the kind's default (lead for svt-plus, paper otherwise).
    visual_law: str | None = None
    # the lead horizon: vehicle velocity response 0.3 s + setpoint transport 0.02 s + the estimate's lag 0.33 s
    lead_tau_s: float = 0.65
    lead_jerk_m_s3: float = 20.0  # the shaper's jerk limit (its ramp lag is part of the delay)
    offset_m: float = 1.0  # wanted distance to the target along the camera axis
    vmax_axis_m_s: float = 1.0  # paper's vmax: speed limit along the camera axis in visual mode
    gain_1_s: float = 1.5  # proportional gain on the position error, 1/s
    feedforward: float = 1.0  # fraction of the target's estimated velocity fed forward
    loss_confirm_s: float = 0.05  # predicted out of view and undetected for this long -> recovery
    detection_timeout_s: float = 1.0  # undetected this long -> recovery, even if its reach still fits the image
    frame_timeout_s: float = 0.25  # no frame at all this long (camera stalled): the time counts as undetected
    image_margin_px: float = 4.0  # a prediction this close to the image border counts as leaving view
    recovery_margin_px: float = 20.0  # the recovery pose keeps the reach box this far inside the image
    recovery_timeout_factor: float = 1.5  # recovery ends after this many t_R without reacquiring
    search_timeout_s: float = 6.0  # then search from the growing reach set, then hold and report lost
    search_horizon_max_s: float = 4.0  # the search's reach box stops growing here
    pursuer_v_max_m_s: float = 3.0  # used by the recoverability check (Definition 1)
    pursuer_a_max_m_s2: float = 3.0

    @property
    def law(self) -> str:
        """The visual law in force: the explicit choice, else the kind's default."""
        if self.visual_law is not None:
            return self.visual_law
        return "lead" if self.kind == "svt-plus" else "paper"

    def __post_init__(self) -> None:
        _require(
            self.kind in TRACKER_KINDS, f"tracker kind must be one of {', '.join(TRACKER_KINDS)}, got {self.kind!r}"
        )
        _require(
            self.visual_law is None or self.visual_law in VISUAL_LAWS,
            f"tracker visual_law must be one of {', '.join(VISUAL_LAWS)}, got {self.visual_law!r}",
        )
        _require(_finite(self.lead_tau_s) and self.lead_tau_s >= 0, "tracker lead_tau_s must be >= 0")
        _require(_finite(self.lead_jerk_m_s3) and self.lead_jerk_m_s3 > 0, "tracker lead_jerk_m_s3 must be > 0")
        _require(_finite(self.offset_m) and self.offset_m > 0, f"offset must be > 0 m, got {self.offset_m}")
        _require(
            _finite(self.vmax_axis_m_s) and self.vmax_axis_m_s > 0, f"vmax must be > 0 m/s, got {self.vmax_axis_m_s}"
        )
        _require(_finite(self.gain_1_s) and self.gain_1_s > 0, "tracker gain must be > 0")
        _require(0 <= self.feedforward <= 1.5, "tracker feedforward must be within [0, 1.5]")
        _require(self.loss_confirm_s >= 0 and self.detection_timeout_s > 0, "tracker loss timers must be >= 0")


@dataclass(frozen=True)
class ShaperParams:
    """Ruckig velocity shaping. Defaults: PX4's multicopter defaults MPC_ACC_HOR = 3 m/s^2 and MPC_ACC_DOWN_MAX =
    3 m/s^2 (up: 4) on every axis, so the companion is not the vehicle's bottleneck; jerk 15 m/s^3 reaches full
    acceleration in 0.2 s."""

    dt_s: float = 0.02  # the control period
    a_max_m_s2: tuple[float, float, float] = (3.0, 3.0, 3.0)
    j_max_m_s3: tuple[float, float, float] = (15.0, 15.0, 15.0)

    def __post_init__(self) -> None:
        _require(_finite(self.dt_s) and self.dt_s > 0, f"shaper dt must be > 0 s, got {self.dt_s}")
        _require(all(_finite(a) and a > 0 for a in self.a_max_m_s2), "shaper a_max must be > 0")
        _require(all(_finite(j) and j > 0 for j in self.j_max_m_s3), "shaper j_max must be > 0")


@dataclass(frozen=True)
class SafetyParams:
    """Last word before a setpoint: geofence, speed limits, stale / NaN input."""

    geofence: Geofence = field(default_factory=Geofence)
    v_max_h_m_s: float = 3.0  # horizontal speed limit
    v_max_up_m_s: float = 1.5
    v_max_down_m_s: float = 1.0
    # The geofence brake: the speed toward a wall is limited so that a vehicle with this velocity response lag
    # stops before it (see companion/core/safety.py). PX4 multirotors: 0.2-0.4 s.
    response_lag_s: float = 0.3
    brake_accel_m_s2: float = 2.0  # deceleration counted on near a wall (below MPC_ACC_HOR, leaving room for wind)
    wall_margin_m: float = 0.05  # distance kept from a wall
    return_speed_m_s: float = 0.3  # speed back inside when outside the fence
    stale_pursuer_s: float = 0.2  # pursuer telemetry older than this -> hold

    def __post_init__(self) -> None:
        _require(
            all(_finite(v) and v > 0 for v in (self.v_max_h_m_s, self.v_max_up_m_s, self.v_max_down_m_s)),
            "speed limits must be > 0 m/s",
        )
        for name in ("response_lag_s", "brake_accel_m_s2", "return_speed_m_s"):
            _require(_finite(getattr(self, name)) and getattr(self, name) > 0, f"safety {name} must be > 0")
        _require(_finite(self.wall_margin_m) and self.wall_margin_m >= 0, "safety wall_margin_m must be >= 0")
