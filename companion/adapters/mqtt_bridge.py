"""MQTT bridge (aiomqtt 2.x): status, events, availability and commands under {prefix}/{vehicle_id}/.

Topics (payloads: companion/schemas/*.json, docs/mqtt.md):
- ``status``        JSON snapshot at mqtt.status_rate_hz, QoS 0 (a late status is worthless; the next one replaces it)
- ``event``         JSON events (mode switches, failsafes, errors), QoS 1
- ``availability``  retained ``online`` once connected; the retained last will ``offline`` covers a crash or a lost
                    link, and a clean stop publishes ``offline`` itself
- ``cmd``           commands in, QoS 1; each one is answered on ``cmd/ack``. With mqtt.commands_enabled = false the
                    bridge still answers, with an error ack, and never passes the command on. At most
                    COMMAND_BURST commands at once and COMMAND_RATE_HZ on average are handled; the rest are dropped
                    unread (no ack) and counted, so that a flood cannot take the CPU the control tick needs.

The caller never waits for the broker: `post_event` is a plain function that appends to a bounded buffer (the oldest
event is dropped and counted when full), and the status comes from a callable the bridge polls. Everything that
talks to the broker runs in `run()`'s tasks with a timeout on every await, and reconnects with exponential back-off
when the broker is absent, goes away or stalls. Call `post_event` from the event loop's thread.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import errno
import json
import logging
import math
import socket
import ssl
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import aiomqtt

from companion.adapters.aio import check_cancelled
from companion.core.events import Event, Scalar

__all__ = [
    "BridgeSettings",
    "BridgeStats",
    "CommandDesk",
    "MqttBridge",
    "StatusSnapshot",
    "StatusSource",
    "Topics",
    "event_payload",
]

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]


def event_payload(ev: Event, dropped_before: int = 0) -> dict[str, object]:
    doc: dict[str, object] = {
        "t_s": _num(ev.t_s),
        "kind": ev.kind.value,
        "message": ev.message[:1024],
        "data": {k: _scalar(v) for k, v in ev.data},
    }
    if dropped_before:
        doc["dropped_before"] = dropped_before
    return doc


_LoopHandler = Callable[[asyncio.AbstractEventLoop, dict[str, object]], object]


def _loop_exception_handler(previous: _LoopHandler | None) -> _LoopHandler:
    """aiomqtt asks the loop to watch paho's socket from paho's thread (`call_soon_threadsafe(loop.add_writer, fd,
    ...)`); when the broker goes away in between, the socket is closed before the loop runs that call, and asyncio
    logs the EBADF with a traceback although nothing is wrong: the session ends and reconnects as usual. That one
    case becomes a warning line; everything else goes on to the previous (default) handler."""

    def handler(loop: asyncio.AbstractEventLoop, context: dict[str, object]) -> object:
        exc, handle = context.get("exception"), context.get("handle")
        callback = getattr(handle, "_callback", None)  # asyncio.Handle keeps no public accessor for it
        if (
            isinstance(exc, OSError)
            and exc.errno == errno.EBADF
            and getattr(callback, "__self__", None) is loop
            and getattr(callback, "__name__", "") in ("add_writer", "add_reader")
        ):
            log.warning("mqtt: the broker's socket closed before the loop could watch it (%s); reconnecting", exc)
            return None
        if previous is not None:
            return previous(loop, context)
        loop.default_exception_handler(context)
        return None

    return handler


@dataclass(frozen=True)
class StatusSnapshot:
    """What the service reports at status rate. Vectors with any NaN are reported as null (unknown)."""

    t_s: float
    state: str | enum.Enum  # the supervisor's state
    mode: str | enum.Enum  # the tracker's Mode
    visible: bool
    target_ned_m: Sequence[float] | None
    pursuer_ned_m: Sequence[float] | None
    setpoint_ned_m_s: Sequence[float] | None
    ftv: float | None
    armed: bool | None = None
    flight_mode: str | None = None
    frame_rate_hz: float | None = None
    tick_rate_hz: float | None = None
    battery_fraction: float | None = None

    def to_payload(self) -> dict[str, object]:
        return {
            "t_s": _num(self.t_s),
            "state": _text(self.state),
            "mode": _text(self.mode),
            "visible": bool(self.visible),
            "target_ned_m": _vec(self.target_ned_m),
            "pursuer_ned_m": _vec(self.pursuer_ned_m),
            "setpoint_ned_m_s": _vec(self.setpoint_ned_m_s),
            "ftv": _num(self.ftv),
            "armed": self.armed,
            "flight_mode": self.flight_mode,
            "frame_rate_hz": _num(self.frame_rate_hz),
            "tick_rate_hz": _num(self.tick_rate_hz),
            "battery_fraction": _num(self.battery_fraction),
        }


def _text(v: str | enum.Enum) -> str:
    return str(v.value) if isinstance(v, enum.Enum) else str(v)


def _num(x: float | None) -> float | None:
    if x is None:
        return None
    f = float(x)
    return f if math.isfinite(f) else None


def _scalar(v: Scalar) -> Scalar:
    return _num(v) if isinstance(v, float) else v


def _vec(v: Sequence[float] | None) -> list[float] | None:
    if v is None:
        return None
    xs = [float(x) for x in v]
    return xs if len(xs) == 3 and all(math.isfinite(x) for x in xs) else None


StatusSource = Callable[[], StatusSnapshot | None]


class BridgeSettings(Protocol):
    """What the bridge reads of its settings (the service passes its validated `mqtt` section)."""

    @property
    def host(self) -> str: ...
    @property
    def port(self) -> int: ...
    @property
    def prefix(self) -> str: ...
    @property
    def client_id(self) -> str: ...
    @property
    def username(self) -> str: ...
    @property
    def status_rate_hz(self) -> float: ...
    @property
    def keepalive_s(self) -> int: ...
    @property
    def timeout_s(self) -> float: ...
    @property
    def reconnect_min_s(self) -> float: ...
    @property
    def reconnect_max_s(self) -> float: ...
    @property
    def event_queue_size(self) -> int: ...


class CommandDesk(Protocol):
    """Who answers commands: the bridge hands over the raw payload and publishes the ack it is given."""

    async def answer(self, payload: bytes, retained: bool) -> tuple[str | None, str | None]:
        """(command id or None, None if accepted else the error for the ack)."""
        ...

    def ack(self, command_id: str | None, error: str | None) -> bytes: ...


@dataclass(frozen=True)
class Topics:
    status: str
    event: str
    availability: str
    cmd: str
    ack: str

    @staticmethod
    def for_vehicle(prefix: str, vehicle_id: str) -> Topics:
        base = f"{prefix}/{vehicle_id}"
        return Topics(f"{base}/status", f"{base}/event", f"{base}/availability", f"{base}/cmd", f"{base}/cmd/ack")


@dataclass(frozen=True)
class BridgeStats:
    connected: bool
    connects: int  # successful connections so far
    connect_failures: int
    status_sent: int
    events_sent: int
    events_dropped: int  # dropped because the buffer was full
    events_pending: int
    commands_accepted: int
    commands_rejected: int
    last_error: str
    commands_dropped: int = 0  # over the rate limit: not read, not answered


@dataclass
class _Counters:
    connected: bool = False
    connects: int = 0
    connect_failures: int = 0
    status_sent: int = 0
    events_sent: int = 0
    events_dropped: int = 0
    commands_accepted: int = 0
    commands_rejected: int = 0
    commands_dropped: int = 0
    last_error: str = ""
    dropped_unreported: int = field(default=0)


async def _wait_for_event(event: asyncio.Event, timeout_s: float) -> None:
    """Wait until `event` is set or `timeout_s` passed, without wait_for's cancellation race."""
    waiter = asyncio.ensure_future(event.wait())
    try:
        await asyncio.wait({waiter}, timeout=timeout_s)
    finally:
        waiter.cancel()


async def _stop_tasks(tasks: Sequence[asyncio.Future[None]], timeout_s: float = 2.0) -> None:
    """Cancel tasks and wait for them, cancelling again if one swallowed the request (see aio.check_cancelled)."""
    deadline = time.monotonic() + timeout_s
    pending = {t for t in tasks if not t.done()}
    while pending and time.monotonic() < deadline:
        for t in pending:
            t.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.1)
    for t in tasks:
        if t.done() and not t.cancelled():
            t.exception()  # retrieved: no "exception was never retrieved" noise
    if pending:
        log.error("mqtt: %d task(s) did not stop within %.1f s", len(pending), timeout_s)


# A ground station sends a command now and then; a flood (a stuck client, an attack) must not starve the control tick
COMMAND_RATE_HZ = 10.0
COMMAND_BURST = 20


class MqttBridge:
    """Owns the broker connection. Create it at start-up, run `run()` as a task, feed it with `post_event`."""

    def __init__(
        self,
        cfg: BridgeSettings,
        vehicle_id: str,
        status_source: StatusSource,
        commands: CommandDesk | None = None,
        *,
        password: str | None = None,
        ssl_context: ssl.SSLContext | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not cfg.host:
            raise ValueError("MqttBridge needs mqtt.host (empty means: run without MQTT)")
        self._cfg = cfg
        self._vehicle_id = vehicle_id
        self.topics = Topics.for_vehicle(cfg.prefix, vehicle_id)
        self._status_source = status_source
        self._commands = commands
        self._password = password
        self._ssl = ssl_context
        self._clock = clock
        self._events: collections.deque[Event] = collections.deque(maxlen=cfg.event_queue_size)
        self._wake = asyncio.Event()
        self._n = _Counters()
        self._connected_once = asyncio.Event()
        self._tokens = float(COMMAND_BURST)
        self._t_tokens = clock()
        self._t_drop_logged = -math.inf

    # --- the caller's side: never blocks -----------------------------------------------------------------------
    def post_event(self, event: Event) -> bool:
        """Queue an event for publishing; False when the buffer was full and the oldest event was dropped."""
        full = len(self._events) == self._events.maxlen
        if full:
            self._n.events_dropped += 1
            self._n.dropped_unreported += 1
        self._events.append(event)
        self._wake.set()
        return not full

    def stats(self) -> BridgeStats:
        n = self._n
        return BridgeStats(
            connected=n.connected,
            connects=n.connects,
            connect_failures=n.connect_failures,
            status_sent=n.status_sent,
            events_sent=n.events_sent,
            events_dropped=n.events_dropped,
            events_pending=len(self._events),
            commands_accepted=n.commands_accepted,
            commands_rejected=n.commands_rejected,
            last_error=n.last_error,
            commands_dropped=n.commands_dropped,
        )

    async def wait_connected(self, timeout_s: float) -> bool:
        """True once the bridge has been connected at least once (for start-up logs and tests)."""
        try:
            await asyncio.wait_for(self._connected_once.wait(), timeout_s)
        except asyncio.TimeoutError:
            return False
        return True

    # --- the broker's side -------------------------------------------------------------------------------------
    async def run(self) -> None:
        """Connect, serve, reconnect with back-off; returns only by cancellation."""
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(_loop_exception_handler(loop.get_exception_handler()))
        backoff = self._cfg.reconnect_min_s
        while True:
            check_cancelled()
            connects_before = self._n.connects
            try:
                await self._session()
            except (aiomqtt.MqttError, OSError, asyncio.TimeoutError) as e:
                self._n.last_error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                if self._n.connects == connects_before:
                    self._n.connect_failures += 1
                log.warning("mqtt: %s; retrying in %.2f s", self._n.last_error, backoff)
            except Exception as e:  # a bug here must not end the service's task group: report it, reconnect
                self._n.last_error = f"{type(e).__name__}: {e}"
                log.exception("mqtt: session failed; retrying in %.2f s", backoff)
            finally:
                self._n.connected = False
            if self._n.connects > connects_before:
                backoff = self._cfg.reconnect_min_s  # it worked for a while: start the back-off again
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2.0, self._cfg.reconnect_max_s)

    def _client(self) -> aiomqtt.Client:
        cfg = self._cfg
        return aiomqtt.Client(
            cfg.host,
            cfg.port,
            username=cfg.username or None,
            password=self._password,
            identifier=cfg.client_id or f"svt-companion-{self._vehicle_id}",
            will=aiomqtt.Will(self.topics.availability, b"offline", qos=1, retain=True),
            tls_context=self._ssl,
            keepalive=cfg.keepalive_s,
            timeout=cfg.timeout_s,
            clean_session=True,  # no queued commands from an earlier session are replayed
            # Nagle + delayed ACK would add ~40 ms to every QoS 1 exchange (acks, events).
            socket_options=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),),
        )

    async def _session(self) -> None:
        cfg = self._cfg
        client = self._client()
        # The TCP connect runs in an executor thread inside aiomqtt; bound the whole handshake.
        await asyncio.wait_for(client.__aenter__(), cfg.timeout_s + 1.0)
        try:
            self._n.connects += 1
            await client.publish(self.topics.availability, b"online", qos=1, retain=True, timeout=cfg.timeout_s)
            await client.subscribe(self.topics.cmd, qos=1, timeout=cfg.timeout_s)
            # Connected = online announced and listening for commands.
            self._n.connected = True
            self._connected_once.set()
            log.info("mqtt: connected to %s:%d", cfg.host, cfg.port)
            tasks = [
                asyncio.ensure_future(self._status_loop(client)),
                asyncio.ensure_future(self._event_loop(client)),
                asyncio.ensure_future(self._command_loop(client)),
            ]
            try:
                done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
                failed = [t.exception() for t in done if not t.cancelled() and t.exception() is not None]
            finally:
                await _stop_tasks(tasks)
            if failed:
                raise failed[0]  # type: ignore[misc]
        except asyncio.CancelledError:
            # A clean stop: say so, since a graceful disconnect does not fire the will.
            with contextlib.suppress(aiomqtt.MqttError, asyncio.TimeoutError):
                await client.publish(self.topics.availability, b"offline", qos=1, retain=True, timeout=1.0)
            raise
        finally:
            self._n.connected = False
            with contextlib.suppress(aiomqtt.MqttError, asyncio.TimeoutError, OSError):
                await asyncio.wait_for(client.__aexit__(None, None, None), cfg.timeout_s)

    async def _status_loop(self, client: aiomqtt.Client) -> None:
        period_s = 1.0 / self._cfg.status_rate_hz
        next_s = self._clock()
        while True:
            check_cancelled()
            snap = self._snapshot()
            if snap is not None:
                payload = json.dumps(snap.to_payload(), separators=(",", ":"), allow_nan=False)
                await client.publish(self.topics.status, payload.encode(), qos=0, timeout=self._cfg.timeout_s)
                self._n.status_sent += 1
            now = self._clock()
            next_s = max(next_s + period_s, now)  # after a stall, carry on at rate instead of bursting
            await asyncio.sleep(next_s - now)

    def _snapshot(self) -> StatusSnapshot | None:
        try:
            return self._status_source()
        except Exception as e:  # a bug in the snapshot must not take MQTT down with it
            self._n.last_error = f"status source: {type(e).__name__}: {e}"
            log.exception("mqtt: status source failed")
            return None

    async def _event_loop(self, client: aiomqtt.Client) -> None:
        while True:
            check_cancelled()
            self._wake.clear()
            while self._events:
                event = self._events[0]  # removed only once published, so a lost connection loses nothing
                dropped = self._n.dropped_unreported
                payload = json.dumps(event_payload(event, dropped), separators=(",", ":"), allow_nan=False)
                await client.publish(self.topics.event, payload.encode(), qos=1, timeout=self._cfg.timeout_s)
                if self._events and self._events[0] is event:
                    self._events.popleft()
                self._n.dropped_unreported -= dropped
                self._n.events_sent += 1
            await _wait_for_event(self._wake, 1.0)

    async def _command_loop(self, client: aiomqtt.Client) -> None:
        messages = client.messages
        next_msg: asyncio.Future[aiomqtt.Message] | None = None
        try:
            while True:
                check_cancelled()
                if next_msg is None:
                    next_msg = asyncio.ensure_future(messages.__anext__())
                # asyncio.wait leaves the pending read in place on timeout: no message is lost between turns.
                done, _ = await asyncio.wait({next_msg}, timeout=1.0)
                if not done:
                    continue
                msg, next_msg = next_msg.result(), None
                await self._answer(client, msg)
        finally:
            if next_msg is not None:
                next_msg.cancel()

    def _take_token(self) -> bool:
        now = self._clock()
        self._tokens = min(float(COMMAND_BURST), self._tokens + (now - self._t_tokens) * COMMAND_RATE_HZ)
        self._t_tokens = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        self._n.commands_dropped += 1
        if now - self._t_drop_logged > 1.0:
            self._t_drop_logged = now
            log.warning("mqtt: more than %g commands/s: dropped %d so far", COMMAND_RATE_HZ, self._n.commands_dropped)
        return False

    async def _answer(self, client: aiomqtt.Client, msg: aiomqtt.Message) -> None:
        if not msg.topic.matches(self.topics.cmd) or self._commands is None or not self._take_token():
            return
        payload = msg.payload
        raw = bytes(payload) if isinstance(payload, (bytes, bytearray)) else str(payload or "").encode()
        try:
            cid, error = await self._commands.answer(raw, bool(msg.retain))
        except Exception as e:  # a bug in one command's handling must not end the command loop (and the service)
            log.exception("mqtt: command handling failed")
            cid, error = None, f"internal error: {type(e).__name__}"
        if error is None:
            self._n.commands_accepted += 1
        else:
            self._n.commands_rejected += 1
            log.warning("mqtt: command %s rejected: %s", cid, error)
        await client.publish(self.topics.ack, self._commands.ack(cid, error), qos=1, timeout=self._cfg.timeout_s)
