"""The service and the vehicle's envelope once connected (companion/service.py `_become_ready`), with a scripted link:
a read that fails, times out or leaves a parameter out keeps the service from flying guessed limits; a good read sets
the limits the pipeline flies, on the ground and after a restart in the air. Against the mock with the real MAVSDK
client: tests/test_vehicle_checks.py."""

from __future__ import annotations

import asyncio
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from companion.adapters.mavsdk_link import LandedState, LinkError, LinkStatus, OffboardState, VehicleMode
from companion.config import load_config
from companion.core.envelope import PX4_DEFAULTS
from companion.core.events import Event, EventKind
from companion.preflight import PREFLIGHT_PARAMS
from companion.service import Service
from companion.supervisor import State

ROOT = Path(__file__).resolve().parents[1]
# every parameter the service reads, good for the pre-flight check (the install guide's COM_OBL_RC_ACT)
GOOD = (
    {n: 0.0 for n in PREFLIGHT_PARAMS}
    | dict(PX4_DEFAULTS)
    | {
        "COM_OF_LOSS_T": 1.0,
        "COM_OBL_RC_ACT": 5.0,
        "NAV_RCL_ACT": 2.0,
        "GF_ACTION": 2.0,
        "BAT_CRIT_THR": 0.07,
    }
)


@dataclass
class ScriptedLink:
    """What `_become_ready` uses of MavsdkLink: the status, waiting for it, and the parameter read."""

    params: dict[str, float] | None  # None: the read fails (LinkError, as on a timeout)
    in_air: bool = False
    reads: list[tuple[str, ...]] = field(default_factory=list)

    def status(self) -> LinkStatus:
        landed = LandedState.IN_AIR if self.in_air else LandedState.ON_GROUND
        mode = VehicleMode.HOLD
        return LinkStatus(0.0, True, self.in_air, mode, landed, self.in_air, True, OffboardState.IDLE, 0.0, 0.9)

    async def wait_until(self, pred: Any, timeout_s: float, what: str) -> LinkStatus:
        st = self.status()
        assert pred(st), what
        return st

    async def get_params(self, names: tuple[str, ...], timeout_s: float | None = None) -> dict[str, float]:
        self.reads.append(tuple(names))
        if self.params is None:
            raise LinkError("get parameters: no complete answer within 5.0 s")
        return {k: v for k, v in self.params.items() if k in names}


def become_ready(link: ScriptedLink, *sets: str) -> tuple[Service, list[Event]]:
    cfg = load_config(ROOT / "examples" / "sim.toml", ['mqtt.host=""', *sets], check_files_exist=False)
    svc = Service(cfg, environ={})
    svc.link = link  # type: ignore[assignment]
    events: list[Event] = []
    svc._publish = events.append  # type: ignore[method-assign]
    asyncio.run(svc._become_ready())
    return svc, events


def envelope_events(events: list[Event]) -> list[Event]:
    return [e for e in events if dict(e.data).get("cause") == "envelope"]


@pytest.mark.parametrize(
    ("params", "why"),
    [
        (None, "no complete answer within"),  # the read failed or timed out
        ({k: v for k, v in GOOD.items() if k != "MPC_TILTMAX_AIR"}, "did not answer MPC_TILTMAX_AIR"),
        (GOOD | {"MPC_TILTMAX_AIR": 95.0}, "MPC_TILTMAX_AIR must be within (0, 90) deg"),
    ],
)
@pytest.mark.parametrize("preflight", [True, False])
def test_an_unknown_envelope_keeps_it_out_of_ready_and_says_why(
    params: dict[str, float] | None, why: str, preflight: bool
) -> None:
    # GIVEN an autopilot whose envelope cannot be read, WHEN the service gets ready (pre-flight check on or off)
    svc, events = become_ready(ScriptedLink(params), f"supervisor.preflight={str(preflight).lower()}")
    # THEN nothing arms (auto_takeoff is on in sim.toml) and a failsafe event names the reason
    assert svc.supervisor.state is State.PREFLIGHT_FAILED
    assert svc._actions.empty()
    (ev,) = envelope_events(events)
    assert ev.kind is EventKind.FAILSAFE and why in ev.message and "not flying on guessed limits" in ev.message
    assert svc.pipeline.params.shaper.a_max_m_s2 == svc.cfg.shaper.a_max_m_s2  # untouched, and never flown


def test_an_unknown_envelope_after_a_restart_in_the_air_keeps_it_hands_off() -> None:
    svc, events = become_ready(ScriptedLink(None, in_air=True))
    assert svc.supervisor.state is State.PREFLIGHT_FAILED and svc._actions.empty()
    assert [e.kind for e in envelope_events(events)] == [EventKind.FAILSAFE]


@pytest.mark.parametrize("in_air", [False, True])
def test_a_lowered_envelope_is_flown_on_the_ground_and_after_a_restart_in_the_air(in_air: bool) -> None:
    # GIVEN a vehicle with a 10 deg tilt limit and 1 m/s down, WHEN the service gets ready
    link = ScriptedLink(GOOD | {"MPC_TILTMAX_AIR": 10.0, "MPC_Z_VEL_MAX_DN": 0.8}, in_air=in_air)
    svc, events = become_ready(link)
    # THEN the parameters were read once, and the pipeline flies the vehicle's limits where they are lower
    assert link.reads == [PREFLIGHT_PARAMS]
    a_axis = 9.80665 * math.tan(math.radians(10.0)) / math.sqrt(2.0)
    p = svc.pipeline.params
    assert p.shaper.a_max_m_s2[:2] == pytest.approx((a_axis, a_axis))
    assert p.shaper.a_max_m_s2[2] == svc.cfg.shaper.a_max_m_s2[2]
    assert p.safety.v_max_down_m_s == 0.8 and p.safety.v_max_h_m_s == svc.cfg.safety.v_max_h_m_s
    assert svc.pipeline.tracker.p.pursuer_a_max_m_s2 == pytest.approx(a_axis)
    (ev,) = envelope_events(events)
    assert ev.kind is EventKind.INFO and "MPC_TILTMAX_AIR" in ev.message and "MPC_Z_VEL_MAX_DN" in ev.message
    assert set(str(dict(ev.data)["from_vehicle"]).split(",")) == {
        "shaper.a_max_m_s2[0]",
        "shaper.a_max_m_s2[1]",
        "safety.v_max_down_m_s",
        "safety.brake_accel_m_s2",
    }
    # and it goes on as before: on the ground ready and (auto_takeoff) arming; in the air, hands off
    assert svc.supervisor.state is (State.HOLDING if in_air else State.ARMING)


@dataclass
class NoBatteryLink(ScriptedLink):
    """An autopilot on the ground that never reports its charge."""

    def status(self) -> LinkStatus:
        return dataclasses.replace(super().status(), battery_fraction=None)

    async def wait_until(self, pred: Any, timeout_s: float, what: str) -> LinkStatus:
        st = self.status()
        if not pred(st):
            raise LinkError(f"{what}: not reached within {timeout_s:.1f} s")
        return st


def test_a_charge_never_reported_on_the_ground_is_said_not_passed_over_in_silence() -> None:
    # GIVEN a vehicle on the ground whose battery never reports, WHEN the service gets ready
    svc, events = become_ready(NoBatteryLink(GOOD), "supervisor.low_battery_fraction=0.3")
    # THEN a warning says the low-battery check cannot gate the takeoff, and the rest goes on as usual
    (ev,) = [e for e in events if "battery charge not reported" in e.message]
    assert ev.kind is EventKind.WARNING and "cannot stop a takeoff" in ev.message
    assert svc.supervisor.state is not State.PREFLIGHT_FAILED
