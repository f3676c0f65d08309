"""The pre-flight check's rules: GIVEN the autopilot's parameters and the companion's limits, THEN ok or wrong, and a
message naming the parameter, its value and what it should be."""

from __future__ import annotations

import pytest

from companion.config import CompanionConfig
from companion.preflight import PREFLIGHT_PARAMS, evaluate, failures, format_table, limits_from_config
from px4_sitl_mock.autopilot import PX4_PARAM_BY_NAME, AutopilotParams, param_value

LIMITS = limits_from_config(CompanionConfig())


def px4_defaults() -> dict[str, float]:
    """PX4's defaults as the mock serves them (its one parameter table)."""
    ap = AutopilotParams()
    return {n: param_value(ap, PX4_PARAM_BY_NAME[n]) for n in PREFLIGHT_PARAMS}


def wrong(params: dict[str, float]) -> set[str]:
    return {v.name for v in failures(evaluate(params, LIMITS))}


def test_every_parameter_it_reads_is_one_the_mock_serves() -> None:
    assert set(PREFLIGHT_PARAMS) <= set(PX4_PARAM_BY_NAME)


def test_px4_defaults_fail_on_the_offboard_loss_action_only() -> None:
    """COM_OBL_RC_ACT 0 (Position) without RC falls back to NAV_RCL_ACT 2 (Return): not a stop."""
    verdicts = evaluate(px4_defaults(), LIMITS)
    bad = failures(verdicts)
    assert {v.name for v in bad} == {"COM_OBL_RC_ACT", "NAV_RCL_ACT"}
    msg = bad[0].message()
    assert msg.startswith("COM_OBL_RC_ACT = 0 (Position), expected 5 (Hold) or 4 (Land)")


@pytest.mark.parametrize(
    ("changes", "bad"),
    [
        ({"COM_OBL_RC_ACT": 5}, set()),  # the install guide's setting
        ({"COM_OBL_RC_ACT": 4}, set()),
        ({"NAV_RCL_ACT": 1}, set()),  # Position with an RC pilot, and Hold without RC
        ({"COM_OBL_RC_ACT": 1, "NAV_RCL_ACT": 3}, set()),
        ({"COM_OBL_RC_ACT": 2, "NAV_RCL_ACT": 1}, {"COM_OBL_RC_ACT"}),  # Manual drifts
        ({"COM_OBL_RC_ACT": 7}, {"COM_OBL_RC_ACT"}),  # Disarm drops it
        ({"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": 0.0}, {"COM_OF_LOSS_T"}),
        ({"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": 30.0}, {"COM_OF_LOSS_T"}),  # the loss practically ignored
        ({"COM_OBL_RC_ACT": 5, "GF_ACTION": 1}, {"GF_ACTION"}),  # a warning does not stop a breach
        ({"COM_OBL_RC_ACT": 5, "GF_ACTION": 5}, set()),
        ({"COM_OBL_RC_ACT": 5, "BAT_CRIT_THR": 0.25}, {"BAT_CRIT_THR"}),  # the autopilot would act first
        # a lower envelope is flown, not refused (companion/core/vehicle_limits.py); an impossible one is wrong
        ({"COM_OBL_RC_ACT": 5, "MPC_XY_VEL_MAX": 2.0}, set()),
        ({"COM_OBL_RC_ACT": 5, "MPC_Z_VEL_MAX_DN": 0.5}, set()),
        ({"COM_OBL_RC_ACT": 5, "MPC_TILTMAX_AIR": 10.0}, set()),
        ({"COM_OBL_RC_ACT": 5, "MPC_XY_VEL_MAX": 0.0}, {"MPC_XY_VEL_MAX"}),
        ({"COM_OBL_RC_ACT": 5, "MPC_Z_VEL_MAX_UP": -1.0}, {"MPC_Z_VEL_MAX_UP"}),
        ({"COM_OBL_RC_ACT": 5, "MPC_TILTMAX_AIR": 90.0}, {"MPC_TILTMAX_AIR"}),
        ({"COM_OBL_RC_ACT": 5, "MPC_TILTMAX_AIR": 0.0}, {"MPC_TILTMAX_AIR"}),
        ({"COM_OBL_RC_ACT": 5, "MPC_THR_HOVER": 0.02}, {"MPC_THR_MIN", "MPC_THR_HOVER", "MPC_THR_MAX"}),
    ],
)
def test_each_rule(changes: dict[str, float], bad: set[str]) -> None:
    assert wrong({**px4_defaults(), **changes}) == bad


def test_a_parameter_the_autopilot_does_not_answer_is_wrong_and_named_missing() -> None:
    params = {**px4_defaults(), "COM_OBL_RC_ACT": 5}
    del params["GF_ACTION"]
    bad = failures(evaluate(params, LIMITS))
    assert [v.name for v in bad] == ["GF_ACTION"]
    assert bad[0].message() == "GF_ACTION = missing, expected 2 (Hold) or 5 (Land)"


def test_the_table_has_one_row_per_parameter_and_the_verdict() -> None:
    table = format_table(evaluate(px4_defaults(), LIMITS)).splitlines()
    assert table[0].split() == ["parameter", "value", "verdict", "expected"]
    assert len(table) == 1 + len(PREFLIGHT_PARAMS) + 1
    row = next(r for r in table if r.startswith("COM_OBL_RC_ACT"))
    assert "WRONG" in row and "0 (Position)" in row
    assert table[-1] == "preflight: FAILED (2 wrong)"
    ok = format_table(evaluate({**px4_defaults(), "COM_OBL_RC_ACT": 5}, LIMITS)).splitlines()
    assert ok[-1] == "preflight: ok" and all("WRONG" not in r for r in ok)


@pytest.mark.parametrize(
    ("name", "value", "lowers"),
    [
        ("MPC_XY_VEL_MAX", 2.0, "safety.v_max_h_m_s"),  # below safety.v_max_h_m_s 3
        ("MPC_Z_VEL_MAX_DN", 0.5, "safety.v_max_down_m_s"),
        ("MPC_TILTMAX_AIR", 10.0, "shaper.a_max_m_s2"),  # the shaper's 6.9 m/s^2 per axis needs 35 deg
    ],
)
def test_a_lower_envelope_is_ok_and_the_table_says_which_limit_it_lowers(name: str, value: float, lowers: str) -> None:
    verdicts = {v.name: v for v in evaluate({**px4_defaults(), "COM_OBL_RC_ACT": 5, name: value}, LIMITS)}
    assert verdicts[name].ok and verdicts[name].meaning == f"lowers {lowers}"
    defaults = {v.name: v for v in evaluate(px4_defaults(), LIMITS)}
    assert defaults[name].ok and defaults[name].meaning == ""
