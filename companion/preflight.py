"""The pre-flight check: the autopilot parameters the companion's safety relies on, judged before the first arm.

Pure: the service (and `svt-companion preflight`) read the parameters over the link and hand them here with the
companion's own limits; this module says, per parameter, ok or wrong and what it should be. Why each rule matters:

- COM_OF_LOSS_T: when the companion stops sending (a crash, its own watchdog), PX4 waits this long before its
  offboard-loss failsafe. Zero or long means the vehicle keeps flying the last setpoint. The geofence brake budgets
  for safety.blackout_s of that flight (companion/core/safety.py), so it must be no longer.
- COM_OBL_RC_ACT: what that failsafe does. Hold (5) or Land (4) stop the vehicle by themselves. Position (0) and
  Altitude (1) hand it to the RC pilot's sticks, and without RC PX4 falls back to NAV_RCL_ACT (failsafe.cpp
  checkModeFallback): safe only if that is Hold (1) or Land (3). Manual (2) drifts, Return (3) climbs to
  RTL_RETURN_ALT (indoors: into the ceiling), Terminate (6) and Disarm (7) drop the vehicle.
- GF_ACTION: a fence breach must stop the vehicle: Hold (2) or Land (5). None (0) and Warning (1) ignore the fence,
  Return (3) climbs, Terminate (4) drops it.
- BAT_CRIT_THR: the companion lands at supervisor.low_battery_fraction, which must come before the autopilot's own
  critical-battery failsafe (COM_LOW_BAT_ACT acts from BAT_CRIT_THR on).
- MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN, MPC_TILTMAX_AIR: the envelope the vehicle flies. PX4 clips a
  setpoint beyond it, so the companion's own speed and acceleration limits must fit inside, or the tracker's model
  of the vehicle is wrong. The service makes them fit: it flies the lower of its config and the vehicle's envelope
  (companion/core/vehicle_limits.py), so any valid value is ok and the table says which config limit it lowers.
- MPC_THR_MIN < MPC_THR_HOVER < MPC_THR_MAX: a thrust range that can hover.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from companion.config import CompanionConfig

__all__ = [
    "PREFLIGHT_PARAMS",
    "CompanionLimits",
    "ParamVerdict",
    "evaluate",
    "failures",
    "format_table",
    "limits_from_config",
]

# Every parameter the check reads, in the order the table prints them.
PREFLIGHT_PARAMS: tuple[str, ...] = (
    "COM_OF_LOSS_T",
    "COM_OBL_RC_ACT",
    "NAV_RCL_ACT",
    "GF_ACTION",
    "COM_LOW_BAT_ACT",
    "BAT_LOW_THR",
    "BAT_CRIT_THR",
    "BAT_EMERGEN_THR",
    "MPC_XY_VEL_MAX",
    "MPC_Z_VEL_MAX_UP",
    "MPC_Z_VEL_MAX_DN",
    "MPC_TILTMAX_AIR",
    "MPC_THR_MIN",
    "MPC_THR_HOVER",
    "MPC_THR_MAX",
    "MC_YAW_P",
    "MC_YAWRATE_MAX",
)

_OBL = {0: "Position", 1: "Altitude", 2: "Manual", 3: "Return", 4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}
_RCL = {0: "disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm", 7: "Hold (no failsafe)"}
_GF = {0: "None", 1: "Warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}
_LOW_BAT = {0: "Warning", 1: "Return", 2: "Land", 3: "Return, then Land"}
_GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class CompanionLimits:
    """What the companion itself will ask of the vehicle (from its config)."""

    blackout_s: float  # safety.blackout_s: the offboard loss the fence brake budgets for
    low_battery_fraction: float  # supervisor.low_battery_fraction
    v_max_h_m_s: float  # safety.v_max_h_m_s
    v_max_up_m_s: float
    v_max_down_m_s: float
    a_max_h_m_s2: float  # the shaper's largest horizontal acceleration


def limits_from_config(cfg: CompanionConfig) -> CompanionLimits:
    return CompanionLimits(
        blackout_s=cfg.safety.blackout_s,
        low_battery_fraction=cfg.supervisor.low_battery_fraction,
        v_max_h_m_s=cfg.safety.v_max_h_m_s,
        v_max_up_m_s=cfg.safety.v_max_up_m_s,
        v_max_down_m_s=cfg.safety.v_max_down_m_s,
        a_max_h_m_s2=max(cfg.shaper.a_max_m_s2[:2]),
    )


@dataclass(frozen=True)
class ParamVerdict:
    name: str
    value: float | None  # None: the autopilot did not answer
    ok: bool
    expected: str  # what it should be, in words
    meaning: str = ""  # the value in words (an action's name)

    def message(self) -> str:
        """One line naming the parameter, its value and what it should be."""
        got = "missing" if self.value is None else f"{_fmt(self.value)}{f' ({self.meaning})' if self.meaning else ''}"
        return f"{self.name} = {got}, expected {self.expected}"


def _fmt(v: float) -> str:
    return str(int(v)) if v == int(v) else f"{v:g}"


def _int(v: float | None) -> int | None:
    return int(v) if v is not None and math.isfinite(v) and v == int(v) else None


def evaluate(params: Mapping[str, float], limits: CompanionLimits) -> list[ParamVerdict]:
    """One verdict per PREFLIGHT_PARAMS entry (a parameter only shown, never wrong, gets ok=True)."""
    g = params.get
    out: list[ParamVerdict] = []

    def add(name: str, ok: bool, expected: str, meaning: str = "") -> None:
        v = g(name)
        out.append(ParamVerdict(name, v, v is not None and ok, expected, meaning))

    loss = g("COM_OF_LOSS_T")
    add(
        "COM_OF_LOSS_T",
        loss is not None and 0 < loss <= limits.blackout_s,
        f"> 0 and <= {_fmt(limits.blackout_s)} s (safety.blackout_s)",
    )
    obl, rcl = _int(g("COM_OBL_RC_ACT")), _int(g("NAV_RCL_ACT"))
    rcl_safe = rcl in (1, 3)
    obl_ok = obl in (4, 5) or (obl in (0, 1) and rcl_safe)
    add(
        "COM_OBL_RC_ACT",
        obl_ok,
        "5 (Hold) or 4 (Land); 0/1 only with NAV_RCL_ACT 1 (Hold) or 3 (Land)",
        _OBL.get(obl, "unknown") if obl is not None else "",
    )
    add(
        "NAV_RCL_ACT",
        obl not in (0, 1) or rcl_safe,
        "1 (Hold) or 3 (Land) when COM_OBL_RC_ACT is 0 or 1 (without RC, PX4 falls back to it)",
        _RCL.get(rcl, "unknown") if rcl is not None else "",
    )
    gf = _int(g("GF_ACTION"))
    add("GF_ACTION", gf in (2, 5), "2 (Hold) or 5 (Land)", _GF.get(gf, "unknown") if gf is not None else "")
    lba = _int(g("COM_LOW_BAT_ACT"))
    add("COM_LOW_BAT_ACT", True, "any (shown)", _LOW_BAT.get(lba, "unknown") if lba is not None else "")
    add("BAT_LOW_THR", True, "any (shown)")
    crit = g("BAT_CRIT_THR")
    add(
        "BAT_CRIT_THR",
        crit is not None and crit < limits.low_battery_fraction,
        f"< {_fmt(limits.low_battery_fraction)} (supervisor.low_battery_fraction: the companion lands first)",
    )
    add("BAT_EMERGEN_THR", True, "any (shown)")
    # The envelope: any valid value is ok, the service flies min(config, vehicle) (companion/core/vehicle_limits.py);
    # the table says which config limit a lower one replaces.
    for name, conf, key in (
        ("MPC_XY_VEL_MAX", limits.v_max_h_m_s, "safety.v_max_h_m_s"),
        ("MPC_Z_VEL_MAX_UP", limits.v_max_up_m_s, "safety.v_max_up_m_s"),
        ("MPC_Z_VEL_MAX_DN", limits.v_max_down_m_s, "safety.v_max_down_m_s"),
    ):
        v = g(name)
        lower = v is not None and 0 < v < conf
        add(
            name,
            v is not None and v > 0,
            f"> 0 m/s (flown: the lower of it and {key} {_fmt(conf)})",
            f"lowers {key}" if lower else "",
        )
    tilt_conf = math.degrees(math.atan2(limits.a_max_h_m_s2, _GRAVITY_M_S2))
    tilt = g("MPC_TILTMAX_AIR")
    add(
        "MPC_TILTMAX_AIR",
        tilt is not None and 0 < tilt < 90,
        f"> 0 and < 90 deg (below {tilt_conf:.1f} deg, atan of shaper.a_max / g, it lowers shaper.a_max)",
        "lowers shaper.a_max_m_s2" if tilt is not None and 0 < tilt < tilt_conf else "",
    )
    lo, hover, hi = g("MPC_THR_MIN"), g("MPC_THR_HOVER"), g("MPC_THR_MAX")
    thr_ok = lo is not None and hover is not None and hi is not None and 0 <= lo < hover < hi <= 1
    for name in ("MPC_THR_MIN", "MPC_THR_HOVER", "MPC_THR_MAX"):
        add(name, thr_ok, "0 <= MPC_THR_MIN < MPC_THR_HOVER < MPC_THR_MAX <= 1")
    # The heading loop: SVT+ models its turning camera with it (companion/core/envelope.py)
    for name, unit in (("MC_YAW_P", "1/s"), ("MC_YAWRATE_MAX", "deg/s")):
        v = g(name)
        add(name, v is not None and math.isfinite(v) and v > 0, f"> 0 {unit} (SVT+'s camera turns as it says)")
    return out


def failures(verdicts: list[ParamVerdict]) -> list[ParamVerdict]:
    return [v for v in verdicts if not v.ok]


def format_table(verdicts: list[ParamVerdict]) -> str:
    """The table `svt-companion preflight` prints: parameter, value, ok/wrong, what it should be."""
    rows = [
        (
            v.name,
            "missing" if v.value is None else _fmt(v.value) + (f" ({v.meaning})" if v.meaning else ""),
            "ok" if v.ok else "WRONG",
            v.expected,
        )
        for v in verdicts
    ]
    head = ("parameter", "value", "verdict", "expected")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(3)]
    lines = [f"{head[0]:<{widths[0]}}  {head[1]:<{widths[1]}}  {head[2]:<{widths[2]}}  {head[3]}"]
    lines += [f"{a:<{widths[0]}}  {b:<{widths[1]}}  {c:<{widths[2]}}  {d}" for a, b, c, d in rows]
    bad = failures(verdicts)
    lines.append(f"preflight: {'ok' if not bad else f'FAILED ({len(bad)} wrong)'}")
    return "\n".join(lines)
