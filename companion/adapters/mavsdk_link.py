"""The companion's link to the autopilot through MAVSDK 4.x (the native binding), for asyncio callers.

What it does, and why it is built this way (../shared/reference/mavsdk-v4.md):
- It uses MAVSDK's callback API, not the asyncio wrappers: the wrappers park a thread of the default executor on
  every call that waits for an ACK, and `destroy()` hangs while such a call is still waiting. Callbacks resolve
  asyncio futures through `call_soon_threadsafe`; every wait has a timeout; pending callbacks are drained before
  MAVSDK is destroyed, and `destroy()` itself runs in a thread with a timeout.
- Telemetry callbacks (C threads) feed the pose buffer and the status snapshot under a lock, independent of the event
  loop. Pose samples are stamped with the autopilot's sampling time mapped onto CLOCK_MONOTONIC (`RemoteClock`),
  the link's liveness with CLOCK_MONOTONIC on arrival.
- The hot setpoint call goes through a dedicated one-thread executor, never the default one.
- Offboard: setpoints are streamed briefly before `start` (PX4's offboardCheck.cpp needs only one younger than
  COM_OF_LOSS_T; a short stream survives a lost datagram and older firmware); the vehicle's flight mode (not
  `is_active()`, which only means "MAVSDK is streaming") decides whether we are in control: the caller commands from
  the switch's ACK, and PX4's 1 Hz heartbeat must show OFFBOARD within `offboard_confirm_s`. When the vehicle leaves
  OFFBOARD (the pilot took over, a failsafe) the link stops commanding, reports an event and never re-enters
  OFFBOARD by itself. A mode chosen by someone else during a start abandons it; if that choice crossed our OFFBOARD
  command in flight, so that ours landed after theirs, the link puts the vehicle in Hold at once.
- Only the control tick sends setpoints once the vehicle is in OFFBOARD. MAVSDK's Offboard plugin re-sends the last
  setpoint at 20 Hz from its own C thread for as long as the process lives, so a companion whose Python threads are
  starved (the whole process held off the CPU, the GIL held) would keep the vehicle flying its last command, past
  PX4's offboard-loss failsafe and out of the geofence (the fault campaign saw it). So the plugin is used for the
  start only (the pre-stream and the mode switch, with MAVSDK's command retries); once the vehicle shows OFFBOARD it
  is destroyed (that stops its re-sending without a mode change) and each setpoint goes out once, as
  SET_POSITION_TARGET_LOCAL_NED through MAVSDK's MavlinkDirect plugin, in exactly the form the Offboard plugin
  sends. A stalled companion then sends nothing, and PX4's COM_OF_LOSS_T failsafe takes over: the safety filter's
  braking budget counts on exactly that second of the last setpoint.
- Watchdog: a thread (so it also works when the event loop itself is frozen) stops commanding when no fresh setpoint
  came for `setpoint_stale_s`. Its last act is a zero-velocity setpoint: PX4 flies the last one it got until its
  failsafe, so the vehicle brakes at once instead of flying a stalled caller's last command on for COM_OF_LOSS_T.
  It waits for a hung setpoint call no longer than a call may take: the trip is reported even then.
- Parameters: `get_params(names)` reads PX4 parameters by name (the pre-flight check uses it). MAVSDK's Param plugin
  has only blocking calls: they run on their own one-thread executor, bounded by a timeout, and count as pending
  calls so close() waits for them.
- MAVSDK errors become LinkError with a one-line reason.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import enum
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action, ActionResult
from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
from mavsdk.plugins.offboard import Offboard, OffboardResult, VelocityBodyYawspeed, VelocityNedYaw
from mavsdk.plugins.param import Param, ParamError, ParamResult
from mavsdk.plugins.telemetry import FlightMode as _MavFlightMode
from mavsdk.plugins.telemetry import LandedState as _MavLandedState
from mavsdk.plugins.telemetry import Telemetry
from numpy.typing import NDArray

from companion.adapters.pose_buffer import PoseBuffer, PoseBufferParams, RemoteClock
from companion.core.types import PursuerState

__all__ = [
    "LandedState",
    "LinkError",
    "LinkEvent",
    "LinkEventKind",
    "LinkParams",
    "LinkStatus",
    "MavsdkLink",
    "OffboardState",
    "Overruled",
    "VehicleMode",
    "route_mavsdk_logs",
]

F64 = NDArray[np.float64]
T = TypeVar("T")


class LinkError(RuntimeError):
    """The autopilot link failed; the message says what and why in one line."""


_log = logging.getLogger("svt.link")


class CommandTimeout(LinkError):
    """A command got no answer: it may still have run (on a lossy link the ACK is what got lost)."""


class Overruled(LinkError):
    """The pilot or a failsafe changed the vehicle's mode while our command was under way: the vehicle is theirs."""


class VehicleMode(enum.Enum):
    """The vehicle's flight mode as MAVSDK reports it."""

    UNKNOWN = "unknown"
    READY = "ready"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    MISSION = "mission"
    RETURN_TO_LAUNCH = "return_to_launch"
    LAND = "land"
    OFFBOARD = "offboard"
    FOLLOW_ME = "follow_me"
    MANUAL = "manual"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    ACRO = "acro"
    STABILIZED = "stabilized"
    RATTITUDE = "rattitude"


class LandedState(enum.Enum):
    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


class OffboardState(enum.Enum):
    IDLE = "idle"  # not commanding
    PRESTREAM = "prestream"  # streaming setpoints before the switch, not yet in OFFBOARD
    COMMANDING = "commanding"
    ENDED = "ended"  # the vehicle left OFFBOARD (pilot, failsafe): we stopped and wait for an explicit restart
    WATCHDOG = "watchdog"  # our caller stalled: we stopped refreshing setpoints


class LinkEventKind(enum.Enum):
    CONNECTED = "connected"
    DISCONNECTED = "disconnected"
    OFFBOARD_STARTED = "offboard_started"
    OFFBOARD_ENDED = "offboard_ended"  # the vehicle left OFFBOARD while we commanded it (or changed mode as we started)
    TAKEOFF_ENDED = "takeoff_ended"  # the vehicle changed mode during our takeoff, or while it held after it
    WATCHDOG_TRIPPED = "watchdog_tripped"


@dataclass(frozen=True)
class LinkEvent:
    t_s: float
    kind: LinkEventKind
    detail: str = ""


@dataclass(frozen=True)
class LinkParams:
    url: str = "udpin://0.0.0.0:14540"  # where PX4 SITL sends; udpout://HOST:PORT to reach a vehicle on PORT
    component: str = "companion"  # MAVLink identity: "companion" (onboard computer) or "gcs"
    connect_timeout_s: float = 10.0
    command_timeout_s: float = 5.0  # a command's ACK (MAVSDK itself gives up after ~2 s and retries)
    prestream_s: float = 1.2  # setpoints before the switch (PX4 needs one; the user guide asks for > 2 Hz for ~1 s)
    prestream_rate_hz: float = 20.0
    offboard_confirm_s: float = 3.0  # after start, the heartbeat must show OFFBOARD within this
    setpoint_stale_s: float = 0.3  # watchdog: no fresh setpoint from the caller for this long -> stop refreshing
    setpoint_call_timeout_s: float = 0.5
    takeoff_timeout_s: float = 30.0
    land_timeout_s: float = 60.0
    close_timeout_s: float = 5.0
    param_timeout_s: float = 10.0  # reading a set of parameters, all together
    pose: PoseBufferParams = field(default_factory=PoseBufferParams)

    def __post_init__(self) -> None:
        if self.component not in ("companion", "gcs"):
            raise ValueError(f"MAVLink component must be 'companion' or 'gcs', got {self.component!r}")
        for name in (
            "connect_timeout_s",
            "command_timeout_s",
            "prestream_s",
            "prestream_rate_hz",
            "offboard_confirm_s",
            "setpoint_stale_s",
            "setpoint_call_timeout_s",
            "takeoff_timeout_s",
            "land_timeout_s",
            "close_timeout_s",
            "param_timeout_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"link {name} must be > 0, got {v}")


@dataclass(frozen=True)
class LinkStatus:
    t_s: float  # when this snapshot was taken
    connected: bool
    armed: bool
    mode: VehicleMode
    landed: LandedState
    in_air: bool
    health_ok: bool  # MAVSDK's is_armable and local position ok
    offboard: OffboardState
    t_last_telemetry_s: float  # arrival of the newest position sample (-inf: none yet)
    battery_fraction: float | None = None  # the autopilot's remaining charge, 0..1 (None: not reported yet)


_MODES = {m.value: m for m in VehicleMode}


# the modes a PX4 takeoff passes through (READY: armed on the ground in an auto mode; UNKNOWN: not a pilot's choice)
_TAKEOFF_MODES = frozenset({VehicleMode.TAKEOFF, VehicleMode.HOLD, VehicleMode.READY, VehicleMode.UNKNOWN})


def _mode_from_mavsdk(m: Any) -> VehicleMode:
    try:
        return _MODES.get(_MavFlightMode(m).name.lower(), VehicleMode.UNKNOWN)
    except ValueError:
        return VehicleMode.UNKNOWN


def _landed_from_mavsdk(s: Any) -> LandedState:
    try:
        return LandedState[_MavLandedState(s).name]
    except (ValueError, KeyError):
        return LandedState.UNKNOWN


_MAVSDK_LOG_LEVELS = (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR)


def route_mavsdk_logs(logger: logging.Logger | None = None) -> None:
    """Send MAVSDK's own log lines (including the autopilot's STATUSTEXTs) to a Python logger instead of stderr.

    Process-wide (MAVSDK has one log sink): call it once at start-up, from the service, not from a library."""
    from mavsdk import log_subscribe

    log = logger or logging.getLogger("mavsdk")

    def sink(level: Any, message: str, file: str | None, line: int) -> bool:
        log.log(_MAVSDK_LOG_LEVELS[min(max(int(level), 0), 3)], "%s", message)
        return True  # handled: MAVSDK does not print it

    log_subscribe(sink)


def _resolve(fut: asyncio.Future[Any], value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


class MavsdkLink:
    def __init__(self, params: LinkParams | None = None) -> None:
        self.params = params or LinkParams()
        self.pose_buffer = PoseBuffer(self.params.pose)
        self._lock = threading.Lock()  # guards everything the C callback threads and the watchdog touch
        self._ob_lock = threading.Lock()  # held around calls into the Offboard plugin and its destruction
        self._loop: asyncio.AbstractEventLoop | None = None
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self._action: Action | None = None
        self._telemetry: Telemetry | None = None
        self._offboard: Offboard | None = None  # for the start only (see the module docstring)
        self._direct: MavlinkDirect | None = None  # every setpoint in OFFBOARD, sent once
        self._target_sysid = 1
        self._t0_boot = time.monotonic()  # our "time since boot" for the setpoints' time_boot_ms, as MAVSDK's
        self._param: Param | None = None
        self._param_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mavsdk-param")
        self._battery: float | None = None
        self._offboard_to_destroy: list[Offboard] = []
        self._setpoint_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mavsdk-setpoint")
        self._pending = 0  # MAVSDK callbacks still outstanding (destroy must wait for them)
        self._connected = False
        self._armed = False
        self._mode = VehicleMode.UNKNOWN
        self._landed = LandedState.UNKNOWN
        self._in_air = False
        self._health_ok = False
        self._t_telemetry = -math.inf
        self._yaw_deg = 0.0
        self._ob_state = OffboardState.IDLE
        self._seen_offboard = False
        self._start_mode = VehicleMode.UNKNOWN
        self._confirm_by_s = math.inf
        self._start_overruled = ""  # the mode the vehicle was switched to during an offboard start
        # from our takeoff until we start OFFBOARD or command a mode: a change to a mode that is not the takeoff's
        # own (TAKEOFF, then Hold) is the pilot's or a failsafe's, and the takeoff is theirs
        self._takeoff_watch = False
        self._takeoff_overruled = ""
        self._t_setpoint = -math.inf
        self._events: deque[LinkEvent] = deque(maxlen=256)
        self._event_signal: asyncio.Event | None = None
        self._watchdog_stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self.setpoints_sent = 0
        self.watchdog_trips = 0

    # --- small helpers -----------------------------------------------------------------------------------------
    def _event(self, kind: LinkEventKind, detail: str = "") -> None:
        """Any thread."""
        self._events.append(LinkEvent(time.monotonic(), kind, detail))
        loop, sig = self._loop, self._event_signal
        if loop is not None and sig is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(sig.set)

    async def _call(self, start: Callable[[Callable[..., None]], None], what: str, timeout_s: float) -> Any:
        """Run a MAVSDK *_async call; its callback's first argument resolves the await."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()

        def done(result: Any, *_: Any) -> None:
            with self._lock:
                self._pending -= 1
            if not loop.is_closed():
                loop.call_soon_threadsafe(_resolve, fut, result)

        with self._lock:
            self._pending += 1
        try:
            start(done)
        except Exception as exc:
            with self._lock:
                self._pending -= 1
            raise LinkError(f"{what}: {exc}") from None
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            raise LinkError(f"{what}: no answer from the autopilot within {timeout_s:.1f} s") from None

    def _require(self, obj: T | None, what: str) -> T:
        if obj is None:
            raise LinkError(f"{what}: not connected")
        return obj

    # --- connection --------------------------------------------------------------------------------------------
    async def connect(self) -> None:
        """Open the connection and wait for the autopilot; raises LinkError on failure or timeout."""
        p = self.params
        self._loop = asyncio.get_running_loop()
        self._event_signal = asyncio.Event()
        comp = ComponentType.COMPANION_COMPUTER if p.component == "companion" else ComponentType.GROUND_STATION
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(comp))
        try:
            self._mavsdk.add_any_connection_with_handle(p.url)
        except Exception as exc:
            raise LinkError(f"cannot open MAVLink connection {p.url!r}: {exc}") from None
        loop = self._loop
        fut: asyncio.Future[Any] = loop.create_future()

        def found(system: Any) -> None:
            if not loop.is_closed():
                loop.call_soon_threadsafe(_resolve, fut, system)

        handle = self._mavsdk.first_autopilot_async(p.connect_timeout_s, found)
        try:
            system = await asyncio.wait_for(fut, p.connect_timeout_s + 1.0)
        except TimeoutError:
            system = None
        finally:
            self._mavsdk.cancel_first_autopilot(handle)
        if system is None:
            raise LinkError(f"no autopilot on {p.url} within {p.connect_timeout_s:.1f} s")
        self._system = system
        self._action = Action(system)
        self._telemetry = Telemetry(system)
        self._offboard = Offboard(system)
        self._direct = MavlinkDirect(system)
        self._target_sysid = int(system.get_system_id())
        self._param = Param(system)
        self._subscribe(system, self._telemetry, self._direct)
        self._connected = True
        self._watchdog = threading.Thread(target=self._watchdog_loop, name="link-watchdog", daemon=True)
        self._watchdog.start()
        self._event(LinkEventKind.CONNECTED, p.url)

    def _subscribe(self, system: Any, tel: Telemetry, direct: MavlinkDirect) -> None:
        """Telemetry callbacks run on MAVSDK's threads: stamp, store, never raise. The pose is stamped with the time
        the autopilot sampled it (its time_boot_ms, `RemoteClock`), not with its arrival: the link's and MAVSDK's
        threads delay samples by a few varying milliseconds, and a turning camera's frames must be paired with the
        attitude they were taken at. MAVSDK's PositionVelocityNed drops LOCAL_POSITION_NED's time_boot_ms, so that
        message is read raw; its EulerAngle keeps ATTITUDE's (timestamp_us)."""
        clock_pv, clock_att = RemoteClock(), RemoteClock()
        sysid = self._target_sysid

        def pos_vel(msg: Any, _: Any = None) -> None:
            t_arrival = time.monotonic()
            try:
                if int(msg.system_id) != sysid:
                    return
                f = json.loads(msg.fields_json)
                p = np.array([f["x"], f["y"], f["z"]], dtype=float)
                v = np.array([f["vx"], f["vy"], f["vz"]], dtype=float)
                t_remote = float(f["time_boot_ms"]) * 1e-3
            except (KeyError, TypeError, ValueError):
                return
            with self._lock:
                self.pose_buffer.add_position_velocity(clock_pv.to_local(t_arrival, t_remote), p, v)
                self._t_telemetry = t_arrival

        def attitude(e: Any, _: Any = None) -> None:
            t_arrival = time.monotonic()
            with self._lock:
                self.pose_buffer.add_attitude(
                    clock_att.to_local(t_arrival, float(e.timestamp_us) * 1e-6),
                    math.radians(e.roll_deg),
                    math.radians(e.pitch_deg),
                    math.radians(e.yaw_deg),
                )
                if math.isfinite(e.yaw_deg):
                    self._yaw_deg = float(e.yaw_deg)

        def armed(a: Any, _: Any = None) -> None:
            with self._lock:
                self._armed = bool(a)

        def landed(s: Any, _: Any = None) -> None:
            with self._lock:
                self._landed = _landed_from_mavsdk(s)

        def in_air(b: Any, _: Any = None) -> None:
            with self._lock:
                self._in_air = bool(b)

        def health(h: Any, _: Any = None) -> None:
            with self._lock:
                self._health_ok = bool(h.is_armable and h.is_local_position_ok)

        def battery(b: Any, _: Any = None) -> None:
            pct = float(b.remaining_percent)
            with self._lock:
                # MAVSDK reports percent (0..100); NaN or out of range: not known
                self._battery = pct / 100.0 if math.isfinite(pct) and 0.0 <= pct <= 100.0 else None

        def flight_mode(m: Any, _: Any = None) -> None:
            mode = _mode_from_mavsdk(m)
            ended = ""
            takeoff_ended = ""
            with self._lock:
                changed = mode is not self._mode
                self._mode = mode
                if self._takeoff_watch and changed and mode not in _TAKEOFF_MODES:
                    self._takeoff_watch = False
                    self._takeoff_overruled = mode.value
                    takeoff_ended = f"{mode.value} during the takeoff"
                if self._ob_state is OffboardState.PRESTREAM and changed and mode is not VehicleMode.OFFBOARD:
                    # the pilot (or a failsafe) chose a mode while we were about to switch: that start is off
                    self._start_overruled = mode.value
                    ended = f"{mode.value} during the offboard start"
                if self._ob_state is OffboardState.COMMANDING:
                    if mode is VehicleMode.OFFBOARD:
                        if not self._seen_offboard:  # the start confirmed: no more re-sending by MAVSDK
                            self._retire_offboard_locked()
                        self._seen_offboard = True
                    elif self._seen_offboard or mode is not self._start_mode:
                        # the pilot or a failsafe took over: stop, and leave the plugin's teardown to the watchdog
                        # thread (destroying a plugin from inside a MAVSDK callback could deadlock)
                        self._ob_state = OffboardState.ENDED
                        self._retire_offboard_locked()
                        ended = mode.value
            if ended:
                self._event(LinkEventKind.OFFBOARD_ENDED, f"vehicle switched to {ended}")
            if takeoff_ended:
                self._event(LinkEventKind.TAKEOFF_ENDED, f"vehicle switched to {takeoff_ended}")

        def connected(c: Any, _: Any = None) -> None:
            with self._lock:
                was, self._connected = self._connected, bool(c)
            if was != bool(c):
                self._event(LinkEventKind.CONNECTED if c else LinkEventKind.DISCONNECTED)

        direct.subscribe_message("LOCAL_POSITION_NED", pos_vel)
        tel.subscribe_attitude_euler(attitude)
        tel.subscribe_armed(armed)
        tel.subscribe_landed_state(landed)
        tel.subscribe_in_air(in_air)
        tel.subscribe_health(health)
        tel.subscribe_flight_mode(flight_mode)
        tel.subscribe_battery(battery)
        system.subscribe_is_connected(connected)

    # --- status ------------------------------------------------------------------------------------------------
    def status(self) -> LinkStatus:
        with self._lock:
            return LinkStatus(
                time.monotonic(),
                self._connected,
                self._armed,
                self._mode,
                self._landed,
                self._in_air,
                self._health_ok,
                self._ob_state,
                self._t_telemetry,
                self._battery,
            )

    def pose_at(self, t_s: float) -> PursuerState | None:
        with self._lock:
            return self.pose_buffer.pose_at(t_s)

    def latest_pose(self) -> PursuerState | None:
        with self._lock:
            return self.pose_buffer.latest()

    def drain_events(self) -> list[LinkEvent]:
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    async def next_event(self, timeout_s: float) -> LinkEvent | None:
        """The oldest undrained event, waiting up to timeout_s; None on timeout."""
        deadline = time.monotonic() + timeout_s
        while not self._events:
            sig = self._event_signal
            remaining = deadline - time.monotonic()
            if sig is None or remaining <= 0:
                return None
            sig.clear()
            if self._events:
                break
            try:
                await asyncio.wait_for(sig.wait(), remaining)
            except TimeoutError:
                return None
        return self._events.popleft()

    async def wait_until(self, pred: Callable[[LinkStatus], bool], timeout_s: float, what: str) -> LinkStatus:
        """Poll the status until pred holds; LinkError naming `what` on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if pred(st):
                return st
            if time.monotonic() > deadline:
                raise LinkError(
                    f"{what}: not reached within {timeout_s:.1f} s (mode {st.mode.value}, armed {st.armed}, "
                    f"landed {st.landed.value})"
                )
            await asyncio.sleep(0.02)

    # --- actions -----------------------------------------------------------------------------------------------
    async def _action_call(self, name: str, timeout_s: float | None = None) -> None:
        action = self._require(self._action, name)
        result = await self._call(
            getattr(action, f"{name}_async"), f"{name}", timeout_s or self.params.command_timeout_s
        )
        if result == ActionResult.TIMEOUT:
            raise CommandTimeout(f"{name}: no answer from the autopilot (TIMEOUT)")
        if result != ActionResult.SUCCESS:
            raise LinkError(f"{name} refused by the autopilot: {ActionResult(result).name}")

    async def _confirmed_call(self, name: str, pred: Callable[[LinkStatus], bool], timeout_s: float) -> None:
        """A command whose effect telemetry shows: an unanswered one counts if the vehicle then shows the effect."""
        try:
            await self._action_call(name)
        except CommandTimeout as e:
            _log.warning("%s; checking the vehicle's state instead", e)
            if not pred(self.status()):
                try:
                    await self.wait_until(pred, timeout_s, name)
                except LinkError:
                    raise e from None

    async def arm(self) -> None:
        await self._confirmed_call("arm", lambda s: s.armed, self.params.command_timeout_s)
        await self.wait_until(lambda s: s.armed, self.params.command_timeout_s, "arm")

    async def disarm(self) -> None:
        await self._action_call("disarm")

    async def set_takeoff_altitude(self, alt_m: float) -> None:
        """MIS_TAKEOFF_ALT (metres above home), through MAVSDK's parameter protocol."""
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise LinkError(f"takeoff altitude must be > 0 m, got {alt_m}")
        action = self._require(self._action, "set takeoff altitude")
        result = await self._call(
            lambda cb: action.set_takeoff_altitude_async(float(alt_m), cb),
            "set takeoff altitude",
            self.params.command_timeout_s,
        )
        if result != ActionResult.SUCCESS:
            raise LinkError(f"set takeoff altitude refused by the autopilot: {ActionResult(result).name}")

    async def takeoff_altitude(self) -> float:
        """The autopilot's MIS_TAKEOFF_ALT, metres."""
        action = self._require(self._action, "get takeoff altitude")
        box: list[float] = []

        def start(cb: Callable[..., None]) -> None:
            def got(result: Any, alt: Any, *_: Any) -> None:
                box.append(float(alt))
                cb(result)

            action.get_takeoff_altitude_async(got)

        result = await self._call(start, "get takeoff altitude", self.params.command_timeout_s)
        if result != ActionResult.SUCCESS or not box:
            raise LinkError(f"get takeoff altitude failed: {ActionResult(result).name}")
        return box[0]

    def _read_params_blocking(self, param: Param, names: Sequence[str]) -> dict[str, float]:
        """On the param thread. A PX4 parameter is INT32 or REAL32: try float, and int on WRONG_TYPE."""
        out: dict[str, float] = {}
        try:
            for name in names:
                try:
                    out[name] = float(param.get_param_float(name))
                except ParamError as e:
                    if e.result != ParamResult.WRONG_TYPE:
                        continue  # not there, or no answer: left out, the caller names it missing
                    try:
                        out[name] = float(param.get_param_int(name))
                    except ParamError:
                        continue
        finally:
            with self._lock:
                self._pending -= 1
        return out

    async def get_params(self, names: Sequence[str], timeout_s: float | None = None) -> dict[str, float]:
        """The autopilot's parameters by name (INT32 ones as whole floats). A name the autopilot does not answer is
        left out of the result; LinkError if not connected or the whole read takes longer than timeout_s."""
        param = self._require(self._param, "get parameters")
        timeout = timeout_s or self.params.param_timeout_s
        loop = asyncio.get_running_loop()
        with self._lock:
            self._pending += 1
        fut = loop.run_in_executor(self._param_pool, self._read_params_blocking, param, list(names))
        try:
            return await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            raise LinkError(f"get parameters: no complete answer within {timeout:.1f} s") from None

    async def takeoff(self, wait: bool = True) -> None:
        """Take off to the autopilot's takeoff altitude (MIS_TAKEOFF_ALT); with wait, until it holds there.

        If the vehicle is switched to another mode meanwhile (the pilot or a failsafe: anything but TAKEOFF and
        Hold), or later while it holds, before we start OFFBOARD or command a mode, a TAKEOFF_ENDED event says so,
        and a takeoff still under way raises Overruled: the vehicle is theirs, and nothing may put it in Hold."""
        with self._lock:
            self._takeoff_watch, self._takeoff_overruled = True, ""
        await self._confirmed_call(
            "takeoff",
            lambda s: s.in_air or s.mode is VehicleMode.TAKEOFF or self._overruled_takeoff() != "",
            self.params.command_timeout_s,
        )
        if wait:
            await self.wait_until(
                lambda s: (
                    (s.in_air and s.landed is LandedState.IN_AIR and s.mode is VehicleMode.HOLD)
                    or self._overruled_takeoff() != ""
                ),
                self.params.takeoff_timeout_s,
                "takeoff",
            )
        overruled = self._overruled_takeoff()
        if overruled:
            raise Overruled(f"takeoff: the vehicle was switched to {overruled} during it (the pilot or a failsafe)")

    def _overruled_takeoff(self) -> str:
        with self._lock:
            return self._takeoff_overruled

    def stop_commanding(self) -> None:
        """Stop sending setpoints and leave the vehicle's mode to whoever changed it (the pilot, a failsafe)."""
        self._stop_commanding(OffboardState.IDLE)

    async def hold(self) -> None:
        """Stop commanding and put the vehicle in Hold (PX4 AUTO.LOITER), waiting until it shows Hold."""
        self._stop_commanding(OffboardState.IDLE)
        await self._confirmed_call("hold", lambda s: s.mode is VehicleMode.HOLD, self.params.command_timeout_s)
        await self.wait_until(lambda s: s.mode is VehicleMode.HOLD, self.params.command_timeout_s, "hold")

    async def land(self, wait: bool = True) -> None:
        """Land; with wait, until the autopilot has disarmed on the ground. Ends our offboard control."""
        self._stop_commanding(OffboardState.IDLE)
        await self._confirmed_call(
            "land",
            lambda s: s.mode is VehicleMode.LAND or s.landed is LandedState.ON_GROUND,
            self.params.command_timeout_s,
        )
        if wait:
            await self.wait_until(
                lambda s: s.landed is LandedState.ON_GROUND and not s.armed, self.params.land_timeout_s, "land"
            )

    # --- offboard ----------------------------------------------------------------------------------------------
    def _retire_offboard_locked(self) -> None:
        """Caller holds the lock. Queue the plugin for destruction (that stops MAVSDK's re-sending)."""
        if self._offboard is not None:
            self._offboard_to_destroy.append(self._offboard)
            self._offboard = None

    def _stop_commanding(self, state: OffboardState) -> None:
        with self._lock:
            if self._ob_state in (OffboardState.PRESTREAM, OffboardState.COMMANDING):
                self._retire_offboard_locked()
            self._ob_state = state
            self._takeoff_watch = False  # a mode we command (Hold, Land) or leave to others ends the watch

    def _setpoint_message(self, sp: VelocityNedYaw | VelocityBodyYawspeed) -> MavlinkMessage:
        """The SET_POSITION_TARGET_LOCAL_NED that MAVSDK's Offboard plugin sends for this setpoint (frame and type
        mask as in ../shared/reference/mavsdk-v4.md): velocity and yaw in LOCAL_NED, or velocity and yaw rate in
        BODY_NED; positions and accelerations ignored."""
        if isinstance(sp, VelocityNedYaw):
            frame, mask, v = 1, 2503, (sp.north_m_s, sp.east_m_s, sp.down_m_s)
            yaw, yaw_rate = math.radians(sp.yaw_deg), 0.0
        else:
            frame, mask, v = 8, 1479, (sp.forward_m_s, sp.right_m_s, sp.down_m_s)
            yaw, yaw_rate = 0.0, math.radians(sp.yawspeed_deg_s)
        fields = {
            "time_boot_ms": int((time.monotonic() - self._t0_boot) * 1000.0) & 0xFFFFFFFF,
            "target_system": self._target_sysid,
            "target_component": 1,
            "coordinate_frame": frame,
            "type_mask": mask,
            "x": 0.0, "y": 0.0, "z": 0.0, "vx": v[0], "vy": v[1], "vz": v[2],
            "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": yaw, "yaw_rate": yaw_rate,
        }  # fmt: skip
        return MavlinkMessage(
            message_name="SET_POSITION_TARGET_LOCAL_NED",
            target_system_id=self._target_sysid,
            target_component_id=1,
            fields_json=json.dumps(fields),
        )

    def _send_locked(self, sp: VelocityNedYaw | VelocityBodyYawspeed) -> OffboardResult:
        """Runs on the setpoint thread. The C call happens under the plugin lock only, never under the state lock
        that MAVSDK's callback threads take, so the two can never wait on each other. Until the vehicle shows
        OFFBOARD the Offboard plugin carries the setpoint (it streams it for the start); after that it goes out once."""
        with self._ob_lock:
            with self._lock:
                ob, state = self._offboard, self._ob_state
                direct = self._direct if ob is None and state is OffboardState.COMMANDING else None
                if state not in (OffboardState.PRESTREAM, OffboardState.COMMANDING) or (ob is None and direct is None):
                    return OffboardResult.NO_SETPOINT_SET
            try:
                if direct is not None:
                    direct.send_message(self._setpoint_message(sp))
                elif isinstance(sp, VelocityNedYaw):
                    self._require(ob, "setpoint").set_velocity_ned(sp)
                else:
                    self._require(ob, "setpoint").set_velocity_body(sp)
            except Exception as exc:  # OffboardError, MavlinkDirectError
                raise LinkError(f"setpoint: {exc}") from None
        with self._lock:
            self._t_setpoint = time.monotonic()
            self.setpoints_sent += 1
        return OffboardResult.SUCCESS

    async def _send(self, sp: VelocityNedYaw | VelocityBodyYawspeed) -> bool:
        loop = asyncio.get_running_loop()
        try:
            fut = loop.run_in_executor(self._setpoint_pool, self._send_locked, sp)
            result = await asyncio.wait_for(fut, self.params.setpoint_call_timeout_s)
        except TimeoutError:
            raise LinkError(
                f"setpoint: MAVSDK did not take it within {self.params.setpoint_call_timeout_s} s"
            ) from None
        return bool(result == OffboardResult.SUCCESS)

    async def start_offboard(self, v0_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Stream v0 for prestream_s and switch to OFFBOARD; on the autopilot's ACK the caller commands. The vehicle
        must show OFFBOARD (its heartbeat, 1 Hz on PX4) within offboard_confirm_s, else the link stops commanding
        and reports OFFBOARD_ENDED; until it does, MAVSDK's plugin still carries (and re-sends) the setpoints.

        Always an explicit call: after the pilot or a failsafe ended OFFBOARD, or the watchdog tripped, only
        calling this again resumes control. If the vehicle changes mode during the pre-stream (the pilot took it,
        maybe after this start was asked for), the start is abandoned with a LinkError and an OFFBOARD_ENDED event."""
        p = self.params
        if not all(math.isfinite(v) for v in v0_ned_m_s):
            raise LinkError("start_offboard: the initial setpoint must be finite")
        system = self._require(self._system, "start_offboard")
        with self._lock:
            ob_new = None if self._offboard is not None else system
        fresh = Offboard(ob_new) if ob_new is not None else None  # outside the lock: a call into MAVSDK
        with self._lock:
            if self._offboard is None:
                self._offboard = fresh
            elif fresh is not None:
                self._offboard_to_destroy.append(fresh)
            self._ob_state = OffboardState.PRESTREAM
            self._seen_offboard = False
            self._start_overruled = ""
            self._takeoff_watch = False  # from here the pre-stream's own check sees a change of mode
            yaw = self._yaw_deg
        sp = VelocityNedYaw(*v0_ned_m_s, yaw)
        t_end = time.monotonic() + p.prestream_s
        while time.monotonic() < t_end:
            if not await self._send(sp):
                raise LinkError("start_offboard: streaming was interrupted")
            await asyncio.sleep(1.0 / p.prestream_rate_hz)
        with self._lock:
            ob, overruled = self._offboard, self._start_overruled
        if overruled:
            # A start that was asked for before the pilot took over must not take the vehicle back from them.
            self._stop_commanding(OffboardState.IDLE)
            raise Overruled(f"offboard start abandoned: the vehicle switched to {overruled} meanwhile")
        if ob is None:
            raise LinkError("start_offboard: streaming was interrupted")
        result = await self._call(ob.start_async, "offboard start", p.command_timeout_s)
        with self._lock:
            overruled = self._start_overruled
        if overruled:
            await self._give_back(overruled, result == OffboardResult.SUCCESS)
        if result != OffboardResult.SUCCESS:
            self._stop_commanding(OffboardState.IDLE)
            raise LinkError(f"offboard start refused by the autopilot: {OffboardResult(result).name}")
        with self._lock:
            # PX4 ACKs the switch once made (commander), but shows the new mode only in its next HEARTBEAT, sent at
            # a constant 1 Hz (mavlink_main.cpp): up to a second later. The caller's tick takes over now; the
            # heartbeat confirms it (the mode callback), or the watchdog thread ends the start at _confirm_by_s.
            self._ob_state = OffboardState.COMMANDING
            self._start_mode = self._mode  # what a heartbeat sent before the switch still shows
            self._seen_offboard = self._mode is VehicleMode.OFFBOARD
            self._confirm_by_s = time.monotonic() + p.offboard_confirm_s
            self._t_setpoint = time.monotonic()  # the start's own stream counts: the tick's first is due now
            if self._seen_offboard:
                self._retire_offboard_locked()  # only the tick sends from here on (the module docstring)
        self._event(LinkEventKind.OFFBOARD_STARTED)

    async def _give_back(self, overruled: str, accepted: bool) -> None:
        """The pilot (or a failsafe) chose a mode while our OFFBOARD command was in flight. If theirs reached the
        vehicle first, ours landed after it and took the vehicle from them: it then shows OFFBOARD after their mode,
        and we put it in Hold at once (their mode is theirs to choose again). If ours came first, their mode stands.
        Either way the start is abandoned."""
        self._stop_commanding(OffboardState.IDLE)
        if accepted:
            try:
                await self.wait_until(lambda s: s.mode is VehicleMode.OFFBOARD, self.params.offboard_confirm_s, "")
            except LinkError:
                pass  # their mode stood
            else:
                try:
                    await self.hold()
                except LinkError as e:
                    raise Overruled(
                        f"offboard start abandoned: the vehicle switched to {overruled} meanwhile, then to OFFBOARD "
                        f"by our late start, and Hold failed: {e}"
                    ) from None
                raise Overruled(
                    f"offboard start abandoned: the vehicle switched to {overruled} meanwhile; our late start took "
                    "it to OFFBOARD after that, so it is in Hold now"
                )
        raise Overruled(f"offboard start abandoned: the vehicle switched to {overruled} meanwhile")

    def _check_finite(self, *xs: float) -> None:
        if not all(math.isfinite(x) for x in xs):
            raise LinkError("setpoint contains NaN or infinity: not sent")

    async def set_velocity_ned(self, v_ned_m_s: F64 | tuple[float, float, float], yaw_rad: float | None = None) -> bool:
        """One control tick's velocity in NED. False (nothing sent) when we are not commanding the vehicle."""
        n, e, d = (float(x) for x in v_ned_m_s)
        with self._lock:
            yaw_deg = self._yaw_deg if yaw_rad is None else math.degrees(yaw_rad)
        self._check_finite(n, e, d, yaw_deg)
        return await self._send(VelocityNedYaw(n, e, d, yaw_deg))

    async def set_velocity_body(self, v_frd_m_s: F64 | tuple[float, float, float], yawspeed_rad_s: float = 0.0) -> bool:
        """Velocity in the body frame (forward, right, down; PX4 rotates it by the heading only)."""
        f, r, d = (float(x) for x in v_frd_m_s)
        self._check_finite(f, r, d, yawspeed_rad_s)
        return await self._send(VelocityBodyYawspeed(f, r, d, math.degrees(yawspeed_rad_s)))

    @property
    def commanding(self) -> bool:
        with self._lock:
            return self._ob_state is OffboardState.COMMANDING

    # --- watchdog ----------------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _plugin_lock_bounded(self) -> Iterator[bool]:
        """The plugin lock, waited for no longer than a setpoint call may take; yields whether it was taken. A call
        stuck in MAVSDK holds it: the watchdog must still trip and report (and the service hold) meanwhile."""
        got = self._ob_lock.acquire(timeout=self.params.setpoint_call_timeout_s)
        try:
            yield got
        finally:
            if got:
                self._ob_lock.release()

    def _watchdog_loop(self) -> None:
        stale_s = self.params.setpoint_stale_s
        while not self._watchdog_stop.wait(0.02):
            tripped = False
            unconfirmed = False
            brake: Any = None
            with self._lock:
                if (
                    self._ob_state is OffboardState.COMMANDING
                    and not self._seen_offboard
                    and time.monotonic() > self._confirm_by_s
                ):
                    # the vehicle never showed OFFBOARD after the start: stop, as when it leaves OFFBOARD
                    self._ob_state = OffboardState.ENDED
                    self._retire_offboard_locked()
                    unconfirmed = True
                if (
                    self._ob_state is OffboardState.COMMANDING
                    and time.monotonic() - self._t_setpoint > stale_s
                    and (self._offboard is not None or self._direct is not None)
                ):
                    brake, yaw_deg = self._offboard or self._direct, self._yaw_deg
                    self._ob_state = OffboardState.WATCHDOG
                    self._retire_offboard_locked()
                    self.watchdog_trips += 1
                    tripped = True
                doomed, self._offboard_to_destroy = self._offboard_to_destroy, []
            brake_failed = ""
            if brake is not None:
                # PX4 flies the last setpoint until COM_OF_LOSS_T runs out: make it zero velocity, so that a stalled
                # caller's last command (towards a wall, say) is not flown on blind for another second
                zero = VelocityNedYaw(0.0, 0.0, 0.0, yaw_deg)
                with self._plugin_lock_bounded() as got:
                    if not got:
                        brake_failed = "; the zero-velocity brake was not sent: a setpoint call into MAVSDK hangs"
                    else:
                        try:
                            if isinstance(brake, Offboard):
                                brake.set_velocity_ned(zero)
                            else:
                                brake.send_message(self._setpoint_message(zero))
                        except Exception as exc:  # said in the event: PX4's COM_OF_LOSS_T failsafe is all there is
                            brake_failed = f"; the zero-velocity brake failed: {exc or type(exc).__name__}"
            for i, ob in enumerate(doomed):
                with self._plugin_lock_bounded() as got:
                    if not got:
                        with self._lock:  # the call in flight still uses them: destroy them on a later round
                            self._offboard_to_destroy[:0] = doomed[i:]
                        break
                    ob.destroy()  # stops MAVSDK's 20 Hz re-sending, without a mode change
            if unconfirmed:
                self._event(
                    LinkEventKind.OFFBOARD_ENDED,
                    f"the vehicle did not show OFFBOARD within {self.params.offboard_confirm_s:.1f} s of the start",
                )
            if tripped:
                why = f"no setpoint for {stale_s:.2f} s: stopped refreshing{brake_failed}"
                if brake_failed:
                    _log.warning("watchdog: %s", why)
                self._event(LinkEventKind.WATCHDOG_TRIPPED, why)

    # --- shutdown ----------------------------------------------------------------------------------------------
    async def close(self) -> None:
        """Stop commanding, let pending MAVSDK calls finish, then destroy MAVSDK (in a thread, with a timeout)."""
        p = self.params
        self._stop_commanding(OffboardState.IDLE)
        deadline = time.monotonic() + p.close_timeout_s
        while True:
            with self._lock:
                pending = self._pending
            if pending <= 0 or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.05)
        self._watchdog_stop.set()
        if self._watchdog is not None:
            await asyncio.to_thread(self._watchdog.join, 1.0)
            self._watchdog = None
        with self._lock:
            doomed, self._offboard_to_destroy = self._offboard_to_destroy, []
            plugins: list[Offboard | MavlinkDirect] = [*doomed]
            for plugin in (self._offboard, self._direct):
                if plugin is not None:
                    plugins.append(plugin)
            self._offboard = self._direct = None
        self._setpoint_pool.shutdown(wait=False)
        self._param_pool.shutdown(wait=False)
        md, self._mavsdk = self._mavsdk, None
        self._action = self._telemetry = None
        self._param = None
        self._system = None
        if md is None and not plugins:
            return
        done = threading.Event()

        def destroy() -> None:
            # the plugins too, off the event loop: a destroy that waits on a call MAVSDK never finishes blocks in C,
            # where nothing (not even a signal) reaches the thread
            for plugin in plugins:
                with self._ob_lock:
                    plugin.destroy()
            if md is not None:
                md.destroy()
            done.set()

        threading.Thread(target=destroy, name="mavsdk-destroy", daemon=True).start()
        if not await asyncio.to_thread(done.wait, max(0.1, deadline - time.monotonic() + 2.0)):
            raise LinkError("MAVSDK did not shut down in time (a call was still pending)")
