"""The companion checks the vehicle before and while it flies, in the full stack (px4-sitl-mock + `svt-companion run`
with the real MAVSDK client + a real Mosquitto):

- the pre-flight check, alone (`svt-companion preflight`) and in the service, with PX4's defaults (wrong: the
  offboard-loss failsafe would hand a vehicle without RC to Return) and with the install guide's parameters;
- the vehicle's envelope: the service reads it from the parameters and flies the lower of it and its config;
- the low-battery rule: the companion stops tracking and lands before the autopilot's own battery failsafe;
- a second MAVLink client (a ground station, the pilot's switch) ending OFFBOARD: the companion stops and says so.
"""

from __future__ import annotations

import itertools
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from mock_process import start_mock
from mosquitto import mosquitto_available
from pymavlink.dialects.v20 import common as mav

from companion.config import load_config
from companion.core.envelope import ENVELOPE_PARAMS, envelope_read
from companion.core.vehicle_limits import within_envelope
from companion.flightlog import read_flight_log
from companion.schemas import validate
from px4_sitl_mock.autopilot import PX4_PARAM_BY_NAME, AutopilotParams, param_value
from svt_sim.fullstack import SIM_CONFIG, fly, wait_state
from svt_sim.mock_process import INSTALL_PX4_PARAMS

pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.timeout(180),
    pytest.mark.skipif(not mosquitto_available(), reason="mosquitto is not installed"),
]


def preflight_cli(url: str, *sets: str) -> subprocess.CompletedProcess[str]:
    cmd = [
        sys.executable,
        "-m",
        "companion.cli",
        "preflight",
        "--config",
        str(SIM_CONFIG),
        "--set",
        f"autopilot.url={url}",
    ]
    for s in sets:
        cmd += ["--set", s]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def test_preflight_command_prints_the_table_and_fails_on_px4_defaults() -> None:
    with start_mock("--no-camera", px4_params=()) as mock:
        bad = preflight_cli(mock.mavsdk_url)
    assert bad.returncode == 1, bad.stderr
    lines = bad.stdout.splitlines()
    assert lines[1].startswith("vehicle envelope: no limit below the config's"), lines[1]
    rows = {line.split()[0]: line for line in lines[3:-1]}
    assert "WRONG" in rows["COM_OBL_RC_ACT"] and "0 (Position)" in rows["COM_OBL_RC_ACT"]
    assert " ok " in rows["COM_OF_LOSS_T"] and rows["COM_OF_LOSS_T"].split()[1] == "1"
    assert bad.stdout.splitlines()[-1] == "preflight: FAILED (2 wrong)"

    # the install guide's COM_OBL_RC_ACT=5, on a vehicle slower than the config: flown, not refused
    with start_mock("--no-camera", px4_params=(*INSTALL_PX4_PARAMS, "MPC_XY_VEL_MAX=2")) as mock:
        good = preflight_cli(mock.mavsdk_url)
    assert good.returncode == 0, good.stdout + good.stderr
    assert good.stdout.splitlines()[-1] == "preflight: ok"
    assert "WRONG" not in good.stdout
    assert "from the vehicle: safety.v_max_h_m_s 3 -> 2 (MPC_XY_VEL_MAX)" in good.stdout.splitlines()[1]
    assert "lowers safety.v_max_h_m_s" in next(r for r in good.stdout.splitlines() if r.startswith("MPC_XY_VEL_MAX"))


def test_preflight_command_without_an_autopilot_is_a_one_line_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nobody answers here
        res = preflight_cli(f"udpout://127.0.0.1:{port}", "autopilot.connect_timeout_s=1.0")
    assert res.returncode == 1
    assert res.stderr.strip().splitlines()[-1].startswith("svt-companion: error: no autopilot on")


def test_a_bad_parameter_set_keeps_the_service_out_of_ready_and_says_which(tmp_path: Path) -> None:
    """examples/sim.toml takes off by itself once ready: with PX4's defaults it must not even arm."""
    with fly(tmp_path, until_offboard_s=None, px4_params=()) as f:
        assert f.listener is not None
        f.listener.wait_for("status", lambda b: b.get("state") == "preflight_failed", 30.0)
        ev = f.listener.wait_for(
            "event", lambda b: b["kind"] == "failsafe" and b["data"].get("parameter") == "COM_OBL_RC_ACT", 5.0
        )
        assert ev["data"]["value"] == 0 and "5 (Hold)" in ev["data"]["expected"]
        assert ev["message"].startswith("preflight: COM_OBL_RC_ACT = 0 (Position), expected 5 (Hold)")
        time.sleep(3.0)  # time enough to have armed and taken off
        st = f.mock.state()
        assert not st["armed"] and st["landed"] == "ON_GROUND", st
        status = f.listener.of("status")
        assert status and all(s["state"] in ("waiting_for_autopilot", "preflight_failed") for s in status)
        assert [s for s in status if validate(s, "status")] == []
        assert [e for e in f.listener.of("event") if validate(e, "event")] == []
        # a start command does nothing either
        ack = f.command({"id": "s1", "command": "start"})
        assert not ack["ok"] and "preflight_failed" in ack["error"], ack
        assert not f.mock.state()["armed"]


def test_the_install_guides_parameters_pass_and_it_flies(tmp_path: Path) -> None:
    with fly(tmp_path, until_offboard_s=90.0) as f:
        assert f.listener is not None
        preflight = [e for e in f.listener.of("event") if e["data"].get("cause") == "preflight"]
        assert preflight == []
        # PX4's default envelope is above every configured limit: the config's fly, none from the vehicle
        (env,) = [e for e in f.listener.of("event") if e["data"].get("cause") == "envelope"]
        cfg = load_config(SIM_CONFIG, check_files_exist=False)
        assert env["kind"] == "info" and env["data"]["from_vehicle"] == "", env
        a_flown = [env["data"][f"shaper_a_max_{ax}_m_s2"] for ax in "ned"]
        assert a_flown == pytest.approx(cfg.shaper.a_max_m_s2, abs=1e-4)
        assert env["data"]["v_max_h_m_s"] == cfg.safety.v_max_h_m_s
        states = [e["message"] for e in f.listener.of("event") if e["kind"] == "state_change"]
        assert states[:2] == ["waiting_for_autopilot -> arming", "arming -> taking_off"], states  # ready, then on


def test_a_lowered_envelope_is_the_one_the_service_flies(tmp_path: Path) -> None:
    """GIVEN a vehicle whose tilt limit (5 deg: 0.61 m/s^2 per horizontal axis) and horizontal speed limit (2 m/s) are
    below the config's shaper and safety limits, and whose heading loop is slower than PX4's default, WHEN the service
    connects and flies, THEN it says the vehicle set them, models the vehicle's heading loop, and its shaped commands
    never accelerate beyond the vehicle's limit, though they reach it."""
    lowered = ("MPC_TILTMAX_AIR=5", "MPC_XY_VEL_MAX=2", "MC_YAW_P=1.5", "MC_YAWRATE_MAX=60")
    with fly(tmp_path, until_offboard_s=90.0, px4_params=(*INSTALL_PX4_PARAMS, *lowered)) as f:
        assert f.listener is not None
        time.sleep(4.0)  # the approach from the takeoff point to the standoff ramps at the limit
        (env,) = [e for e in f.listener.of("event") if e["data"].get("cause") == "envelope"]
        ap = AutopilotParams()  # the mock's defaults, but for the four set above
        vehicle = {n: param_value(ap, PX4_PARAM_BY_NAME[n]) for n in ENVELOPE_PARAMS}
        vehicle |= {"MPC_TILTMAX_AIR": 5.0, "MPC_XY_VEL_MAX": 2.0, "MC_YAW_P": 1.5, "MC_YAWRATE_MAX": 60.0}
        cfg = load_config(SIM_CONFIG, check_files_exist=False)
        want = within_envelope(cfg.shaper, cfg.safety, envelope_read(vehicle))
        assert env["kind"] == "info" and "MPC_TILTMAX_AIR" in env["message"] and "MPC_XY_VEL_MAX" in env["message"]
        assert set(env["data"]["from_vehicle"].split(",")) == {x.key for x in want.lowered}
        a_want = want.shaper.a_max_m_s2
        assert [env["data"][f"shaper_a_max_{ax}_m_s2"] for ax in "ned"] == pytest.approx(a_want, abs=1e-4)
        assert a_want[0] < 0.62 and env["data"]["v_max_h_m_s"] == 2.0
        # the heading loop SVT+'s camera model turns with is the vehicle's, read with the envelope
        assert env["data"]["yaw_p_1_s"] == 1.5 and env["data"]["yaw_rate_max_deg_s"] == 60.0
        assert f.mock.state()["mode"] == "OFFBOARD"
    ticks = read_flight_log(f.flight_log()).ticks
    dt = 1.0 / cfg.control.rate_hz
    dv = [
        abs(b.v_cmd_ned_m_s[i] - a.v_cmd_ned_m_s[i]) / dt
        for a, b in itertools.pairwise(ticks)
        if any(a.v_cmd_ned_m_s) and any(b.v_cmd_ned_m_s)  # both engaged (not the step to zero on landing)
        for i in (0, 1)
    ]
    assert len(dv) > 100
    assert max(dv) <= a_want[0] + 1e-6  # the shaper flies the vehicle's limit ...
    assert max(dv) > 0.9 * a_want[0]  # ... and reaches it: the config's 6.9 m/s^2 would show here


def test_low_battery_stops_tracking_and_lands_before_the_autopilot_failsafe(tmp_path: Path) -> None:
    """supervisor.low_battery_fraction 0.2 against the mock's battery: 22 % left when tracking,
    draining at 1 % per 0.6 s of flight (--battery-endurance-s 60). The companion lands at 20 %; PX4's own warning
    starts at BAT_LOW_THR 15 % and its failsafe at BAT_CRIT_THR 7 %: it never gets there."""
    sets = ["supervisor.low_battery_fraction=0.2", "supervisor.on_stop=hold"]
    mock_args = (
        "--scenario",
        "ellip",
        "--offset",
        "1.0",
        "--battery-endurance-s",
        "60",
        "--param",
        "COM_LOW_BAT_ACT=2",
    )
    with fly(tmp_path, sets, mock_args) as f:
        assert f.listener is not None
        f.mock.control("battery 0.22")
        ev = f.listener.wait_for("event", lambda b: b["data"].get("cause") == "low_battery", 10.0)
        assert ev["kind"] == "failsafe" and ev["data"]["threshold"] == 0.2
        assert 0.17 < ev["data"]["battery_fraction"] < 0.2, ev
        assert ev["message"].startswith("battery 1") and "stop tracking and land" in ev["message"]
        st = wait_state(f.mock, lambda s: s["mode"] == "LAND", 5.0, "the companion's land")
        assert st["battery_warning"] == "NONE"  # the autopilot had not warned yet: the companion came first
        st = wait_state(f.mock, lambda s: s["landed"] == "ON_GROUND" and not s["armed"], 30.0, "landed")
        f.listener.wait_for("event", lambda b: b["message"] == "landing -> landed", 10.0)
        changes = [e for e in f.listener.of("event") if e["kind"] == "state_change"]
        # the landing is the low battery's (from tracking; on a starved machine the tick watchdog may have put it
        # in failsafe a moment before, and the low battery lands it from there just the same)
        to_landing = [e for e in changes if e["message"].endswith("-> landing")]
        assert len(to_landing) == 1 and to_landing[0]["data"]["trigger"] == "low_battery", changes
        assert changes[-1]["message"] == "landing -> landed", changes
        status = f.listener.of("status")
        fractions = [s["battery_fraction"] for s in status if s.get("battery_fraction") is not None]
        assert fractions and min(fractions) < 0.2 and max(fractions) > 0.9  # the status carried the charge


class _Gcs:
    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", port)
        self.mav = mav.MAVLink(self, srcSystem=250, srcComponent=190)

    def write(self, data: bytes) -> None:
        self.sock.sendto(bytes(data), self.addr)


def test_a_ground_station_mode_change_ends_offboard_and_the_companion_stops_and_says_so(tmp_path: Path) -> None:
    with fly(tmp_path, until_offboard_s=90.0) as f:
        assert f.listener is not None
        time.sleep(1.0)
        gcs = _Gcs(f.mock.mavlink_port)
        try:
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)  # Position mode
            ev = f.listener.wait_for("event", lambda b: b["data"].get("cause") == "mode_change", 5.0)
        finally:
            gcs.sock.close()
        assert ev["kind"] == "failsafe" and "stopped commanding" in ev["message"] and "posctl" in ev["message"]
        f.listener.wait_for("status", lambda b: b["state"] == "failsafe", 3.0)
        n0 = f.mock.state()["counters"]["setpoints"]
        time.sleep(1.5)
        st: dict[str, Any] = f.mock.state()
        assert st["mode"] == "POSCTL"  # the companion did not take it back
        assert st["counters"]["setpoints"] - n0 <= 2
