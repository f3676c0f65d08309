"""The drone and the simulator fly one pipeline: the same inputs through the service's control tick (with fake
adapters) and through the lockstep simulator's stepping give the same setpoints, modes, switch reasons, events and
flight-log rows, tick by tick.

The input sequence is scripted, open loop: the pursuer hovers and drifts; the target crosses the view, leaves it to
the east, stays out for ~2 s and comes back; some frames miss the marker, some have no pursuer pose.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from fake_adapters import tracking_service

from companion.config import CompanionConfig, load_config
from companion.core.events import Event, EventKind
from companion.core.geometry import Pose
from companion.core.pipeline import FrameInput, Pipeline
from companion.core.types import Mode, PursuerState, SwitchReason, TickRecord
from companion.flightlog import read_flight_log, write_flight_log
from companion.service import FrameResult, pipeline_params
from svt_sim.lockstep import LockstepStepper
from svt_world.camera import CameraSimParams, GeometricCamera

ROOT = Path(__file__).resolve().parents[1]
TICK_S = 0.02
FRAME_S = 0.01
LATENCY_S = 0.04


def target_at(t: float) -> np.ndarray:
    """North 1.5 m; east sweeps out of the 70 deg view (half-width ~1.05 m at 1.5 m range) and back."""
    east = 2.2 * math.sin(2 * math.pi * t / 9.0) if 2.0 < t < 11.0 else 0.0
    return np.array([1.5, east, -1.5 - 0.2 * math.sin(t)])


def pursuer_at(t: float) -> PursuerState:
    return PursuerState(
        t,
        np.array([0.5 + 0.02 * math.sin(t), 0.1 * math.sin(0.5 * t), -1.5]),
        np.array([0.02 * math.cos(t), 0.05 * math.cos(0.5 * t), 0.0]),
        0.01 * math.sin(3 * t),
        0.02,
        0.0,
    )


@dataclass(frozen=True)
class Script:
    frames: list[FrameInput]
    ticks: list[float]


def make_script(duration_s: float = 14.0) -> Script:
    cam_cfg = load_config(ROOT / "examples" / "sim.toml", check_files_exist=False)
    from companion.service import camera_model

    camera = camera_model(cam_cfg)
    geo = GeometricCamera(camera, cam_cfg.marker, CameraSimParams(), np.random.default_rng(3))
    rng = np.random.default_rng(4)
    frames = []
    for k in range(int(duration_s / FRAME_S)):
        t_c = k * FRAME_S
        st = pursuer_at(t_c)
        pose = Pose.from_euler(st.p_ned_m, st.roll_rad, st.pitch_rad, st.yaw_rad)
        if rng.random() < 0.03:
            frames.append(FrameInput(t_c, None, None))  # no pose in the buffer for this capture time
            continue
        det = geo.measure(pose, target_at(t_c))
        if det is not None and rng.random() < 0.1:
            det = None  # a missed detection (blur)
        frames.append(FrameInput(t_c, pose, det))
    return Script(frames, [k * TICK_S for k in range(int(duration_s / TICK_S))])


# --- the service with fake adapters (fake_adapters.py) ---------------------------------------------------------------
def fly_service(cfg: CompanionConfig, script: Script) -> tuple[list[np.ndarray], list[TickRecord], list[Event]]:
    svc, link, bridge, flog = tracking_service(cfg, pursuer_at(0.0))
    pending = list(script.frames)

    async def run() -> None:
        for t in script.ticks:
            while pending and pending[0].t_capture_s + LATENCY_S <= t + 1e-9:
                svc.perception.results.append(FrameResult(pending.pop(0), t))
            link.pose = pursuer_at(t)
            await svc._tick(t)

    asyncio.run(run())
    return link.sent, flog.rows, [e for e in bridge.events if e.kind is EventKind.MODE_SWITCH]


def fly_lockstep(cfg: CompanionConfig, script: Script) -> tuple[list[np.ndarray], list[TickRecord], list[Event]]:
    from companion.service import camera_model

    stepper = LockstepStepper(Pipeline(pipeline_params(cfg), camera_model(cfg)), cfg.target_model.t_recovery_s)
    pending = list(script.frames)
    setpoints, events = [], []
    for t in script.ticks:
        while pending and pending[0].t_capture_s + LATENCY_S <= t + 1e-9:
            stepper.frame(pending.pop(0))
        out = stepper.tick(t, pursuer_at(t), None)
        setpoints.append(out.setpoint_ned_m_s)
        events.extend(e for e in out.events if e.kind is EventKind.MODE_SWITCH)
    return setpoints, stepper.ticks, events


@pytest.mark.parametrize("kind", ["svt", "baseline"])
def test_service_and_lockstep_step_the_same_pipeline(kind: str, tmp_path: Path) -> None:
    """GIVEN one scripted input sequence with a loss and a reacquisition
    WHEN it is fed through the service's control tick and through the lockstep simulator's stepping
    THEN setpoints, modes, switch reasons, mode-switch events and flight-log rows agree tick by tick."""
    cfg = load_config(
        ROOT / "examples" / "sim.toml", [f'tracker.kind="{kind}"', f"log.dir={tmp_path}"], check_files_exist=False
    )
    script = make_script()
    sp_s, rows_s, ev_s = fly_service(cfg, script)
    sp_l, rows_l, ev_l = fly_lockstep(cfg, script)

    assert len(sp_s) == len(sp_l) == len(rows_s) == len(rows_l) == len(script.ticks)
    for k, (a, b) in enumerate(zip(sp_s, sp_l, strict=True)):
        np.testing.assert_array_equal(a, b, err_msg=f"setpoint at tick {k}")
    assert [r.mode for r in rows_s] == [r.mode for r in rows_l]
    assert [r.switch_reason for r in rows_s] == [r.switch_reason for r in rows_l]
    assert [(e.message, e.data) for e in ev_s] == [(e.message, e.data) for e in ev_l]
    write_flight_log(tmp_path / "service.csv", rows_s)
    write_flight_log(tmp_path / "lockstep.csv", rows_l)
    assert (tmp_path / "service.csv").read_text() == (tmp_path / "lockstep.csv").read_text()

    # The sequence did what it is meant to: tracked, lost the target, got it back; every switch has a reason.
    modes = [r.mode for r in rows_s]
    reasons = {r.switch_reason for r in rows_s} - {None}
    assert Mode.VISUAL in modes and (Mode.RECOVERY in modes or Mode.HOLD in modes)
    assert SwitchReason.REACQUIRED in reasons and SwitchReason.FIRST_DETECTION in reasons
    for prev, r in itertools.pairwise(rows_s):
        if r.mode is not prev.mode:
            assert r.switch_reason is not None, r
    if kind == "svt":
        rec = [r for r in rows_s if r.mode is Mode.RECOVERY]
        assert rec and all(r.recovery_pose_ned_m is not None for r in rec)
        back = read_flight_log(tmp_path / "service.csv").ticks
        assert any(r.recovery_pose_ned_m is not None for r in back)
