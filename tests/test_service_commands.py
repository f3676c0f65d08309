"""Commands over MQTT to the running service (the full stack: px4-sitl-mock + `svt-companion run` + Mosquitto).

Every bad command gets an error ack on cmd/ack and changes nothing -- not the tracker's offset (read back from the
flight log, tick by tick), not the vehicle (the mock's ground truth); a valid `set` moves the pursuer to the new
standoff, and `hold` puts the vehicle in Hold.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mosquitto import mosquitto_available

from companion.flightlog import read_flight_log
from companion.schemas import validate
from svt_sim.fullstack import Flight, fly, stop_service, wait_state

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(not mosquitto_available(), reason="mosquitto is not installed"),
]


def standoff_m(f: Flight, window_s: float = 1.0) -> float:
    """Mean north distance pursuer -> target over a short window (the tracker's offset, as flown)."""
    d = []
    t_end = time.monotonic() + window_s
    while time.monotonic() < t_end:
        st = f.mock.state()
        d.append(st["p_target_ned_m"][0] - st["p_ned_m"][0])
        time.sleep(0.05)
    return float(np.mean(d))


BAD: list[tuple[bytes | dict[str, Any], str | None, str]] = [
    # (payload, the id the ack must carry, a fragment of its error)
    (b"{not json", None, "not valid JSON"),
    (b'["set"]', None, "expected a JSON object"),
    ({"command": "hold"}, None, "id: missing"),
    ({"id": 7, "command": "hold"}, None, "id: expected a string, got number 7"),
    ({"id": "b1", "command": "set", "params": {"offset_m": 1.5}, "force": True}, "b1", "force: unknown field"),
    ({"id": "b2", "command": "fly"}, "b2", "command: must be one of"),
    ({"id": "b3", "command": "set", "params": {"offset_m": "1.5"}}, "b3", "expected a number, got string"),
    ({"id": "b4", "command": "set", "params": {"offset_m": True}}, "b4", "expected a number, got boolean"),
    ({"id": "b5", "command": "set", "params": {"offset_m": 5.0}}, "b5", "offset_m: must be >= 0.5 and <= 3, got 5"),
    ({"id": "b6", "command": "set", "params": {"offset_m": 0.1}}, "b6", "offset_m: must be >= 0.5 and <= 3, got 0.1"),
    # one good value and one out of range: nothing is applied, not even the good one
    ({"id": "b7", "command": "set", "params": {"offset_m": 1.5, "gain_1_s": 99}}, "b7", "params.gain_1_s"),
    ({"id": "b8", "command": "set", "params": {"geofence": 10}}, "b8", "params.geofence: unknown field"),
    ({"id": "b9", "command": "set", "params": {}}, "b9", "'set' needs params"),
    ({"id": "b10", "command": "hold", "params": {"now": 1}}, "b10", "takes no params"),
    ({"id": "b11", "command": "set", "params": [1.5]}, "b11", "params: expected an object, got array"),
    # not in mqtt.allowed_commands on this vehicle: unauthorised
    ({"id": "b12", "command": "land"}, "b12", "not allowed on this vehicle"),
]


@pytest.mark.slow
def test_bad_commands_change_nothing_a_valid_set_moves_the_standoff_and_hold_holds(tmp_path: Path) -> None:
    ack_schema = "ack"
    with fly(tmp_path, ['mqtt.allowed_commands=["start", "stop", "hold", "set"]']) as f:
        assert f.listener is not None
        time.sleep(4.0)  # settle on the 1.0 m standoff
        assert abs(standoff_m(f) - 1.0) < 0.15
        t_bad = time.monotonic()
        for payload, cid, fragment in BAD:
            ack = f.command(payload)
            assert validate(ack, ack_schema) == [], ack
            assert ack["ok"] is False and ack["id"] == cid and fragment in ack["error"], (payload, ack)
        st = f.mock.state()
        assert st["mode"] == "OFFBOARD" and st["armed"], st  # `land` was refused: still tracking
        assert abs(standoff_m(f, 1.5) - 1.0) < 0.15
        t_good = time.monotonic()
        ack = f.command({"id": "g1", "command": "set", "params": {"offset_m": 1.5}})
        assert ack == {"id": "g1", "ok": True, "error": None}
        t_acked = time.monotonic()
        deadline = time.monotonic() + 10.0
        while abs(standoff_m(f, 0.5) - 1.5) > 0.15:
            assert time.monotonic() < deadline, "the pursuer did not move to the new 1.5 m standoff"
        assert f.mock.state()["mode"] == "OFFBOARD"
        ack = f.command({"id": "h1", "command": "hold"})
        assert ack == {"id": "h1", "ok": True, "error": None}
        st = wait_state(f.mock, lambda s: s["mode"] == "HOLD", 3.0, "Hold after the hold command")
        assert st["armed"] and st["landed"] == "IN_AIR"
        f.listener.wait_for("status", lambda b: b["state"] == "holding", 3.0)
        time.sleep(1.0)
        v = f.mock.state()["v_ned_m_s"]
        assert float(np.linalg.norm(v)) < 0.1, v
        assert stop_service(f.proc) == 0, f.service_log()
        ticks = read_flight_log(f.flight_log()).ticks
    # the offset in the flight log, tick by tick: 1.0 m through every bad command, 1.5 m once the good one landed
    flying = [tk for tk in ticks if np.all(np.isfinite(tk.offset_ned_m))]
    before = [tk.offset_ned_m[0] for tk in flying if t_bad - 1.0 <= tk.t_s < t_good]
    after = [tk.offset_ned_m[0] for tk in flying if tk.t_s > t_acked]
    assert before and set(np.round(before, 6)) == {1.0}
    assert after and set(np.round(after, 6)) == {1.5}


@pytest.mark.slow
def test_commands_disabled_in_the_config_are_refused_and_nothing_moves(tmp_path: Path) -> None:
    sets = ["mqtt.commands_enabled=false", "supervisor.auto_takeoff=false", "supervisor.auto_start=false"]
    with fly(tmp_path, sets, until_offboard_s=None) as f:
        assert f.listener is not None
        f.listener.wait_for("status", lambda b: b["state"] == "ready", 30.0)
        for cmd in ("start", "land", "hold"):
            ack = f.command({"id": f"c-{cmd}", "command": cmd})
            assert ack["ok"] is False and ack["id"] == f"c-{cmd}", ack
            assert "commands are disabled" in ack["error"], ack
        ack = f.command({"id": "c-set", "command": "set", "params": {"offset_m": 1.5}})
        assert ack["ok"] is False and "commands are disabled" in ack["error"], ack
        time.sleep(2.0)
        st = f.mock.state()
        assert not st["armed"] and st["landed"] == "ON_GROUND" and st["counters"]["setpoints"] == 0, st
        statuses = [b for b in f.listener.of("status") if isinstance(b, dict)]
        assert statuses[-1]["state"] == "ready"
        assert stop_service(f.proc) == 0, f.service_log()
