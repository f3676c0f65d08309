"""Parameters of the pure core: frozen, validated at construction, with units in the names and limits on the fields.

Defaults follow the paper's set-up (section 4) and PX4's defaults where the paper is silent; each says where it
comes from. The service builds these from its TOML config (whose keys they are, with the same limits); the lockstep
simulator from its flags. A bad value raises pydantic's ValidationError (a ValueError);
companion.core.validation.problems() words it as one line per key.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from typing import Annotated

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator, model_validator
from pydantic.dataclasses import dataclass

from companion.core.aruco import aruco_dictionary
from companion.core.envelope import envelope_from_params
from companion.core.validation import MODEL_CONFIG, FieldProblem, Matches

__all__ = [
    "EstimatorParams",
    "Geofence",
    "MarkerParams",
    "SafetyParams",
    "ShaperParams",
    "TargetModelParams",
    "TrackerKind",
    "TrackerParams",
    "VisualLaw",
]


class TrackerKind(str, enum.Enum):
    """Which tracker flies. The values are the config's and the CLIs' spellings."""

    SVT = "svt"  # the paper's Switched Visual Tracker
    BASELINE = "baseline"  # the paper's baseline: visual tracking only, hold on loss
    SVT_PLUS = "svt-plus"  # SVT+ (svt_plus.py): the lead law, a loss decision never worse than holding

    def __str__(self) -> str:
        return self.value


class VisualLaw(str, enum.Enum):
    """The visual mode's law (companion/core/lead.py)."""

    PAPER = "paper"  # the paper's: feed the target's velocity forward
    LEAD = "lead"  # also feed its acceleration forward over the loop's delay

    def __str__(self) -> str:
        return self.value


_Coord = Annotated[float, Field(ge=-10_000.0, le=10_000.0)]  # a geofence limit, m
_Accel = Annotated[float, Field(ge=0.0, le=50.0)]  # m/s^2, 0 allowed (an axis the target cannot move on)
_PosAccel = Annotated[float, Field(gt=0.0, le=50.0)]  # m/s^2
_Jerk = Annotated[float, Field(gt=0.0, le=500.0)]  # m/s^3


@dataclass(frozen=True, config=MODEL_CONFIG)
class Geofence:
    """An axis-aligned box in local NED, given as north/east limits and altitude (= -down) limits, metres.

    Default: the paper's 5.6 x 5.4 x 3 m room shrunk by 0.3 m on every side.
    """

    north_min_m: _Coord = -2.5
    north_max_m: _Coord = 2.5
    east_min_m: _Coord = -2.4
    east_max_m: _Coord = 2.4
    alt_min_m: _Coord = 0.3
    alt_max_m: _Coord = 2.7

    @model_validator(mode="after")
    def _min_below_max(self) -> Geofence:
        for axis in ("north", "east", "alt"):
            lo, hi = getattr(self, f"{axis}_min_m"), getattr(self, f"{axis}_max_m")
            if not lo < hi:
                raise FieldProblem([(f"{axis}_max_m", f"must be > {{here}}.{axis}_min_m ({lo:g}), got {hi:g}")])
        return self

    @staticmethod
    def parse(text: str) -> Geofence:
        """'N_MIN,N_MAX,E_MIN,E_MAX,ALT_MIN,ALT_MAX' (metres)."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 6:
            raise ValueError(
                f"geofence needs 6 comma-separated numbers N_MIN,N_MAX,E_MIN,E_MAX,ALT_MIN,ALT_MAX, got {text!r}"
            )
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"geofence values must be numbers, got {text!r}") from None
        for name, v in zip(("N_MIN", "N_MAX", "E_MIN", "E_MAX", "ALT_MIN", "ALT_MAX"), vals, strict=True):
            if not math.isfinite(v):
                raise ValueError(f"geofence {name} must be a finite number, got {v}")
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


@dataclass(frozen=True, config=MODEL_CONFIG)
class MarkerParams:
    """The ArUco marker on the target's back. Reference: DICT_4X4_50, id 0, 0.16 m."""

    dictionary: Annotated[
        str, Field(pattern=r"^DICT_[A-Z0-9_]+$"), Matches("an OpenCV ArUco dictionary, e.g. DICT_4X4_50")
    ] = "DICT_4X4_50"
    marker_id: int = Field(default=0, ge=0, le=999)
    size_m: float = Field(default=0.16, ge=0.01, le=5.0)  # edge length of the black square

    @model_validator(mode="after")
    def _a_marker_of_the_dictionary(self) -> MarkerParams:
        # here, not at the first frame: an unknown dictionary or an id it has no marker for can never be detected
        try:
            n = int(aruco_dictionary(self.dictionary).bytesList.shape[0])
        except ValueError as e:
            raise FieldProblem([("dictionary", str(e))]) from None
        if self.marker_id >= n:
            raise FieldProblem(
                [("marker_id", f"must be < {n} ({self.dictionary} has ids 0..{n - 1}), got {self.marker_id}")]
            )
        return self


@dataclass(frozen=True, config=MODEL_CONFIG)
class EstimatorParams:
    """Kalman filter on target [p, v] in NED (constant-velocity model driven by white acceleration noise)."""

    # process noise: the target model's acceleration bound
    accel_noise_m_s2: float = Field(default=2.0, gt=0.0, le=100.0)
    # position noise at 1 m range, m; grows with range squared (PnP depth error)
    meas_sigma_m: float = Field(default=0.01, gt=0.0, le=10.0)
    meas_sigma_min_m: float = Field(default=0.005, ge=0.0, le=10.0)
    # chi-square 3 dof at p = 0.999: a detection outside is rejected and counted
    gate_chi2: float = Field(default=16.27, gt=0.0, le=1000.0)
    init_vel_sigma_m_s: float = Field(default=1.0, gt=0.0, le=100.0)
    # after this many rejections in a row, re-initialise on the detection
    max_gate_rejections: int = Field(default=5, ge=1, le=1000)
    reset_after_s: float = Field(default=5.0, gt=0.0, le=600.0)  # an estimate older than this is re-initialised


_ROOM = Geofence(-2.8, 2.8, -2.7, 2.7, 0.0, 3.0)  # the paper's 5.6 x 5.4 x 3 m room


@dataclass(frozen=True, config=MODEL_CONFIG)
class TargetModelParams:
    """What the pursuer assumes the target can do (paper section 4): a double integrator, |a| <= a_max per axis."""

    a_max_m_s2: tuple[_Accel, _Accel, _Accel] = (2.0, 2.0, 2.0)
    t_recovery_s: float = Field(default=1.5, gt=0.0, le=30.0)  # t_R
    # the reach box is widened by this many standard deviations
    sigma_widen: float = Field(default=2.0, ge=0.0, le=10.0)
    # Where the target can be at all (the reach box is clipped to it): the paper's 5.6 x 5.4 x 3 m room. None: nowhere
    # known (outdoors), only the ground (altitude >= 0) clips.
    arena: Geofence | None = Field(default_factory=lambda: _ROOM)

    @field_validator("arena", mode="before")
    @classmethod
    def _arena_from_document(cls, v: object) -> object:
        # A TOML/JSON document says "none" for no arena; a partial table starts from the room, not Geofence().
        if v in ("none", ""):
            return None
        if isinstance(v, dict):
            return {f.name: getattr(_ROOM, f.name) for f in dataclasses.fields(Geofence)} | v
        return v


@dataclass(frozen=True, config=MODEL_CONFIG)
class TrackerParams:
    """The SVT mode machine and the visual-mode tracking controller."""

    kind: TrackerKind = TrackerKind.SVT
    # The visual law (companion/core/lead.py). None (a document's ""): the kind's default (lead for svt-plus, paper
    # otherwise).
    visual_law: VisualLaw | None = None
    # the lead horizon: vehicle velocity response 0.3 s + setpoint transport 0.02 s + the estimate's lag 0.33 s
    lead_tau_s: float = Field(default=0.65, ge=0.0, le=5.0)
    lead_jerk_m_s3: float = Field(default=20.0, gt=0.0, le=500.0)  # the shaper's jerk limit (its ramp lag is a delay)
    offset_m: float = Field(default=1.0, gt=0.0, le=20.0)  # wanted distance to the target along the camera axis
    # paper's vmax: speed limit along the camera axis (visual)
    vmax_axis_m_s: float = Field(default=1.0, gt=0.0, le=20.0)
    gain_1_s: float = Field(default=1.5, gt=0.0, le=20.0)  # proportional gain on the position error, 1/s
    feedforward: float = Field(default=1.0, ge=0.0, le=1.5)  # fraction of the target's estimated velocity fed forward
    # predicted out of view and undetected this long -> recovery
    loss_confirm_s: float = Field(default=0.05, ge=0.0, le=5.0)
    # undetected this long -> recovery, even if its reach still fits the image
    detection_timeout_s: float = Field(default=1.0, gt=0.0, le=10.0)
    # no frame at all this long (camera stalled): the time counts as undetected
    frame_timeout_s: float = Field(default=0.25, gt=0.0, le=10.0)
    # a prediction this close to the border is leaving view
    image_margin_px: float = Field(default=4.0, ge=0.0, le=500.0)
    # the recovery pose keeps the reach box this far inside
    recovery_margin_px: float = Field(default=20.0, ge=0.0, le=500.0)
    recovery_timeout_factor: float = Field(default=1.5, gt=0.0, le=20.0)  # recovery ends after this many t_R
    # then search from the growing reach set, then hold, lost
    search_timeout_s: float = Field(default=6.0, ge=0.0, le=600.0)
    search_horizon_max_s: float = Field(default=4.0, gt=0.0, le=60.0)  # the search's reach box stops growing here
    pursuer_v_max_m_s: float = Field(default=3.0, gt=0.0, le=30.0)  # used by the recoverability check (Definition 1)
    pursuer_a_max_m_s2: float = Field(default=3.0, gt=0.0, le=30.0)
    # SVT+ only: the camera turns towards the target by up to this much either side of the engaged heading
    # (docs/svt-plus.md section 3a); 0 holds the heading. SVT and the Baseline always hold it, as the paper's do.
    yaw_max_deg: float = Field(default=30.0, ge=0.0, le=90.0)

    @field_validator("visual_law", mode="before")
    @classmethod
    def _law_from_document(cls, v: object) -> object:
        return None if v == "" else v

    @property
    def law(self) -> VisualLaw:
        """The visual law in force: the explicit choice, else the kind's default."""
        if self.visual_law is not None:
            return self.visual_law
        return VisualLaw.LEAD if self.kind is TrackerKind.SVT_PLUS else VisualLaw.PAPER


_PX4_ENVELOPE = envelope_from_params()  # PX4's default parameters


@dataclass(frozen=True, config=MODEL_CONFIG)
class ShaperParams:
    """Ruckig velocity shaping. Defaults: the envelope PX4 enforces on offboard velocity setpoints with its default
    parameters (companion/core/envelope.py: the tilt-limited horizontal acceleration per axis, the smaller of the
    thrust-limited climb and descent, and the companion's own jerk limit), which is what the simulated vehicle and
    its shaper fly, so that a simulated flight speaks for the drone. Lower them for a vehicle whose parameters are
    lower (`svt-companion preflight` prints them)."""

    # the control period (the service derives it from control.rate_hz)
    dt_s: float = Field(default=0.02, gt=0.0, le=1.0)
    a_max_m_s2: tuple[_PosAccel, _PosAccel, _PosAccel] = _PX4_ENVELOPE.shaper_a_max_m_s2
    j_max_m_s3: tuple[_Jerk, _Jerk, _Jerk] = _PX4_ENVELOPE.shaper_j_max_m_s3


@dataclass(frozen=True, config=MODEL_CONFIG)
class SafetyParams:
    """Last word before a setpoint: geofence, speed limits, stale / NaN input."""

    geofence: Geofence = Field(default_factory=Geofence)
    v_max_h_m_s: float = Field(default=3.0, gt=0.0, le=20.0)  # horizontal speed limit
    v_max_up_m_s: float = Field(default=1.5, gt=0.0, le=10.0)
    v_max_down_m_s: float = Field(default=1.0, gt=0.0, le=10.0)
    # The geofence brake: the speed toward a wall is limited so that a vehicle with this velocity response lag
    # stops before it (see companion/core/safety.py). PX4 multirotors: 0.2-0.4 s.
    response_lag_s: float = Field(default=0.3, gt=0.0, le=5.0)
    # deceleration counted on near a wall (below MPC_ACC_HOR, leaving room for wind)
    brake_accel_m_s2: float = Field(default=2.0, gt=0.0, le=20.0)
    wall_margin_m: float = Field(default=0.05, ge=0.0, le=10.0)  # distance kept from a wall
    # If the companion stops (killed, frozen, starved), PX4 flies its last setpoint for COM_OF_LOSS_T before its
    # failsafe brakes: the speed towards a wall is also kept low enough that such a blackout, then the brake, ends no
    # more than blackout_overrun_m past this fence (keep the autopilot's geofence at least that far outside it).
    blackout_s: float = Field(default=1.0, ge=0.0, le=10.0)  # PX4's COM_OF_LOSS_T default
    blackout_overrun_m: float = Field(default=0.25, ge=0.0, le=10.0)
    return_speed_m_s: float = Field(default=0.3, gt=0.0, le=5.0)  # speed back inside when outside the fence
    stale_pursuer_s: float = Field(default=0.2, gt=0.0, le=10.0)  # pursuer telemetry older than this -> hold
