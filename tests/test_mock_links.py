"""The mock's MAVLink links as a client sees them: each message once per peer (UDP, both networking modes), a serial
device (through a socat pseudo-terminal pair) that the companion's MAVSDK link flies through, and PX4 parameters
read and set by name."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import select
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mock_process import free_udp_port, start_mock
from pymavlink.dialects.v20 import common as mav

from companion.adapters.mavsdk_link import LinkParams, MavsdkLink, VehicleMode

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

WINDOW_S = 3.0


class Listener:
    """A plain MAVLink client on its own UDP port (as pymavlink's udpin would be): sends a heartbeat now and then,
    counts what arrives."""

    def __init__(self, port: int = 0, dest: tuple[str, int] | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.dest = dest
        self.mav = mav.MAVLink(self, srcSystem=255, srcComponent=190)
        self._dec = mav.MAVLink(None)
        self._dec.robust_parsing = True
        self.src: tuple[str, int] | None = dest

    def write(self, data: bytes) -> None:
        if self.src is not None:
            self.sock.sendto(bytes(data), self.src)

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def collect(self, dur_s: float) -> list[Any]:
        out: list[Any] = []
        t_end = time.monotonic() + dur_s
        t_hb = 0.0
        while (now := time.monotonic()) < t_end:
            if now - t_hb > 0.5:
                self.heartbeat()
                t_hb = now
            ready, _, _ = select.select([self.sock], [], [], 0.05)
            if not ready:
                continue
            data, addr = self.sock.recvfrom(65535)
            self.src = self.src or addr  # PX4 SITL's way: answer where the autopilot sends from
            out += [m for m in (self._dec.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        return out

    def close(self) -> None:
        self.sock.close()


def assert_each_message_once(msgs: list[Any], sent_delta: dict[str, int]) -> None:
    """No duplicates: every (type, timestamp) of the timestamped streams arrives once, and heartbeats arrive at the
    documented 1 Hz (PX4's), as many as the mock sent in the window (loopback loses nothing): a heartbeat sent twice
    would show 6 in 3 s."""
    for kind in ("ATTITUDE", "LOCAL_POSITION_NED"):
        stamps = collections.Counter(m.time_boot_ms for m in msgs if m.get_type() == kind)
        assert stamps, kind
        assert max(stamps.values()) == 1, (kind, [k for k, n in stamps.items() if n > 1][:5])
    n_hb = sum(m.get_type() == "HEARTBEAT" for m in msgs)
    assert WINDOW_S - 1 <= n_hb <= WINDOW_S + 1, n_hb
    assert abs(n_hb - sent_delta["HEARTBEAT"]) <= 1, (n_hb, sent_delta["HEARTBEAT"])


def sent_counts(mock: Any) -> dict[str, int]:
    return dict(mock.control("sent")["sent"])


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost"])
def test_default_mode_sends_each_message_once_to_its_partner(host: str) -> None:
    """PX4 SITL's networking (no --bind): sent to --target, then to whoever talks; a host name is that address."""
    port = free_udp_port()
    listener = Listener(port)
    try:
        with start_mock("--no-camera", "--target", f"{host}:{port}", bind=False) as mock:
            listener.collect(1.0)  # the mock learns the listener as its partner
            before = sent_counts(mock)
            msgs = listener.collect(WINDOW_S)
            after = sent_counts(mock)
            assert_each_message_once(msgs, {k: after[k] - before.get(k, 0) for k in after})
    finally:
        listener.close()


def test_bind_mode_sends_each_message_once_to_each_client() -> None:
    with start_mock("--no-camera") as mock:
        a = Listener(dest=("127.0.0.1", mock.mavlink_port))
        b = Listener(dest=("127.0.0.1", mock.mavlink_port))
        try:
            a.collect(0.5)
            b.collect(0.5)
            before = sent_counts(mock)
            msgs_a: list[Any] = []
            msgs_b: list[Any] = []
            t_end = time.monotonic() + WINDOW_S
            while time.monotonic() < t_end:  # both listen over the same window
                msgs_a += a.collect(0.25)
                msgs_b += b.collect(0.25)
            after = sent_counts(mock)
            delta = {k: after[k] - before.get(k, 0) for k in after}
            assert_each_message_once(msgs_a, delta)
            assert_each_message_once(msgs_b, delta)
        finally:
            a.close()
            b.close()


# --- serial ------------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def pty_pair(tmp: Path) -> Iterator[tuple[str, str]]:
    """Two linked pseudo-terminals from socat (Debian's socat package): the mock opens one, MAVSDK the other."""
    socat = shutil.which("socat")
    assert socat is not None, "socat is not installed (make sysdeps installs it)"
    a, b = tmp / "autopilot", tmp / "companion"
    proc = subprocess.Popen(
        [socat, "-d", "-d", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 5.0
        while not (a.exists() and b.exists()):
            assert time.monotonic() < deadline, "socat made no pty pair"
            time.sleep(0.02)
        yield str(a), str(b)
    finally:
        proc.terminate()
        proc.wait(timeout=5)


@pytest.mark.slow
def test_the_companion_flies_through_a_serial_link(tmp_path: Path) -> None:
    """A drone's companion talks to PX4 over a UART: arm, take off, fly offboard velocity, land, over a pty pair."""

    async def body(mock: Any, companion_end: str) -> None:
        link = MavsdkLink(LinkParams(url=f"serial://{companion_end}:921600", connect_timeout_s=10.0))
        try:
            await link.connect()
            await link.arm()
            await link.takeoff()
            st = mock.state()
            assert st["mode"] == "HOLD" and st["landed"] == "IN_AIR"
            p0 = st["p_ned_m"]
            await link.start_offboard()
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                assert await link.set_velocity_ned((0.4, 0.0, 0.0), 0.0)
                await asyncio.sleep(0.02)
            st = mock.state()
            assert st["mode"] == "OFFBOARD"
            assert st["p_ned_m"][0] - p0[0] > 0.4  # flew north
            assert link.status().mode is VehicleMode.OFFBOARD
            await link.land(wait=True)
            st = mock.state()
            assert st["landed"] == "ON_GROUND" and not st["armed"]
            assert mock.state()["counters"]["setpoints"] > 50
        finally:
            await link.close()

    # --bind on a free port nobody uses: the serial device is the only link the companion has
    with (
        pty_pair(tmp_path) as (autopilot_end, companion_end),
        start_mock("--no-camera", "--serial", f"{autopilot_end}:921600") as mock,
    ):
        assert mock.endpoints["serial"] == f"serial://{autopilot_end}"
        asyncio.run(asyncio.wait_for(body(mock, companion_end), 90.0))


def test_a_serial_path_that_is_not_there_is_a_one_line_error(tmp_path: Path) -> None:
    missing = tmp_path / "nope"
    proc = subprocess.run(
        [sys.executable, "-m", "px4_sitl_mock.cli", "--no-camera", "--serial", f"{missing}:57600"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--serial" in lines[0] and "No such file" in lines[0], proc.stderr


# --- parameters --------------------------------------------------------------------------------------------------


def test_parameters_are_read_by_name_and_a_second_client_can_set_them() -> None:
    """PX4's defaults served as INT32 / REAL32 (INT32 bytewise, as PX4 does), read by MAVSDK through the link; a
    PARAM_SET from a ground station changes the rule the mock applies."""

    async def body(mock: Any) -> None:
        link = MavsdkLink(LinkParams(url=mock.mavsdk_url))
        gcs = Listener(dest=("127.0.0.1", mock.mavlink_port))
        try:
            await link.connect()
            names = ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_RCL_ACT", "GF_ACTION", "MPC_XY_VEL_MAX", "NOT_A_PARAM"]
            got = await link.get_params(names, timeout_s=15.0)
            assert got == {
                "COM_OF_LOSS_T": 1.0,
                "COM_OBL_RC_ACT": 0.0,
                "NAV_RCL_ACT": 2.0,
                "GF_ACTION": 2.0,
                "MPC_XY_VEL_MAX": 12.0,
            }
            gcs.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 0.8, mav.MAV_PARAM_TYPE_REAL32)
            gcs.collect(0.3)
            assert mock.control("param MPC_XY_VEL_MAX")["MPC_XY_VEL_MAX"] == pytest.approx(0.8)
            # the heading loop's gain and rate cap (PX4's mc_att_control defaults), which the dynamics obey
            heading = await link.get_params(["MC_YAW_P", "MC_YAWRATE_MAX"], timeout_s=15.0)
            assert heading == pytest.approx({"MC_YAW_P": 2.8, "MC_YAWRATE_MAX": 200.0})
            gcs.mav.param_set_send(1, 1, b"MC_YAWRATE_MAX", 45.0, mav.MAV_PARAM_TYPE_REAL32)
            gcs.collect(0.3)
            assert mock.control("param MC_YAWRATE_MAX")["MC_YAWRATE_MAX"] == pytest.approx(45.0)
        finally:
            gcs.close()
            await link.close()

    with start_mock("--no-camera", px4_params=()) as mock:
        asyncio.run(asyncio.wait_for(body(mock), 60.0))


def test_goto_location_flies_inside_the_fence_and_is_ignored_outside_it() -> None:
    """MAVSDK's action.goto_location (DO_REPOSITION in global coordinates): inside the fence the vehicle goes there
    and holds; outside it PX4's navigator says so and the vehicle keeps its point."""
    import math

    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry

    with start_mock("--no-camera", "--takeoff-alt", "1.5") as mock:
        md = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        md.add_any_connection(mock.mavsdk_url)
        system = md.first_autopilot(10.0)
        assert system is not None
        try:
            action, telemetry = Action(system), Telemetry(system)
            action.arm()
            action.takeoff()
            mock.wait_for(lambda s: s["mode"] == "HOLD" and s["landed"] == "IN_AIR", 15.0)
            home = telemetry.home()
            p0 = mock.state()["p_ned_m"]

            def goto(north_m: float, east_m: float) -> None:
                lat = home.latitude_deg + math.degrees(north_m / 6378137.0)
                lon = home.longitude_deg + math.degrees(
                    east_m / (6378137.0 * math.cos(math.radians(home.latitude_deg)))
                )
                action.goto_location(lat, lon, home.absolute_altitude_m + 1.5, 0.0)

            goto(0.8, 0.5)  # relative to home: inside the room's fence
            st = mock.wait_for(lambda s: abs(s["p_ned_m"][0] - p0[0] - 0.8) < 0.05, 10.0)
            assert abs(st["p_ned_m"][1] - p0[1] - 0.5) < 0.05 and st["mode"] == "HOLD"
            p1 = st["p_ned_m"]
            goto(20.0, 0.0)  # far outside it
            time.sleep(1.5)
            st = mock.state()
            assert st["mode"] == "HOLD" and abs(st["p_ned_m"][0] - p1[0]) < 0.05  # stayed
        finally:
            md.destroy()
