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
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from companion.core.envelope import VehicleEnvelope, envelope_from_params
from companion.core.geometry import CameraModel, Pose, default_camera
from companion.core.lead import ESTIMATE_LAG_S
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
from companion.core.pipeline import FrameInput, Pipeline, PipelineParams, TickOutput, heading_loop_of
from companion.core.svt_plus import SvtPlusParams
from companion.core.types import Mode, PursuerState, TickRecord
from companion.evaluation.metrics import compute_metrics
from svt_world.camera import CameraMode, CameraSimParams, ExposureMotion, GeometricCamera, RenderedCamera
from svt_world.dynamics import PursuerParams, PursuerSim
from svt_world.scenarios import TargetTrajectory, scenario_name, target_trajectory

if TYPE_CHECKING:  # the recorder (and the Foxglove SDK) is imported only by a caller that records
    from companion.recording import Recorder

__all__ = ["FlightResult", "LockstepStepper", "SimConfig", "open_recorder", "pipeline_params", "run_flight"]

F64 = NDArray[np.float64]
_NAN3 = np.full(3, np.nan)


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
    camera_mode: CameraMode = CameraMode.RENDERED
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
        try:
            object.__setattr__(self, "camera_mode", CameraMode(self.camera_mode))  # the CLIs pass the spelling
        except ValueError:
            choices = " or ".join(repr(m.value) for m in CameraMode)
            raise ValueError(f"camera must be {choices}, got {self.camera_mode!r}") from None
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
    return target_trajectory(cfg.scenario, cfg.target_csv, cfg.speed_scale)


def _body_rates(prev: Pose | None, now: Pose, dt_s: float) -> F64:
    """Body rates from two attitudes dt apart (small-angle log map of dR = R_prev^T R_now)."""
    if prev is None or dt_s <= 0:
        return np.zeros(3)
    dR = prev.R_ned_body.T @ now.R_ned_body
    return np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2.0 * dt_s)


class LockstepStepper:
    """The simulator's side of the pipeline: frames and ticks in, the flight's records out.

    It adds only what needs the ground truth (whether the target stayed inside the reach box each recovery was
    planned for); everything else is the pipeline the drone flies."""

    def __init__(self, pipeline: Pipeline, t_recovery_s: float) -> None:
        self.pipeline = pipeline
        self.t_recovery_s = t_recovery_s
        self.ticks: list[TickRecord] = []
        self.reach_misses = 0
        self.recoveries_checked = 0
        self._recovery_checks: deque[tuple[float, Any]] = deque()
        self._prev_mode = Mode.IDLE

    def frame(self, f: FrameInput) -> None:
        self.pipeline.frame(f)

    def tick(self, t_s: float, pursuer: PursuerState, p_target_true_ned_m: F64 | None) -> TickOutput:
        out = self.pipeline.tick(t_s, pursuer, engaged=True, p_target_true_ned_m=p_target_true_ned_m)
        rec = out.record
        self.ticks.append(rec)
        if rec.mode is Mode.RECOVERY and self._prev_mode is not Mode.RECOVERY and out.recovery is not None:
            self._recovery_checks.append((t_s + self.t_recovery_s, out.recovery.box))
        self._prev_mode = rec.mode
        checks = self._recovery_checks
        while checks and checks[0][0] <= t_s and p_target_true_ned_m is not None:
            _, box = checks.popleft()
            self.recoveries_checked += 1
            self.reach_misses += not box.contains(p_target_true_ned_m, tol_m=1e-6)
        return out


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


def pipeline_params(cfg: SimConfig) -> PipelineParams:
    """The pipeline the simulated vehicle flies: the shaper's limits and SVT+'s heading loop from the envelope, the
    lead horizon from the simulated vehicle's response (lead.py); the lead law's jerk and the recoverability check's
    acceleration the pipeline takes from the shaper, its speed from the safety filter (`with_flight_limits`), as on
    the drone."""
    a_shaper, j_shaper = shaper_limits(cfg)
    pr = cfg.pursuer
    tracker = replace(
        cfg.tracker,
        offset_m=cfg.offset_m,
        lead_tau_s=pr.tau_v_s + pr.cmd_delay_s + ESTIMATE_LAG_S if cfg.lead_tau_s is None else cfg.lead_tau_s,
    )
    return PipelineParams(
        tracker=tracker,
        target_model=cfg.target_model,
        estimator=cfg.estimator,
        safety=cfg.safety,
        shaper=ShaperParams(1.0 / cfg.control_rate_hz, a_shaper, j_shaper),
        marker=cfg.marker,
        svt_plus=heading_loop_of(cfg.svt_plus, cfg.envelope),
    )


def vehicle_params(cfg: SimConfig) -> PursuerParams:
    """The simulated vehicle, obeying the envelope (its heading loop too)."""
    env = cfg.envelope
    return replace(
        cfg.pursuer,
        a_max_h_m_s2=env.a_max_h_m_s2,
        a_max_up_m_s2=env.a_max_up_m_s2,
        a_max_down_m_s2=env.a_max_down_m_s2,
        v_max_h_m_s=env.v_max_h_m_s,
        v_max_up_m_s=env.v_max_up_m_s,
        v_max_down_m_s=env.v_max_down_m_s,
        yaw_p_1_s=env.yaw_p_1_s,
        yaw_rate_max_rad_s=env.yaw_rate_max_rad_s,
    )


def open_recorder(cfg: SimConfig, path: Path, image_hz: float = 10.0) -> Recorder:
    """A recorder for a flight of `cfg` writing `path` (MCAP, replaced if it exists); simulated t = 0 is shown as the
    wall-clock time now. Raises ValueError or companion.recording.RecorderError (one line)."""
    from companion.recording import Recorder, RecorderParams

    meta = {"scenario": cfg.name, "tracker": cfg.tracker.kind, "seed": cfg.seed, "speed_scale": cfg.speed_scale}
    params = RecorderParams(mcap_path=path, image_hz=image_hz, overwrite=True, lossless=True)
    return Recorder(params, cfg.camera, cfg.safety.geofence, time_offset_s=time.time(), metadata=meta)


def run_flight(cfg: SimConfig, recorder: Recorder | None = None) -> FlightResult:
    """One closed-loop flight. Raises ValueError (one line) for bad input. `recorder` gets every processed frame,
    tick and mode switch (companion/recording)."""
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
    dt_ctrl = 1.0 / cfg.control_rate_hz
    rng = np.random.default_rng(cfg.seed)

    pursuer = PursuerSim(vehicle_params(cfg), p0, yaw_rad=yaw)
    pipeline = Pipeline(pipeline_params(cfg), cfg.camera, yaw_rad=yaw)
    stepper = LockstepStepper(pipeline, cfg.target_model.t_recovery_s)
    observer = MarkerObserver(
        cfg.camera,
        cfg.marker,
        use_roi=cfg.use_roi,
        full_frame=cfg.full_frame_search if cfg.use_roi else FullFrameSearch.FULL,
    )
    rendered = (
        RenderedCamera(cfg.camera, cfg.marker, cfg.camera_sim, rng) if cfg.camera_mode is CameraMode.RENDERED else None
    )
    geometric = GeometricCamera(cfg.camera, cfg.marker, cfg.camera_sim, rng) if rendered is None else None

    frame_dt = cfg.camera_sim.frame_period_s
    latency = cfg.camera_sim.latency_s
    pending: deque[tuple[float, float, Pose, F64, ExposureMotion]] = deque()
    prev_pose: Pose | None = None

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
            if rendered is not None:
                img = rendered.render(pose_c, p_t_c, motion=motion)
                roi = pipeline.roi(t_c, pose_c) if cfg.use_roi else None
                det = observer.detect(img, roi)
                if recorder is not None:
                    recorder.on_frame(t_c, img, det, roi, pose_c, t_done_s=t)
            else:
                assert geometric is not None
                det = geometric.measure(pose_c, p_t_c, motion=motion)
            stepper.frame(FrameInput(t_c, pose_c, det))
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
        p_true = p_t_frame if t_p_frame == t else traj.position(t)  # ticks fall on every other frame
        out = stepper.tick(t, st, p_true)
        pursuer.command_velocity(t, out.setpoint_ned_m_s, out.yaw_rad)
        if recorder is not None:
            for ev in out.events:
                recorder.on_event(ev)
            recorder.on_tick(out.record)
        k_tick += 1

    c = pipeline.counters
    counters = dict(
        frames=c.frames,
        detections=c.detections,
        fused=c.fused,
        gate_rejections=c.gate_rejections,
        reach_misses=stepper.reach_misses,
        recoveries_checked=stepper.recoveries_checked,
        shaper_fallbacks=pipeline.shaper.fallbacks,
        unrecoverable_recoveries=getattr(pipeline.tracker, "unrecoverable", 0),
        safety_interventions=c.safety_interventions,
    )
    metrics = compute_metrics(stepper.ticks, geofence=fence).to_dict()
    return FlightResult(cfg, stepper.ticks, metrics, time.perf_counter() - wall0, counters)
