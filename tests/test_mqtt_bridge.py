"""The MQTT bridge against a real Mosquitto on a free port: status, events, availability and last will, commands,
authentication, TLS, a broker that goes away or stalls, and a caller that never waits for any of it."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import math
import subprocess
import sys
import textwrap
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import aiomqtt
import pytest
from mosquitto import MAX_PACKET_SIZE, Mosquitto, free_port, mosquitto_available

from companion.adapters.mqtt_bridge import (
    COMMAND_BURST,
    COMMAND_RATE_HZ,
    MqttBridge,
    StatusSnapshot,
    Topics,
    event_payload,
)
from companion.commands import Command, CommandDesk, CommandKind
from companion.config import ConfigError, MqttConfig, MqttTlsConfig, parse_config, read_password
from companion.core.events import Event, EventKind
from companion.core.types import Mode
from companion.schemas import validate
from companion.service import make_bridge

pytestmark = pytest.mark.timeout(120)


def needs_broker(f: Callable[..., None]) -> Callable[..., None]:
    """A test that starts Mosquitto (or another process)."""
    f = pytest.mark.integration(f)
    return pytest.mark.skipif(not mosquitto_available(), reason="mosquitto not installed (Debian package)")(f)


NAN3 = (math.nan, math.nan, math.nan)


def mqtt_cfg(port: int, **kw: Any) -> MqttConfig:
    base = MqttConfig(
        host="127.0.0.1",
        port=port,
        prefix="test",
        status_rate_hz=20.0,
        keepalive_s=2,
        timeout_s=1.0,
        reconnect_min_s=0.05,
        reconnect_max_s=0.4,
        commands_enabled=True,
    )
    return replace(base, **kw)


def snapshot(t_s: float = 1.0, target: tuple[float, float, float] = NAN3) -> StatusSnapshot:
    return StatusSnapshot(
        t_s=t_s,
        state="tracking",
        mode=Mode.VISUAL,
        visible=True,
        target_ned_m=target,
        pursuer_ned_m=(0.0, 0.0, -1.5),
        setpoint_ned_m_s=(0.1, 0.2, 0.0),
        ftv=0.9,
        tick_rate_hz=50.0,
    )


@dataclass
class Inbox:
    """Messages a ground-side client received, by topic."""

    messages: list[aiomqtt.Message] = field(default_factory=list)
    arrived: asyncio.Event = field(default_factory=asyncio.Event)

    def on(self, topic: str) -> list[aiomqtt.Message]:
        return [m for m in self.messages if m.topic.matches(topic)]

    def payloads(self, topic: str) -> list[Any]:
        return [json.loads(bytes(m.payload)) for m in self.on(topic)]  # type: ignore[arg-type]

    async def wait_for(self, pred: Callable[[], bool], timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out; got {[(str(m.topic), m.payload) for m in self.messages]}")
            self.arrived.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.arrived.wait(), min(left, 0.2))


@contextlib.asynccontextmanager
async def ground(broker: Mosquitto, topic: str = "test/#", **kw: Any) -> AsyncIterator[tuple[aiomqtt.Client, Inbox]]:
    """A ground station: subscribed to `topic`, collecting into an Inbox."""
    inbox = Inbox()
    async with aiomqtt.Client(broker.host, broker.port, timeout=5, **kw) as client:
        await client.subscribe(topic, qos=1)

        async def collect() -> None:
            async for m in client.messages:
                inbox.messages.append(m)
                inbox.arrived.set()

        task = asyncio.ensure_future(collect())
        try:
            yield client, inbox
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await task


def desk(cfg: MqttConfig, handler: Any) -> CommandDesk:
    """What the service gives the bridge to answer commands with (companion.service.make_bridge)."""
    return CommandDesk(handler, cfg.commands_enabled, cfg.allowed_commands, cfg.timeout_s)


@contextlib.asynccontextmanager
async def running(bridge: MqttBridge) -> AsyncIterator[MqttBridge]:
    task = asyncio.ensure_future(bridge.run())
    try:
        yield bridge
    finally:
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=10)
        assert done, "the bridge did not stop within 10 s of its cancellation"
        assert task.cancelled() or task.exception() is None


def run(coro: Awaitable[None]) -> None:
    asyncio.run(asyncio.wait_for(coro, 90))  # type: ignore[arg-type]


@pytest.fixture
def broker(tmp_path: Path) -> Any:
    with Mosquitto(tmp_path) as b:
        yield b


# --- status, events, availability --------------------------------------------------------------------------------


@needs_broker
def test_status_arrives_at_rate_and_validates(broker: Mosquitto) -> None:
    schema = "status"
    calls = 0

    def source() -> StatusSnapshot:
        nonlocal calls
        calls += 1
        return snapshot(t_s=float(calls), target=(1.5, 0.0, -1.5) if calls % 2 else NAN3)

    async def main() -> None:
        async with ground(broker) as (_, inbox):
            bridge = MqttBridge(mqtt_cfg(broker.port), "v1", source)
            async with running(bridge):
                await inbox.wait_for(lambda: len(inbox.on("test/v1/status")) >= 6)
            docs = inbox.payloads("test/v1/status")
            for doc in docs:
                assert validate(doc, schema) == [], doc
            assert {d["target_ned_m"] is None for d in docs} == {True, False}  # NaN is reported as unknown
            assert docs[0]["mode"] == "visual" and docs[0]["state"] == "tracking"
            assert [d["t_s"] for d in docs] == sorted(d["t_s"] for d in docs)
            assert all(not m.retain for m in inbox.on("test/v1/status"))
            assert bridge.stats().status_sent >= 6

    run(main())


@needs_broker
def test_no_status_while_the_source_has_none_and_a_failing_source_does_not_stop_the_bridge(broker: Mosquitto) -> None:
    state = {"n": 0}

    def source() -> StatusSnapshot | None:
        state["n"] += 1
        if state["n"] <= 3:
            return None
        if state["n"] == 4:
            raise RuntimeError("bug in the snapshot")
        return snapshot()

    async def main() -> None:
        async with ground(broker) as (_, inbox):
            bridge = MqttBridge(mqtt_cfg(broker.port), "v1", source)
            async with running(bridge):
                await inbox.wait_for(lambda: len(inbox.on("test/v1/status")) >= 2)
            assert "bug in the snapshot" in bridge.stats().last_error
            assert bridge.stats().connects == 1

    run(main())


@needs_broker
def test_events_are_published_in_order_and_validate(broker: Mosquitto) -> None:
    schema = "event"

    async def main() -> None:
        async with ground(broker) as (_, inbox):
            bridge = MqttBridge(mqtt_cfg(broker.port), "v1", lambda: None)
            bridge.post_event(Event.make(1.0, EventKind.WARNING, "queued before the connection"))
            async with running(bridge):
                assert await bridge.wait_connected(10)
                bridge.post_event(
                    Event.make(2.0, EventKind.MODE_SWITCH, "visual -> recovery", to=Mode.RECOVERY, reason="left")
                )
                bridge.post_event(Event.make(3.0, EventKind.FAILSAFE, "geofence", alt_m=float("nan")))
                await inbox.wait_for(lambda: len(inbox.on("test/v1/event")) >= 3)
            docs = inbox.payloads("test/v1/event")
            assert [d["t_s"] for d in docs] == [1.0, 2.0, 3.0]
            for d in docs:
                assert validate(d, schema) == [], d
            assert docs[1]["data"] == {"to": "recovery", "reason": "left"}
            assert docs[2]["data"] == {"alt_m": None}
            assert bridge.stats().events_sent == 3 and bridge.stats().events_pending == 0

    run(main())


@needs_broker
def test_availability_online_retained_and_offline_on_a_clean_stop(broker: Mosquitto) -> None:
    async def main() -> None:
        bridge = MqttBridge(mqtt_cfg(broker.port), "v1", lambda: None)
        async with running(bridge):
            assert await bridge.wait_connected(10)
            async with ground(broker, "test/v1/availability") as (_, inbox):  # subscribes after: gets the retained
                await inbox.wait_for(lambda: bool(inbox.on("test/v1/availability")))
                (m,) = inbox.on("test/v1/availability")
                assert m.payload == b"online" and m.retain
        async with ground(broker, "test/v1/availability") as (_, inbox):
            await inbox.wait_for(lambda: bool(inbox.on("test/v1/availability")))
            assert [m.payload for m in inbox.on("test/v1/availability")] == [b"offline"]

    run(main())


BRIDGE_PROCESS = textwrap.dedent(
    """
    import asyncio, sys
    from companion.adapters.mqtt_bridge import MqttBridge
    from companion.config import MqttConfig
    cfg = MqttConfig(host="127.0.0.1", port=int(sys.argv[1]), prefix="test", keepalive_s=2, timeout_s=1.0)
    async def main():
        bridge = MqttBridge(cfg, "v9", lambda: None)
        task = asyncio.ensure_future(bridge.run())
        await bridge.wait_connected(20)
        print("connected", flush=True)
        await asyncio.sleep(600)
    asyncio.run(main())
    """
)


@needs_broker
def test_last_will_offline_when_the_bridge_process_is_killed(broker: Mosquitto) -> None:
    async def main() -> None:
        proc = subprocess.Popen(
            [sys.executable, "-c", BRIDGE_PROCESS, str(broker.port)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None
            line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 30)
            assert line.strip() == "connected"
            async with ground(broker, "test/v9/availability") as (_, inbox):
                await inbox.wait_for(lambda: [m.payload for m in inbox.on("test/v9/availability")] == [b"online"])
                proc.kill()  # SIGKILL: no clean disconnect, the broker fires the will
                await inbox.wait_for(lambda: len(inbox.on("test/v9/availability")) >= 2)
                assert inbox.on("test/v9/availability")[1].payload == b"offline"
        finally:
            proc.kill()
            proc.wait(10)
            if proc.stdout is not None:
                proc.stdout.close()
        async with ground(broker, "test/v9/availability") as (_, inbox):  # the will was retained
            await inbox.wait_for(lambda: bool(inbox.on("test/v9/availability")))
            (m,) = inbox.on("test/v9/availability")
            assert m.payload == b"offline" and m.retain

    run(main())


# --- commands ------------------------------------------------------------------------------------------------------


async def send(client: aiomqtt.Client, payload: bytes | dict[str, Any], *, retain: bool = False) -> None:
    raw = json.dumps(payload).encode() if isinstance(payload, dict) else payload
    await client.publish("test/v1/cmd", raw, qos=1, retain=retain)


@needs_broker
def test_commands_are_validated_handed_over_and_acked(broker: Mosquitto) -> None:
    schema = "ack"
    handled: list[Command] = []

    async def handler(cmd: Command) -> str | None:
        handled.append(cmd)
        return "not airborne" if cmd.kind is CommandKind.START else None

    async def main() -> None:
        async with ground(broker) as (client, inbox):
            bridge = MqttBridge(mqtt_cfg(broker.port), "v1", lambda: None, desk(mqtt_cfg(broker.port), handler))
            async with running(bridge):
                assert await bridge.wait_connected(10)
                await send(client, {"id": "c1", "command": "hold"})
                await send(client, {"id": "c2", "command": "start"})
                await send(client, {"id": "c3", "command": "set", "params": {"offset_m": 9.0}})
                await send(client, {"id": "c4", "command": "set", "params": {"offset_m": 1.5}})
                await send(client, b"not json")
                await send(client, {"id": "c6", "command": "land", "sudo": True})
                await inbox.wait_for(lambda: len(inbox.on("test/v1/cmd/ack")) >= 6)
            acks = inbox.payloads("test/v1/cmd/ack")
            for a in acks:
                assert validate(a, schema) == [], a
            by_id = {a["id"]: a for a in acks}
            assert by_id["c1"] == {"id": "c1", "ok": True, "error": None}
            assert by_id["c2"] == {"id": "c2", "ok": False, "error": "not airborne"}  # the handler's verdict
            assert by_id["c3"]["ok"] is False and "params.offset_m: must be >= 0.5 and <= 3" in by_id["c3"]["error"]
            assert by_id["c4"]["ok"] is True
            assert by_id[None]["ok"] is False and "not valid JSON" in by_id[None]["error"]
            assert by_id["c6"]["ok"] is False and "sudo: unknown field" in by_id["c6"]["error"]
            # only the valid ones reached the handler, the rejected ones changed nothing
            assert [c.id for c in handled] == ["c1", "c2", "c4"]
            assert handled[2].changes == (("offset_m", 1.5),)
            s = bridge.stats()
            assert (s.commands_accepted, s.commands_rejected) == (2, 4)

    run(main())


@needs_broker
def test_a_command_flood_is_cut_to_the_rate_limit_and_counted(broker: Mosquitto) -> None:
    """Found by the soak: 300-500 malformed commands at once kept the service busy long enough for its control tick
    to fall below the watchdog's rate, and systemd's watchdog restarted it in flight. Past COMMAND_BURST (then
    COMMAND_RATE_HZ) commands are dropped unread and counted. The bridge's clock is held still, then stepped."""
    clock = [100.0]
    handled: list[Command] = []

    async def main() -> None:
        async with ground(broker) as (client, inbox):
            cfg = mqtt_cfg(broker.port)
            bridge = MqttBridge(cfg, "v1", lambda: None, desk(cfg, handled.append), clock=lambda: clock[0])
            async with running(bridge):
                assert await bridge.wait_connected(10)
                n = 300
                for i in range(n):
                    await send(client, b"not json" if i % 2 else {"id": f"f{i}", "command": "hold"})
                await inbox.wait_for(lambda: bridge.stats().commands_dropped + len(inbox.on("test/v1/cmd/ack")) >= n)
                assert len(inbox.on("test/v1/cmd/ack")) == COMMAND_BURST
                assert bridge.stats().commands_dropped == n - COMMAND_BURST
                assert len(handled) == COMMAND_BURST // 2  # the valid ones among those read
                clock[0] += 1.0  # a second later: COMMAND_RATE_HZ more
                for i in range(int(COMMAND_RATE_HZ) + 5):
                    await send(client, {"id": f"g{i}", "command": "hold"})
                total = n + int(COMMAND_RATE_HZ) + 5
                await inbox.wait_for(
                    lambda: bridge.stats().commands_dropped + len(inbox.on("test/v1/cmd/ack")) >= total
                )
                assert len(inbox.on("test/v1/cmd/ack")) == COMMAND_BURST + int(COMMAND_RATE_HZ)

    run(main())


@needs_broker
def test_commands_disabled_get_an_error_ack_and_never_reach_the_handler(broker: Mosquitto) -> None:
    handled: list[Command] = []

    async def main() -> None:
        async with ground(broker) as (client, inbox):
            cfg = mqtt_cfg(broker.port, commands_enabled=False)
            bridge = MqttBridge(cfg, "v1", lambda: None, desk(cfg, handled.append))  # type: ignore[arg-type]
            async with running(bridge):
                assert await bridge.wait_connected(10)
                await send(client, {"id": "d1", "command": "land"})
                await inbox.wait_for(lambda: bool(inbox.on("test/v1/cmd/ack")))
            (ack,) = inbox.payloads("test/v1/cmd/ack")
            assert ack["id"] == "d1" and ack["ok"] is False and "commands are disabled" in ack["error"]
            assert handled == []

    run(main())


@needs_broker
def test_a_payload_that_breaks_the_parser_is_one_rejected_command_and_the_bridge_serves_on(broker: Mosquitto) -> None:
    """A deeply nested JSON document (4 KB of brackets) raised RecursionError out of the command loop, which ended
    the bridge's run() and with it the service's task group: the flight service exited mid-flight. Whatever the
    command handling raises is now an error ack, and the next command is answered."""
    handled: list[str] = []

    async def main() -> None:
        async with ground(broker) as (client, inbox):
            for enabled in (False, True):
                cfg = mqtt_cfg(broker.port, commands_enabled=enabled)
                bridge = MqttBridge(cfg, "v1", lambda: None, desk(cfg, lambda c: handled.append(c.id)))
                task = asyncio.ensure_future(bridge.run())
                try:
                    assert await bridge.wait_connected(10)
                    n = len(inbox.on("test/v1/cmd/ack"))
                    deep = b'{"id": "x", "command": "land", "p": ' + b"[" * 2000 + b"]" * 2000 + b"}"
                    await client.publish("test/v1/cmd", deep, qos=1)
                    await send(client, {"id": f"after-{enabled}", "command": "hold"})
                    await inbox.wait_for(lambda n=n: len(inbox.on("test/v1/cmd/ack")) >= n + 2)
                    assert not task.done(), "the bridge ended on a command payload"
                finally:
                    task.cancel()
                    await asyncio.wait({task}, timeout=10)
                first, second = inbox.payloads("test/v1/cmd/ack")[n : n + 2]
                assert first == {"id": None, "ok": False, "error": "not valid JSON: nested too deeply"}
                assert second["id"] == f"after-{enabled}" and second["ok"] is enabled
            assert handled == ["after-True"]

    run(main())


@needs_broker
def test_a_bug_in_a_session_is_reported_and_the_bridge_reconnects(broker: Mosquitto) -> None:
    """Only the broker's errors were retried; any other exception out of a session ended run(), and the service."""

    class Flaky(CommandDesk):
        calls = 0

        async def answer(self, payload: bytes, retained: bool) -> tuple[str | None, str | None]:
            Flaky.calls += 1
            if Flaky.calls == 1:
                raise KeyError("a bug")
            return await super().answer(payload, retained)

    class Broken(MqttBridge):
        sessions = 0

        async def _session(self) -> None:
            Broken.sessions += 1
            if Broken.sessions == 1:
                raise RuntimeError("a bug in the session")
            await super()._session()

    async def main() -> None:
        async with ground(broker) as (client, inbox):
            cfg = mqtt_cfg(broker.port)
            bridge = Broken(cfg, "v1", lambda: None, Flaky(lambda c: None, True, cfg.allowed_commands, 1.0))
            async with running(bridge):
                assert await bridge.wait_connected(10)
                await send(client, {"id": "c1", "command": "hold"})
                await send(client, {"id": "c2", "command": "hold"})
                await inbox.wait_for(lambda: len(inbox.on("test/v1/cmd/ack")) >= 2)
                assert bridge.stats().last_error == "RuntimeError: a bug in the session"
            assert Broken.sessions == 2
            assert inbox.payloads("test/v1/cmd/ack") == [
                {"id": None, "ok": False, "error": "internal error: KeyError"},
                {"id": "c2", "ok": True, "error": None},
            ]

    run(main())


HUGE_SENDER = textwrap.dedent(
    """
    import asyncio, sys
    import aiomqtt
    async def main():
        async with aiomqtt.Client("127.0.0.1", int(sys.argv[1]), timeout=5) as c:
            payload = b'{"id": "huge", "command": "land", "p": "' + b"x" * int(sys.argv[2]) + b'"}'
            await asyncio.wait_for(c.publish("test/v1/cmd", payload, qos=1), 10)
    asyncio.run(main())
    """
)


@needs_broker
def test_a_huge_command_is_stopped_at_the_broker_and_never_reaches_the_bridge(broker: Mosquitto) -> None:
    """A 128 MB publish on cmd was read whole by the vehicle's MQTT client, on the service's event loop, before the
    4096-byte check rejected it (0.3 s without a tick). MQTT 3.1.1 gives the vehicle no way to tell the broker a
    limit: the broker's max_packet_size (docs/mqtt.md) disconnects the sender instead, and the bridge sees nothing
    of it and answers the next command as usual."""
    assert broker.max_packet_size == MAX_PACKET_SIZE
    handled: list[str] = []

    async def main() -> None:
        async with ground(broker) as (client, inbox):
            cfg = mqtt_cfg(broker.port)
            bridge = MqttBridge(cfg, "v1", lambda: None, desk(cfg, lambda c: handled.append(c.id)))
            async with running(bridge):
                assert await bridge.wait_connected(10)
                # from another process, as a ground station would: the broker's disconnect ends its publish
                sender = await asyncio.create_subprocess_exec(
                    sys.executable, "-c", HUGE_SENDER, str(broker.port), str(4 * MAX_PACKET_SIZE),
                    stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
                )  # fmt: skip
                assert await asyncio.wait_for(sender.wait(), 30) != 0, "the broker took the huge publish"
                await send(client, {"id": "after", "command": "hold"})
                await inbox.wait_for(lambda: len(inbox.on("test/v1/cmd/ack")) >= 1)
                await asyncio.sleep(0.2)  # a forwarded huge command would have been answered before "after"
                stats = bridge.stats()
            assert inbox.payloads("test/v1/cmd/ack") == [{"id": "after", "ok": True, "error": None}]
            assert handled == ["after"] and stats.commands_rejected == 0 and stats.connects == 1

    run(main())


@needs_broker
def test_not_allowed_retained_slow_and_failing_commands(broker: Mosquitto) -> None:
    handled: list[str] = []

    async def handler(cmd: Command) -> str | None:
        handled.append(cmd.id)
        if cmd.id == "slow":
            await asyncio.sleep(30)
        if cmd.id == "boom":
            raise RuntimeError("secret internals")
        return None

    async def main() -> None:
        async with ground(broker) as (client, inbox):
            # A retained command would be replayed on every reconnect: the bridge rejects what comes retained.
            await send(client, {"id": "ret", "command": "hold"}, retain=True)
            cfg = mqtt_cfg(broker.port, allowed_commands=("hold", "stop"))
            bridge = MqttBridge(cfg, "v1", lambda: None, desk(cfg, handler))
            async with running(bridge):
                assert await bridge.wait_connected(10)
                await inbox.wait_for(lambda: len(inbox.on("test/v1/cmd/ack")) >= 1)
                await client.publish("test/v1/cmd", b"", qos=1, retain=True)  # clears the retained command
                await send(client, {"id": "na", "command": "land"})
                await send(client, {"id": "slow", "command": "hold"})
                await send(client, {"id": "boom", "command": "stop"})
                await inbox.wait_for(lambda: len(inbox.on("test/v1/cmd/ack")) >= 5)
            by_id = {a["id"]: a for a in inbox.payloads("test/v1/cmd/ack")}
            assert "is not allowed" in by_id["na"]["error"]
            assert "did not answer within 1 s" in by_id["slow"]["error"]
            assert by_id["boom"]["error"] == "internal error: RuntimeError"  # no internals on the air
            assert "retained commands are rejected" in by_id["ret"]["error"]
            assert handled == ["slow", "boom"]

    run(main())


# --- authentication and TLS ---------------------------------------------------------------------------------------


@needs_broker
def test_password_from_a_file_and_a_wrong_password(tmp_path: Path) -> None:
    with Mosquitto(tmp_path, users={"svt1": "right-horse", "ground": "gs"}) as broker:
        good = tmp_path / "good.pw"
        good.write_text("right-horse\n")
        bad = tmp_path / "bad.pw"
        bad.write_text("wrong-horse\n")
        toml = {"mqtt": {"host": "127.0.0.1", "port": broker.port, "prefix": "test", "username": "svt1"}}

        async def main() -> None:
            async with ground(broker, username="ground", password="gs") as (_, inbox):
                cfg = parse_config(toml, [f"mqtt.password_file={good}"]).mqtt
                bridge = make_bridge(cfg, "v1", snapshot)
                async with running(bridge):
                    await inbox.wait_for(lambda: bool(inbox.on("test/v1/status")))
                cfg = parse_config(toml, [f"mqtt.password_file={bad}", "mqtt.reconnect_max_s=0.2"]).mqtt
                bridge = make_bridge(cfg, "v2", snapshot)
                async with running(bridge):
                    assert not await bridge.wait_connected(1.5)
                s = bridge.stats()
                assert s.connects == 0 and s.connect_failures >= 2 and not s.connected
                assert "135" in s.last_error or "authori" in s.last_error.lower(), s.last_error
                assert not inbox.on("test/v2/#")

        run(main())


def test_password_file_problems_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^config: mqtt.password_file: cannot read .*nope"):
        read_password(tmp_path / "nope")
    (tmp_path / "empty").write_text("")
    with pytest.raises(ConfigError, match=r"^config: mqtt.password_file: .* is empty$"):
        read_password(tmp_path / "empty")
    (tmp_path / "pw").write_text("s3cret\nignored\n")
    assert read_password(tmp_path / "pw") == "s3cret"


@needs_broker
def test_tls_with_the_brokers_ca(tmp_path: Path) -> None:
    with Mosquitto(tmp_path, tls=True) as broker:
        assert broker.ca_file is not None

        async def main() -> None:
            tls = MqttTlsConfig(enabled=True, ca_file=broker.ca_file)
            cfg = mqtt_cfg(broker.port, tls=tls)
            bridge = make_bridge(cfg, "v1", snapshot)
            async with running(bridge):
                assert await bridge.wait_connected(10)
                await asyncio.sleep(0.3)
            assert bridge.stats().status_sent >= 2

        run(main())


# paho-mqtt 2.2 does not close the socket when the TLS handshake fails; CPython closes it when the exception is freed
# and says so with a ResourceWarning, which is all this filter hides.
@needs_broker
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.filterwarnings("ignore::ResourceWarning")
def test_tls_refused_without_the_brokers_ca(tmp_path: Path) -> None:
    with Mosquitto(tmp_path, tls=True) as broker:

        async def main() -> None:
            # The system trust store does not know the test CA: no connection.
            cfg = mqtt_cfg(broker.port, tls=MqttTlsConfig(enabled=True))
            bridge = make_bridge(cfg, "v2", snapshot)
            async with running(bridge):
                assert not await bridge.wait_connected(1.5)
            assert bridge.stats().connects == 0 and bridge.stats().connect_failures >= 1
            assert "certificate" in bridge.stats().last_error.lower(), bridge.stats().last_error

        run(main())
        gc.collect()  # finalise the leaked sockets inside this test


# --- a broker that is absent, goes away or stalls -----------------------------------------------------------------


async def ticker(period_s: float, gaps: list[float], stop: asyncio.Event) -> None:
    """Stands in for the control tick: records how late each wake-up was."""
    last = time.monotonic()
    while not stop.is_set():
        await asyncio.sleep(period_s)
        now = time.monotonic()
        gaps.append(now - last)
        last = now


@needs_broker
def test_broker_stopped_and_restarted_reconnects_and_delivers_what_was_queued(broker: Mosquitto) -> None:
    async def main() -> None:
        bridge = MqttBridge(mqtt_cfg(broker.port), "v1", snapshot)
        async with running(bridge):
            assert await bridge.wait_connected(10)
            broker.stop()
            deadline = time.monotonic() + 10
            while bridge.stats().connected and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert not bridge.stats().connected
            for i in range(5):  # events during the outage wait in the buffer
                assert bridge.post_event(Event.make(float(i), EventKind.WARNING, f"during outage {i}"))
            await asyncio.sleep(0.5)  # a few failed reconnects
            assert bridge.stats().connect_failures >= 1
            broker.start()
            async with ground(broker) as (_, inbox):
                await inbox.wait_for(lambda: len(inbox.on("test/v1/event")) >= 5 and bool(inbox.on("test/v1/status")))
                assert [d["message"] for d in inbox.payloads("test/v1/event")] == [
                    f"during outage {i}" for i in range(5)
                ]
            assert bridge.stats().connects == 2
        async with ground(broker, "test/v1/availability") as (_, inbox):  # and it said online again, then offline
            await inbox.wait_for(lambda: bool(inbox.on("test/v1/availability")))
            assert inbox.on("test/v1/availability")[0].payload == b"offline"

    run(main())


@needs_broker
def test_the_callers_put_never_blocks_while_the_broker_is_absent() -> None:
    port = free_port()  # nothing listens here

    async def main() -> None:
        bridge = MqttBridge(mqtt_cfg(port, event_queue_size=10), "v1", snapshot)
        gaps: list[float] = []
        stop = asyncio.Event()
        async with running(bridge):
            tick = asyncio.ensure_future(ticker(0.01, gaps, stop))
            for i in range(1000):
                bridge.post_event(Event.make(float(i), EventKind.WARNING, "x"))  # a plain call: it cannot wait
                if i % 50 == 0:
                    await asyncio.sleep(0.01)
            await asyncio.sleep(1.0)
            stop.set()
            await tick
        s = bridge.stats()
        assert s.connects == 0 and s.connect_failures >= 2
        assert s.events_pending == 10 and s.events_dropped == 990  # drop-oldest, counted
        assert len(gaps) > 50
        # The event loop was never held up by the bridge (a generous bound: the machine is shared).
        assert max(gaps) < 0.5, max(gaps)

    run(main())


@needs_broker
@pytest.mark.slow
def test_a_stalled_broker_never_stalls_the_caller_and_the_bridge_recovers(broker: Mosquitto) -> None:
    async def main() -> None:
        bridge = MqttBridge(mqtt_cfg(broker.port, event_queue_size=50), "v1", snapshot)
        gaps: list[float] = []
        stop = asyncio.Event()
        async with running(bridge):
            assert await bridge.wait_connected(10)
            tick = asyncio.ensure_future(ticker(0.01, gaps, stop))
            broker.pause()  # SIGSTOP: the TCP connection stays, nothing answers
            try:
                t0 = time.monotonic()
                while bridge.stats().connected and time.monotonic() - t0 < 15:
                    bridge.post_event(Event.make(time.monotonic(), EventKind.WARNING, "while stalled"))
                    await asyncio.sleep(0.02)
                assert not bridge.stats().connected  # timeouts / keepalive noticed the stall
            finally:
                broker.resume()
            # the status seen below may be the retained one from before the stall: wait for the reconnect itself
            t0 = time.monotonic()
            while bridge.stats().connects < 2 and time.monotonic() - t0 < 20:
                await asyncio.sleep(0.05)
            async with ground(broker) as (_, inbox):
                await inbox.wait_for(lambda: bool(inbox.on("test/v1/status")), timeout_s=20)
            stop.set()
            await tick
        assert bridge.stats().connects >= 2
        assert max(gaps) < 0.5, max(gaps)

    run(main())


def test_topics() -> None:
    t = Topics.for_vehicle("fleet/a", "v1")
    assert (t.status, t.event, t.availability, t.cmd, t.ack) == (
        "fleet/a/v1/status",
        "fleet/a/v1/event",
        "fleet/a/v1/availability",
        "fleet/a/v1/cmd",
        "fleet/a/v1/cmd/ack",
    )
    with pytest.raises(ValueError, match=r"mqtt\.host"):
        MqttBridge(MqttConfig(host=""), "v1", snapshot)


def test_payload_builders_report_unknown_as_null_and_validate() -> None:
    s = StatusSnapshot(
        t_s=2.0,
        state="holding",
        mode=Mode.LOST,
        visible=False,
        target_ned_m=(1.0, math.nan, 0.0),
        pursuer_ned_m=None,
        setpoint_ned_m_s=(0.0, 0.0, math.inf),
        ftv=math.nan,
    )
    doc = s.to_payload()
    assert doc["target_ned_m"] is None and doc["pursuer_ned_m"] is None and doc["setpoint_ned_m_s"] is None
    assert doc["ftv"] is None and doc["mode"] == "lost"
    assert validate(doc, "status") == []
    json.dumps(doc, allow_nan=False)
    e = Event.make(3.0, EventKind.MODE_SWITCH, "m" * 2000, reason=Mode.SEARCH, n=3, x=math.nan)
    doc = event_payload(e, dropped_before=4)
    assert doc["data"] == {"n": 3, "reason": "search", "x": None} and doc["dropped_before"] == 4
    assert len(str(doc["message"])) == 1024
    assert validate(doc, "event") == []


def test_post_event_drops_the_oldest_when_full() -> None:
    bridge = MqttBridge(mqtt_cfg(1, event_queue_size=3), "v1", snapshot)
    results = [bridge.post_event(Event.make(float(i), EventKind.WARNING, str(i))) for i in range(5)]
    assert results == [True, True, True, False, False]
    s = bridge.stats()
    assert (s.events_pending, s.events_dropped) == (3, 2)


@needs_broker
def test_a_cancel_at_any_moment_stops_the_bridge(broker: Mosquitto) -> None:
    """The service's TaskGroup shutdown must never hang on the bridge, whatever the bridge is doing just then."""

    async def main() -> None:
        async with ground(broker) as (client, _):
            for i in range(16):
                cfg = mqtt_cfg(broker.port, status_rate_hz=50.0)
                bridge = MqttBridge(cfg, "v1", snapshot, desk(cfg, lambda c: None))
                async with running(bridge):  # asserts the stop within 10 s
                    if i % 2:
                        assert await bridge.wait_connected(10)
                        await send(client, {"id": f"c{i}", "command": "hold"})
                    bridge.post_event(Event.make(float(i), EventKind.WARNING, "x"))
                    await asyncio.sleep(0.013 * i)

    run(main())


def test_a_socket_closed_before_the_loop_watches_it_is_a_warning_not_a_traceback(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Found by the soak: a broker restart closed paho's socket between aiomqtt's call_soon_threadsafe(add_writer)
    and the loop running it; asyncio logged the EBADF with a traceback (an 'unhandled exception' in the service log)
    although the bridge only had to reconnect. GIVEN the bridge's loop exception handler, WHEN the loop is asked to
    watch a closed socket, THEN one warning line is logged and no traceback; any other callback error still reaches
    asyncio's own handler with its traceback."""
    import logging
    import socket

    from companion.adapters.mqtt_bridge import _loop_exception_handler

    async def body() -> None:
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(_loop_exception_handler(loop.get_exception_handler()))
        s = socket.socket()
        fd = s.fileno()
        s.close()
        loop.call_soon(loop.add_writer, fd, lambda: None)
        await asyncio.sleep(0.05)
        loop.call_soon(lambda: 1 / 0)
        await asyncio.sleep(0.05)

    with caplog.at_level(logging.WARNING):
        asyncio.run(body())
    ebadf = [r for r in caplog.records if "closed before the loop could watch it" in r.getMessage()]
    assert len(ebadf) == 1 and ebadf[0].levelno == logging.WARNING and ebadf[0].exc_info is None
    others = [r for r in caplog.records if r.name == "asyncio" and r.levelno == logging.ERROR]
    assert len(others) == 1 and others[0].exc_info is not None and others[0].exc_info[0] is ZeroDivisionError
