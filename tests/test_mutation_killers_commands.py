"""Command validation's exact answers (docs/testing.md): the error ack is what the ground station shows, so each
rejection's one-line message is pinned in full; and the edges of the checks where planted bugs survived."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging

import pytest

from companion import commands
from companion.commands import (
    MAX_PAYLOAD_BYTES,
    SETTABLE,
    Command,
    CommandDesk,
    CommandError,
    CommandKind,
    Settable,
    ack_json,
    apply_set,
    parse_command,
)
from companion.core.params import TargetModelParams, TrackerParams
from companion.schemas import load_schema

KEYS = "offset_m, vmax_axis_m_s, gain_1_s, feedforward, detection_timeout_s, search_timeout_s, t_recovery_s"
ID_RULE = "id: expected a string, got"


def cmd(**doc: object) -> bytes:
    return json.dumps(doc).encode()


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"", "not valid JSON: Expecting value: line 1 column 1 (char 0)"),
        (b"\xff", "not valid JSON: 'utf-8' codec can't decode byte 0xff in position 0: invalid start byte"),
        (b"[1]", "expected a JSON object, got array"),
        (b"true", "expected a JSON object, got boolean"),
        (b"1.5", "expected a JSON object, got number"),
        (b"{}", "id: missing"),
        (cmd(id=None, command="start"), f"{ID_RULE} null"),
        (cmd(id=["a"], command="start"), f"{ID_RULE} array"),
        (cmd(id={"a": 1}, command="start"), f"{ID_RULE} object"),
        (cmd(id="a", command="start", zz=1, extra=2), "zz: unknown field (known: id, command, params)"),
        (cmd(id="a"), "command: missing"),
        (cmd(id="a", command=None), "command: expected a string, got null"),
        (cmd(id="a", command="x" * 40), f"command: must be one of start, stop, hold, land, set, got {'x' * 40!r}"),
        (cmd(id="a", command="hold", params=3), "params: expected an object, got number 3"),
        (cmd(id="a", command="hold", params={"b": 1, "a": 2}), "command 'hold' takes no params, got a, b"),
        (cmd(id="a", command="set"), f"'set' needs params, one or more of {KEYS}"),
        (
            cmd(id="a", command="set", params={"k" * 40: 1}),
            f"params.{'k' * 40}: unknown field (known fields of [params]: {KEYS})",
        ),
        (
            cmd(id="a", command="set", params={"feedforward": "x"}),
            "params.feedforward: expected a number, got string 'x'",
        ),
        (cmd(id="a", command="set", params={"feedforward": 1.5}), "params.feedforward: must be >= 0 and <= 1, got 1.5"),
        (cmd(id="a", command="set", params={"gain_1_s": 0.1}), "params.gain_1_s: must be >= 0.2 and <= 3, got 0.1"),
        (b'{"id": "a", "command": "set", "params": {"x": -Infinity}}', "not valid JSON: -Infinity is not allowed"),
        (b"{" + b" " * MAX_PAYLOAD_BYTES + b"}", f"payload too large: {MAX_PAYLOAD_BYTES + 2} bytes (at most 4096)"),
    ],
)
def test_each_rejection_says_exactly_what_is_wrong(payload: bytes | str, message: str) -> None:
    """GIVEN a bad payload WHEN it is parsed THEN the CommandError's message is this one line, in full."""
    with pytest.raises(CommandError) as err:
        parse_command(payload)
    assert err.value.message == message
    assert str(err.value) == err.value.message


def test_a_payload_of_exactly_the_limit_is_read() -> None:
    """GIVEN a command padded to exactly MAX_PAYLOAD_BYTES WHEN parsed THEN it is accepted; one byte more is not."""
    base = cmd(id="a", command="hold")
    pad = b" " * (MAX_PAYLOAD_BYTES - len(base))
    assert parse_command(base[:-1] + pad + b"}").kind is CommandKind.HOLD
    with pytest.raises(CommandError, match="payload too large"):
        parse_command(base[:-1] + pad + b" }")


def test_a_str_payload_is_counted_in_utf8_bytes() -> None:
    """GIVEN a str payload whose UTF-8 form is over the limit though it has fewer characters
    WHEN parsed THEN it is too large."""
    text = '{"id": "a", "command": "hold", "x": "' + "é" * (MAX_PAYLOAD_BYTES // 2) + '"}'
    assert len(text) < MAX_PAYLOAD_BYTES
    with pytest.raises(CommandError, match="payload too large"):
        parse_command(text)


def test_a_str_payload_that_is_not_utf8_is_read_with_replacements() -> None:
    """GIVEN a str payload with a lone surrogate WHEN parsed THEN it is encoded with replacement characters (no
    UnicodeError), and so fails as an unknown command."""
    with pytest.raises(CommandError) as err:
        parse_command('{"id": "a", "command": "st\udcffart"}')
    assert err.value.message.endswith("got 'st?art'")


def test_disabled_and_not_allowed_name_the_setting() -> None:
    """GIVEN commands disabled, or a command outside the allowed list WHEN parsed THEN the error names the setting
    and carries the command's id."""
    with pytest.raises(CommandError) as err:
        parse_command(cmd(id="d1", command="hold"), enabled=False)
    assert err.value.message == "commands are disabled on this vehicle (mqtt.commands_enabled = false)"
    assert err.value.command_id == "d1"
    with pytest.raises(CommandError) as err:
        parse_command(cmd(id="d2", command="land"), allowed=(CommandKind.HOLD,))
    assert err.value.message == "command 'land' is not allowed on this vehicle (mqtt.allowed_commands)"
    assert err.value.command_id == "d2"


def test_a_set_carries_its_changes_sorted_and_as_floats() -> None:
    """GIVEN a set of two keys, in reverse order, one an integer WHEN parsed THEN the changes are sorted by key, floats,
    and changes_dict gives them back by key; the command keeps its id."""
    c = parse_command(cmd(id="s", command="set", params={"vmax_axis_m_s": 1, "offset_m": 2.0}))
    assert (c.id, c.kind) == ("s", CommandKind.SET)
    assert c.changes == (("offset_m", 2.0), ("vmax_axis_m_s", 1.0))
    assert all(type(v) is float for _, v in c.changes)
    assert c.changes_dict() == {"offset_m": 2.0, "vmax_axis_m_s": 1.0}


def test_apply_set_names_what_it_refuses() -> None:
    """GIVEN a set the parser would never make (an unknown key), a non-set, and a value the tracker refuses
    WHEN applied THEN each CommandError says why and carries the id."""
    tracker, model = TrackerParams(), TargetModelParams()
    with pytest.raises(CommandError) as err:
        apply_set(Command("x1", CommandKind.SET, (("nope", 1.0),)), tracker, model)
    assert (err.value.message, err.value.command_id) == ("params.nope: not settable", "x1")
    with pytest.raises(CommandError) as err:
        apply_set(Command("x2", CommandKind.LAND), tracker, model)
    assert (err.value.message, err.value.command_id) == ("not a 'set' command: land", "x2")
    with pytest.raises(CommandError) as err:
        apply_set(Command("x3", CommandKind.SET, (("offset_m", -1.0),)), tracker, model)
    assert err.value.message == "rejected by the tracker: offset_m: must be > 0, got -1"
    assert err.value.command_id == "x3"
    new_tracker, new_model = apply_set(Command("x4", CommandKind.SET, (("t_recovery_s", 2.5),)), tracker, model)
    assert new_tracker == tracker and new_model.t_recovery_s == 2.5


def test_an_error_without_an_id_acks_with_a_null_id() -> None:
    """GIVEN a payload whose id cannot be read WHEN rejected THEN the error has no id and the ack says null."""
    with pytest.raises(CommandError) as err:
        parse_command(b"[]")
    assert err.value.command_id is None
    assert json.loads(ack_json(err.value.command_id, err.value.message))["id"] is None
    assert ack_json("a") == b'{"id":"a","ok":true,"error":null}'


def test_the_settable_table_is_built_from_the_set_schema() -> None:
    """GIVEN the `set` command's schema WHEN the table of settable keys is built THEN each key carries the schema's
    bounds and description and the section whose parameters have that field, in the schema's order; SETTABLE is
    that table. (The table is built at import, where mutation testing cannot reach it: this builds it again.)"""
    props = load_schema("cmd")["$defs"]["SetParams"]["properties"]
    tracker_fields = {f.name for f in dataclasses.fields(TrackerParams)}
    built = commands._settable()
    assert list(built) == list(props)
    for key, spec in built.items():
        section = "tracker" if key in tracker_fields else "target_model"
        p = props[key]
        assert spec == Settable(section, p["minimum"], p["maximum"], p["description"]), key
    assert dict(SETTABLE) == built


START = cmd(id="c1", command="start")


def answer(desk: CommandDesk, payload: bytes = START, retained: bool = False) -> tuple[str | None, str | None]:
    return asyncio.run(asyncio.wait_for(desk.answer(payload, retained), 1.0))  # the desk's own timeouts are shorter


def test_the_desk_acks_each_outcome_with_the_id_and_one_error_line(caplog: pytest.LogCaptureFixture) -> None:
    """GIVEN the desk between the MQTT bridge and the service's handler
    WHEN a command is malformed, retained, has no handler, or the handler accepts, refuses, hangs or fails
    THEN the desk answers (id, None) for an accepted command and (id, the reason) otherwise, and never raises."""
    seen: list[Command] = []

    def accept(c: Command) -> None:
        seen.append(c)

    async def accept_later(c: Command) -> str | None:
        await asyncio.sleep(0)
        return None

    def refuse(c: Command) -> str:
        return "not while landing"

    def reject(c: Command) -> None:
        raise CommandError("rejected here", c.id)

    async def hang(c: Command) -> None:
        await asyncio.sleep(3.0)

    def crash(c: Command) -> None:
        raise RuntimeError("bug")

    assert answer(CommandDesk(accept)) == ("c1", None)
    assert seen == [Command("c1", CommandKind.START)]
    assert answer(CommandDesk(accept_later)) == ("c1", None)
    assert answer(CommandDesk(refuse)) == ("c1", "not while landing")
    assert answer(CommandDesk(reject)) == ("c1", "rejected here")
    assert answer(CommandDesk(hang, timeout_s=0.05)) == ("c1", "the vehicle did not answer within 0.05 s")
    with caplog.at_level(logging.ERROR, logger="svt.commands"):
        assert answer(CommandDesk(crash)) == ("c1", "internal error: RuntimeError")
    (failed,) = [r for r in caplog.records if r.name == "svt.commands"]
    assert failed.getMessage() == f"command handler failed on {Command('c1', CommandKind.START)}"
    assert answer(CommandDesk(None)) == ("c1", "this vehicle has no command handler")
    seen.clear()
    assert answer(CommandDesk(accept), retained=True) == (
        "c1",
        "retained commands are rejected; publish commands with retain = false",
    )
    assert answer(CommandDesk(accept), b"{") == (
        None,
        "not valid JSON: Expecting property name enclosed in double quotes: line 1 column 2 (char 1)",
    )
    disabled = CommandDesk(accept, enabled=False)
    assert answer(disabled) == ("c1", "commands are disabled on this vehicle (mqtt.commands_enabled = false)")
    only_stop = CommandDesk(accept, allowed=(CommandKind.STOP,))
    assert answer(only_stop) == ("c1", "command 'start' is not allowed on this vehicle (mqtt.allowed_commands)")
    assert seen == [], "a rejected command reached the handler"
    assert json.loads(CommandDesk(accept).ack("c1", "why")) == {"id": "c1", "ok": False, "error": "why"}
    assert CommandDesk(accept).ack("c1", None) == b'{"id":"c1","ok":true,"error":null}'


def test_an_unknown_field_is_reported_before_a_bad_command() -> None:
    """GIVEN a command with both an unknown field and an unknown command name
    WHEN it is validated
    THEN the ack names the unknown field (the shape of the message first, then what it asks for), whatever the
    order of the fields."""
    for doc in ({"id": "a", "command": "fly", "x": 1}, {"x": 1, "id": "a", "command": "fly"}):
        with pytest.raises(CommandError) as e:
            parse_command(json.dumps(doc))
        assert e.value.message == "x: unknown field (known: id, command, params)"
        assert e.value.command_id == "a"
