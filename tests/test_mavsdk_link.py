"""The companion's MAVSDK link flying the mock autopilot with the real MAVSDK 4.x client.

Each test starts its own mock on free ports (parallel-safe). Ground truth comes from the mock's control port.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import math
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import numpy as np
import pytest
from mock_process import MockProcess, free_udp_port, start_mock
from pymavlink.dialects.v20 import common as mav

from companion.adapters.mavsdk_link import (
    LinkError,
    LinkEvent,
    LinkEventKind,
    LinkParams,
    MavsdkLink,
    OffboardState,
    Overruled,
    VehicleMode,
)
from svt_world.dynamics import PursuerParams, PursuerSim

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(90)]

RATE_HZ = 50.0


def run(coro_fn: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(coro_fn(), 80.0))


async def flying_link(mock: MockProcess, **params: Any) -> MavsdkLink:
    link = MavsdkLink(LinkParams(url=mock.mavsdk_url, **params))
    await link.connect()
    await link.arm()
    await link.takeoff()
    return link


@contextlib.asynccontextmanager
async def commanding_north() -> AsyncIterator[tuple[MockProcess, MavsdkLink]]:
    """A mock without a fence and a link (watchdog at 0.3 s) that has flown 1 m/s north in OFFBOARD for 1.5 s."""
    with start_mock("--no-camera", "--geofence", "none") as mock:
        link = await flying_link(mock, setpoint_stale_s=0.3)
        try:
            await link.start_offboard()
            await stream_velocity(link, (1.0, 0.0, 0.0), 1.5)
            yield mock, link
        finally:
            await link.close()


def p_of(state: dict[str, Any]) -> np.ndarray:
    return np.array(state["p_ned_m"], dtype=float)


async def stream_velocity(
    link: MavsdkLink, v: tuple[float, float, float], dur_s: float, body: bool = False
) -> list[float]:
    """Send v at the control rate for dur_s; returns the send times."""
    sent = []
    t_next = time.monotonic()
    t_end = t_next + dur_s
    while time.monotonic() < t_end:
        ok = await (link.set_velocity_body(v) if body else link.set_velocity_ned(v, 0.0))
        assert ok
        sent.append(time.monotonic())
        t_next += 1.0 / RATE_HZ
        await asyncio.sleep(max(0.0, t_next - time.monotonic()))
    return sent


def replay(p0: np.ndarray, segments: list[tuple[list[float], tuple[float, float, float]]], t_end: float) -> np.ndarray:
    """PursuerSim (the mock's dynamics) driven with the same setpoints at the same times."""
    t0 = segments[0][0][0]
    sim = PursuerSim(PursuerParams(), p0, 0.0, t0)
    events = sorted((t, v) for times, v in segments for t in times)
    for t, v in events:
        sim.advance(t)
        sim.command_velocity(t, np.array(v), 0.0)
    sim.advance(t_end)
    return sim.p.copy()


class _SecondClient:
    """A ground station / the pilot's switch, over plain pymavlink: sends, and reads what the mock sends it."""

    def __init__(self, port: int) -> None:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", port)
        self.mav = mav.MAVLink(self, srcSystem=250, srcComponent=190)
        self._dec = mav.MAVLink(None)
        self._dec.robust_parsing = True

    def write(self, data: bytes) -> None:
        self.sock.sendto(bytes(data), self.addr)

    def recv(self, timeout_s: float) -> list[Any]:
        """Messages received within timeout_s (at least one datagram's worth, if any arrives)."""
        import select

        out: list[Any] = []
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        while ready:
            data = self.sock.recv(65535)
            out += [m for m in (self._dec.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
            ready, _, _ = select.select([self.sock], [], [], 0)
        return out

    def recv_for(self, duration_s: float) -> list[Any]:
        """Everything received within duration_s (PX4's heartbeat comes once a second)."""
        out: list[Any] = []
        t_end = time.monotonic() + duration_s
        while (left := t_end - time.monotonic()) > 0:
            out += self.recv(left)
        return out

    def close(self) -> None:
        self.sock.close()


def test_connect_arm_takeoff_offboard_ned_and_body_land_disarm() -> None:
    """Tolerances: the mock's position after each move is within 0.05 m of PursuerSim replayed with the same
    setpoint times, and within 0.10 m of the closed-form double integrator's v*T (the velocity loop's lag shifts the
    motion in time but, once settled, not its length)."""

    async def body() -> None:
        with start_mock("--no-camera", "--takeoff-alt", "1.5") as mock:
            link = await flying_link(mock)
            try:
                st = mock.state()
                assert st["mode"] == "HOLD" and st["landed"] == "IN_AIR" and st["armed"]
                # takeoff is declared done near the altitude; Hold then settles on it
                st = mock.wait_for(lambda s: abs(s["p_ned_m"][2] + 1.5) < 0.03, 5.0)
                assert st["mode"] == "HOLD"
                status = link.status()
                assert status.in_air and status.health_ok and status.mode is VehicleMode.HOLD

                await link.start_offboard()
                await stream_velocity(link, (0.0, 0.0, 0.0), 0.6)
                p0 = p_of(mock.state())

                v = (0.6, 0.3, -0.2)
                t_move = await stream_velocity(link, v, 2.0)
                t_stop = await stream_velocity(link, (0.0, 0.0, 0.0), 1.5)
                st = mock.state()
                p1 = p_of(st)
                expected_cf = p0 + np.array(v) * (t_stop[0] - t_move[0])
                expected_sim = replay(p0, [(t_move, v), (t_stop, (0.0, 0.0, 0.0))], st["t_mono_s"])
                assert np.linalg.norm(p1 - expected_sim) < 0.05, (p1, expected_sim)
                assert np.linalg.norm(p1 - expected_cf) < 0.10, (p1, expected_cf)
                assert st["mode"] == "OFFBOARD"
                # the link's telemetry agrees with the truth
                pose = link.latest_pose()
                assert pose is not None and np.linalg.norm(pose.p_ned_m - p1) < 0.05

                # body frame: turn to face east, then "forward" must move east
                await link.set_velocity_ned((0.0, 0.0, 0.0), math.pi / 2)
                t_turn = time.monotonic() + 2.5
                while time.monotonic() < t_turn:
                    await link.set_velocity_ned((0.0, 0.0, 0.0), math.pi / 2)
                    await asyncio.sleep(1.0 / RATE_HZ)
                st = mock.state()
                assert abs(st["yaw_deg"] - 90.0) < 2.0
                p0 = p_of(st)
                t_move = await stream_velocity(link, (0.5, 0.0, 0.0), 2.0, body=True)
                t_stop = await stream_velocity(link, (0.0, 0.0, 0.0), 1.5, body=True)
                p1 = p_of(mock.state())
                d = p1 - p0
                # the forward setpoint held from its first to the first zero one (a late tick lengthens it)
                assert abs(d[1] - 0.5 * (t_stop[0] - t_move[0])) < 0.10, (d, t_stop[0] - t_move[0])
                assert abs(d[0]) < 0.05 and abs(d[2]) < 0.05, d

                await link.land()
                st = mock.state()
                assert st["landed"] == "ON_GROUND" and not st["armed"] and abs(st["p_ned_m"][2]) < 0.01
                assert not link.status().armed
            finally:
                await link.close()

    run(body)


def _latest_by_type(msgs: list[Any]) -> dict[str, Any]:
    return {m.get_type(): m for m in msgs}


def _ack(gcs: _SecondClient, command: int, timeout_s: float = 2.0) -> int:
    """The COMMAND_ACK result for `command` that reaches the second client."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for msg in gcs.recv(0.1):
            if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                return int(msg.result)
    raise AssertionError(f"no COMMAND_ACK for {command}")


def test_offboard_needs_a_setpoint_younger_than_com_of_loss_t_and_nothing_more() -> None:
    """offboardCheck.cpp, over plain MAVLink: no setpoint -> TEMPORARILY_REJECTED; one setpoint, then the switch at
    once -> ACCEPTED; a setpoint older than COM_OF_LOSS_T -> rejected again."""

    def setpoint(gcs: _SecondClient) -> None:
        gcs.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b0000_1111_1100_0111, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )

    def offboard(gcs: _SecondClient) -> None:
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)

    def hold(gcs: _SecondClient) -> None:
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)

    with start_mock("--no-camera", "--offboard-loss-s", "0.5") as mock:
        gcs = _SecondClient(mock.mavlink_port)
        try:
            gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            offboard(gcs)
            assert _ack(gcs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_TEMPORARILY_REJECTED
            setpoint(gcs)
            offboard(gcs)
            assert _ack(gcs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
            assert mock.state()["mode"] == "OFFBOARD"
            hold(gcs)
            assert _ack(gcs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
            setpoint(gcs)
            time.sleep(0.7)  # older than COM_OF_LOSS_T = 0.5 s
            offboard(gcs)
            assert _ack(gcs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_TEMPORARILY_REJECTED
            assert mock.state()["mode"] == "HOLD"
        finally:
            gcs.close()


_CLIENT = textwrap.dedent(
    """
    import asyncio, sys
    from companion.adapters.mavsdk_link import LinkParams, MavsdkLink

    async def main():
        link = MavsdkLink(LinkParams(url=sys.argv[1]))
        await link.connect()
        await link.arm()
        await link.takeoff()
        await link.start_offboard()
        print("commanding", flush=True)
        while True:
            await link.set_velocity_ned((0.0, 0.0, 0.0))
            await asyncio.sleep(0.02)

    asyncio.run(main())
    """
)


def test_killed_client_makes_the_vehicle_hold_about_one_second_later() -> None:
    with start_mock("--no-camera") as mock:
        client = subprocess.Popen(
            [sys.executable, "-c", _CLIENT, mock.mavsdk_url], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
        )
        try:
            assert client.stdout is not None
            assert client.stdout.readline().strip() == b"commanding"
            time.sleep(0.5)
            assert mock.state()["mode"] == "OFFBOARD"
            client.kill()
            t_kill = time.monotonic()
            st = mock.wait_for(lambda s: s["mode"] != "OFFBOARD", 5.0, poll_s=0.02)
            dt = time.monotonic() - t_kill
            assert st["mode"] == "HOLD"
            assert 0.8 < dt < 1.6, dt  # COM_OF_LOSS_T = 1 s after the last setpoint
        finally:
            client.kill()
            client.wait(timeout=5)
            if client.stdout is not None:
                client.stdout.close()


@pytest.mark.parametrize("via", ["do_set_mode", "set_mode"])
def test_mode_change_from_a_second_client_ends_offboard_and_the_link_stops_commanding(via: str) -> None:
    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = await flying_link(mock)
            gcs = _SecondClient(mock.mavlink_port)
            try:
                gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                await link.start_offboard()
                await stream_velocity(link, (0.0, 0.0, 0.0), 0.5)
                link.drain_events()
                # the ground station sees what PX4 shows it over a heartbeat's second (the tick streaming on)
                msgs, _ = await asyncio.gather(
                    asyncio.to_thread(gcs.recv_for, 1.2), stream_velocity(link, (0.0, 0.0, 0.0), 1.2)
                )
                seen = _latest_by_type(msgs)
                hb = seen["HEARTBEAT"]
                assert hb.custom_mode == 6 << 16 and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
                # in percent; the 2 Hz message may be up to 0.5 s older than the state, and the battery drains
                pct_now = round(100 * mock.state()["battery"])
                assert pct_now <= seen["SYS_STATUS"].battery_remaining <= pct_now + 1
                assert 0 < seen["BATTERY_STATUS"].battery_remaining <= 100
                assert seen["LOCAL_POSITION_NED"].z == pytest.approx(mock.state()["p_ned_m"][2], abs=0.05)
                assert "GLOBAL_POSITION_INT" in seen
                # the pilot flips the switch to Position mode
                if via == "do_set_mode":
                    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
                else:  # the legacy message some RC bridges and ground stations still send
                    gcs.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16)
                t_switch = time.monotonic()
                ended = False
                while time.monotonic() - t_switch < 3.0 and not ended:
                    await link.set_velocity_ned((0.5, 0.0, 0.0))  # the tracker keeps ticking
                    ended = any(e.kind is LinkEventKind.OFFBOARD_ENDED for e in link.drain_events())
                    await asyncio.sleep(1.0 / RATE_HZ)
                assert ended
                assert link.status().offboard is OffboardState.ENDED and not link.commanding
                assert not await link.set_velocity_ned((0.5, 0.0, 0.0))
                n0 = mock.state()["counters"]["setpoints"]
                for _ in range(50):  # one more second of ticks: nothing reaches the vehicle
                    await link.set_velocity_ned((0.5, 0.0, 0.0))
                    await asyncio.sleep(1.0 / RATE_HZ)
                st = mock.state()
                assert st["counters"]["setpoints"] - n0 <= 2  # at most what was in flight
                assert st["mode"] == "POSCTL"  # and the link did not fight back into OFFBOARD
                hb = _latest_by_type(gcs.recv_for(1.2))["HEARTBEAT"]
                assert hb.custom_mode == 3 << 16  # and the ground station sees the mode it set
            finally:
                gcs.close()
                await link.close()

    run(body)


def test_geofence_breach_switches_to_hold() -> None:
    async def body() -> None:
        with start_mock("--no-camera", "--geofence=-2.8,1.2,-2.7,2.7,0,3") as mock:
            link = await flying_link(mock)
            try:
                await link.start_offboard()
                link.drain_events()
                t_end = time.monotonic() + 5.0
                while link.commanding and time.monotonic() < t_end:
                    await link.set_velocity_ned((0.8, 0.0, 0.0))
                    await asyncio.sleep(1.0 / RATE_HZ)
                st = mock.state()
                assert st["mode"] == "HOLD"
                assert 1.2 <= st["p_ned_m"][0] < 1.8  # crossed the fence, then braked
                ev = await link.next_event(1.0)
                assert ev is not None and ev.kind is LinkEventKind.OFFBOARD_ENDED and "hold" in ev.detail
                assert await link.next_event(0.1) is None
            finally:
                await link.close()

    run(body)


def test_nan_setpoints_are_ignored_by_the_vehicle_and_refused_by_the_link() -> None:
    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = await flying_link(mock)
            gcs = _SecondClient(mock.mavlink_port)
            try:
                await link.start_offboard()
                await stream_velocity(link, (0.0, 0.0, 0.0), 0.5)
                with pytest.raises(LinkError, match="NaN"):
                    await link.set_velocity_ned((math.nan, 0.0, 0.0))
                p0 = p_of(mock.state())
                rejected0 = mock.state()["counters"]["setpoints_rejected"]
                for k in range(50):
                    bad = (math.nan, math.inf, -math.inf)[k % 3]
                    gcs.mav.set_position_target_local_ned_send(
                        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0, bad, 2.0, bad, 0, 0, 0, 0.0, 0.0
                    )
                    await link.set_velocity_ned((0.0, 0.0, 0.0), 0.0)
                    await asyncio.sleep(1.0 / RATE_HZ)
                st = mock.state()
                assert st["mode"] == "OFFBOARD"
                assert np.linalg.norm(p_of(st) - p0) < 0.03
                assert st["counters"]["setpoints_rejected"] - rejected0 >= 45
            finally:
                gcs.close()
                await link.close()

    run(body)


def test_watchdog_stops_refreshing_when_the_event_loop_freezes_so_px4_holds() -> None:
    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = await flying_link(mock, setpoint_stale_s=0.3)
            try:
                await link.start_offboard()
                await stream_velocity(link, (0.0, 0.0, 0.0), 0.5)
                n0 = mock.state()["counters"]["setpoints"]
                t_last = time.monotonic()
                time.sleep(2.0)  # the whole application freezes: no tick, no event loop
                st = mock.state()
                assert st["mode"] == "HOLD"  # PX4's offboard-loss failsafe fired
                assert st["counters"]["setpoints"] - n0 < 0.5 * 20  # MAVSDK's 20 Hz re-sending stopped early
                events = link.drain_events()
                trip = [e for e in events if e.kind is LinkEventKind.WATCHDOG_TRIPPED]
                assert len(trip) == 1 and 0.25 < trip[0].t_s - t_last < 0.45
                assert link.status().offboard is OffboardState.WATCHDOG
                assert not await link.set_velocity_ned((0.0, 0.0, 0.0))  # no silent re-entry
                await asyncio.sleep(0.5)
                assert mock.state()["mode"] == "HOLD"
                # an explicit restart gives control back
                await link.start_offboard()
                assert mock.state()["mode"] == "OFFBOARD"
            finally:
                await link.close()

    run(body)


def test_default_networking_sends_to_the_target_like_px4_sitl() -> None:
    """Without --bind the mock sends to --target (PX4 SITL: 14540; here a free port) and MAVSDK listens there."""
    port = free_udp_port()

    async def body() -> None:
        with start_mock("--no-camera", "--target", f"127.0.0.1:{port}", bind=False) as mock:
            assert mock.endpoints["mavlink_target"] == f"udp://127.0.0.1:{port}"
            link = MavsdkLink(LinkParams(url=f"udpin://127.0.0.1:{port}"))
            try:
                await link.connect()
                await link.arm()
                assert mock.state()["armed"]
            finally:
                await link.close()

    run(body)


def test_no_autopilot_is_a_link_error_within_the_timeout() -> None:
    async def body() -> None:
        link = MavsdkLink(LinkParams(url=f"udpout://127.0.0.1:{free_udp_port()}", connect_timeout_s=1.0))
        t0 = time.monotonic()
        try:
            with pytest.raises(LinkError, match="no autopilot"):
                await link.connect()
            assert time.monotonic() - t0 < 3.0
        finally:
            await link.close()

    run(body)


def test_close_with_a_command_still_pending_does_not_hang() -> None:
    """destroy() while a call waits hangs MAVSDK for good; the link waits for the pending callback first."""

    async def body() -> None:
        with start_mock("--no-camera", "--withhold-acks") as mock:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url, command_timeout_s=0.3))
            await link.connect()
            with pytest.raises(LinkError, match="no answer"):
                await link.arm()  # our timeout, MAVSDK is still retrying
            t0 = time.monotonic()
            await link.close()
            assert time.monotonic() - t0 < link.params.close_timeout_s + 2.5

    run(body)


def test_stalled_tick_with_a_live_event_loop_trips_the_watchdog_and_reports_disconnect() -> None:
    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = await flying_link(mock)
            try:
                await link.start_offboard()
                await stream_velocity(link, (0.0, 0.0, 0.0), 0.3)
                link.drain_events()
                await asyncio.sleep(1.6)  # the tracker stops ticking; the loop (and telemetry) keep running
                kinds = [e.kind for e in link.drain_events()]
                assert LinkEventKind.WATCHDOG_TRIPPED in kinds
                assert mock.state()["mode"] == "HOLD"
                await link.wait_until(lambda s: s.mode is VehicleMode.HOLD, 1.0, "hold seen by the link")
                # the autopilot goes away: the link says so
                mock.stop()
                deadline = time.monotonic() + 5.0
                while time.monotonic() < deadline and link.status().connected:
                    await asyncio.sleep(0.1)
                assert not link.status().connected
                assert LinkEventKind.DISCONNECTED in [e.kind for e in link.drain_events()]
            finally:
                await link.close()

    run(body)


def test_mavsdk_logs_and_autopilot_statustexts_reach_python_logging() -> None:
    import logging

    from mavsdk import log_unsubscribe

    from companion.adapters.mavsdk_link import route_mavsdk_logs

    records: list[logging.LogRecord] = []

    class _Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    logger = logging.getLogger("test.mavsdk")
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    handler = _Keep()
    logger.addHandler(handler)

    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url))
            try:
                await link.connect()
                await link.arm()
                await asyncio.sleep(0.3)
            finally:
                await link.close()

    route_mavsdk_logs(logger)
    try:
        run(body)
    finally:
        log_unsubscribe()
        logger.removeHandler(handler)
    assert any("Armed by external command" in r.getMessage() for r in records)


def test_takeoff_altitude_is_read_and_set_through_px4_parameters() -> None:
    async def body() -> None:
        with start_mock("--no-camera", "--takeoff-alt", "1.5") as mock:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url))
            try:
                await link.connect()
                assert await link.takeoff_altitude() == pytest.approx(1.5)
                await link.set_takeoff_altitude(1.0)
                assert await link.takeoff_altitude() == pytest.approx(1.0)
                await link.arm()
                await link.takeoff()
                st = mock.wait_for(lambda s: abs(s["p_ned_m"][2] + 1.0) < 0.03, 5.0)
                assert st["mode"] == "HOLD"
                with pytest.raises(LinkError, match="> 0"):
                    await link.set_takeoff_altitude(math.nan)
            finally:
                await link.close()

    run(body)


def test_an_offboard_start_outlasts_px4s_one_hertz_heartbeat_without_tripping_the_watchdog() -> None:
    """PX4 shows OFFBOARD in its next 1 Hz heartbeat, up to a second after the ACK. The link used to wait for it
    sending nothing itself, so its 0.3 s watchdog tripped in the middle of the start, which still reported success:
    the vehicle then fell to PX4's offboard-loss failsafe while the service went on as if in control."""

    async def body() -> None:
        with start_mock("--no-camera", "--geofence", "none") as mock:  # the mock's default: PX4's 1 Hz heartbeat
            link = await flying_link(mock, setpoint_stale_s=0.3)
            try:
                for _ in range(3):
                    await link.start_offboard()
                    events = [e.kind for e in link.drain_events()]
                    assert LinkEventKind.WATCHDOG_TRIPPED not in events and events[-1] is LinkEventKind.OFFBOARD_STARTED
                    assert link.commanding and link.watchdog_trips == 0
                    await stream_velocity(link, (0.3, 0.0, 0.0), 1.5)  # past COM_OF_LOSS_T: still flying it
                    assert mock.state()["mode"] == "OFFBOARD" and link.commanding
                    await link.hold()
                    await link.wait_until(lambda s: s.mode is VehicleMode.HOLD, 3.0, "hold")
                    link.drain_events()
            finally:
                await link.close()

    run(body)


def test_a_start_the_vehicle_never_shows_ends_within_offboard_confirm_s() -> None:
    """GIVEN an autopilot that ACKs the switch but whose heartbeat stops (so OFFBOARD is never shown) WHEN the link
    starts offboard and the tick streams on THEN the start returns at the ACK, and offboard_confirm_s later the link
    stops commanding and reports why: it never flies on a mode it could not see."""

    async def body() -> None:
        with start_mock("--no-camera", "--geofence", "none") as mock:
            link = await flying_link(mock, offboard_confirm_s=1.0)
            gcs = _SecondClient(mock.mavlink_port)
            try:
                gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, -1, 0, 0, 0, 0, 0)  # no HB
                assert _ack(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL) == mav.MAV_RESULT_ACCEPTED
                link.drain_events()
                await link.start_offboard()
                t_start = time.monotonic()
                assert link.commanding and mock.state()["mode"] == "OFFBOARD"
                ended: list[Any] = []
                while time.monotonic() - t_start < 2.0 and not ended:
                    await link.set_velocity_ned((0.0, 0.0, 0.0))
                    ended = [e for e in link.drain_events() if e.kind is LinkEventKind.OFFBOARD_ENDED]
                    await asyncio.sleep(1.0 / RATE_HZ)
                assert ended and "did not show OFFBOARD within 1.0 s" in ended[0].detail
                assert 0.9 <= time.monotonic() - t_start <= 1.5
                assert not link.commanding and not await link.set_velocity_ned((0.0, 0.0, 0.0))
            finally:
                gcs.close()
                await link.close()

    run(body)


def test_a_tripped_watchdog_brakes_instead_of_leaving_the_last_velocity_to_be_flown_on() -> None:
    """Found by the soak: a caller stalled (machine load) while commanding 1 m/s towards a wall; PX4 flies the last
    setpoint until COM_OF_LOSS_T runs out, so the vehicle flew on for the watchdog's 0.3 s plus that second and left
    the geofence. The watchdog's last setpoint is zero velocity: the vehicle brakes as soon as it trips."""

    async def body() -> None:
        async with commanding_north() as (mock, link):
            assert mock.state()["v_ned_m_s"][0] > 0.8
            t_last = time.monotonic()
            time.sleep(1.1)  # the caller freezes: the watchdog trips at 0.3 s, COM_OF_LOSS_T would end at 1.3 s
            st = mock.state()
            assert st["mode"] == "OFFBOARD"  # PX4's failsafe has not fired yet ...
            assert abs(st["v_ned_m_s"][0]) < 0.15, st  # ... but the vehicle is no longer flying the old command
            trip = [e for e in link.drain_events() if e.kind is LinkEventKind.WATCHDOG_TRIPPED]
            assert len(trip) == 1 and trip[0].t_s - t_last < 0.45
            st = mock.wait_for(lambda s: s["mode"] == "HOLD", 2.0)  # and then PX4's failsafe, as before
            assert st["counters"]["setpoints"] > 0

    run(body)


def test_a_setpoint_call_stuck_in_mavsdk_does_not_silence_the_watchdog() -> None:
    """GIVEN the vehicle commanded at 1 m/s in OFFBOARD, WHEN a setpoint call hangs in MAVSDK (it holds the plugin
    lock and never returns) and the caller stops, THEN the watchdog still trips within its 0.3 s plus a call's
    timeout, says that its brake could not be sent, and PX4's offboard-loss failsafe holds the vehicle."""

    async def body() -> None:
        async with commanding_north() as (mock, link):
            t_last = time.monotonic()
            assert link._ob_lock.acquire(timeout=1.0)  # the hung call
            try:
                trip: list[Any] = []
                while not trip and time.monotonic() - t_last < 2.0:
                    await asyncio.sleep(0.02)
                    trip = [e for e in link.drain_events() if e.kind is LinkEventKind.WATCHDOG_TRIPPED]
                assert len(trip) == 1, "the watchdog waited on the hung call"
                t_trip = trip[0].t_s - t_last
                assert t_trip < 0.3 + link.params.setpoint_call_timeout_s + 0.3, t_trip
                assert "brake was not sent: a setpoint call into MAVSDK hangs" in trip[0].detail
                assert not link.commanding
                st = mock.wait_for(lambda s: s["mode"] == "HOLD", 2.5)  # COM_OF_LOSS_T after the last setpoint
                assert st["mode"] == "HOLD"
            finally:
                link._ob_lock.release()
            assert not await link.set_velocity_ned((1.0, 0.0, 0.0))  # no re-entry once it has tripped

    run(body)


def test_a_starved_companion_sends_nothing_so_px4_holds_after_com_of_loss_t() -> None:
    """Found by the soak: with the whole service starved of CPU for over a second, MAVSDK's Offboard plugin kept
    re-sending the last velocity from its C thread while every Python thread (the watchdog's too) waited, and the
    vehicle flew on past the geofence. GIVEN the vehicle commanded at 1 m/s in OFFBOARD, WHEN every Python thread of
    the companion stops (the GIL held in C, as a starved process) while MAVSDK's own threads run on, THEN no setpoint
    reaches the vehicle and PX4's offboard-loss failsafe holds it within COM_OF_LOSS_T + 0.5 s."""

    async def body() -> None:
        async with commanding_north() as (mock, link):
            st0 = mock.state()
            assert st0["mode"] == "OFFBOARD" and st0["v_ned_m_s"][0] > 0.8
            n0 = st0["counters"]["setpoints"]
            ctypes.PyDLL(None).usleep(1_500_000)  # COM_OF_LOSS_T (1 s) + 0.5 s with the GIL held
            st = mock.state()
            assert st["counters"]["setpoints"] - n0 <= 1, st["counters"]  # nobody re-sent the last command
            assert st["mode"] == "HOLD", st  # MAVSDK's re-sending kept it in OFFBOARD, flying on at 1 m/s
            assert st["p_ned_m"][0] - st0["p_ned_m"][0] < 1.4  # 1 s of the last setpoint, then braking
            await asyncio.sleep(0.3)
            assert not await link.set_velocity_ned((1.0, 0.0, 0.0))  # the link saw the failsafe: no re-entry

    run(body)


@pytest.mark.parametrize("when", ["climbing", "holding after it"])
def test_a_mode_change_during_our_takeoff_is_the_pilots(when: str) -> None:
    """GIVEN our takeoff WHEN the pilot switches to Position mode while the vehicle climbs (or once it holds at the
    takeoff altitude, before we start OFFBOARD) THEN the link reports TAKEOFF_ENDED, a takeoff still under way raises
    Overruled at once (it waited 30 s, and its LinkError put the vehicle in Hold, out of the pilot's hands), and the
    vehicle stays in the pilot's mode. A takeoff nobody interrupts reports nothing."""

    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url))
            gcs = _SecondClient(mock.mavlink_port)
            try:
                await link.connect()
                await link.arm()
                taking_off = asyncio.ensure_future(link.takeoff())
                if when == "climbing":
                    await link.wait_until(lambda s: s.mode is VehicleMode.TAKEOFF, 5.0, "takeoff mode")
                else:
                    await taking_off
                    assert all(e.kind is not LinkEventKind.TAKEOFF_ENDED for e in link.drain_events())
                t0 = time.monotonic()
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)  # Position mode
                if when == "climbing":
                    with pytest.raises(Overruled, match="switched to posctl during it"):
                        await asyncio.wait_for(taking_off, 5.0)
                    assert time.monotonic() - t0 < 2.5  # PX4's 1 Hz heartbeat shows the mode, not 30 s later
                ended: list[LinkEvent] = []
                while time.monotonic() - t0 < 3.0 and not ended:
                    ended = [e for e in link.drain_events() if e.kind is LinkEventKind.TAKEOFF_ENDED]
                    await asyncio.sleep(0.05)
                assert len(ended) == 1 and ended[0].detail == "vehicle switched to posctl during the takeoff"
                await asyncio.sleep(1.0)
                assert mock.state()["mode"] == "POSCTL"  # the pilot keeps it
                assert not link.commanding
            finally:
                gcs.close()
                await link.close()

    run(body)


def test_a_mode_change_during_the_offboard_start_abandons_it() -> None:
    """Found by the soak: a `start` sent just before the pilot took over (delayed by a broker restart) reached the
    service while the pilot flew; its offboard start then switched the vehicle back to OFFBOARD, out of the pilot's
    hands. A mode change during the pre-stream now abandons the start and is reported as the pilot's."""

    async def body() -> None:
        with start_mock("--no-camera") as mock:
            link = await flying_link(mock, prestream_s=1.5)
            gcs = _SecondClient(mock.mavlink_port)
            try:
                starting = asyncio.ensure_future(link.start_offboard())
                await asyncio.sleep(0.5)  # pre-streaming
                assert link.status().offboard is OffboardState.PRESTREAM
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)  # Position mode
                with pytest.raises(LinkError, match="switched to posctl meanwhile"):
                    await starting
                ended = [e for e in link.drain_events() if e.kind is LinkEventKind.OFFBOARD_ENDED]
                assert len(ended) == 1 and "posctl during the offboard start" in ended[0].detail
                await asyncio.sleep(1.0)
                assert mock.state()["mode"] == "POSCTL"  # the pilot keeps it
                assert link.status().offboard is OffboardState.IDLE
                assert not await link.set_velocity_ned((0.0, 0.0, 0.0))
            finally:
                gcs.close()
                await link.close()

    run(body)


def test_a_mode_change_that_crosses_our_offboard_command_is_given_back() -> None:
    """The pilot's mode change and our OFFBOARD command in flight at once (0.5 s each way on the link): theirs reaches
    the vehicle first, ours lands after it and takes the vehicle from them, and the link learns of their mode only
    while its start is waiting for the ACK. The start is abandoned and the vehicle put in Hold at once, not flown
    on in OFFBOARD. The pilot's mode lasts 0.2 s on the vehicle: at PX4's 1 Hz heartbeat it may never be shown to
    anyone (the link then cannot know, and the pilot sees OFFBOARD); the mock's heartbeat at 10 Hz shows it."""

    async def body() -> None:
        with start_mock("--no-camera", "--heartbeat-hz", "10") as mock:
            link = await flying_link(mock, prestream_s=1.0)
            gcs = _SecondClient(mock.mavlink_port)
            modes: list[str] = []
            watching = threading.Event()
            try:
                mock.control("latency 0.5")

                def watch() -> None:  # the vehicle's modes, as they change
                    while not watching.is_set():
                        try:
                            m = mock.state()["mode"]
                        except OSError:
                            return
                        if not modes or modes[-1] != m:
                            modes.append(m)
                        time.sleep(0.01)

                watcher = threading.Thread(target=watch, daemon=True)
                watcher.start()
                t0 = time.monotonic()
                starting = asyncio.ensure_future(link.start_offboard())
                # ours leaves at t0 + 1.0 (later on a loaded machine) and arrives 0.5 s after; theirs leaves at 0.8
                # and arrives at 1.3, and the link can see it at 1.8 at the earliest: after its last look before the
                # switch unless the pre-stream runs 0.8 s late
                await asyncio.sleep(max(0.0, t0 + 0.8 - time.monotonic()))
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)  # Position mode
                with pytest.raises(LinkError, match="switched to posctl meanwhile") as err:
                    await starting
                await asyncio.sleep(1.0)
                watching.set()
                assert modes == ["HOLD", "POSCTL", "OFFBOARD", "HOLD"], modes  # crossed as planned, then given back
                assert "it is in Hold now" in str(err.value)
                assert mock.state()["mode"] == "HOLD"
                assert link.status().offboard is OffboardState.IDLE
                assert not await link.set_velocity_ned((0.0, 0.0, 0.0))
            finally:
                watching.set()
                gcs.close()
                await link.close()

    run(body)


def test_the_pose_is_stamped_when_the_autopilot_sampled_it_not_when_it_arrived() -> None:
    """GIVEN telemetry delayed by a further 0-40 ms at random per datagram (the mock's jitter fault: a busy link or
    companion) WHEN the vehicle turns at a steady 90 deg/s THEN the heading the pose buffer gives for a time lies on
    the turn's straight line within 3 ms of it: the samples carry the autopilot's time (ATTITUDE's time_boot_ms),
    mapped onto the monotonic clock. (Measured: 0.2-0.3 ms; stamped on arrival, as the link did before, 7.8 ms.)"""
    rate = math.radians(90.0)

    async def body() -> None:
        with start_mock("--no-camera", "--geofence", "none", "--link-jitter-s", "0.04") as mock:
            link = await flying_link(mock)
            try:
                await link.start_offboard()
                t_next = time.monotonic()
                t_end = t_next + 2.5
                while time.monotonic() < t_end:
                    assert await link.set_velocity_body((0.0, 0.0, 0.0), rate)
                    t_next += 1.0 / RATE_HZ
                    await asyncio.sleep(max(0.0, t_next - time.monotonic()))
                # the last second of the turn, well inside the buffered span, every 5 ms
                ts = np.arange(t_end - 1.3, t_end - 0.3, 0.005)
                poses = [link.pose_buffer.pose_at(float(t)) for t in ts]
                assert all(p is not None for p in poses)
                yaw = np.unwrap([p.yaw_rad for p in poses if p is not None])
                slope, icpt = np.polyfit(ts, yaw, 1)
                resid_ms = 1e3 * np.std(yaw - (slope * ts + icpt)) / rate
                assert slope == pytest.approx(rate, rel=0.03)
                assert resid_ms < 3.0, resid_ms
            finally:
                await link.close()

    run(body)
