"""The service's configuration: one TOML file -> one frozen, validated `CompanionConfig`.

Every key is declared here, with its type and its range; an unknown key, a wrong type or a value out of range is an
error that names the key, e.g. ``config: tracker.offset_m: must be > 0, got -1``. All problems of a file are
collected, one line each, into a single `ConfigError`. Keys and units are documented in docs/configuration.md.

The core's sections reuse the core's frozen parameter classes (companion/core/params.py); the service-side sections
are defined below. `shaper.dt_s` is not a key: it is derived from `control.rate_hz`.

Paths (camera.calibration, mqtt.password_file, TLS files, log.dir) are resolved relative to the config file's
directory. `load_config(..., check_files=True)` also checks the files that a run would open: the calibration exists
and its resolution matches the camera's, and (when MQTT is on) the password and TLS files exist.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.core.params import (
    EstimatorParams,
    Geofence,
    MarkerParams,
    SafetyParams,
    ShaperParams,
    TargetModelParams,
    TrackerParams,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

__all__ = [
    "AutopilotConfig",
    "CameraConfig",
    "CompanionConfig",
    "ConfigError",
    "ControlConfig",
    "LogConfig",
    "LogLevel",
    "MqttConfig",
    "MqttTlsConfig",
    "StopAction",
    "SupervisorConfig",
    "VehicleConfig",
    "check_files",
    "load_config",
    "parse_config",
    "parse_override",
    "read_camera_info_size",
]


class ConfigError(ValueError):
    """One or more problems in a configuration; `problems` holds one line each."""

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems: tuple[str, ...] = tuple(problems)
        super().__init__("\n".join(self.problems))


# --- the service-side sections ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limit:
    """Range and choices of one key; `None` means unbounded. `lo_open` excludes lo itself (> instead of >=)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | None = None
    pattern: str | None = None  # a regular expression a string must match fully
    pattern_doc: str = ""


class StopAction(enum.Enum):
    """What the service does on stop (SIGTERM, `stop` command) while flying."""

    HOLD = "hold"
    LAND = "land"


class LogLevel(enum.Enum):
    DEBUG = "debug"
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


_POSITIVE = Limit(lo=0.0, lo_open=True)
_PORT = Limit(lo=1, hi=65535)
# An MQTT topic level: no wildcards, no separators, so the id cannot widen a subscription.
_TOPIC_LEVEL = Limit(pattern=r"[A-Za-z0-9_.-]{1,64}", pattern_doc="1-64 letters, digits, '_', '.', '-'")
_TOPIC_PREFIX = Limit(
    pattern=r"[A-Za-z0-9_.-]{1,64}(/[A-Za-z0-9_.-]{1,64}){0,4}",
    pattern_doc="1-5 '/'-separated levels of letters, digits, '_', '.', '-' (no wildcards, no leading '/')",
)


@dataclass(frozen=True)
class VehicleConfig:
    id: str = "svt1"  # the vehicle's name in MQTT topics and logs


@dataclass(frozen=True)
class AutopilotConfig:
    # A MAVSDK connection URL: udpin://0.0.0.0:14540, udpout://127.0.0.1:PORT, tcpout://HOST:PORT,
    # serial:///dev/ttyTHS1:921600.
    url: str = "udpin://0.0.0.0:14540"
    connect_timeout_s: float = 30.0  # waiting for the first autopilot heartbeat
    command_timeout_s: float = 10.0  # arm, takeoff, land, offboard start/stop


@dataclass(frozen=True)
class CameraConfig:
    # "v4l2:/dev/video0", "gst:<GStreamer pipeline ending in appsink>", "tcp://127.0.0.1:PORT" (the mock's camera),
    # "file:video.mp4".
    source: str = "v4l2:/dev/video0"
    calibration: Path = field(default=Path("camera_info.yaml"))  # ROS camera_info YAML written by svt-calibrate
    width: int = 640  # px
    height: int = 480  # px
    fps: float = 100.0  # frame rate asked of the camera; the delivered one is measured
    fourcc: str = "MJPG"
    # Mounting: the optical centre in the body FRD frame, and the pitch of the optical axis (positive = up).
    mount_offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_pitch_deg: float = 0.0
    stale_frame_s: float = 0.5  # no new frame this long -> camera reported stalled


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 50.0  # the fixed control-tick rate
    # systemd's WATCHDOG=1 is sent only while the measured tick rate stays above this fraction of rate_hz.
    watchdog_min_rate_fraction: float = 0.8


@dataclass(frozen=True)
class MqttTlsConfig:
    enabled: bool = False
    ca_file: Path | None = None  # CA to verify the broker with; none: the system's trust store
    cert_file: Path | None = None  # client certificate (mutual TLS), with key_file
    key_file: Path | None = None
    insecure: bool = False  # skip the broker host name check (self-signed test brokers only)


_ALL_COMMANDS = ("start", "stop", "hold", "land", "set")


@dataclass(frozen=True)
class MqttConfig:
    host: str = ""  # broker host name; empty = no MQTT
    port: int = 1883
    prefix: str = "svt"  # topics are {prefix}/{vehicle.id}/...
    client_id: str = ""
    username: str = ""  # empty: anonymous
    password_file: Path | None = None  # a file holding the password (first line), never the password itself
    tls: MqttTlsConfig = field(default_factory=MqttTlsConfig)
    commands_enabled: bool = False  # off: every command gets an error ack
    allowed_commands: tuple[str, ...] = _ALL_COMMANDS
    status_rate_hz: float = 5.0
    keepalive_s: int = 10
    timeout_s: float = 2.0  # bound on every broker operation (connect, publish)
    reconnect_min_s: float = 0.2  # back-off starts here, doubles to reconnect_max_s
    reconnect_max_s: float = 10.0
    event_queue_size: int = 256  # when full, the oldest event is dropped and counted


@dataclass(frozen=True)
class LogConfig:
    dir: Path = field(default=Path("/var/log/svt-companion"))  # flight logs, one per run
    level: LogLevel = field(default=LogLevel.INFO)
    flight_log: bool = True  # write the per-tick flight log


@dataclass(frozen=True)
class SupervisorConfig:
    on_stop: StopAction = field(default=StopAction.HOLD)  # action on SIGTERM/SIGINT or a `stop` command while flying
    takeoff_alt_m: float = 1.5  # must lie inside the geofence's altitude range
    auto_takeoff: bool = False  # arm and take off by itself once ready (simulation)
    auto_start: bool = False  # start tracking by itself once airborne
    lost_action: StopAction = field(default=StopAction.HOLD)  # when the tracker reports the target lost
    # The tracker holds in place once its search has timed out and reacquires by itself if the target comes back;
    # only after this long without the target does the supervisor carry out lost_action.
    lost_timeout_s: float = 20.0
    low_battery_fraction: float = 0.2  # remaining charge below this -> stop tracking and land
    ready_timeout_s: float = 60.0  # autopilot not ready this long -> failsafe
    # Before the first arm, check the autopilot's parameters (companion/preflight.py); failed -> never ready.
    preflight: bool = True
    max_offboard_loss_s: float = 2.0  # the pre-flight check wants 0 < COM_OF_LOSS_T <= this


_SERVICE_LIMITS: dict[type, dict[str, Limit]] = {
    VehicleConfig: {
        "id": _TOPIC_LEVEL,
    },
    AutopilotConfig: {
        "connect_timeout_s": Limit(lo=0.5, hi=600.0),
        "command_timeout_s": Limit(lo=0.5, hi=120.0),
    },
    CameraConfig: {
        "width": Limit(lo=16, hi=8192),
        "height": Limit(lo=16, hi=8192),
        "fps": Limit(lo=1.0, hi=1000.0),
        "fourcc": Limit(pattern=r"[A-Za-z0-9 ]{4}", pattern_doc="4 characters, e.g. MJPG, YUYV"),
        "mount_offset_body_m": Limit(lo=-2.0, hi=2.0),
        "mount_pitch_deg": Limit(lo=-90.0, hi=90.0),
        "stale_frame_s": _POSITIVE,
    },
    ControlConfig: {
        "rate_hz": Limit(lo=5.0, hi=250.0),
        "watchdog_min_rate_fraction": Limit(lo=0.1, hi=1.0),
    },
    MqttConfig: {
        "port": _PORT,
        "prefix": _TOPIC_PREFIX,
        "client_id": Limit(pattern=r"[A-Za-z0-9_.-]{0,64}", pattern_doc="0-64 letters, digits, '_.-'"),
        "allowed_commands": Limit(choices=_ALL_COMMANDS),
        "status_rate_hz": Limit(lo=0.1, hi=50.0),
        "keepalive_s": Limit(lo=2, hi=600),
        "timeout_s": Limit(lo=0.1, hi=60.0),
        "reconnect_min_s": Limit(lo=0.01, hi=60.0),
        "reconnect_max_s": Limit(lo=0.1, hi=600.0),
        "event_queue_size": Limit(lo=1, hi=100_000),
    },
    SupervisorConfig: {
        "takeoff_alt_m": Limit(lo=0.3, hi=50.0),
        "low_battery_fraction": Limit(lo=0.0, hi=1.0),
        "ready_timeout_s": Limit(lo=1.0, hi=3600.0),
        "max_offboard_loss_s": Limit(lo=0.1, hi=10.0),
        "lost_timeout_s": Limit(lo=0.0, hi=3600.0),
    },
}


# --- limits of the core's parameters (the core checks them again, but without naming the key) -----------------------

_A3 = Limit(lo=0.0, lo_open=True, hi=50.0)
_CORE_LIMITS: dict[type, dict[str, Limit]] = {
    MarkerParams: {
        "dictionary": Limit(pattern=r"DICT_[A-Z0-9_]+", pattern_doc="an OpenCV ArUco dictionary, e.g. DICT_4X4_50"),
        "marker_id": Limit(lo=0, hi=999),
        "size_m": Limit(lo=0.01, hi=5.0),
    },
    TrackerParams: {
        "kind": Limit(choices=("svt", "baseline")),
        "offset_m": Limit(lo=0.0, lo_open=True, hi=20.0),
        "vmax_axis_m_s": Limit(lo=0.0, lo_open=True, hi=20.0),
        "gain_1_s": Limit(lo=0.0, lo_open=True, hi=20.0),
        "feedforward": Limit(lo=0.0, hi=1.5),
        "loss_confirm_s": Limit(lo=0.0, hi=5.0),
        "detection_timeout_s": Limit(lo=0.0, lo_open=True, hi=10.0),
        "frame_timeout_s": Limit(lo=0.0, lo_open=True, hi=10.0),
        "image_margin_px": Limit(lo=0.0, hi=500.0),
        "recovery_margin_px": Limit(lo=0.0, hi=500.0),
        "recovery_timeout_factor": Limit(lo=0.0, lo_open=True, hi=20.0),
        "search_timeout_s": Limit(lo=0.0, hi=600.0),
        "search_horizon_max_s": Limit(lo=0.0, lo_open=True, hi=60.0),
        "pursuer_v_max_m_s": Limit(lo=0.0, lo_open=True, hi=30.0),
        "pursuer_a_max_m_s2": Limit(lo=0.0, lo_open=True, hi=30.0),
    },
    TargetModelParams: {
        "a_max_m_s2": Limit(lo=0.0, hi=50.0),
        "t_recovery_s": Limit(lo=0.0, lo_open=True, hi=30.0),
        "sigma_widen": Limit(lo=0.0, hi=10.0),
    },
    EstimatorParams: {
        "accel_noise_m_s2": Limit(lo=0.0, lo_open=True, hi=100.0),
        "meas_sigma_m": Limit(lo=0.0, lo_open=True, hi=10.0),
        "meas_sigma_min_m": Limit(lo=0.0, hi=10.0),
        "gate_chi2": Limit(lo=0.0, lo_open=True, hi=1000.0),
        "init_vel_sigma_m_s": Limit(lo=0.0, lo_open=True, hi=100.0),
        "max_gate_rejections": Limit(lo=1, hi=1000),
        "reset_after_s": Limit(lo=0.0, lo_open=True, hi=600.0),
    },
    ShaperParams: {"a_max_m_s2": _A3, "j_max_m_s3": Limit(lo=0.0, lo_open=True, hi=500.0)},
    SafetyParams: {
        "v_max_h_m_s": Limit(lo=0.0, lo_open=True, hi=20.0),
        "v_max_up_m_s": Limit(lo=0.0, lo_open=True, hi=10.0),
        "v_max_down_m_s": Limit(lo=0.0, lo_open=True, hi=10.0),
        "response_lag_s": Limit(lo=0.0, lo_open=True, hi=5.0),
        "brake_accel_m_s2": Limit(lo=0.0, lo_open=True, hi=20.0),
        "wall_margin_m": Limit(lo=0.0, hi=10.0),
        "return_speed_m_s": Limit(lo=0.0, lo_open=True, hi=5.0),
        "stale_pursuer_s": Limit(lo=0.0, lo_open=True, hi=10.0),
    },
    Geofence: {
        k: Limit(lo=-10_000.0, hi=10_000.0)
        for k in ("north_min_m", "north_max_m", "east_min_m", "east_max_m", "alt_min_m", "alt_max_m")
    },
}
# Keys of the core's classes that the file cannot set (derived from other keys).
_DERIVED: dict[type, frozenset[str]] = {ShaperParams: frozenset({"dt_s"})}


@dataclass(frozen=True)
class CompanionConfig:
    """Everything the service needs, validated. Built only by `parse_config` / `load_config`."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    marker: MarkerParams = field(default_factory=MarkerParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    target_model: TargetModelParams = field(default_factory=TargetModelParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    shaper: ShaperParams = field(default_factory=ShaperParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    control: ControlConfig = field(default_factory=ControlConfig)
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    log: LogConfig = field(default_factory=LogConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    source_path: Path | None = None  # the file it came from (not a key)

    @property
    def mqtt_enabled(self) -> bool:
        return bool(self.mqtt.host)

    def summary(self) -> str:
        """A few lines for check-config and the start-up log."""
        m = self.mqtt
        mqtt = (
            f"{m.host}:{m.port} prefix {m.prefix}/{self.vehicle.id} tls {'on' if m.tls.enabled else 'off'} "
            f"commands {'on' if m.commands_enabled else 'off'}"
            if m.host
            else "off"
        )
        c = self.camera
        return "\n".join(
            [
                f"vehicle    {self.vehicle.id}",
                f"autopilot  {self.autopilot.url}",
                f"camera     {c.source} {c.width}x{c.height} @ {c.fps:g} fps {c.fourcc}, calibration {c.calibration}",
                f"tracker    {self.tracker.kind}, offset {self.tracker.offset_m:g} m, "
                f"vmax {self.tracker.vmax_axis_m_s:g} m/s",
                f"control    {self.control.rate_hz:g} Hz",
                f"supervisor on_stop {self.supervisor.on_stop.value}, takeoff {self.supervisor.takeoff_alt_m:g} m, "
                f"auto_takeoff {self.supervisor.auto_takeoff}, auto_start {self.supervisor.auto_start}",
                f"mqtt       {mqtt}",
                f"log        {self.log.dir}",
            ]
        )


# The TOML sections and the class each becomes; order = CompanionConfig's.
_SECTIONS: dict[str, type] = {
    f.name: typing.get_type_hints(CompanionConfig)[f.name]
    for f in dataclasses.fields(CompanionConfig)
    if f.name != "source_path"
}


# --- building ------------------------------------------------------------------------------------------------------


class _Problem(Exception):
    pass


def _type_name(v: object) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    if isinstance(v, dict):
        return "table"
    return type(v).__name__


def _show(v: object) -> str:
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return repr(v) if isinstance(v, str) else str(v)


def _check_number(x: float, lim: Limit) -> None:
    if not math.isfinite(x):
        raise _Problem(f"must be a finite number, got {x}")
    if lim.lo is not None and (x <= lim.lo if lim.lo_open else x < lim.lo):
        op = ">" if lim.lo_open else ">="
        if lim.hi is not None:
            op_hi = "<" if lim.hi_open else "<="
            raise _Problem(f"must be {op} {_show(lim.lo)} and {op_hi} {_show(lim.hi)}, got {_show(x)}")
        raise _Problem(f"must be {op} {_show(lim.lo)}, got {_show(x)}")
    if lim.hi is not None and (x >= lim.hi if lim.hi_open else x > lim.hi):
        op = "<" if lim.hi_open else "<="
        if lim.lo is not None:
            op_lo = ">" if lim.lo_open else ">="
            raise _Problem(f"must be {op_lo} {_show(lim.lo)} and {op} {_show(lim.hi)}, got {_show(x)}")
        raise _Problem(f"must be {op} {_show(lim.hi)}, got {_show(x)}")


def _check_str(s: str, lim: Limit) -> None:
    if lim.choices is not None and s not in lim.choices:
        raise _Problem(f"must be one of {', '.join(lim.choices)}, got {s!r}")
    if lim.pattern is not None and not re.fullmatch(lim.pattern, s):
        raise _Problem(f"must be {lim.pattern_doc}, got {s!r}")


def _convert(v: object, typ: Any, lim: Limit) -> object:
    """The TOML value `v` as a value of type `typ`, range-checked; raises _Problem."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in (typing.Union, types.UnionType):  # only `X | None`
        inner = next(a for a in args if a is not type(None))
        if v == "":  # "" is how a TOML file (or --set k=) says "none"
            return None
        return _convert(v, inner, lim)
    if typ is bool:
        if not isinstance(v, bool):
            raise _Problem(f"expected true or false, got {_type_name(v)} {_show(v)}")
        return v
    if typ is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _Problem(f"expected an integer, got {_type_name(v)} {_show(v)}")
        _check_number(v, lim)
        return v
    if typ is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _Problem(f"expected a number, got {_type_name(v)} {_show(v)}")
        _check_number(float(v), lim)
        return float(v)
    if typ is str:
        if not isinstance(v, str):
            raise _Problem(f"expected a string, got {_type_name(v)} {_show(v)}")
        _check_str(v, lim)
        return v
    if typ is Path:
        if not isinstance(v, str) or not v:
            raise _Problem(f"expected a non-empty path string, got {_type_name(v)} {_show(v)}")
        return Path(v)
    if isinstance(typ, type) and issubclass(typ, enum.Enum):
        choices = [m.value for m in typ]
        if not isinstance(v, str) or v not in choices:
            raise _Problem(f"must be one of {', '.join(choices)}, got {_show(v)}")
        return typ(v)
    if origin is tuple:
        if not isinstance(v, list):
            raise _Problem(f"expected an array, got {_type_name(v)} {_show(v)}")
        if len(args) == 2 and args[1] is Ellipsis:
            out = [_convert(x, args[0], lim) for x in v]
            if len(set(out)) != len(out):
                raise _Problem(f"has duplicates: {v}")
            return tuple(out)
        if len(v) != len(args):
            raise _Problem(f"expected an array of {len(args)} numbers, got {len(v)} values")
        out = []
        for i, (x, a) in enumerate(zip(v, args, strict=True)):
            try:
                out.append(_convert(x, a, lim))
            except _Problem as e:
                raise _Problem(f"[{i}]: {e}") from None
        return tuple(out)
    raise TypeError(f"config: no conversion for {typ!r}")  # a programming error, not a user's


def _table_type(typ: Any) -> tuple[type | None, bool]:
    """(the dataclass, whether it is optional) when `typ` is a dataclass or `dataclass | None`, else (None, False)."""
    if isinstance(typ, type) and dataclasses.is_dataclass(typ):
        return typ, False
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if len(args) == 1 and isinstance(args[0], type) and dataclasses.is_dataclass(args[0]):
            return args[0], True
    return None, False


def _build(cls: type, table: Mapping[str, object], where: str, problems: list[str], base: Any = None) -> Any:
    """`base` (default: `cls()`) with the keys of a TOML table; problems are appended, defaults stand in for bad keys.

    A nested table starts from its parent's default (e.g. target_model.arena is not safety.geofence's default).
    """
    if base is None:
        base = cls()
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in _DERIVED.get(cls, frozenset())}
    limits = _CORE_LIMITS.get(cls) or _SERVICE_LIMITS.get(cls) or {}
    kwargs: dict[str, object] = {}
    for key, value in table.items():
        name = f"{where}.{key}"
        f = fields.get(key)
        if f is None:
            known = ", ".join(fields)
            problems.append(f"config: {name}: unknown key (known keys of [{where}]: {known})")
            continue
        typ = hints[key]
        table_cls, optional = _table_type(typ)
        if table_cls is not None:
            if optional and value in ("", "none"):  # an optional table switched off
                kwargs[key] = None
                continue
            if not isinstance(value, dict):
                alt = ' or "none"' if optional else ""
                problems.append(
                    f"config: {name}: expected a table [{name}]{alt}, got {_type_name(value)} {_show(value)}"
                )
                continue
            sub_base = getattr(base, key)
            kwargs[key] = _build(
                table_cls, value, name, problems, sub_base if isinstance(sub_base, table_cls) else None
            )
            continue
        lim = limits.get(key) or Limit()
        try:
            kwargs[key] = _convert(value, typ, lim)
        except _Problem as e:
            problems.append(f"config: {name}: {e}")
    if cls is Geofence:
        full = {f.name: getattr(base, f.name) for f in dataclasses.fields(Geofence)} | kwargs
        for axis in ("north", "east", "alt"):
            lo, hi = full[f"{axis}_min_m"], full[f"{axis}_max_m"]
            if isinstance(lo, float) and isinstance(hi, float) and not lo < hi:
                problems.append(f"config: {where}.{axis}_max_m: must be > {where}.{axis}_min_m ({lo:g}), got {hi:g}")
                return base
    try:
        return dataclasses.replace(base, **kwargs)
    except (ValueError, TypeError) as e:
        # The core's own check caught a combination the key limits do not cover: name the section.
        problems.append(f"config: {where}: {e}")
        return base


def _cross_checks(cfg: CompanionConfig, problems: list[str]) -> None:
    g = cfg.safety.geofence
    alt = cfg.supervisor.takeoff_alt_m
    if not (g.alt_min_m <= alt <= g.alt_max_m):
        problems.append(
            f"config: supervisor.takeoff_alt_m: must lie inside the geofence's altitude range "
            f"[{g.alt_min_m:g}, {g.alt_max_m:g}] m, got {alt:g}"
        )
    m = cfg.mqtt
    if m.reconnect_min_s > m.reconnect_max_s:
        problems.append(
            f"config: mqtt.reconnect_min_s: must be <= mqtt.reconnect_max_s ({m.reconnect_max_s:g}), "
            f"got {m.reconnect_min_s:g}"
        )
    if m.status_rate_hz > cfg.control.rate_hz:
        problems.append(
            f"config: mqtt.status_rate_hz: must be <= control.rate_hz ({cfg.control.rate_hz:g}), "
            f"got {m.status_rate_hz:g}"
        )
    if m.password_file is not None and not m.username:
        problems.append("config: mqtt.password_file: set, but mqtt.username is empty")
    if (m.tls.cert_file is None) != (m.tls.key_file is None):
        problems.append("config: mqtt.tls.cert_file: a client certificate needs both cert_file and key_file")
    if not m.tls.enabled and (m.tls.ca_file or m.tls.cert_file or m.tls.key_file):
        problems.append("config: mqtt.tls.enabled: TLS files are given but enabled = false")
    try:
        _check_url(cfg.autopilot.url)
    except _Problem as e:
        problems.append(f"config: autopilot.url: {e}")
    try:
        _check_source(cfg.camera.source)
    except _Problem as e:
        problems.append(f"config: camera.source: {e}")


_URL_NET = re.compile(r"(udpin|udpout|tcpin|tcpout)://([^:/\s]+|\[[0-9a-fA-F:]+\]):(\d{1,5})")
_URL_SERIAL = re.compile(r"serial(_flowcontrol)?://(/[^:\s]+)(:(\d{3,8}))?")


def _check_url(url: str) -> None:
    """A MAVSDK 4 connection URL (mavsdk cli_arg: udpin, udpout, tcpin, tcpout, serial, serial_flowcontrol)."""
    m = _URL_NET.fullmatch(url)
    if m:
        port = int(m.group(3))
        if not (1 <= port <= 65535):
            raise _Problem(f"port must be 1-65535, got {port} in {url!r}")
        return
    if _URL_SERIAL.fullmatch(url):
        return
    raise _Problem(
        f"not a MAVSDK connection URL: {url!r} (udpin://0.0.0.0:14540, udpout://HOST:PORT, tcpout://HOST:PORT, "
        "serial:///dev/ttyTHS1:921600)"
    )


def _check_source(src: str) -> None:
    kind, sep, rest = src.partition(":")
    if sep and kind in ("v4l2", "gst", "file") and rest:
        return
    if src.startswith("tcp://"):
        host, _, port = src[len("tcp://") :].rpartition(":")
        if host and port.isdigit() and 1 <= int(port) <= 65535:
            return
        raise _Problem(f"expected tcp://HOST:PORT, got {src!r}")
    raise _Problem(f"expected v4l2:DEVICE, gst:PIPELINE, tcp://HOST:PORT or file:PATH, got {src!r}")


def _resolve(cfg: CompanionConfig, base: Path) -> CompanionConfig:
    """Relative paths are relative to the config file's directory."""

    def r(p: Path | None) -> Path | None:
        return p if p is None or p.is_absolute() else base / p

    tls = dataclasses.replace(cfg.mqtt.tls, ca_file=r(cfg.mqtt.tls.ca_file), cert_file=r(cfg.mqtt.tls.cert_file))
    tls = dataclasses.replace(tls, key_file=r(cfg.mqtt.tls.key_file))
    mqtt = dataclasses.replace(cfg.mqtt, password_file=r(cfg.mqtt.password_file), tls=tls)
    camera = dataclasses.replace(cfg.camera, calibration=base / cfg.camera.calibration)
    log = dataclasses.replace(cfg.log, dir=base / cfg.log.dir)
    return dataclasses.replace(cfg, mqtt=mqtt, camera=camera, log=log)


def parse_override(text: str) -> tuple[list[str], object]:
    """'section.key=value' -> (['section', 'key'], value); the value is read as TOML, else taken as a bare string."""
    path, sep, raw = text.partition("=")
    keys = path.strip().split(".")
    if not sep or len(keys) < 2 or not all(re.fullmatch(r"[A-Za-z0-9_]+", k) for k in keys):
        raise ConfigError([f"config: --set {text!r}: expected section.key=value"])
    raw = raw.strip()
    try:
        value: object = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return keys, value


def _apply_override(doc: dict[str, Any], keys: list[str], value: object, problems: list[str]) -> None:
    node = doc
    for i, k in enumerate(keys[:-1]):
        nxt = node.setdefault(k, {})
        if not isinstance(nxt, dict):
            problems.append(f"config: {'.'.join(keys[: i + 1])}: is a value, not a table (in --set)")
            return
        node = nxt
    node[keys[-1]] = value


def parse_config(
    doc: Mapping[str, Any], overrides: Sequence[str] = (), *, base_dir: Path | None = None
) -> CompanionConfig:
    """A config from an already-parsed TOML document plus overrides; raises ConfigError listing every problem."""
    problems: list[str] = []
    merged: dict[str, Any] = _deep_copy(doc)
    for text in overrides:
        try:
            keys, value = parse_override(text)
        except ConfigError as e:
            problems.extend(e.problems)
            continue
        _apply_override(merged, keys, value, problems)
    sections: dict[str, object] = {}
    for name, table in merged.items():
        cls = _SECTIONS.get(name)
        if cls is None:
            problems.append(f"config: [{name}]: unknown section (known: {', '.join(_SECTIONS)})")
            continue
        if not isinstance(table, dict):
            problems.append(f"config: {name}: expected a table [{name}], got {_type_name(table)} {_show(table)}")
            continue
        sections[name] = _build(cls, table, name, problems)
    control = sections.get("control", ControlConfig())
    assert isinstance(control, ControlConfig)
    shaper = sections.get("shaper", ShaperParams())
    assert isinstance(shaper, ShaperParams)
    sections["shaper"] = dataclasses.replace(shaper, dt_s=1.0 / control.rate_hz)
    cfg = CompanionConfig(**sections)  # type: ignore[arg-type]
    if not problems:
        _cross_checks(cfg, problems)
    if problems:
        raise ConfigError(problems)
    return _resolve(cfg, base_dir) if base_dir is not None else cfg


def _deep_copy(doc: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in doc.items()}


def read_camera_info_size(path: Path) -> tuple[int, int]:
    """(image_width, image_height) of a ROS camera_info YAML, read and validated by the same loader the service uses
    (companion.adapters.camera_info); any problem raises ConfigError naming camera.calibration."""
    from companion.adapters.camera_info import read_camera_info  # OpenCV and YAML only when a file is checked

    where = "config: camera.calibration"
    if not path.is_file():
        raise ConfigError([f"{where}: file not found: {path}"])
    try:
        camera = read_camera_info(path)
    except ValueError as e:
        raise ConfigError([f"{where}: {e}"]) from None
    return camera.width_px, camera.height_px


def check_files(cfg: CompanionConfig) -> None:
    """Check what a run would open: the calibration (and that its resolution is the camera's), MQTT secrets."""
    problems: list[str] = []
    try:
        w, h = read_camera_info_size(cfg.camera.calibration)
        if (w, h) != (cfg.camera.width, cfg.camera.height):
            problems.append(
                f"config: camera.calibration: {cfg.camera.calibration} is for {w}x{h}, "
                f"but camera.width x camera.height is {cfg.camera.width}x{cfg.camera.height}"
            )
    except ConfigError as e:
        problems.extend(e.problems)
    m = cfg.mqtt
    if m.host:
        files = {
            "mqtt.password_file": m.password_file,
            "mqtt.tls.ca_file": m.tls.ca_file,
            "mqtt.tls.cert_file": m.tls.cert_file,
            "mqtt.tls.key_file": m.tls.key_file,
        }
        for key, p in files.items():
            if p is not None and not p.is_file():
                problems.append(f"config: {key}: file not found: {p}")
    if problems:
        raise ConfigError(problems)


def load_config(path: str | Path, overrides: Sequence[str] = (), *, check_files_exist: bool = True) -> CompanionConfig:
    """Read, validate and (by default) check the files of a TOML config; raises ConfigError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"config: {p}: file not found"]) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError([f"config: {p}: cannot read: {e}"]) from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([f"config: {p}: not valid TOML: {e}"]) from None
    cfg = parse_config(doc, overrides, base_dir=p.resolve().parent)
    cfg = dataclasses.replace(cfg, source_path=p)
    if check_files_exist:
        check_files(cfg)
    return cfg
