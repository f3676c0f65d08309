"""Bad input never stops the mock: a storm of malformed MAVLink, then it still answers and flies.

Also: the command line refuses bad flags with one line and exit code 2.
"""

from __future__ import annotations

import asyncio
import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from mock_process import start_mock
from pymavlink.dialects.v20 import common as mav

from companion.adapters.mavsdk_link import LinkParams, MavsdkLink


class _Capture:
    def __init__(self) -> None:
        self.out: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.out.append(bytes(data))


def _storm(rng: np.random.Generator, n: int) -> list[bytes]:
    """n datagrams: random bytes, truncated and bit-flipped messages, unknown ids, other system ids, NaN fields."""
    cap = _Capture()
    enc = mav.MAVLink(cap, srcSystem=66, srcComponent=1)
    valid: list[bytes] = []
    # commands meant for another vehicle (system 7): must be ignored, not executed
    enc.command_long_send(7, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    enc.command_long_send(7, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
    # commands for us with absurd parameters
    enc.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, math.nan, 0, 0, 0, 0, 0, 0)
    enc.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, math.inf, math.nan, 0, 0, 0, 0, 0)
    enc.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, -5, 0, 0, 0, 0, 0)
    enc.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 1e30, 0, 0, 0, 0, 0, 0)
    enc.command_long_send(1, 1, 65000, 0, 0, 0, 0, 0, 0, 0, 0)  # unknown command
    enc.set_mode_send(1, 1, 0xDEAD)
    enc.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    enc.param_request_read_send(1, 1, b"", 9999)
    enc.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", math.nan, 9)
    enc.param_set_send(1, 1, b"COM_OF_LOSS_T", -1.0, 9)
    enc.set_position_target_local_ned_send(0, 1, 1, 99, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)  # unknown frame
    enc.set_position_target_local_ned_send(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0, math.nan, math.inf, -math.inf, 0, 0, 0, math.nan, 0
    )
    enc.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0xFFFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    enc.heartbeat_send(99, 99, 255, 0xFFFFFFFF, 255)
    valid = list(cap.out)
    out: list[bytes] = []
    for i in range(n):
        kind = i % 6
        if kind == 0:
            out.append(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        elif kind == 1:  # a valid message cut short
            m = valid[int(rng.integers(len(valid)))]
            out.append(m[: int(rng.integers(1, len(m)))])
        elif kind == 2:  # a valid message with a flipped byte (bad CRC, or a corrupt length)
            b = bytearray(valid[int(rng.integers(len(valid)))])
            b[int(rng.integers(len(b)))] ^= 0xFF
            out.append(bytes(b))
        elif kind == 3:  # a well-framed MAVLink 2 packet with an unknown message id and a random payload
            payload = rng.integers(0, 256, int(rng.integers(0, 60)), dtype=np.uint8).tobytes()
            msgid = int(rng.integers(20000, 2**24))
            hdr = bytes([0xFD, len(payload), 0, 0, i & 0xFF, 66, 1]) + msgid.to_bytes(3, "little")
            out.append(hdr + payload + b"\x00\x00")
        elif kind == 4:  # the odd but valid message (commands for others, NaN fields, unknown command ids)
            out.append(valid[int(rng.integers(len(valid)))])
        else:  # several messages glued with garbage between
            parts = [valid[int(rng.integers(len(valid)))] for _ in range(3)]
            out.append(parts[0] + b"\xfe\x09garbage" + parts[1] + parts[2][:5])
    return out


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(90)
def test_malformed_packet_storm_then_it_still_answers_and_flies() -> None:
    with start_mock("--no-camera") as mock:
        packets = _storm(np.random.default_rng(1), 6000)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k, pkt in enumerate(packets):
                s.sendto(pkt, ("127.0.0.1", mock.mavlink_port))
                if k % 200 == 199:
                    time.sleep(0.005)  # let it breathe: we test robustness, not the kernel's UDP buffer
        st = mock.state()
        assert mock.proc.poll() is None
        assert not st["armed"] and st["mode"] == "HOLD"  # nothing meant for system 7 was executed
        assert st["counters"]["bad_packets"] > 1000
        assert st["counters"]["errors"] == 0  # the handlers took every odd message without an exception

        async def fly() -> None:
            link = MavsdkLink(LinkParams(url=mock.mavsdk_url))
            try:
                await link.connect()
                await link.arm()
                await link.takeoff()
                await link.start_offboard()
                for _ in range(50):
                    await link.set_velocity_ned((0.5, 0.0, 0.0), 0.0)
                    await asyncio.sleep(0.02)
            finally:
                await link.close()

        p0 = np.array(mock.state()["p_ned_m"])
        asyncio.run(asyncio.wait_for(fly(), 60.0))
        st = mock.state()
        assert st["landed"] == "IN_AIR" and st["p_ned_m"][2] < -1.0
        assert st["p_ned_m"][0] - p0[0] > 0.2  # it answered the link and flew the setpoints


@pytest.mark.integration
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--bind", "nonsense"], "--bind"),
        (["--offset", "-1"], "--offset"),
        (["--speed", "0"], "--speed"),
        (["--packet-loss", "2"], "--packet-loss"),
        (["--link-jitter-s", "nan"], "--link-jitter-s"),
        (["--heartbeat-hz", "0"], "--heartbeat-hz"),
        (["--seed", "-1"], "--seed"),
        (["--geofence=nan,1,-1,1,0,3"], "N_MIN must be a finite number"),
        (["--target-csv", "examples/trajectories/zigzag.csv", "--scenario", "slem"], "give one"),
        (["--target-csv", "examples/trajectories/zigzag.csv", "--scenario", "ellip"], "give one"),  # the default too
        (["--speed", "21"], "argument --speed: must be a number > 0 and <= 20, got 21"),
        (["--camera-fps", "inf"], "argument --camera-fps: must be a number > 0"),
        (["--takeoff-alt", "0"], "argument --takeoff-alt: must be a number > 0"),
        (["--geofence=1,2,3"], "geofence"),
        (["--target-csv", "/nonexistent/t.csv"], "cannot read"),
        (["--scenario", "zigzag"], "scenario"),
    ],
)
def test_bad_flags_exit_2_with_one_line(args: list[str], needle: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "px4_sitl_mock.cli", "--no-camera", *args], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def test_a_replay_is_played_at_the_speed_scale_as_the_simulator_plays_it() -> None:
    """The mock ignored --speed-scale with --target-csv, so the mock and svt-sim flew different targets."""
    from px4_sitl_mock.cli import _build, build_parser
    from svt_world.scenarios import CsvTrajectory

    csv = "examples/trajectories/dash.csv"
    args = build_parser().parse_args(
        ["--bind", "127.0.0.1:0", "--no-camera", "--target-csv", csv, "--speed-scale", "2"]
    )
    world, _, mock = _build(args)
    try:
        inner = CsvTrajectory.load(csv)
        for t in (0.0, 1.3, 4.0):
            np.testing.assert_allclose(world.target.position(t), inner.position(2.0 * t))
    finally:
        mock.close()
