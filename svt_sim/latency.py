"""`svt-bench latency`: what perception costs per frame, full-frame `detectMarkers` against the project's pipeline.

The frames come from one closed-loop lockstep flight in which the target moves, leaves the view and comes back
(Ellip-1.0 at x2.5 with the SVT tracker): the flight is flown once with a recording camera, then every frame is
rendered again from the same seed (checked by checksum: the same pixels) and, frame by frame, timed both ways:

(a) OpenCV's `detectMarkers` on the whole frame with the observer's detector settings (the reference), and
(b) the whole per-frame pipeline: ROI from the estimator's prediction, detection with the BUDGETED fallback, pose,
    camera -> NED, filter update, then one tracker, safety and shaper step.

The order of (a) and (b) alternates from frame to frame so machine noise hits both alike. Every frame counts, lost
ones included. `detection_agreement` is the fraction of the frames in which (a) finds the marker where (b) finds it
too with every corner within 1 px of (a)'s.
"""

from __future__ import annotations

import gc
import math
import os
import platform
import statistics
import time
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.core.estimator import TargetEstimator, UpdateResult
from companion.core.geometry import Pose
from companion.core.observer import FullFrameSearch, MarkerObserver
from companion.core.params import ShaperParams
from companion.core.safety import SafetyFilter
from companion.core.shaper import VelocityShaper
from companion.core.tracker import Tracker
from companion.core.types import PursuerState
from svt_world.camera import ExposureMotion, RenderedCamera

from . import lockstep
from .lockstep import SimConfig, run_flight, shaper_limits
from .machine import cpu_name

__all__ = [
    "AGREEMENT_PX",
    "RecordedFrame",
    "Recording",
    "bench_config",
    "newest_frame_wins",
    "record_flight",
    "replay_frames",
    "run_latency_bench",
]

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

AGREEMENT_PX = 1.0


@dataclass(frozen=True, slots=True)
class RecordedFrame:
    """What the camera was given for one frame: the pursuer's pose and the target's position at capture."""

    t_capture_s: float
    pose: Pose
    p_target_ned_m: F64
    motion: ExposureMotion | None
    crc32: int  # of the rendered pixels, so a replay can prove it renders the same image


@dataclass(frozen=True)
class Recording:
    config: SimConfig
    frames: list[RecordedFrame]
    counters: dict[str, int]


def bench_config(frames: int, seed: int) -> SimConfig:
    """A flight long enough for `frames` camera frames: Ellip-1.0 at x2.5, SVT, rendered camera.

    At x2.5 the target outruns the pursuer: it leaves the view for ~1.5 s several times and is regained, so the
    sequence has tracking, losses, single missed frames and reacquisitions in it.
    """
    cfg = SimConfig(scenario="ellip", offset_m=1.0, speed_scale=2.5, camera_mode="rendered", seed=seed)
    # A frame is rendered when its detection is due (capture + latency): fly that much longer.
    return replace(cfg, duration_s=(frames + 1) * cfg.camera_sim.frame_period_s + cfg.camera_sim.latency_s)


@contextmanager
def _recording_camera(sink: list[tuple[Pose, F64, ExposureMotion | None, int]]) -> Iterator[None]:
    """Swap the lockstep simulator's camera class for one that also notes what it rendered (the simulator builds
    its camera itself and has no hook for this); restored on exit."""

    class _Recorder(RenderedCamera):
        def render(  # type: ignore[override]
            self, pose: Pose, p_target_ned_m: F64, *, motion: ExposureMotion | None = None, **kw: Any
        ) -> U8:
            img = super().render(pose, p_target_ned_m, motion=motion, **kw)
            sink.append(
                (pose, np.array(p_target_ned_m, dtype=float), motion, zlib.crc32(np.ascontiguousarray(img).data))
            )
            return img

    saved = lockstep.RenderedCamera
    lockstep.RenderedCamera = _Recorder  # type: ignore[misc]
    try:
        yield
    finally:
        lockstep.RenderedCamera = saved  # type: ignore[misc]


def record_flight(cfg: SimConfig, max_frames: int | None = None) -> Recording:
    """Fly `cfg` closed loop (ROI detection as configured) and keep what each frame was rendered from."""
    if cfg.camera_mode != "rendered":
        raise ValueError("the latency bench needs the rendered camera")
    sink: list[tuple[Pose, F64, ExposureMotion | None, int]] = []
    with _recording_camera(sink):
        res = run_flight(cfg)
    dt = cfg.camera_sim.frame_period_s
    # The simulator renders frames in capture order, frame k exposed at k * dt.
    frames = [RecordedFrame(k * dt, pose, p, m, crc) for k, (pose, p, m, crc) in enumerate(sink)]
    return Recording(cfg, frames[:max_frames] if max_frames is not None else frames, res.counters)


def replay_frames(rec: Recording) -> Iterator[tuple[RecordedFrame, U8]]:
    """The recording's images, rendered again from the same seed (the simulator's camera is the rng's only user)."""
    cfg = rec.config
    cam = RenderedCamera(cfg.camera, cfg.marker, cfg.camera_sim, np.random.default_rng(cfg.seed))
    for k, fr in enumerate(rec.frames):
        img = cam.render(fr.pose, fr.p_target_ned_m, motion=fr.motion)
        if zlib.crc32(np.ascontiguousarray(img).data) != fr.crc32:
            raise RuntimeError(f"replayed frame {k} differs from the recorded one: the renderer is not deterministic")
        yield fr, img


def _euler(R: F64) -> tuple[float, float, float]:
    """roll, pitch, yaw of a body-to-NED rotation (ZYX)."""
    return (
        math.atan2(float(R[2, 1]), float(R[2, 2])),
        math.asin(max(-1.0, min(1.0, -float(R[2, 0])))),
        math.atan2(float(R[1, 0]), float(R[0, 0])),
    )


class _Pipeline:
    """The companion's per-frame work, as the service does it for one frame (no I/O)."""

    def __init__(self, cfg: SimConfig, full_frame: FullFrameSearch) -> None:
        dt = cfg.camera_sim.frame_period_s
        fence = cfg.safety.geofence
        self.observer = MarkerObserver(cfg.camera, cfg.marker, use_roi=cfg.use_roi, full_frame=full_frame)
        self.estimator = TargetEstimator(cfg.estimator)
        self.tracker = Tracker(replace(cfg.tracker, offset_m=cfg.offset_m), cfg.target_model, cfg.camera, fence)
        self.safety = SafetyFilter(cfg.safety)
        self.shaper = VelocityShaper(ShaperParams(dt, *shaper_limits(cfg)))

    def step(self, t_c: float, img: U8, pose: Pose, v_pursuer: F64) -> F64 | None:
        """One frame; returns the corners found (full-image px) or None."""
        est = self.estimator.estimate(t_c)
        roi = None
        if est is not None and est.is_finite():
            sigma = math.sqrt(max(0.0, float(np.trace(est.P[:3, :3]))))
            roi = self.observer.roi_from_prediction(est.p_ned_m, sigma, pose)
        det = self.observer.detect(img, roi)
        fused = False
        if det is not None:
            res = self.estimator.update(self.observer.to_observation(t_c, det, pose))
            fused = res in (UpdateResult.FUSED, UpdateResult.INITIALISED)
        self.tracker.notify_frame(t_c, fused)
        st = PursuerState(t_c, pose.p_ned_m, v_pursuer, *_euler(pose.R_ned_body))
        out = self.tracker.update(t_c, st, self.estimator.estimate(t_c))
        safe = self.safety.apply(t_c, out.v_cmd_ned_m_s, st)
        self.shaper.step(safe.v_ned_m_s)
        return det.corners_px if det is not None else None


def _full_frame_corners(observer: MarkerObserver, img: U8) -> F64 | None:
    corners, ids, _ = observer.detector.detectMarkers(img)
    if ids is None:
        return None
    for c, i in zip(corners, ids.ravel(), strict=True):
        if int(i) == observer.marker.marker_id:
            return np.asarray(c, dtype=float).reshape(4, 2)
    return None


def newest_frame_wins(durations_s: Sequence[float], period_s: float) -> int:
    """Frames a newest-frame-wins consumer would drop if frame k arrived at k * period and took durations_s[k].

    The policy of companion.adapters.frames: when the consumer is free it takes the newest frame that has arrived;
    older unread ones were overwritten (dropped).
    """
    n = len(durations_s)
    dropped, k, t_free = 0, 0, 0.0
    while k < n:
        t_done = max(t_free, k * period_s) + durations_s[k]
        newest = min(n - 1, math.floor(t_done / period_s + 1e-9))
        if newest > k + 1:
            dropped += newest - k - 1
            k = newest
        else:
            k += 1
        t_free = t_done
    return dropped


def _stats_ms(x_s: Sequence[float]) -> dict[str, float]:
    a = np.asarray(x_s, dtype=float) * 1e3
    if a.size == 0:
        return {"median": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    return {
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def machine() -> str:
    return f"{cpu_name()}, nproc {os.cpu_count()}, Python {platform.python_version()}"


def run_latency_bench(frames: int, seed: int = 0) -> dict[str, Any]:
    """Record a closed-loop flight, then time (a) and (b) side by side on its first `frames` frames."""
    import cv2

    cfg = bench_config(frames, seed)
    rec = record_flight(cfg, max_frames=frames)
    ref = MarkerObserver(cfg.camera, cfg.marker, use_roi=False)
    pipe = _Pipeline(cfg, FullFrameSearch.BUDGETED)
    # The recording is the bench's own heap, not the service's: keep the collector from walking it mid-frame (a
    # service would freeze what it built at start-up the same way).
    gc.collect()
    gc.freeze()
    # A fixed piece of work about as long as the pipeline's median, timed alongside: its p99 against its median is
    # what the machine alone (preemption by other processes) does to a constant ~1 ms cost.
    control_img = np.random.default_rng(seed).integers(0, 256, (480, 640), dtype=np.uint8)
    t_control: list[float] = []
    t_full: list[float] = []
    t_pipe: list[float] = []
    with_marker = agree = 0
    paths: dict[str, list[float]] = {"roi_hit": [], "marker_found_outside_roi": [], "marker_not_found": []}
    clock, cpu = time.perf_counter, time.thread_time
    cpu_full: list[float] = []
    cpu_pipe: list[float] = []
    for k, (fr, img) in enumerate(replay_frames(rec)):
        v = fr.motion.v_pursuer_ned_m_s if fr.motion is not None else np.zeros(3)
        hits0 = pipe.observer.stats.roi_hits
        # Wall time is the figure; this thread's CPU time beside it shows what the work itself cost, without the
        # time the scheduler gave to other processes.
        if k % 2 == 0:
            t0, c0 = clock(), cpu()
            c_ref = _full_frame_corners(ref, img)
            t1, c1 = clock(), cpu()
            c_pipe = pipe.step(fr.t_capture_s, img, fr.pose, v)
            t2, c2 = clock(), cpu()
            t_full.append(t1 - t0)
            t_pipe.append(t2 - t1)
            cpu_full.append(c1 - c0)
            cpu_pipe.append(c2 - c1)
        else:
            t0, c0 = clock(), cpu()
            c_pipe = pipe.step(fr.t_capture_s, img, fr.pose, v)
            t1, c1 = clock(), cpu()
            c_ref = _full_frame_corners(ref, img)
            t2, c2 = clock(), cpu()
            t_pipe.append(t1 - t0)
            t_full.append(t2 - t1)
            cpu_pipe.append(c1 - c0)
            cpu_full.append(c2 - c1)
        t0 = clock()
        cv2.GaussianBlur(cv2.GaussianBlur(control_img, (0, 0), 2.0), (0, 0), 2.0)
        t_control.append(clock() - t0)
        path = (
            "roi_hit"
            if pipe.observer.stats.roi_hits > hits0
            else ("marker_found_outside_roi" if c_pipe is not None else "marker_not_found")
        )
        paths[path].append(t_pipe[-1])
        if c_ref is not None:
            with_marker += 1
            agree += c_pipe is not None and float(np.max(np.abs(c_pipe - c_ref))) <= AGREEMENT_PX
    st = pipe.observer.stats
    full = _stats_ms(t_full)
    pl = _stats_ms(t_pipe)
    period = cfg.camera_sim.frame_period_s
    return {
        "frames": len(t_pipe),
        "frames_with_marker": with_marker,
        "full_frame_detect_ms": full,
        "pipeline_ms": pl,
        "pipeline_over_full_median": pl["median"] / full["median"],
        "pipeline_frames_over_3ms": int(sum(t > 3e-3 for t in t_pipe)),
        "detection_agreement": agree / with_marker if with_marker else math.nan,
        "roi_hit_rate": st.roi_hits / with_marker if with_marker else math.nan,
        "full_frame_detect_cpu_ms": _stats_ms(cpu_full),
        "pipeline_cpu_ms": _stats_ms(cpu_pipe),
        "control_workload_ms": _stats_ms(t_control),
        "control_frames_over_3ms": int(sum(t > 3e-3 for t in t_control)),
        "pipeline_ms_by_path": {k: _stats_ms(v) for k, v in paths.items()},
        "observer": {
            "roi_hits": st.roi_hits,
            "roi_misses": st.roi_misses,
            "fast_searches": st.fast_searches,
            "fast_hits": st.fast_hits,
            "full_frame_searches": st.full_frame_searches,
            "full_searches_skipped": st.full_searches_skipped,
            "detections": st.detections,
        },
        "dropped_at_camera_rate": {
            "fps": 1.0 / period,
            "full_frame_detect": newest_frame_wins(t_full, period),
            "pipeline": newest_frame_wins(t_pipe, period),
        },
        "flight": {
            "scenario": cfg.name,
            "tracker": cfg.tracker.kind,
            "speed_scale": cfg.speed_scale,
            "seed": seed,
            "closed_loop_frames": rec.counters["frames"],
            "closed_loop_detections": rec.counters["detections"],
        },
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "cpu_affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "machine": machine(),
        "median_of": "per-frame times over every frame of the sequence",
        "stdev_pipeline_ms": statistics.pstdev(t_pipe) * 1e3 if t_pipe else math.nan,
    }
