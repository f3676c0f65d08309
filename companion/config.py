"""The service's configuration: one TOML file -> one frozen, validated `CompanionConfig`.

Every key is a field of a frozen pydantic dataclass, with its type and its limits on the field; an unknown key, a
wrong type or a value out of range is an error that names the key and the value, e.g.
``config: tracker.offset_m: must be > 0 and <= 20, got -1``. All problems of a file are collected, one line each,
into a single `ConfigError`. Keys and units are documented in docs/configuration.md.

The core's sections are the core's own parameter classes (companion/core/params.py), limits included; the
service-side sections are defined below. `shaper.dt_s`, `tracker.lead_jerk_m_s3` and `tracker.pursuer_a_max_m_s2`
are not keys: they are derived (DERIVED_KEYS).

Paths (camera.calibration, mqtt.password_file, TLS files, log.dir) are resolved relative to the config file's
directory. `load_config(..., check_files=True)` also checks the files that a run would open: the calibration exists
and its resolution matches the camera's, and (when MQTT is on) the password and TLS files exist.
"""

from __future__ import annotations

import dataclasses
import enum
import re
import ssl
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

from pydantic import AfterValidator, BeforeValidator, Field, ValidationError, model_validator
from pydantic.dataclasses import dataclass

from companion.core.params import (
    EstimatorParams,
    MarkerParams,
    SafetyParams,
    ShaperParams,
    TargetModelParams,
    TrackerParams,
)
from companion.core.validation import MODEL_CONFIG, FieldProblem, Matches, got, problems, validate_document
from companion.schemas import CommandKind
from companion.supervisor import StopAction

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
    "FoxgloveConfig",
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
    "read_password",
    "tls_context",
]


class ConfigError(ValueError):
    """One or more problems in a configuration; `problems` holds one line each."""

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems: tuple[str, ...] = tuple(problems)
        super().__init__("\n".join(self.problems))


class LogLevel(str, enum.Enum):
    DEBUG = "debug"
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


# --- field types ---------------------------------------------------------------------------------------------------


def _path(v: object) -> object:
    if isinstance(v, Path) or (isinstance(v, str) and v):
        if "\0" in str(v):  # no file can be named so: the OS refuses it with ValueError, not OSError
            raise ValueError("a path cannot hold a NUL character (\\u0000)")
        return v
    raise ValueError(f"expected a non-empty path string, got {got(v)}")


def _optional_path(v: object) -> object:
    return None if v in ("", None) else _path(v)  # "" is how a TOML file (or --set k=) says "none"


def _no_duplicates(v: tuple[Any, ...]) -> tuple[Any, ...]:
    if len(set(v)) != len(v):
        raise ValueError(f"has duplicates: {[str(x) for x in v]}")
    return v


_URL_NET = re.compile(r"(udpin|udpout|tcpin|tcpout)://([^:/\s]+|\[[0-9a-fA-F:]+\]):(\d{1,5})")
_URL_SERIAL = re.compile(r"serial(_flowcontrol)?://(/[^:\s]+)(:(\d{3,8}))?")


def _check_url(url: str) -> str:
    """A MAVSDK 4 connection URL (mavsdk cli_arg: udpin, udpout, tcpin, tcpout, serial, serial_flowcontrol)."""
    m = _URL_NET.fullmatch(url)
    if m:
        port = int(m.group(3))
        if not (1 <= port <= 65535):
            raise ValueError(f"port must be 1-65535, got {port} in {url!r}")
        return url
    if _URL_SERIAL.fullmatch(url):
        return url
    raise ValueError(
        f"not a MAVSDK connection URL: {url!r} (udpin://0.0.0.0:14540, udpout://HOST:PORT, tcpout://HOST:PORT, "
        "serial:///dev/ttyTHS1:921600)"
    )


def _check_source(src: str) -> str:
    kind, sep, rest = src.partition(":")
    if sep and kind in ("v4l2", "gst", "file") and rest:
        return src
    if src.startswith("tcp://"):
        host, _, port = src[len("tcp://") :].rpartition(":")
        if host and port.isdigit() and 1 <= int(port) <= 65535:
            return src
        raise ValueError(f"expected tcp://HOST:PORT, got {src!r}")
    raise ValueError(f"expected v4l2:DEVICE, gst:PIPELINE, tcp://HOST:PORT or file:PATH, got {src!r}")


FilePath = Annotated[Path, BeforeValidator(_path)]
OptionalPath = Annotated[Path | None, BeforeValidator(_optional_path)]
# An MQTT topic level: no wildcards, no separators, so the id cannot widen a subscription.
TopicLevel = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$"), Matches("1-64 letters, digits, '_', '.', '-'")]
TopicPrefix = Annotated[
    str,
    Field(pattern=r"^[A-Za-z0-9_.-]{1,64}(/[A-Za-z0-9_.-]{1,64}){0,4}$"),
    Matches("1-5 '/'-separated levels of letters, digits, '_', '.', '-' (no wildcards, no leading '/')"),
]
_Mount = Annotated[float, Field(ge=-2.0, le=2.0)]


# --- the service-side sections --------------------------------------------------------------------------------------


@dataclass(frozen=True, config=MODEL_CONFIG)
class VehicleConfig:
    id: TopicLevel = "svt1"  # the vehicle's name in MQTT topics and logs


@dataclass(frozen=True, config=MODEL_CONFIG)
class AutopilotConfig:
    # A MAVSDK connection URL: udpin://0.0.0.0:14540, udpout://127.0.0.1:PORT, tcpout://HOST:PORT,
    # serial:///dev/ttyTHS1:921600.
    url: Annotated[str, AfterValidator(_check_url)] = "udpin://0.0.0.0:14540"
    connect_timeout_s: float = Field(default=30.0, ge=0.5, le=600.0)  # waiting for the first autopilot heartbeat
    command_timeout_s: float = Field(default=10.0, ge=0.5, le=120.0)  # arm, takeoff, land, offboard start/stop


@dataclass(frozen=True, config=MODEL_CONFIG)
class CameraConfig:
    # "v4l2:/dev/video0", "gst:<GStreamer pipeline ending in appsink>", "tcp://127.0.0.1:PORT" (the mock's camera),
    # "file:video.mp4".
    source: Annotated[str, AfterValidator(_check_source)] = "v4l2:/dev/video0"
    calibration: FilePath = Path("camera_info.yaml")  # ROS camera_info YAML written by svt-calibrate
    width: int = Field(default=640, ge=16, le=8192)  # px
    height: int = Field(default=480, ge=16, le=8192)  # px
    # frame rate asked of the camera; the delivered one is measured
    fps: float = Field(default=100.0, ge=1.0, le=1000.0)
    fourcc: Annotated[str, Field(pattern=r"^[A-Za-z0-9 ]{4}$"), Matches("4 characters, e.g. MJPG, YUYV")] = "MJPG"
    # Mounting: the optical centre in the body FRD frame, and the pitch of the optical axis (positive = up).
    mount_offset_body_m: tuple[_Mount, _Mount, _Mount] = (0.0, 0.0, 0.0)
    mount_pitch_deg: float = Field(default=0.0, ge=-90.0, le=90.0)
    stale_frame_s: float = Field(default=0.5, gt=0.0)  # no new frame this long -> camera reported stalled


@dataclass(frozen=True, config=MODEL_CONFIG)
class ControlConfig:
    rate_hz: float = Field(default=50.0, ge=5.0, le=250.0)  # the fixed control-tick rate
    # systemd's WATCHDOG=1 is sent only while the measured tick rate stays above this fraction of rate_hz.
    watchdog_min_rate_fraction: float = Field(default=0.8, ge=0.1, le=1.0)


@dataclass(frozen=True, config=MODEL_CONFIG)
class MqttTlsConfig:
    enabled: bool = False
    ca_file: OptionalPath = None  # CA to verify the broker with; none: the system's trust store
    cert_file: OptionalPath = None  # client certificate (mutual TLS), with key_file
    key_file: OptionalPath = None
    insecure: bool = False  # skip the broker host name check (self-signed test brokers only)

    @model_validator(mode="after")
    def _files_need_tls(self) -> MqttTlsConfig:
        if (self.cert_file is None) != (self.key_file is None):
            raise FieldProblem([("cert_file", "a client certificate needs both cert_file and key_file")])
        if not self.enabled and (self.ca_file or self.cert_file or self.key_file):
            raise FieldProblem([("enabled", "TLS files are given but enabled = false")])
        return self


@dataclass(frozen=True, config=MODEL_CONFIG)
class MqttConfig:
    host: str = ""  # broker host name; empty = no MQTT
    port: int = Field(default=1883, ge=1, le=65535)
    prefix: TopicPrefix = "svt"  # topics are {prefix}/{vehicle.id}/...
    client_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{0,64}$"), Matches("0-64 letters, digits, '_.-'")] = ""
    username: str = ""  # empty: anonymous
    password_file: OptionalPath = None  # a file holding the password (first line), never the password itself
    tls: MqttTlsConfig = Field(default_factory=MqttTlsConfig)
    commands_enabled: bool = False  # off: every command gets an error ack
    allowed_commands: Annotated[tuple[CommandKind, ...], AfterValidator(_no_duplicates)] = tuple(CommandKind)
    status_rate_hz: float = Field(default=5.0, ge=0.1, le=50.0)
    keepalive_s: int = Field(default=10, ge=2, le=600)
    timeout_s: float = Field(default=2.0, ge=0.1, le=60.0)  # bound on every broker operation (connect, publish)
    reconnect_min_s: float = Field(default=0.2, ge=0.01, le=60.0)  # back-off starts here, doubles to reconnect_max_s
    reconnect_max_s: float = Field(default=10.0, ge=0.1, le=600.0)
    event_queue_size: int = Field(default=256, ge=1, le=100_000)  # when full, the oldest event is dropped and counted

    @model_validator(mode="after")
    def _consistent(self) -> MqttConfig:
        bad = []
        if self.reconnect_min_s > self.reconnect_max_s:
            bad.append(
                (
                    "reconnect_min_s",
                    f"must be <= {{here}}.reconnect_max_s ({self.reconnect_max_s:g}), got {self.reconnect_min_s:g}",
                )
            )
        if self.password_file is not None and not self.username:
            bad.append(("password_file", "set, but {here}.username is empty"))
        if bad:
            raise FieldProblem(bad)
        return self


@dataclass(frozen=True, config=MODEL_CONFIG)
class LogConfig:
    dir: FilePath = Path("/var/log/svt-companion")  # flight logs, one per run
    level: LogLevel = LogLevel.INFO
    flight_log: bool = True  # write the per-tick flight log
    mcap: bool = False  # also record the run as flight-*.mcap beside it (docs/visualize.md)
    # camera frames kept per second in the recording and the live view (0: none)
    mcap_image_hz: float = Field(default=10.0, ge=0.0, le=100.0)


@dataclass(frozen=True, config=MODEL_CONFIG)
class FoxgloveConfig:
    # The live view: a Foxglove WebSocket server streaming the recording's channels. 0 = off.
    port: int = Field(default=0, ge=0, le=65535)
    # the address it binds; 0.0.0.0 exposes the camera to the whole network
    host: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:-]{1,253}$"), Matches("a host name or IP address")] = "127.0.0.1"


@dataclass(frozen=True, config=MODEL_CONFIG)
class SupervisorConfig:
    on_stop: StopAction = StopAction.HOLD  # action on SIGTERM/SIGINT or a `stop` command while flying
    takeoff_alt_m: float = Field(default=1.5, ge=0.3, le=50.0)  # must lie inside the geofence's altitude range
    auto_takeoff: bool = False  # arm and take off by itself once ready (simulation)
    auto_start: bool = False  # start tracking by itself once airborne
    lost_action: StopAction = StopAction.HOLD  # when the tracker reports the target lost
    # The tracker holds in place once its search has timed out and reacquires by itself if the target comes back;
    # only after this long without the target does the supervisor carry out lost_action.
    lost_timeout_s: float = Field(default=20.0, ge=0.0, le=3600.0)
    low_battery_fraction: float = Field(default=0.2, ge=0.0, le=1.0)  # charge below this -> stop tracking, land
    ready_timeout_s: float = Field(default=60.0, ge=1.0, le=3600.0)  # autopilot not ready this long -> failsafe
    # Before the first arm, check the autopilot's parameters (companion/preflight.py); failed -> never ready.
    preflight: bool = True


@dataclass(frozen=True, config=MODEL_CONFIG)
class CompanionConfig:
    """Everything the service needs, validated. Built by `parse_config` / `load_config`."""

    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    autopilot: AutopilotConfig = Field(default_factory=AutopilotConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    marker: MarkerParams = Field(default_factory=MarkerParams)
    tracker: TrackerParams = Field(default_factory=TrackerParams)
    target_model: TargetModelParams = Field(default_factory=TargetModelParams)
    estimator: EstimatorParams = Field(default_factory=EstimatorParams)
    shaper: ShaperParams = Field(default_factory=ShaperParams)
    safety: SafetyParams = Field(default_factory=SafetyParams)
    control: ControlConfig = Field(default_factory=ControlConfig)
    mqtt: MqttConfig = Field(default_factory=MqttConfig)
    log: LogConfig = Field(default_factory=LogConfig)
    foxglove: FoxgloveConfig = Field(default_factory=FoxgloveConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    source_path: Path | None = None  # the file it came from (not a key)

    @model_validator(mode="after")
    def _across_sections(self) -> CompanionConfig:
        bad = []
        g = self.safety.geofence
        alt = self.supervisor.takeoff_alt_m
        if not (g.alt_min_m <= alt <= g.alt_max_m):
            bad.append(
                (
                    "supervisor.takeoff_alt_m",
                    f"must lie inside the geofence's altitude range [{g.alt_min_m:g}, {g.alt_max_m:g}] m, got {alt:g}",
                )
            )
        if self.mqtt.status_rate_hz > self.control.rate_hz:
            bad.append(
                (
                    "mqtt.status_rate_hz",
                    f"must be <= control.rate_hz ({self.control.rate_hz:g}), got {self.mqtt.status_rate_hz:g}",
                )
            )
        if bad:
            raise FieldProblem(bad)
        return self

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
                f"tracker    {self.tracker.kind.value}, offset {self.tracker.offset_m:g} m, "
                f"vmax {self.tracker.vmax_axis_m_s:g} m/s",
                f"control    {self.control.rate_hz:g} Hz",
                f"supervisor on_stop {self.supervisor.on_stop.value}, takeoff {self.supervisor.takeoff_alt_m:g} m, "
                f"auto_takeoff {self.supervisor.auto_takeoff}, auto_start {self.supervisor.auto_start}",
                f"mqtt       {mqtt}",
                f"log        {self.log.dir}{', MCAP' if self.log.mcap else ''}",
                f"foxglove   {f'{self.foxglove.host}:{self.foxglove.port}' if self.foxglove.port else 'off'}",
            ]
        )


# The TOML sections (every field but source_path), in CompanionConfig's order.
_SECTIONS = tuple(f.name for f in dataclasses.fields(CompanionConfig) if f.name != "source_path")


# --- building ------------------------------------------------------------------------------------------------------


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
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise ConfigError([f"config: --set {path.strip()}: the value is nested too deeply"]) from None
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


# Keys of the core's sections that the service derives and a file may not set: (section, key, what it comes from).
DERIVED_KEYS: tuple[tuple[str, str, str], ...] = (
    ("shaper", "dt_s", "control.rate_hz"),
    ("tracker", "lead_jerk_m_s3", "shaper.j_max_m_s3"),
    ("tracker", "pursuer_a_max_m_s2", "shaper.a_max_m_s2"),
)
# Keys that were replaced: (section, key, the key that took its place).
REPLACED_KEYS: tuple[tuple[str, str, str], ...] = (("supervisor", "max_offboard_loss_s", "safety.blackout_s"),)


def parse_config(
    doc: Mapping[str, Any], overrides: Sequence[str] = (), *, base_dir: Path | None = None
) -> CompanionConfig:
    """A config from an already-parsed TOML document plus overrides; raises ConfigError listing every problem."""
    problem_lines: list[str] = []
    merged: dict[str, Any] = _deep_copy(doc)
    for text in overrides:
        try:
            keys, value = parse_override(text)
        except ConfigError as e:
            problem_lines.extend(e.problems)
            continue
        _apply_override(merged, keys, value, problem_lines)
    for name in [k for k in merged if k not in _SECTIONS]:
        problem_lines.append(f"config: [{name}]: unknown section (known: {', '.join(_SECTIONS)})")
        del merged[name]
    for listed, why in ((DERIVED_KEYS, "derived from"), (REPLACED_KEYS, "replaced by")):
        for section, key, source in listed:
            table = merged.get(section)
            if isinstance(table, dict) and key in table:
                problem_lines.append(f"config: {section}.{key}: unknown key ({why} {source})")
                del table[key]
    try:
        cfg = validate_document(CompanionConfig, merged)
    except ValidationError as e:
        problem_lines.extend(f"config: {p}" for p in problems(e, CompanionConfig))
    if problem_lines:
        raise ConfigError(problem_lines)
    cfg = dataclasses.replace(cfg, shaper=dataclasses.replace(cfg.shaper, dt_s=1.0 / cfg.control.rate_hz))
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
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise ConfigError([f"config: {p}: not valid TOML: nested too deeply"]) from None
    cfg = parse_config(doc, overrides, base_dir=p.resolve().parent)
    cfg = dataclasses.replace(cfg, source_path=p)
    if check_files_exist:
        check_files(cfg)
    return cfg


def read_password(path: Path) -> str:
    """The first line of the password file (read once at start-up); ConfigError naming mqtt.password_file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError([f"config: mqtt.password_file: cannot read {path}: {e.strerror or e}"]) from None
    lines = text.splitlines()
    if not lines or not lines[0]:
        raise ConfigError([f"config: mqtt.password_file: {path} is empty"])
    return lines[0]


def tls_context(cfg: MqttConfig) -> ssl.SSLContext | None:
    """An SSL context from mqtt.tls (None when TLS is off); ConfigError naming the key on unreadable files."""
    t = cfg.tls
    if not t.enabled:
        return None
    try:
        ctx = ssl.create_default_context(cafile=str(t.ca_file) if t.ca_file else None)
    except (OSError, ssl.SSLError) as e:
        raise ConfigError([f"config: mqtt.tls.ca_file: cannot load {t.ca_file}: {e}"]) from None
    if t.cert_file is not None and t.key_file is not None:
        try:
            ctx.load_cert_chain(str(t.cert_file), str(t.key_file))
        except (OSError, ssl.SSLError) as e:
            raise ConfigError([f"config: mqtt.tls.cert_file: cannot load {t.cert_file} / {t.key_file}: {e}"]) from None
    if t.insecure:
        ctx.check_hostname = False
    return ctx
