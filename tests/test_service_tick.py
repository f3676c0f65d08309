"""The service acts on what its control tick finds: the pursuer outside the geofence and a tripped setpoint watchdog
each end tracking and put the vehicle in Hold (fake adapters; the rules themselves are the supervisor's)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
from fake_adapters import tracking_service

from companion.adapters.mavsdk_link import LinkEvent, LinkEventKind
from companion.config import load_config
from companion.core.events import EventKind
from companion.core.types import PursuerState
from companion.supervisor import Action, State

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
