"""Fake adapters for driving the service's control tick without MAVSDK, a broker or a disk: the link records the
setpoints and hands out queued link events, the bridge and the flight log keep what they are given."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.adapters.mavsdk_link import LandedState, LinkEvent, LinkStatus, OffboardState, VehicleMode
from companion.config import CompanionConfig
from companion.core.events import Event
from companion.core.types import PursuerState, TickRecord
from companion.service import Service
from companion.supervisor import Action, State, Trigger


@dataclass
class FakeLink:
    pose: PursuerState | None = None
    sent: list[np.ndarray] = field(default_factory=list)
    commanding: bool = True
    events: list[LinkEvent] = field(default_factory=list)  # what the next drain_events hands out
    holds: int = 0
    arms: int = 0
    stops: int = 0
    takeoff_error: Exception | None = None  # what takeoff() raises (None: it reaches Hold)

    def latest_pose(self) -> PursuerState | None:
        return self.pose

    async def set_velocity_ned(self, v: np.ndarray, yaw_rad: float | None = None) -> bool:
        self.sent.append(np.array(v, dtype=float))
        return True

    async def start_offboard(self, v0: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        return None

    async def arm(self) -> None:
        self.arms += 1

    async def hold(self) -> None:
        self.holds += 1
        self.commanding = False

    def stop_commanding(self) -> None:
        self.stops += 1
        self.commanding = False

    async def set_takeoff_altitude(self, alt_m: float) -> None:
        return None

    async def takeoff(self, wait: bool = True) -> None:
        if self.takeoff_error is not None:
            raise self.takeoff_error

    def drain_events(self) -> list[Any]:
        out, self.events = self.events, []
        return out

    def status(self) -> LinkStatus:
        return LinkStatus(
            0.0, True, True, VehicleMode.OFFBOARD, LandedState.IN_AIR, True, True, OffboardState.COMMANDING, 0.0
        )


@dataclass
class FakeBridge:
    events: list[Event] = field(default_factory=list)

    def post_event(self, ev: Event) -> bool:
        self.events.append(ev)
        return True


@dataclass
class FakeLog:
    rows: list[TickRecord] = field(default_factory=list)

    def put(self, rec: TickRecord) -> None:
        self.rows.append(rec)


def service_on_fakes(cfg: CompanionConfig, pose: PursuerState) -> tuple[Service, FakeLink, FakeBridge, FakeLog]:
    """The service on fake adapters, the link reporting `pose`; nothing connected yet."""
    svc = Service(cfg, environ={})
    link, bridge, flog = FakeLink(pose=pose), FakeBridge(), FakeLog()
    svc.link = link  # type: ignore[assignment]
    svc.bridge = bridge  # type: ignore[assignment]
    svc.flight_log = flog  # type: ignore[assignment]
    return svc, link, bridge, flog


def tracking_service(cfg: CompanionConfig, pose: PursuerState) -> tuple[Service, FakeLink, FakeBridge, FakeLog]:
    """The service on fake adapters, airborne and tracking (OFFBOARD started from `pose`)."""
    svc, link, bridge, flog = service_on_fakes(cfg, pose)
    svc.supervisor.handle(0.0, Trigger.AUTOPILOT_CONNECTED_IN_AIR)
    assert svc.supervisor.state is State.HOLDING
    asyncio.run(svc._do(Action.START_OFFBOARD))
    assert svc.supervisor.state is State.TRACKING
    return svc, link, bridge, flog
