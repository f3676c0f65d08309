"""The one pymavlink adapter: MAVLink over UDP (and a serial device) in and out of the world, looking like PX4 SITL.

A single-threaded loop (select with a short timeout) receives datagrams and serial bytes, decodes them robustly,
turns them into World calls, steps the world and sends telemetry at fixed rates. Each message is encoded once and
written once to each link: on UDP once to each peer (without --bind: one peer, PX4's partner, see _UdpLink), on the
serial device once. Fault injection (packet loss, added latency,
withheld ACKs, a frozen vehicle, a camera stop) is set by flags and at runtime on the control port: a local TCP
port taking one command per line and answering one JSON line (see docs/mock-autopilot.md).

Anything a client sends is untrusted: every datagram is parsed in a try block, handler errors are counted, never
raised, and commands for another system id are ignored like PX4 does.
"""

from __future__ import annotations

import collections
import contextlib
import heapq
import json
import math
import os
import select
import socket
import struct
import termios
import time
import tty
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from px4_sitl_mock.autopilot import (
    PX4_PARAM_BY_NAME,
    PX4_PARAMS,
    BatteryWarning,
    CommandResult,
    FlightMode,
    Setpoint,
    SetpointFrame,
    mode_from_main_sub,
    param_value,
)
from px4_sitl_mock.camera_server import CameraServer
from px4_sitl_mock.world import World

__all__ = ["Faults", "MockAutopilot", "SerialLink", "UdpLink", "open_serial"]

SYSID = 1
COMPID = 1
EARTH_R_M = 6378137.0

# MAV_SYS_STATUS_SENSOR bits PX4 reports present, enabled and healthy on a ready vehicle
_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_PREARM_CHECK
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
)
_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE  # PX4 sends INT32 parameters bytewise in the float
)
_PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0 release

# type mask bits of SET_POSITION_TARGET_LOCAL_NED
_IGN_POS = 0b111
_IGN_VEL = 0b111 << 3
_IGN_YAW = 1 << 10
_IGN_YAW_RATE = 1 << 11

# default stream rates (Hz), by message id; SET_MESSAGE_INTERVAL changes them. The pose streams at the rates of PX4's
# onboard MAVLink mode, the one a companion's link runs in (src/modules/mavlink/mavlink_main.cpp,
# `configure_stream_local` under MAVLINK_MODE_ONBOARD: ATTITUDE 100 Hz, LOCAL_POSITION_NED 30 Hz). The heartbeat, which
# alone carries the flight mode to a client, comes at PX4's constant 1 Hz (the same file, `configure_stream("HEARTBEAT",
# 1.0f)` in every mode): a mode change shows up to a second after it happened.
_DEFAULT_RATES_HZ = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
}

# a 4S pack, PX4's BAT1_V_EMPTY / BAT1_V_CHARGED per cell: the voltage the charge is shown with
_CELLS = 4
_V_EMPTY, _V_CHARGED = 3.6, 4.05
_BATTERY_BIT = mav.MAV_SYS_STATUS_SENSOR_BATTERY


@dataclass
class Faults:
    loss: float = 0.0  # probability of dropping each datagram, both directions
    latency_s: float = 0.0  # added delay, each direction
    withhold_acks: bool = False  # commands are executed but their COMMAND_ACK is never sent
    # a further delay drawn uniformly from [0, jitter_s] per datagram, each direction, in order (a queue: none
    # overtakes another), as a busy link or a loaded companion delays telemetry by varying amounts
    jitter_s: float = 0.0

    @property
    def delays(self) -> bool:
        """Datagrams are queued, not sent at once (a latency or jitter is set)."""
        return self.latency_s > 0 or self.jitter_s > 0

    def to_json(self) -> dict[str, object]:
        return {
            "loss": self.loss,
            "latency_s": self.latency_s,
            "withhold_acks": self.withhold_acks,
            "jitter_s": self.jitter_s,
        }


# the control port's link faults: command -> (Faults field, largest value, unit)
_LINK_FAULTS = {"loss": ("loss", 1.0, ""), "latency": ("latency_s", 5.0, " s"), "jitter": ("jitter_s", 1.0, " s")}


class _Sink:
    """pymavlink writes encoded messages here; the loop sends them."""

    def __init__(self) -> None:
        self.out: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.out.append(bytes(data))


def _encode_param(value: float, is_int: bool) -> float:
    """PX4's bytewise encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): an INT32's bytes in the float."""
    if not is_int:
        return float(value)
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def _decode_param(raw: float, is_int: bool) -> float:
    if not is_int:
        return float(raw)
    return float(struct.unpack("<i", struct.pack("<f", raw))[0])


class UdpLink:
    """MAVLink over one UDP socket.

    Without --bind (PX4 SITL's way): until a client sends, the mock sends to the target; after that to the address
    the last valid message came from, one partner, as PX4's mavlink module does (mavlink_receiver.cpp takes the
    sender's address as its partner). With --bind: every address that sent valid MAVLink in the last 10 s (the
    mock's own convenience, so a test's ground station and the companion both see it). Addresses are compared
    resolved (a host name and its IP are one peer), so each message goes to each peer exactly once."""

    PEER_TIMEOUT_S = 10.0
    MAX_PEERS = 16

    def __init__(self, bind: tuple[str, int] | None, target: tuple[str, int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.multi = bind is not None
        if bind is not None:
            self.sock.bind(bind)
            self._target: tuple[str, int] | None = None
        else:
            self.sock.bind(("0.0.0.0", 0))
            host = socket.gethostbyname(target[0])  # resolved once: the learned peer compares equal to it
            self._target = (host, target[1])
        self.sock.setblocking(False)
        self.address: tuple[str, int] = self.sock.getsockname()[:2]
        self.peers: dict[tuple[str, int], float] = {}

    def fileno(self) -> int:
        return self.sock.fileno()

    def destinations(self) -> list[tuple[str, int]]:
        if self.multi:
            return list(self.peers)
        if self.peers:
            return [max(self.peers, key=lambda a: self.peers[a])]  # the partner: the last one that sent
        return [self._target] if self._target is not None else []

    def send(self, data: bytes, drop: Any) -> None:
        for peer in self.destinations():
            if drop():
                continue
            # nobody listening (ICMP port unreachable) or a full buffer: UDP, carry on
            with contextlib.suppress(OSError):
                self.sock.sendto(data, peer)

    def seen(self, addr: tuple[str, int], now: float) -> None:
        """A valid message came from addr."""
        if not self.multi:
            self.peers = {addr: now}
            return
        if addr not in self.peers and len(self.peers) >= self.MAX_PEERS:
            self.peers.pop(min(self.peers, key=lambda a: self.peers[a]))
        self.peers[addr] = now

    def expire(self, now: float) -> None:
        if self.multi:
            for addr, t_seen in list(self.peers.items()):
                if now - t_seen > self.PEER_TIMEOUT_S:
                    del self.peers[addr]

    def close(self) -> None:
        self.sock.close()


def open_serial(path: str, baud: int) -> int:
    """Open a serial device raw (8N1, no flow control) at baud; returns the non-blocking fd. OSError on failure."""
    speed = getattr(termios, f"B{baud}", None)
    if speed is None:
        raise ValueError(f"unsupported baud rate {baud}")
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        attrs[4] = attrs[5] = speed  # ispeed, ospeed
        attrs[2] &= ~termios.CRTSCTS
        attrs[2] |= termios.CLOCAL | termios.CREAD
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except (OSError, termios.error) as exc:
        os.close(fd)
        raise OSError(f"{path}: not a serial device ({exc})") from None
    return fd


class SerialLink:
    """MAVLink over a serial device: a byte stream (the parser keeps its state between reads). A write that would
    block is dropped, as a full UART buffer drops on a real link."""

    def __init__(self, fd: int, path: str) -> None:
        self.fd = fd
        self.path = path
        self.dropped_writes = 0

    def fileno(self) -> int:
        return self.fd

    def send(self, data: bytes, drop: Any) -> None:
        if drop():
            return
        try:
            os.write(self.fd, data)
        except (BlockingIOError, InterruptedError):
            self.dropped_writes += 1
        except OSError:
            self.dropped_writes += 1  # the other end went away: keep running, it may come back

    def read(self) -> bytes:
        try:
            return os.read(self.fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return b""

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.fd)


class MockAutopilot:
    def __init__(
        self,
        world: World,
        camera: CameraServer | None,
        *,
        bind: tuple[str, int] | None,
        target: tuple[str, int] = ("127.0.0.1", 14540),
        serial_fd: int | None = None,
        serial_path: str = "",
        faults: Faults | None = None,
        rng: np.random.Generator | None = None,
        home_lat_lon_alt: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
        control_host: str = "127.0.0.1",
        heartbeat_hz: float = _DEFAULT_RATES_HZ[mav.MAVLINK_MSG_ID_HEARTBEAT],
    ) -> None:
        self.world = world
        self.camera = camera
        self.faults = faults or Faults()
        self.rng = rng or np.random.default_rng(0)
        self.home_lla = home_lat_lon_alt
        self.udp = UdpLink(bind, target)
        self.serial = SerialLink(serial_fd, serial_path) if serial_fd is not None else None
        self.sock = self.udp.sock
        self.address: tuple[str, int] = self.udp.address
        self._sink = _Sink()
        self._enc = mav.MAVLink(self._sink, srcSystem=SYSID, srcComponent=COMPID)
        self._enc.robust_parsing = True
        self._dec = self._new_decoder()
        self._serial_dec = self._new_decoder()
        # (due, tie, link, data) for added latency; link 0 = UDP, 1 = serial
        self._out_q: list[tuple[float, int, int, bytes]] = []
        self._due_out = self._due_in = 0.0  # the newest delayed datagram's due time, each way (none overtakes it)
        self._in_q: list[tuple[float, int, bytes, tuple[str, int]]] = []
        self._tie = 0
        self._next_send: dict[int, float] = {}
        self._rates_hz = dict(_DEFAULT_RATES_HZ)
        self._rates_hz[mav.MAVLINK_MSG_ID_HEARTBEAT] = heartbeat_hz
        self._boot_rates_hz = dict(self._rates_hz)  # what an interval of 0 ("the default") goes back to
        self.errors = 0  # handler exceptions (bad input that got past the parser)
        self.bad_packets = 0
        self.received = 0
        self.setpoints_rejected = 0
        self.setpoints = 0
        self.sent: collections.Counter[str] = collections.Counter()  # messages encoded, by type (once per message)
        # arrival times (monotonic) of accepted setpoints: the setpoint rate and jitter as the autopilot sees them
        self.setpoint_times: collections.deque[float] = collections.deque(maxlen=30000)
        self._running = True
        self._control = socket.create_server((control_host, 0))
        self._control.setblocking(False)
        self.control_address: tuple[str, int] = self._control.getsockname()[:2]
        self._control_clients: dict[socket.socket, bytearray] = {}

    @staticmethod
    def _new_decoder() -> mav.MAVLink:
        d = mav.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        d.robust_parsing = True
        return d

    # --- transport ---------------------------------------------------------------------------------------------
    def _delay(self) -> float:
        f = self.faults
        return f.latency_s + (f.jitter_s * float(self.rng.random()) if f.jitter_s > 0 else 0.0)

    def _drop(self) -> bool:
        return self.faults.loss > 0 and float(self.rng.random()) < self.faults.loss

    def _links(self) -> list[UdpLink | SerialLink]:
        return [self.udp] if self.serial is None else [self.udp, self.serial]

    def _emit(self, msg: Any, now: float) -> None:
        self._enc.send(msg)
        self.sent[msg.get_type()] += 1
        for data in self._sink.out:
            for i, link in enumerate(self._links()):
                if self.faults.delays:
                    self._tie += 1
                    self._due_out = max(self._due_out, now + self._delay())
                    heapq.heappush(self._out_q, (self._due_out, self._tie, i, data))
                else:
                    link.send(data, self._drop)
        self._sink.out.clear()

    def _receive(self, now: float) -> None:
        for _ in range(256):  # bounded per pass, so a flood cannot starve the world and the telemetry
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._drop():
                continue
            if self.faults.delays:
                self._tie += 1
                self._due_in = max(self._due_in, now + self._delay())
                heapq.heappush(self._in_q, (self._due_in, self._tie, data, addr))
            else:
                self._handle_datagram(data, addr, now)

    def _receive_serial(self, now: float) -> None:
        assert self.serial is not None
        data = self.serial.read()
        if not data:
            return
        try:
            msgs = self._serial_dec.parse_buffer(data) or []
        except Exception:
            self.bad_packets += 1
            self._serial_dec = self._new_decoder()
            return
        self._handle_messages(msgs, None, now)

    def _flush_delayed(self, now: float) -> None:
        links = self._links()
        while self._out_q and self._out_q[0][0] <= now:
            _, _, i, data = heapq.heappop(self._out_q)
            if i < len(links):
                links[i].send(data, self._drop)
        while self._in_q and self._in_q[0][0] <= now:
            _, _, data, addr = heapq.heappop(self._in_q)
            self._handle_datagram(data, addr, now)

    def _handle_datagram(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        try:
            msgs = self._dec.parse_buffer(data) or []
        except Exception:
            self.bad_packets += 1
            self._dec = self._new_decoder()  # a parser left mid-message would eat the next datagram
            return
        # One datagram carries whole messages: whatever is left in the parser is garbage.
        self._dec = self._new_decoder() if self._dec.buf_len() else self._dec
        self._handle_messages(msgs, addr, now)

    def _handle_messages(self, msgs: list[Any], addr: tuple[str, int] | None, now: float) -> None:
        for msg in msgs:
            if msg.get_type() == "BAD_DATA" or msg.get_msgId() < 0:
                self.bad_packets += 1
                continue
            if msg.get_srcSystem() == SYSID and msg.get_srcComponent() == COMPID:
                continue  # our own echo
            self.received += 1
            if addr is not None:
                self.udp.seen(addr, now)
            try:
                self._handle(msg, now)
            except Exception:
                self.errors += 1

    # --- incoming messages -------------------------------------------------------------------------------------
    def _handle(self, msg: Any, now: float) -> None:
        t = msg.get_type()
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system not in (0, SYSID) or msg.target_component not in (0, COMPID):
                return
            p = [msg.param1, msg.param2, msg.param3, msg.param4]
            if t == "COMMAND_LONG":
                p += [msg.param5, msg.param6, msg.param7]
            else:
                p += [float(msg.x), float(msg.y), float(msg.z)]
            result = self._command(int(msg.command), p, now)
            if result is not None and not self.faults.withhold_acks:
                ack = self._enc.command_ack_encode(
                    msg.command, result.value, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                )
                self._emit(ack, now)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system not in (0, SYSID):
                return
            sp = self._decode_setpoint(msg)
            if sp is None or not self.world.setpoint(now, sp):
                self.setpoints_rejected += 1
            else:
                self.setpoints += 1
                self.setpoint_times.append(now)
        elif t == "SET_MODE":
            if msg.target_system not in (0, SYSID):
                return
            if msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self.world.set_mode(now, FlightMode.from_custom_mode(int(msg.custom_mode)))
        elif t == "PARAM_REQUEST_READ":
            if msg.target_system not in (0, SYSID):
                return
            self._param_read(msg.param_id, int(msg.param_index), now)
        elif t == "PARAM_REQUEST_LIST":
            if msg.target_system not in (0, SYSID):
                return
            for prm in PX4_PARAMS:
                self._send_param(prm.name, now)
        elif t == "PARAM_SET":
            if msg.target_system not in (0, SYSID):
                return
            self._param_set(msg.param_id, float(msg.param_value), now)
        elif t == "TIMESYNC" and msg.tc1 == 0:
            self._emit(self._enc.timesync_encode(time.monotonic_ns(), msg.ts1), now)

    @staticmethod
    def _decode_setpoint(msg: Any) -> Setpoint | None:
        frame = int(msg.coordinate_frame)
        if frame in (mav.MAV_FRAME_LOCAL_NED,):
            f = SetpointFrame.LOCAL_NED
        elif frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED):
            f = SetpointFrame.BODY_NED
        else:
            return None  # PX4 supports a few more frames; the mock rejects what it does not emulate
        m = int(msg.type_mask)
        pos = None if m & _IGN_POS == _IGN_POS else (float(msg.x), float(msg.y), float(msg.z))
        vel = None if m & _IGN_VEL == _IGN_VEL else (float(msg.vx), float(msg.vy), float(msg.vz))
        yaw = None if m & _IGN_YAW else float(msg.yaw)
        yaw_rate = None if m & _IGN_YAW_RATE else float(msg.yaw_rate)
        return Setpoint(f, pos, vel, yaw, yaw_rate)

    def _command(self, cmd: int, p: list[float], now: float) -> CommandResult | None:
        w = self.world
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
                return CommandResult.DENIED
            return w.arm(now, p[0] == 1.0, force=p[1] == 21196.0)
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            alt = p[6] - self.home_lla[2] if math.isfinite(p[6]) else None
            return w.takeoff(now, alt)
        if cmd == mav.MAV_CMD_NAV_LAND:
            return w.land(now)
        if cmd == mav.MAV_CMD_DO_REPOSITION:
            return w.reposition(now, self._reposition_target(p, now))
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]) or not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return CommandResult.DENIED
            return w.set_mode(now, mode_from_main_sub(int(p[1]), int(p[2])))
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return CommandResult.DENIED
            mid, interval_us = int(p[0]), p[1]
            if mid not in _DEFAULT_RATES_HZ:
                return CommandResult.UNSUPPORTED
            if interval_us == 0:
                self._rates_hz[mid] = self._boot_rates_hz[mid]
            elif interval_us < 0:
                self._rates_hz[mid] = 0.0
            else:
                self._rates_hz[mid] = min(250.0, 1e6 / interval_us)
            self._next_send.pop(mid, None)
            return CommandResult.ACCEPTED
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            return (
                CommandResult.ACCEPTED
                if self._send_by_id(int(p[0]) if math.isfinite(p[0]) else -1, now)
                else (CommandResult.UNSUPPORTED)
            )
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_by_id(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)
            return CommandResult.ACCEPTED
        if cmd == mav.MAV_CMD_GET_HOME_POSITION:
            self._send_by_id(mav.MAVLINK_MSG_ID_HOME_POSITION, now)
            return CommandResult.ACCEPTED
        return CommandResult.UNSUPPORTED

    def _reposition_target(self, p: list[float], now: float) -> Any:
        """DO_REPOSITION's lat, lon (degrees, or 1e7 degrees in COMMAND_INT) and AMSL altitude -> local NED; a NaN
        field keeps the vehicle's current coordinate (navigator_main.cpp)."""
        cur = self.world.snapshot(now).pursuer.p_ned_m.copy()
        lat0, lon0, alt0 = self.home_lla
        home = self.world.home_ned_m
        lat, lon, alt = p[4], p[5], p[6]
        if math.isfinite(lat) and math.isfinite(lon):
            if abs(lat) > 90 or abs(lon) > 180:  # COMMAND_INT carries degrees * 1e7
                lat, lon = lat / 1e7, lon / 1e7
            cur[0] = home[0] + math.radians(lat - lat0) * EARTH_R_M
            cur[1] = home[1] + math.radians(lon - lon0) * EARTH_R_M * math.cos(math.radians(lat0))
        if math.isfinite(alt):
            cur[2] = home[2] - (alt - alt0)
        return cur

    def _param_read(self, param_id: str, index: int, now: float) -> None:
        if index >= 0:
            if index < len(PX4_PARAMS):
                self._send_param(PX4_PARAMS[index].name, now)
            return
        name = param_id.rstrip("\x00")
        if name in PX4_PARAM_BY_NAME:
            self._send_param(name, now)

    def _param_set(self, param_id: str, raw: float, now: float) -> None:
        name = param_id.rstrip("\x00")
        p = PX4_PARAM_BY_NAME.get(name)
        if p is None:
            return  # PX4 ignores an unknown name (no PARAM_VALUE: the client times out)
        # refused (read-only, invalid): the answer carries the unchanged value, as PX4 does
        with contextlib.suppress(ValueError):
            self.world.set_autopilot_param(name, _decode_param(raw, p.is_int))
        self._send_param(name, now)

    def _send_param(self, name: str, now: float) -> None:
        p = PX4_PARAM_BY_NAME[name]
        value = _encode_param(param_value(self.world.autopilot_params(), p), p.is_int)
        ptype = mav.MAV_PARAM_TYPE_INT32 if p.is_int else mav.MAV_PARAM_TYPE_REAL32
        index = PX4_PARAMS.index(p)
        self._emit(self._enc.param_value_encode(name.encode(), value, ptype, len(PX4_PARAMS), index), now)

    # --- outgoing telemetry ------------------------------------------------------------------------------------
    def _send_by_id(self, mid: int, now: float) -> bool:
        snap = self.world.snapshot(now)
        e = self._enc
        t_ms = int(snap.t_world_s * 1000) & 0xFFFFFFFF
        s = snap.pursuer
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if snap.armed else 0)
            status = mav.MAV_STATE_ACTIVE if snap.armed else mav.MAV_STATE_STANDBY
            msg = e.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, snap.mode.value, status, 3)
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            healthy = _SENSORS if snap.battery_warning < BatteryWarning.CRITICAL else _SENSORS & ~_BATTERY_BIT
            mv, ca, pct = self._battery_figures(snap.battery, snap.armed)
            msg = e.sys_status_encode(_SENSORS, _SENSORS, healthy, 200, mv, ca, pct, 0, 0, 0, 0, 0, 0)
        elif mid == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
            mv, ca, pct = self._battery_figures(snap.battery, snap.armed)
            cell_mv = mv // _CELLS
            voltages = [cell_mv] * _CELLS + [0xFFFF] * (10 - _CELLS)
            msg = e.battery_status_encode(
                0,
                mav.MAV_BATTERY_FUNCTION_ALL,
                mav.MAV_BATTERY_TYPE_LIPO,
                0x7FFF,  # temperature unknown
                voltages,
                ca,
                -1,
                -1,
                pct,
                0,
                int(snap.battery_warning) + 1,  # MAV_BATTERY_CHARGE_STATE: OK 1, LOW 2, CRITICAL 3, EMERGENCY 4
            )
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            msg = e.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, snap.landed.value)
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            msg = e.attitude_encode(t_ms, s.roll_rad, s.pitch_rad, s.yaw_rad, 0.0, 0.0, 0.0)
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = s.p_ned_m, s.v_ned_m_s
            msg = e.local_position_ned_encode(t_ms, p[0], p[1], p[2], v[0], v[1], v[2])
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self._lla(s.p_ned_m)
            v = s.v_ned_m_s
            hdg = round(math.degrees(s.yaw_rad) % 360 * 100) % 36000
            rel = round(-(s.p_ned_m[2] - self.world.home_ned_m[2]) * 1000)
            msg = e.global_position_int_encode(
                t_ms, lat, lon, int(alt * 1000), rel, int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), hdg
            )
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = self._lla(self.world.home_ned_m)
            h = self.world.home_ned_m
            msg = e.home_position_encode(lat, lon, int(alt * 1000), h[0], h[1], h[2], [1, 0, 0, 0], 0, 0, 0)
        elif mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            msg = e.autopilot_version_encode(
                _CAPABILITIES, _PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, 0x4D4F434B
            )
        else:
            return False
        self._emit(msg, now)
        return True

    @staticmethod
    def _battery_figures(soc: float, armed: bool) -> tuple[int, int, int]:
        """(pack mV, current cA, remaining %) for a state of charge: the voltage on PX4's default cell curve."""
        mv = round(1000 * _CELLS * (_V_EMPTY + (_V_CHARGED - _V_EMPTY) * soc))
        return mv, (1500 if armed else 50), round(100 * soc)

    def _lla(self, p_ned_m: Any) -> tuple[int, int, float]:
        """Local NED (relative to the room's origin) -> lat, lon (1e-7 deg) and AMSL altitude (m), flat earth."""
        lat0, lon0, alt0 = self.home_lla
        d = np.asarray(p_ned_m, dtype=float) - self.world.home_ned_m
        lat = lat0 + math.degrees(d[0] / EARTH_R_M)
        lon = lon0 + math.degrees(d[1] / (EARTH_R_M * math.cos(math.radians(lat0))))
        return round(lat * 1e7), round(lon * 1e7), alt0 - float(d[2])

    def _telemetry(self, now: float) -> None:
        for mid, hz in self._rates_hz.items():
            if hz <= 0:
                continue
            due = self._next_send.get(mid, now)
            if now >= due:
                self._send_by_id(mid, now)
                self._next_send[mid] = max(due + 1.0 / hz, now)
        for severity, text in self.world.drain_statustexts():
            self._emit(self._enc.statustext_encode(severity, text.encode()[:50]), now)

    # --- control port ------------------------------------------------------------------------------------------
    def _control_poll(self) -> list[socket.socket]:
        return [self._control, *self._control_clients]

    def _control_ready(self, s: socket.socket, now: float) -> None:
        if s is self._control:
            try:
                c, _ = self._control.accept()
            except OSError:
                return
            c.setblocking(False)
            self._control_clients[c] = bytearray()
            return
        try:
            data = s.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._control_clients.pop(s, None)
            s.close()
            return
        buf = self._control_clients[s]
        buf += data
        while b"\n" in buf:
            line, _, rest = bytes(buf).partition(b"\n")
            buf[:] = rest
            reply = self._control_command(line.decode(errors="replace").strip(), now)
            try:
                s.sendall((json.dumps(reply) + "\n").encode())
            except OSError:
                self._control_clients.pop(s, None)
                s.close()
                return
        if len(buf) > 4096:
            buf.clear()

    def _control_command(self, line: str, now: float) -> dict[str, object]:
        words = line.split()
        if not words:
            return {"ok": False, "error": "empty command"}
        cmd, args = words[0].lower(), words[1:]
        try:
            if cmd == "state":
                out: dict[str, object] = {"ok": True, **self.world.snapshot(now).to_json()}
                out["faults"] = self.faults.to_json()
                out["camera_stopped"] = bool(self.camera and self.camera.stopped)
                out["camera_corrupt"] = bool(self.camera and self.camera.corrupt)
                out["counters"] = {
                    "received": self.received,
                    "bad_packets": self.bad_packets,
                    "errors": self.errors,
                    "setpoints": self.setpoints,
                    "setpoints_rejected": self.setpoints_rejected,
                    "frames_sent": self.camera.frames_sent if self.camera else 0,
                    "frames_corrupted": self.camera.frames_corrupted if self.camera else 0,
                }
                return out
            if cmd == "setpoint_times":
                since = float(args[0]) if args else -math.inf
                return {"ok": True, "t_mono_s": [round(x, 6) for x in self.setpoint_times if x >= since]}
            if cmd == "target" and args == ["start"]:
                self.world.start_target(time.monotonic())
                return {"ok": True}
            if cmd == "camera" and args and args[0] in ("stop", "start", "corrupt", "clean"):
                if self.camera is None:
                    return {"ok": False, "error": "no camera"}
                if args[0] in ("stop", "start"):
                    self.camera.stopped = args[0] == "stop"
                else:
                    self.camera.corrupt = args[0] == "corrupt"
                return {"ok": True}
            if cmd in _LINK_FAULTS and len(args) == 1:
                field, hi, unit = _LINK_FAULTS[cmd]
                v = float(args[0])
                if not (math.isfinite(v) and 0.0 <= v <= hi):
                    raise ValueError(f"{cmd} must be within [0, {hi:g}]{unit}")
                setattr(self.faults, field, v)
                return {"ok": True}
            if cmd == "acks" and args and args[0] in ("withhold", "send"):
                self.faults.withhold_acks = args[0] == "withhold"
                return {"ok": True}
            if cmd == "freeze" and args and args[0] in ("on", "off"):
                self.world.set_frozen(args[0] == "on")
                return {"ok": True}
            if cmd == "battery" and len(args) == 1:
                self.world.set_battery(float(args[0]))
                return {"ok": True}
            if cmd == "param" and len(args) in (1, 2):
                name = args[0].upper()
                if len(args) == 2:
                    self.world.set_autopilot_param(name, float(args[1]))
                if name not in PX4_PARAM_BY_NAME:
                    raise ValueError(f"unknown parameter {name!r}")
                return {"ok": True, name: param_value(self.world.autopilot_params(), PX4_PARAM_BY_NAME[name])}
            if cmd == "sent":
                return {"ok": True, "sent": dict(self.sent)}
            if cmd == "quit":
                self._running = False
                return {"ok": True}
        except ValueError as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": False, "error": f"unknown command {line!r}"}

    # --- the loop ----------------------------------------------------------------------------------------------
    def stop(self) -> None:
        self._running = False

    def run(self, step_s: float = 0.005) -> None:
        """Until stop() or the control port's `quit`."""
        while self._running:
            now = time.monotonic()
            watch: list[Any] = [self.sock, *self._control_poll()]
            if self.serial is not None:
                watch.append(self.serial)
            try:
                readable, _, _ = select.select(watch, [], [], step_s)
            except (InterruptedError, ValueError):
                readable = []
            now = time.monotonic()
            for s in readable:
                if s is self.sock:
                    self._receive(now)
                elif s is self.serial:
                    self._receive_serial(now)
                else:
                    self._control_ready(s, now)
            self._flush_delayed(now)
            self.world.step(now)
            self._telemetry(now)
            self.udp.expire(now)  # forget clients that went quiet

    def close(self) -> None:
        self.udp.close()
        if self.serial is not None:
            self.serial.close()
        self._control.close()
        for c in self._control_clients:
            c.close()
