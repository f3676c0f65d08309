"""MQTT command validation: malformed, unauthorised and out-of-range commands are rejected and change nothing."""

from __future__ import annotations

import json
import re

import pytest

from companion.commands import (
    MAX_PAYLOAD_BYTES,
    SETTABLE,
    Command,
    CommandError,
    CommandKind,
    ack_json,
    ack_payload,
    apply_set,
    parse_command,
)
from companion.core.params import TargetModelParams, TrackerParams
from companion.schemas import json_schema, load_schema, validate


def cmd(**doc: object) -> bytes:
    return json.dumps(doc).encode()


@pytest.mark.parametrize("name", ["start", "stop", "hold", "land"])
def test_simple_commands(name: str) -> None:
    c = parse_command(cmd(id="a1", command=name))
    assert c == Command("a1", CommandKind(name))
    assert parse_command(cmd(id="a1", command=name, params={})) == c
    assert validate(json.loads(cmd(id="a1", command=name)), "cmd") == []


def test_set_command() -> None:
    c = parse_command(cmd(id="s-1", command="set", params={"offset_m": 1.5, "t_recovery_s": 2}))
    assert c.kind is CommandKind.SET
    assert c.changes == (("offset_m", 1.5), ("t_recovery_s", 2.0))
    tracker, model = apply_set(c, TrackerParams(), TargetModelParams())
    assert tracker.offset_m == 1.5 and model.t_recovery_s == 2.0
    assert tracker.vmax_axis_m_s == TrackerParams().vmax_axis_m_s  # nothing else changed


def test_set_bounds_edges_are_inclusive() -> None:
    for key, spec in SETTABLE.items():
        for x in (spec.lo, spec.hi):
            c = parse_command(cmd(id="e", command="set", params={key: x}))
            apply_set(c, TrackerParams(), TargetModelParams())


def test_settable_keys_exist_in_their_sections() -> None:
    sections = {"tracker": TrackerParams(), "target_model": TargetModelParams()}
    for key, spec in SETTABLE.items():
        assert hasattr(sections[spec.section], key), key
        assert spec.lo <= getattr(sections[spec.section], key) <= spec.hi, f"default of {key} outside its set bounds"


def test_settable_table_matches_the_cmd_schema() -> None:
    props = load_schema("cmd")["$defs"]["SetParams"]["properties"]
    assert set(props) == set(SETTABLE)
    for key, spec in SETTABLE.items():
        assert (props[key]["minimum"], props[key]["maximum"]) == (spec.lo, spec.hi)


REJECTED: list[tuple[bytes | str, str | None, str]] = [
    # (payload, the id the ack carries, a fragment of the error)
    (b"", None, "not valid JSON"),
    (b"{", None, "not valid JSON"),
    (b"\xff\xfe", None, "not valid JSON"),
    (b'"start"', None, "expected a JSON object, got string"),
    (b"[1, 2]", None, "expected a JSON object, got array"),
    (b"null", None, "expected a JSON object, got null"),
    (cmd(command="start"), None, "id: missing"),
    (cmd(id=7, command="start"), None, "id: expected a string, got number 7"),
    (cmd(id="", command="start"), None, "id: must be 1-64 letters, digits or '_.:-', got ''"),
    (cmd(id="a b", command="start"), None, "id: must be 1-64 letters"),
    (cmd(id="x" * 65, command="start"), None, "id: must be 1-64 letters"),
    (cmd(id="a", command="start", extra=1), "a", "extra: unknown field (known: id, command, params)"),
    (cmd(id="a"), "a", "command: missing"),
    (cmd(id="a", command=3), "a", "command: expected a string, got number 3"),
    (cmd(id="a", command="START"), "a", "command: must be one of start, stop, hold, land, set, got 'START'"),
    (cmd(id="a", command="arm"), "a", "command: must be one of"),
    (cmd(id="a", command="start", params=[]), "a", "params: expected an object, got array"),
    (cmd(id="a", command="land", params={"offset_m": 1}), "a", "takes no params"),
    (cmd(id="a", command="set"), "a", "'set' needs params"),
    (cmd(id="a", command="set", params={}), "a", "'set' needs params"),
    (
        cmd(id="a", command="set", params={"kind": "baseline"}),
        "a",
        "params.kind: unknown field (known fields of [params]: offset_m,",
    ),
    (cmd(id="a", command="set", params={"pursuer_v_max_m_s": 9}), "a", "params.pursuer_v_max_m_s: unknown field"),
    (cmd(id="a", command="set", params={"offset_m": "1"}), "a", "params.offset_m: expected a number, got string"),
    (cmd(id="a", command="set", params={"offset_m": True}), "a", "params.offset_m: expected a number, got boolean"),
    (cmd(id="a", command="set", params={"offset_m": None}), "a", "expected a number, got null"),
    (cmd(id="a", command="set", params={"offset_m": [1]}), "a", "expected a number, got array"),
    (
        cmd(id="a", command="set", params={"offset_m": 0.49}),
        "a",
        "params.offset_m: must be >= 0.5 and <= 3, got 0.49",
    ),
    (cmd(id="a", command="set", params={"offset_m": 3.01}), "a", "params.offset_m: must be >= 0.5 and <= 3, got 3.01"),
    (cmd(id="a", command="set", params={"offset_m": -1}), "a", "must be >= 0.5"),
    (
        cmd(id="a", command="set", params={"vmax_axis_m_s": 1e9}),
        "a",
        "params.vmax_axis_m_s: must be >= 0.1 and <= 2, got 1000000000",
    ),
    (b'{"id": "a", "command": "set", "params": {"offset_m": NaN}}', None, "not valid JSON"),
    (b'{"id": "a", "command": "set", "params": {"offset_m": Infinity}}', None, "not valid JSON"),
    (b'{"id": "a", "command": "set", "params": {"offset_m": 1e999}}', "a", "must be a finite number, got inf"),
    # one bad key among good ones: the whole command is rejected (never half-applied)
    (
        cmd(id="a", command="set", params={"offset_m": 1.5, "gain_1_s": 99}),
        "a",
        "params.gain_1_s: must be >= 0.2 and <= 3, got 99",
    ),
    (b"{" + b" " * MAX_PAYLOAD_BYTES + b"}", None, "payload too large"),
    # json keeps the last of two equal keys: this one would have landed
    (b'{"id": "a", "command": "start", "command": "land"}', None, "not valid JSON: duplicate key 'command'"),
    (b'{"id": "a", "command": "set", "params": {"offset_m": 1.0, "offset_m": 2.9}}', None, "duplicate key 'offset_m'"),
    # 4 KB of brackets exhaust json's stack (RecursionError, not ValueError): one rejected command, not a crash
    (b'{"id": "a", "command": "start", "x": ' + b"[" * 2000 + b"]" * 2000 + b"}", None, "nested too deeply"),
    (b'{"id": "a", "command": "set", "params": {"offset_m": ' + b"[" * 1000 + b"]" * 1000 + b"}}", None, "nested"),
]


@pytest.mark.parametrize(
    ("payload", "cid", "fragment"), REJECTED, ids=[f"{i}:{r[2][:24]}" for i, r in enumerate(REJECTED)]
)
def test_malformed_or_out_of_range_commands_are_rejected(payload: bytes | str, cid: str | None, fragment: str) -> None:
    with pytest.raises(CommandError) as ei:
        parse_command(payload)
    assert ei.value.command_id == cid
    assert fragment in ei.value.message, ei.value.message
    assert "\n" not in ei.value.message
    ack = json.loads(ack_json(ei.value.command_id, ei.value.message))
    assert ack == {"id": cid, "ok": False, "error": ei.value.message}
    assert validate(ack, "ack") == []


def test_the_committed_schema_files_are_generated_from_the_models() -> None:
    """companion/schemas/*.json (what ground tools read) cannot drift from the models the service validates with."""
    from companion.schemas.__main__ import main as regenerate

    for name in ("status", "event", "cmd", "ack"):
        assert load_schema(name) == json_schema(name), f"run python -m companion.schemas ({name}.json is stale)"
    assert regenerate(["--check"]) == 0


def test_unauthorised_commands() -> None:
    with pytest.raises(CommandError, match="commands are disabled") as ei:
        parse_command(cmd(id="u1", command="land"), enabled=False)
    assert ei.value.command_id == "u1"
    allowed = {CommandKind.HOLD, CommandKind.STOP}
    assert parse_command(cmd(id="u2", command="hold"), allowed=allowed).kind is CommandKind.HOLD
    for name in ("start", "land", "set"):
        params = {"offset_m": 1.0} if name == "set" else {}
        with pytest.raises(CommandError, match=f"command '{name}' is not allowed"):
            parse_command(cmd(id="u3", command=name, params=params), allowed=allowed)
    # disabled wins over a malformed command only after the command is understood: garbage is still "not JSON"
    with pytest.raises(CommandError, match="not valid JSON"):
        parse_command(b"garbage", enabled=False)


def test_apply_set_is_all_or_nothing() -> None:
    tracker, model = TrackerParams(), TargetModelParams()
    bad = Command("x", CommandKind.SET, (("offset_m", 1.5), ("no_such_key", 1.0)))
    with pytest.raises(CommandError):
        apply_set(bad, tracker, model)
    with pytest.raises(CommandError, match="not a 'set' command"):
        apply_set(Command("x", CommandKind.HOLD), tracker, model)
    # the inputs are frozen, so "nothing changed" means: the same objects come back only from a success
    assert tracker == TrackerParams() and model == TargetModelParams()


def test_ack_payload() -> None:
    assert ack_payload("a") == {"id": "a", "ok": True, "error": None}
    assert ack_payload(None, "bad") == {"id": None, "ok": False, "error": "bad"}
    assert json.loads(ack_json("a")) == {"id": "a", "ok": True, "error": None}
    assert validate(ack_payload("a"), "ack") == []


def test_the_payload_validator_finds_each_kind_of_violation() -> None:
    """The validator the MQTT tests check payloads with can fail, with one line naming the field and the value."""
    status = "status"
    good = {
        "t_s": 1.0,
        "state": "tracking",
        "mode": "visual",
        "visible": True,
        "target_ned_m": None,
        "pursuer_ned_m": [0.0, 0.0, -1.0],
        "setpoint_ned_m_s": [0.0, 0.0, 0.0],
        "ftv": 0.5,
    }
    assert validate(good, status) == []
    bad = [
        ({**good, "t_s": "1"}, "t_s: expected a number, got string '1'"),
        ({**good, "state": "flying"}, "state: must be one of waiting_for_autopilot, preflight_failed, ready,"),
        ({**good, "visible": 1}, "visible: expected true or false, got number 1"),
        ({**good, "pursuer_ned_m": [0.0, 0.0]}, "pursuer_ned_m: expected an array of 3 numbers, got 2 values"),
        ({**good, "pursuer_ned_m": [0.0, 0.0, 1.0, 2.0]}, "pursuer_ned_m: expected an array of 3 numbers, got 4"),
        ({**good, "pursuer_ned_m": [0.0, "x", 1.0]}, "pursuer_ned_m: [1]: expected a number, got string 'x'"),
        ({**good, "ftv": 1.5}, "ftv: must be >= 0 and <= 1, got 1.5"),
        ({**good, "ftv": float("nan")}, "ftv: must be a finite number, got nan"),
        ({**good, "extra": 1}, "extra: unknown field"),
        ({k: v for k, v in good.items() if k != "mode"}, "mode: missing"),
    ]
    for doc, fragment in bad:
        errors = validate(doc, status)
        assert any(fragment in e for e in errors), (doc, errors)
    assert validate({"id": "a b", "command": "hold"}, "cmd") == [
        "id: must be 1-64 letters, digits or '_.:-', got 'a b'"
    ]


def test_status_mode_enum_is_the_cores_mode() -> None:
    from companion.core.types import Mode, SwitchReason

    assert load_schema("status")["$defs"]["Mode"]["enum"] == [m.value for m in Mode]
    assert {r.value for r in SwitchReason}  # names used in mode_switch events (data.reason)


def test_docs_list_the_settable_keys_with_their_bounds() -> None:
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "mqtt.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| ([0-9.]+) - ([0-9.]+) \|", doc, re.M)
    assert {k: (float(lo), float(hi)) for k, lo, hi in rows} == {k: (s.lo, s.hi) for k, s in SETTABLE.items()}
