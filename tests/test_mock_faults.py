"""Fault injection on the mock: withheld ACKs, a frozen vehicle, loss with latency, seen through the real link."""

from __future__ import annotations

import asyncio

import pytest
from mock_process import start_mock

from companion.adapters.mavsdk_link import LinkParams, MavsdkLink

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(90)]


def test_withheld_acks_are_confirmed_by_the_vehicles_state() -> None:
    """An unanswered command that ran (only its ACK was lost) counts once telemetry shows its effect."""

    async def body() -> None:
        with start_mock("--no-camera", "--withhold-acks") as mock:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url, command_timeout_s=3.0))
            try:
                await link.connect()
                await link.arm()  # no ACK, but the vehicle shows armed
                assert mock.state()["armed"]  # executed, only the answer was lost
                mock.control("acks send")
                await link.takeoff()
                assert mock.state()["landed"] == "IN_AIR"
            finally:
                await link.close()

    asyncio.run(asyncio.wait_for(body(), 60.0))


def test_frozen_vehicle_keeps_reporting_the_same_state_then_moves_again() -> None:
    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url))
            try:
                await link.connect()
                await link.arm()
                await link.takeoff(wait=False)
                await asyncio.sleep(0.6)  # climbing
                mock.control("freeze on")
                z0 = mock.state()["p_ned_m"][2]
                t0 = link.status().t_last_telemetry_s
                await asyncio.sleep(1.0)
                st = mock.state()
                assert st["frozen"] and st["p_ned_m"][2] == z0 and z0 < -0.05
                assert link.status().t_last_telemetry_s > t0 + 0.5  # telemetry still flows
                pose = link.latest_pose()
                assert pose is not None and abs(pose.p_ned_m[2] - z0) < 1e-3
                mock.control("freeze off")
                await link.wait_until(lambda s: s.in_air and s.mode.value == "hold", 20.0, "takeoff after freeze")
                assert mock.state()["p_ned_m"][2] < z0 - 0.3
            finally:
                await link.close()

    asyncio.run(asyncio.wait_for(body(), 60.0))


def test_lossy_slow_link_still_arms_and_takes_off() -> None:
    async def body() -> None:
        faults = ("--packet-loss", "0.2", "--link-latency-s", "0.1", "--link-jitter-s", "0.05")
        with start_mock("--no-camera", *faults) as mock:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url))
            try:
                await link.connect()
                await link.arm()
                await link.takeoff()
                st = mock.state()
                assert st["landed"] == "IN_AIR" and st["faults"] == {
                    "loss": 0.2,
                    "latency_s": 0.1,
                    "withhold_acks": False,
                    "jitter_s": 0.05,
                }
                assert st["counters"]["received"] > 0
            finally:
                await link.close()

    asyncio.run(asyncio.wait_for(body(), 60.0))


def test_control_port_rejects_bad_commands() -> None:
    with start_mock("--no-camera") as mock:
        for bad in ("loss 7", "latency x", "jitter 2", "fly away", "camera maybe"):
            with pytest.raises(RuntimeError, match="refused"):
                mock.control(bad)
        assert mock.state()["faults"]["loss"] == 0.0
