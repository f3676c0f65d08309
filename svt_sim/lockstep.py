"""The lockstep closed-loop simulator: world + camera + the companion's core at a simulated clock.

Event order follows the real pipeline: a frame is exposed at t_c (the pursuer's pose and the target's position at
t_c), its detection becomes available at t_c + latency (exposure -> estimate), when it is fused into the filter;
control ticks run at a fixed rate (tracker -> safety -> shaper -> setpoint), and the setpoint reaches the vehicle's
velocity loop after the vehicle's own transport delay. Everything is seeded: a run is reproducible.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.core.envelope import VehicleEnvelope, envelope_from_params
from companion.core.estimator import UpdateResult
from companion.core.geometry import CameraModel, Pose, default_camera
from companion.core.lead import ESTIMATE_LAG_S
from companion.core.metrics import compute_metrics
from companion.core.observer import FullFrameSearch, MarkerObserver
from companion.core.params import (
    EstimatorParams,
    Geofence,
    MarkerParams,
    SafetyParams,
    ShaperParams,
    TargetModelParams,
    TrackerParams,
)
from companion.core.safety import SafetyFilter
from companion.core.shaper import VelocityShaper
from companion.core.svt_plus import SvtPlusParams
from companion.core.trackers import make_estimator, make_tracker
from companion.core.types import Mode, TickRecord
from svt_world.camera import CameraSimParams, ExposureMotion, GeometricCamera, RenderedCamera
from svt_world.dynamics import PursuerParams, PursuerSim
from svt_world.scenarios import CsvTrajectory, TargetTrajectory, make_scenario, scenario_name

__all__ = ["FlightResult", "SimConfig", "run_flight"]

F64 = NDArray[np.float64]
_NAN3 = np.full(3, np.nan)


@dataclass(frozen=True)
class ScaledTrajectory:
    """Plays a trajectory `scale` times faster."""

    inner: TargetTrajectory
    scale: float

    def position(self, t_s: float) -> F64:
        return self.inner.position(self.scale * t_s)

    def velocity(self, t_s: float) -> F64:
        return self.scale * self.inner.velocity(self.scale * t_s)


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "ellip"
    offset_m: float = 1.0
    target_csv: Path | None = None
    speed_scale: float = 1.0
    tracker: TrackerParams = field(default_factory=TrackerParams)
    target_model: TargetModelParams = field(default_factory=TargetModelParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    # The vehicle's envelope (companion/core/envelope.py): PX4's defaults. The shaper takes its limits from it unless
    # these lower them, and the simulated vehicle obeys it; every tracker gets the same.
    envelope: VehicleEnvelope = field(default_factory=envelope_from_params)
    shaper_a_max_m_s2: tuple[float, float, float] | None = None
    shaper_j_max_m_s3: tuple[float, float, float] | None = None
    svt_plus: SvtPlusParams = field(default_factory=SvtPlusParams)
    # the lead law's horizon; None: the vehicle's velocity response + transport delay + the estimate's lag (lead.py)
    lead_tau_s: float | None = None
    marker: MarkerParams = field(default_factory=MarkerParams)
    camera: CameraModel = field(default_factory=default_camera)
    camera_mode: str = "rendered"  # or "geometric"
    camera_sim: CameraSimParams = field(default_factory=CameraSimParams)
    use_roi: bool = True
    # What the observer does when the ROI misses or there is none (companion/core/observer.py, docs/perception.md).
    # The service's policy by default, so that the simulator flies the perception the drone flies.
    full_frame_search: FullFrameSearch = FullFrameSearch.BUDGETED
    pursuer: PursuerParams = field(default_factory=PursuerParams)
    control_rate_hz: float = 50.0
    duration_s: float = 60.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.camera_mode not in ("rendered", "geometric"):
            raise ValueError(f"camera must be 'rendered' or 'geometric', got {self.camera_mode!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        if not (math.isfinite(self.control_rate_hz) and self.control_rate_hz > 0):
            raise ValueError(f"control rate must be > 0 Hz, got {self.control_rate_hz}")
        if not (math.isfinite(self.speed_scale) and self.speed_scale > 0):
            raise ValueError(f"speed scale must be > 0, got {self.speed_scale}")

    @property
    def name(self) -> str:
        if self.target_csv is not None:
            return f"{Path(self.target_csv).name}-{self.offset_m:.1f}"
        return scenario_name(self.scenario, self.offset_m)


@dataclass
class FlightResult:
    config: SimConfig
    ticks: list[TickRecord]
    metrics: dict[str, Any]
    wall_time_s: float
    counters: dict[str, int]

    def summary(self) -> dict[str, Any]:
        out = dict(self.metrics)
        out.update(
            scenario=self.config.name,
            tracker=self.config.tracker.kind,
            visual_law=self.config.tracker.law,
            seed=self.config.seed,
            speed_scale=self.config.speed_scale,
            camera=self.config.camera_mode,
            sim_time_s=self.config.duration_s,
            wall_time_s=self.wall_time_s,
            realtime_factor=self.config.duration_s / self.wall_time_s if self.wall_time_s > 0 else math.inf,
        )
        out.update(self.counters)
        return out


def make_trajectory(cfg: SimConfig) -> TargetTrajectory:
    inner: TargetTrajectory
    if cfg.target_csv is not None:
        inner = CsvTrajectory.load(cfg.target_csv)
        return inner if cfg.speed_scale == 1.0 else ScaledTrajectory(inner, cfg.speed_scale)
    return make_scenario(cfg.scenario, cfg.speed_scale)


def _body_rates(prev: Pose | None, now: Pose, dt_s: float) -> F64:
    """Body rates from two attitudes dt apart (small-angle log map of dR = R_prev^T R_now)."""
    if prev is None or dt_s <= 0:
        return np.zeros(3)
    # Floats: the off-diagonal entries of dR are all that is needed; dR[i][j] = sum_k P[k][i] N[k][j].
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = prev.R_ned_body.tolist()
    (n00, n01, n02), (n10, n11, n12), (n20, n21, n22) = now.R_ned_body.tolist()
    d21 = p02 * n01 + p12 * n11 + p22 * n21
    d12 = p01 * n02 + p11 * n12 + p21 * n22
    d02 = p00 * n02 + p10 * n12 + p20 * n22
    d20 = p02 * n00 + p12 * n10 + p22 * n20
    d10 = p01 * n00 + p11 * n10 + p21 * n20
    d01 = p00 * n01 + p10 * n11 + p20 * n21
    k = 1.0 / (2.0 * dt_s)
    return np.array([(d21 - d12) * k, (d02 - d20) * k, (d10 - d01) * k])


def _lowered(
    limit: tuple[float, float, float], wanted: tuple[float, float, float] | None, name: str
) -> tuple[float, float, float]:
    """The envelope's limit, or the configured one where it is lower; a higher one is an error."""
    if wanted is None:
        return limit
    if any(w > lim + 1e-12 for w, lim in zip(wanted, limit, strict=True)):
        raise ValueError(f"{name} {wanted} exceeds the vehicle's envelope {tuple(round(x, 2) for x in limit)}")
    return (float(wanted[0]), float(wanted[1]), float(wanted[2]))


def shaper_limits(cfg: SimConfig) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The shaper's (a_max, j_max): the envelope's, lowered where the configuration asks."""
    return (
        _lowered(cfg.envelope.shaper_a_max_m_s2, cfg.shaper_a_max_m_s2, "shaper a_max"),
        _lowered(cfg.envelope.shaper_j_max_m_s3, cfg.shaper_j_max_m_s3, "shaper j_max"),
    )


def run_flight(cfg: SimConfig) -> FlightResult:
    """One closed-loop flight. Raises ValueError (one line) for bad input."""
    wall0 = time.perf_counter()
    traj = make_trajectory(cfg)
    yaw = 0.0
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    p_target0 = traj.position(0.0)
    p0 = p_target0 - cfg.offset_m * axis
    fence: Geofence = cfg.safety.geofence
    if not fence.contains(p0):
        raise ValueError(
            f"the geofence excludes the start position N={p0[0]:.2f} E={p0[1]:.2f} alt={-p0[2]:.2f} m "
            "(target(0) - offset)"
        )
    env = cfg.envelope
    a_shaper, j_shaper = shaper_limits(cfg)
    pursuer_params = replace(
        cfg.pursuer,
        a_max_h_m_s2=env.a_max_h_m_s2,
        a_max_up_m_s2=env.a_max_up_m_s2,
        a_max_down_m_s2=env.a_max_down_m_s2,
        v_max_h_m_s=env.v_max_h_m_s,
        v_max_up_m_s=env.v_max_up_m_s,
        v_max_down_m_s=env.v_max_down_m_s,
    )
    tracker_params = replace(
        cfg.tracker,
        offset_m=cfg.offset_m,
        lead_tau_s=(
            pursuer_params.tau_v_s + pursuer_params.cmd_delay_s + ESTIMATE_LAG_S
            if cfg.lead_tau_s is None
            else cfg.lead_tau_s
        ),
        lead_jerk_m_s3=min(j_shaper),
        pursuer_a_max_m_s2=min(a_shaper),
    )
    dt_ctrl = 1.0 / cfg.control_rate_hz
    rng = np.random.default_rng(cfg.seed)

    pursuer = PursuerSim(pursuer_params, p0, yaw_rad=yaw)
    plus = replace(
        cfg.svt_plus,
        v_max_h_m_s=cfg.safety.v_max_h_m_s,
        v_max_up_m_s=cfg.safety.v_max_up_m_s,
        v_max_down_m_s=cfg.safety.v_max_down_m_s,
    )
    estimator = make_estimator(cfg.estimator, tracker_params, plus)
    tracker = make_tracker(
        tracker_params, cfg.target_model, cfg.camera, fence, yaw_rad=yaw, marker_size_m=cfg.marker.size_m, plus=plus
    )
    safety = SafetyFilter(cfg.safety)
    shaper = VelocityShaper(ShaperParams(dt_ctrl, a_shaper, j_shaper))
    observer = MarkerObserver(
        cfg.camera,
        cfg.marker,
        use_roi=cfg.use_roi,
        full_frame=cfg.full_frame_search if cfg.use_roi else FullFrameSearch.FULL,
    )
    rendered = RenderedCamera(cfg.camera, cfg.marker, cfg.camera_sim, rng) if cfg.camera_mode == "rendered" else None
    geometric = GeometricCamera(cfg.camera, cfg.marker, cfg.camera_sim, rng) if rendered is None else None

    frame_dt = cfg.camera_sim.frame_period_s
    latency = cfg.camera_sim.latency_s
    pending: deque[tuple[float, float, Pose, F64, ExposureMotion]] = deque()
    ticks: list[TickRecord] = []
    # counters as plain locals: the loop below runs ~250 times per simulated second
    n_frames = n_detections = n_fused = n_gate_rejections = n_reach_misses = n_recoveries_checked = 0
    n_safety_interventions = 0
    frames_since = det_since = 0
    fused_since = False
    recovery_checks: deque[tuple[float, Any]] = deque()
    prev_pose: Pose | None = None
    prev_mode = Mode.IDLE

    k_frame, k_tick = 0, 0
    st, st_t = pursuer.state(), math.nan
    p_t_frame, t_p_frame = p_target0, math.nan
    t_end = cfg.duration_s
    while True:
        t_frame = k_frame * frame_dt
        t_tick = k_tick * dt_ctrl
        t_ready = pending[0][0] if pending else math.inf
        t = min(t_frame, t_tick, t_ready)
        if t > t_end + 1e-9:
            break

        if t == t_ready:  # uses the pose stored at exposure: the vehicle need not be advanced
            _, t_c, pose_c, p_t_c, motion = pending.popleft()
            n_frames += 1
            frames_since += 1
            det = None
            if rendered is not None:
                img = rendered.render(pose_c, p_t_c, motion=motion)
                est_c = estimator.estimate(t_c)
                roi = None
                if est_c is not None and est_c.is_finite():
                    sigma = float(math.sqrt(max(0.0, float(np.trace(est_c.P[:3, :3])))))
                    roi = observer.roi_from_prediction(est_c.p_ned_m, sigma, pose_c)
                det = observer.detect(img, roi)
            else:
                assert geometric is not None
                det = geometric.measure(pose_c, p_t_c, motion=motion)
            if det is not None:
                n_detections += 1
                obs = observer.to_observation(t_c, det, pose_c)
                res = estimator.update(obs)
                if res in (UpdateResult.FUSED, UpdateResult.INITIALISED):
                    n_fused += 1
                    det_since += 1
                    fused_since = True
                    tracker.notify_frame(t_c, True)
                else:
                    n_gate_rejections += res is UpdateResult.REJECTED_GATE
                    tracker.notify_frame(t_c, False)
            else:
                tracker.notify_frame(t_c, False)
            continue

        pursuer.advance(t)
        if st_t != t:  # a control tick at a frame's exposure time reuses the frame's state
            st, st_t = pursuer.state(), t
        if t == t_frame:
            pose = Pose.from_euler(st.p_ned_m, st.roll_rad, st.pitch_rad, st.yaw_rad)
            motion = ExposureMotion(st.v_ned_m_s, _body_rates(prev_pose, pose, frame_dt), traj.velocity(t))
            prev_pose = pose
            p_t_frame, t_p_frame = traj.position(t), t
            pending.append((t + latency, t, pose, p_t_frame, motion))
            k_frame += 1
            continue

        # control tick
        est = estimator.estimate(t)
        out = tracker.update(t, st, est)
        safe = safety.apply(t, out.v_cmd_ned_m_s, st)
        shaped = shaper.step(safe.v_ned_m_s)
        pursuer.command_velocity(t, shaped.v_ned_m_s, yaw)
        p_true = p_t_frame if t_p_frame == t else traj.position(t)  # ticks fall on every other frame
        n_safety_interventions += bool(safe.reasons)
        if out.mode is Mode.RECOVERY and prev_mode is not Mode.RECOVERY and out.recovery is not None:
            recovery_checks.append((t + cfg.target_model.t_recovery_s, out.recovery.box))
        while recovery_checks and recovery_checks[0][0] <= t:
            _, box = recovery_checks.popleft()
            n_recoveries_checked += 1
            n_reach_misses += not box.contains(p_true, tol_m=1e-6)
        prev_mode = out.mode
        p_est, v_est = (est.p_ned_m, est.v_ned_m_s) if est is not None else (_NAN3.copy(), _NAN3.copy())
        ticks.append(
            TickRecord(
                t_s=t,
                mode=out.mode,
                detected=fused_since,
                p_pursuer_ned_m=st.p_ned_m,
                v_pursuer_ned_m_s=st.v_ned_m_s,
                p_target_est_ned_m=p_est,
                v_target_est_ned_m_s=v_est,
                v_cmd_ned_m_s=shaped.v_ned_m_s,
                p_target_true_ned_m=p_true,
                offset_ned_m=tracker.offset_ned_m,
                frames=frames_since,
                frames_detected=det_since,
                switch_reason=out.switch,
                recovery_pose_ned_m=out.recovery.pose_ned_m if out.recovery is not None else None,
                recoverable=out.recovery.recoverable if out.recovery is not None else None,
            )
        )
        frames_since = det_since = 0
        fused_since = False
        k_tick += 1

    counters = dict(
        frames=n_frames,
        detections=n_detections,
        fused=n_fused,
        gate_rejections=n_gate_rejections,
        reach_misses=n_reach_misses,
        recoveries_checked=n_recoveries_checked,
        shaper_fallbacks=shaper.fallbacks,
        unrecoverable_recoveries=getattr(tracker, "unrecoverable", 0),
        safety_interventions=n_safety_interventions,
    )
    metrics = compute_metrics(ticks, geofence=fence).to_dict()
    return FlightResult(cfg, ticks, metrics, time.perf_counter() - wall0, counters)
