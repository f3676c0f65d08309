"""The one pymavlink adapter: MAVLink over UDP in and out of the world, looking like PX4 SITL to a client.

A single-threaded loop (select with a short timeout) receives datagrams, decodes them robustly, turns them into
World calls, steps the world and sends telemetry at fixed rates. Fault injection (packet loss, added latency,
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
import select
import socket
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from px4_sitl_mock.autopilot import CommandResult, FlightMode, Setpoint, SetpointFrame, mode_from_main_sub
from px4_sitl_mock.camera_server import CameraServer
from px4_sitl_mock.world import World

__all__ = ["Faults", "MockAutopilot"]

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
)
_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
_PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0 release

# type mask bits of SET_POSITION_TARGET_LOCAL_NED
_IGN_POS = 0b111
_IGN_VEL = 0b111 << 3
_IGN_YAW = 1 << 10
_IGN_YAW_RATE = 1 << 11

# default stream rates (Hz), by message id; SET_MESSAGE_INTERVAL changes them
_DEFAULT_RATES_HZ = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 5.0,  # PX4 sends 1 Hz; faster makes mode changes visible sooner
    mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}


@dataclass
class Faults:
    loss: float = 0.0  # probability of dropping each datagram, both directions
    latency_s: float = 0.0  # added delay, each direction
    withhold_acks: bool = False  # commands are executed but their COMMAND_ACK is never sent

    def to_json(self) -> dict[str, object]:
        return {"loss": self.loss, "latency_s": self.latency_s, "withhold_acks": self.withhold_acks}


class _Sink:
    """pymavlink writes encoded messages here; the loop sends them."""

    def __init__(self) -> None:
        self.out: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.out.append(bytes(data))


@dataclass(frozen=True)
class _Param:
    name: str
    value: float
    ptype: int


class MockAutopilot:
    def __init__(
        self,
        world: World,
        camera: CameraServer | None,
        *,
        bind: tuple[str, int] | None,
        target: tuple[str, int] = ("127.0.0.1", 14540),
        faults: Faults | None = None,
        rng: np.random.Generator | None = None,
        home_lat_lon_alt: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
        control_host: str = "127.0.0.1",
    ) -> None:
        self.world = world
        self.camera = camera
        self.faults = faults or Faults()
        self.rng = rng or np.random.default_rng(0)
        self.home_lla = home_lat_lon_alt
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if bind is not None:
            self.sock.bind(bind)
            self._fixed_peers: list[tuple[str, int]] = []
        else:
            self.sock.bind(("0.0.0.0", 0))
            self._fixed_peers = [target]  # like PX4 SITL: send to the well-known GCS/offboard port
        self.sock.setblocking(False)
        self.address: tuple[str, int] = self.sock.getsockname()[:2]
        self._peers: dict[tuple[str, int], float] = {}
        self._sink = _Sink()
        self._enc = mav.MAVLink(self._sink, srcSystem=SYSID, srcComponent=COMPID)
        self._enc.robust_parsing = True
        self._dec = self._new_decoder()
        self._out_q: list[tuple[float, int, bytes]] = []  # (due, tie, datagram) for added latency
        self._in_q: list[tuple[float, int, bytes, tuple[str, int]]] = []
        self._tie = 0
        self._next_send: dict[int, float] = {}
        self._rates_hz = dict(_DEFAULT_RATES_HZ)
        self.errors = 0  # handler exceptions (bad input that got past the parser)
        self.bad_packets = 0
        self.received = 0
        self.setpoints_rejected = 0
        self.setpoints = 0
        # arrival times (monotonic) of accepted setpoints: the setpoint rate and jitter as the autopilot sees them
        self.setpoint_times: collections.deque[float] = collections.deque(maxlen=30000)
        self._running = True
        self._control = socket.create_server((control_host, 0))
        self._control.setblocking(False)
        self.control_address: tuple[str, int] = self._control.getsockname()[:2]
        self._control_clients: dict[socket.socket, bytearray] = {}
        ap = world.ap.params
        self._params: dict[str, _Param] = {
            p.name: p
            for p in (
                _Param("MIS_TAKEOFF_ALT", ap.takeoff_alt_m, mav.MAV_PARAM_TYPE_REAL32),
                _Param("COM_OF_LOSS_T", ap.offboard_loss_s, mav.MAV_PARAM_TYPE_REAL32),
                _Param("COM_DISARM_LAND", ap.disarm_land_s, mav.MAV_PARAM_TYPE_REAL32),
                _Param("MPC_LAND_SPEED", ap.land_speed_m_s, mav.MAV_PARAM_TYPE_REAL32),
                _Param("COM_OBL_RC_ACT", 0.0, mav.MAV_PARAM_TYPE_INT32),
                _Param("GF_ACTION", 1.0 if ap.fence_action.value == "hold" else 3.0, mav.MAV_PARAM_TYPE_INT32),
                _Param("SYS_AUTOSTART", 4001.0, mav.MAV_PARAM_TYPE_INT32),
            )
        }

    @staticmethod
    def _new_decoder() -> mav.MAVLink:
        d = mav.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        d.robust_parsing = True
        return d

    # --- transport ---------------------------------------------------------------------------------------------
    def _drop(self) -> bool:
        return self.faults.loss > 0 and float(self.rng.random()) < self.faults.loss

    def _emit(self, msg: Any, now: float) -> None:
        self._enc.send(msg)
        for data in self._sink.out:
            if self.faults.latency_s > 0:
                self._tie += 1
                heapq.heappush(self._out_q, (now + self.faults.latency_s, self._tie, data))
            else:
                self._sendto_peers(data)
        self._sink.out.clear()

    def _sendto_peers(self, data: bytes) -> None:
        for peer in dict.fromkeys([*self._fixed_peers, *self._peers]):  # a learned peer may be the fixed target
            if self._drop():
                continue
            # nobody listening (ICMP port unreachable) or a full buffer: UDP, carry on
            with contextlib.suppress(OSError):
                self.sock.sendto(data, peer)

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
            if self.faults.latency_s > 0:
                self._tie += 1
                heapq.heappush(self._in_q, (now + self.faults.latency_s, self._tie, data, addr))
            else:
                self._handle_datagram(data, addr, now)

    def _flush_delayed(self, now: float) -> None:
        while self._out_q and self._out_q[0][0] <= now:
            self._sendto_peers(heapq.heappop(self._out_q)[2])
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
        for msg in msgs:
            if msg.get_type() == "BAD_DATA" or msg.get_msgId() < 0:
                self.bad_packets += 1
                continue
            if msg.get_srcSystem() == SYSID and msg.get_srcComponent() == COMPID:
                continue  # our own echo
            self.received += 1
            if addr not in self._peers and len(self._peers) >= 16:
                self._peers.pop(min(self._peers, key=lambda a: self._peers[a]))
            self._peers[addr] = now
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
            for name in self._params:
                self._send_param(name, now)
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
                self._rates_hz[mid] = _DEFAULT_RATES_HZ[mid]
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

    def _param_read(self, param_id: str, index: int, now: float) -> None:
        if index >= 0:
            names = list(self._params)
            if index < len(names):
                self._send_param(names[index], now)
            return
        name = param_id.rstrip("\x00")
        if name in self._params:
            self._send_param(name, now)

    def _param_set(self, param_id: str, value: float, now: float) -> None:
        name = param_id.rstrip("\x00")
        if name not in self._params or not math.isfinite(value):
            return
        fields = {
            "MIS_TAKEOFF_ALT": "takeoff_alt_m",
            "COM_OF_LOSS_T": "offboard_loss_s",
            "MPC_LAND_SPEED": "land_speed_m_s",
            "COM_DISARM_LAND": "disarm_land_s",
        }
        try:
            if name in fields:
                self.world.update_autopilot_params(**{fields[name]: value})
        except ValueError:
            self._send_param(name, now)  # refused: answer with the unchanged value
            return
        self._params[name] = replace(self._params[name], value=value)
        self._send_param(name, now)

    def _send_param(self, name: str, now: float) -> None:
        names = list(self._params)
        p = self._params[name]
        self._emit(self._enc.param_value_encode(name.encode(), p.value, p.ptype, len(names), names.index(name)), now)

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
            msg = e.sys_status_encode(_SENSORS, _SENSORS, _SENSORS, 200, 16000, 500, 80, 0, 0, 0, 0, 0, 0)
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
                out["counters"] = {
                    "received": self.received,
                    "bad_packets": self.bad_packets,
                    "errors": self.errors,
                    "setpoints": self.setpoints,
                    "setpoints_rejected": self.setpoints_rejected,
                    "frames_sent": self.camera.frames_sent if self.camera else 0,
                }
                return out
            if cmd == "setpoint_times":
                since = float(args[0]) if args else -math.inf
                return {"ok": True, "t_mono_s": [round(x, 6) for x in self.setpoint_times if x >= since]}
            if cmd == "target" and args == ["start"]:
                self.world.start_target(time.monotonic())
                return {"ok": True}
            if cmd == "camera" and args and args[0] in ("stop", "start"):
                if self.camera is None:
                    return {"ok": False, "error": "no camera"}
                self.camera.stopped = args[0] == "stop"
                return {"ok": True}
            if cmd == "loss" and len(args) == 1:
                v = float(args[0])
                if not 0.0 <= v <= 1.0:
                    raise ValueError("loss must be within [0, 1]")
                self.faults.loss = v
                return {"ok": True}
            if cmd == "latency" and len(args) == 1:
                v = float(args[0])
                if not (math.isfinite(v) and 0.0 <= v <= 5.0):
                    raise ValueError("latency must be within [0, 5] s")
                self.faults.latency_s = v
                return {"ok": True}
            if cmd == "acks" and args and args[0] in ("withhold", "send"):
                self.faults.withhold_acks = args[0] == "withhold"
                return {"ok": True}
            if cmd == "freeze" and args and args[0] in ("on", "off"):
                self.world.set_frozen(args[0] == "on")
                return {"ok": True}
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
            try:
                readable, _, _ = select.select([self.sock, *self._control_poll()], [], [], step_s)
            except (InterruptedError, ValueError):
                readable = []
            now = time.monotonic()
            for s in readable:
                if s is self.sock:
                    self._receive(now)
                else:
                    self._control_ready(s, now)
            self._flush_delayed(now)
            self.world.step(now)
            self._telemetry(now)
            # forget clients that went quiet (the fixed target stays)
            for addr, t_seen in list(self._peers.items()):
                if now - t_seen > 10.0:
                    del self._peers[addr]

    def close(self) -> None:
        self.sock.close()
        self._control.close()
        for c in self._control_clients:
            c.close()
