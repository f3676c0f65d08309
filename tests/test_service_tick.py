"""The service acts on what its control tick finds: the pursuer outside the geofence and a tripped setpoint watchdog
each end tracking and put the vehicle in Hold; a camera that delivers nothing keeps it from arming (fake adapters;
the rules themselves are the supervisor's)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest
from fake_adapters import service_on_fakes, tracking_service

from companion.adapters.mavsdk_link import LinkEvent, LinkEventKind, Overruled
from companion.config import load_config
from companion.core.events import EventKind
from companion.core.pipeline import FrameInput
from companion.core.types import PursuerState
from companion.service import FrameResult
from companion.supervisor import Action, State, Trigger

ROOT = Path(__file__).resolve().parents[1]


def at(t: float, p: tuple[float, float, float]) -> PursuerState:
    return PursuerState(t, np.array(p), np.zeros(3), 0.0, 0.0, 0.0)


def queued(svc: object) -> list[Action]:
    q = svc._actions  # type: ignore[attr-defined]
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


def test_a_pursuer_outside_the_geofence_ends_tracking_and_holds(tmp_path: Path) -> None:
    """GIVEN the service tracking inside the fence WHEN a tick finds the pursuer's reported position outside it
    THEN the supervisor leaves TRACKING for HOLDING, the Hold action is carried out, and no further setpoint goes
    out."""
    cfg = load_config(ROOT / "examples" / "sim.toml", [f"log.dir={tmp_path}"], check_files_exist=False)
    svc, link, bridge, _ = tracking_service(cfg, at(0.0, (0.0, 0.0, -1.5)))
    fence = cfg.safety.geofence

    async def fly() -> None:
        await svc._tick(0.02)
        assert svc.supervisor.state is State.TRACKING and len(link.sent) == 1
        link.pose = at(0.04, (fence.hi_ned_m[0] + 0.5, 0.0, -1.5))  # past the north wall
        await svc._tick(0.04)
        assert svc.supervisor.state is State.HOLDING
        actions = queued(svc)
        assert actions == [Action.HOLD]
        for a in actions:
            await svc._do(a)
        n = len(link.sent)
        await svc._tick(0.06)
        assert len(link.sent) == n  # not commanding any more: nothing sent

    asyncio.run(fly())
    assert link.holds == 1
    changes = [e for e in bridge.events if e.kind is EventKind.STATE_CHANGE]
    assert changes and dict(changes[-1].data)["trigger"] == "geofence"


def test_a_tripped_setpoint_watchdog_ends_tracking_and_holds(tmp_path: Path) -> None:
    """GIVEN the service tracking WHEN the link reports that its setpoint watchdog tripped THEN the supervisor goes
    to FAILSAFE and puts the vehicle in Hold."""
    cfg = load_config(ROOT / "examples" / "sim.toml", [f"log.dir={tmp_path}"], check_files_exist=False)
    svc, link, _, _ = tracking_service(cfg, at(0.0, (0.0, 0.0, -1.5)))

    async def fly() -> None:
        await svc._tick(0.02)
        link.events.append(LinkEvent(0.03, LinkEventKind.WATCHDOG_TRIPPED, "no setpoint for 0.30 s"))
        await svc._tick(0.04)
        assert svc.supervisor.state is State.FAILSAFE
        assert queued(svc) == [Action.HOLD]

    asyncio.run(fly())


@pytest.mark.parametrize("frames", [False, True])
def test_a_camera_that_delivers_nothing_keeps_the_vehicle_on_the_ground(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, frames: bool
) -> None:
    """GIVEN the service ready on the ground and asked to start WHEN the camera has delivered no frame by the time
    it would arm (a camera that never opened) THEN it does not arm, goes back to READY and says why; with frames
    arriving it arms."""
    monkeypatch.setattr("companion.service.CAMERA_WAIT_S", 0.3)
    cfg = load_config(ROOT / "examples" / "sim.toml", [f"log.dir={tmp_path}"], check_files_exist=False)
    svc, link, bridge, _ = service_on_fakes(cfg, at(0.0, (0.0, 0.0, 0.0)))
    # sim.toml takes off by itself once the autopilot is ready
    assert svc.supervisor.handle(0.0, Trigger.AUTOPILOT_CONNECTED) == [Action.ARM]

    async def fly() -> None:
        if frames:  # a frame just captured, fused by a tick
            svc.perception.results.append(FrameResult(FrameInput(time.monotonic(), None, None), time.monotonic()))
            await svc._tick(time.monotonic())
        await svc._do(Action.ARM)

    asyncio.run(fly())
    if frames:
        assert link.arms == 1 and svc.supervisor.state is State.TAKING_OFF
    else:
        assert link.arms == 0 and svc.supervisor.state is State.READY
        (ev,) = [e for e in bridge.events if e.kind is EventKind.ERROR]
        assert "camera delivered no frame within 0 s: not arming" in ev.message


@pytest.mark.parametrize("how", ["takeoff raises", "event first"])
def test_a_pilot_who_takes_the_vehicle_during_the_takeoff_keeps_it(tmp_path: Path, how: str) -> None:
    """GIVEN the service taking off by itself WHEN the pilot switches to Position mode before the takeoff ends
    THEN the service stops commanding and never puts the vehicle in Hold or OFFBOARD: not when the takeoff fails
    (that was an ERROR, and the failsafe's Hold took the vehicle from the pilot 30 s into their flight), and not
    when the service is stopped afterwards (on_stop's Hold or Land is for a vehicle the service flies)."""
    cfg = load_config(ROOT / "examples" / "sim.toml", [f"log.dir={tmp_path}"], check_files_exist=False)
    svc, link, bridge, _ = service_on_fakes(cfg, at(0.0, (0.0, 0.0, -0.5)))
    assert svc.supervisor.handle(0.0, Trigger.AUTOPILOT_CONNECTED) == [Action.ARM]
    svc.supervisor.handle(0.1, Trigger.ARMED)
    assert svc.supervisor.state is State.TAKING_OFF
    link.takeoff_error = Overruled("takeoff: the vehicle was switched to posctl during it (the pilot or a failsafe)")

    async def fly() -> None:
        if how == "event first":  # the mode callback's event drained by a tick before the takeoff returns
            link.events.append(
                LinkEvent(0.2, LinkEventKind.TAKEOFF_ENDED, "vehicle switched to posctl during the takeoff")
            )
            await svc._tick(0.2)
            assert svc.supervisor.state is State.FAILSAFE
        await svc._do(Action.TAKEOFF)
        assert svc.supervisor.state is State.FAILSAFE
        for a in queued(svc):
            await svc._do(a)
        svc._trigger(Trigger.SHUTDOWN, "SIGTERM")
        assert queued(svc) == [Action.STOP_COMMANDING, Action.EXIT]

    asyncio.run(fly())
    assert link.holds == 0 and link.stops >= 1
    assert svc.supervisor.hands_off
    if how == "event first":
        (ev,) = [e for e in bridge.events if e.kind is EventKind.FAILSAFE]
        assert ev.message == "takeoff ended (vehicle switched to posctl during the takeoff): stopped commanding"
