"""The TOML config: every kind of bad key or value gives one line naming the key; overrides; the examples."""

from __future__ import annotations

import dataclasses
import enum
import re
import subprocess
import sys
from pathlib import Path

import pytest

from companion.cli import main
from companion.config import (
    DERIVED_KEYS,
    CompanionConfig,
    ConfigError,
    LogLevel,
    StopAction,
    check_files,
    load_config,
    parse_config,
    parse_override,
)
from companion.core.params import Geofence, TrackerParams
from companion.core.validation import limits

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
CAMERA_INFO = (EXAMPLES / "camera_info.yaml").read_text()


def problems(doc: dict[str, object] | None = None, *overrides: str) -> tuple[str, ...]:
    with pytest.raises(ConfigError) as ei:
        parse_config(doc or {}, overrides)
    return ei.value.problems


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    (tmp_path / "camera_info.yaml").write_text(CAMERA_INFO)
    return p


def test_defaults_are_valid_and_use_the_core_params() -> None:
    cfg = parse_config({})
    assert isinstance(cfg.tracker, TrackerParams)
    assert cfg.tracker == TrackerParams()
    assert cfg.safety.geofence == Geofence()
    assert cfg.control.rate_hz == 50.0
    assert cfg.shaper.dt_s == pytest.approx(1 / 50)
    assert cfg.mqtt.host == "" and not cfg.mqtt_enabled
    assert cfg.supervisor.on_stop is StopAction.HOLD


def test_config_is_frozen() -> None:
    cfg = parse_config({})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.tracker = TrackerParams()  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.mqtt.port = 1  # type: ignore[misc]


def test_the_brief_example_message() -> None:
    assert problems({"tracker": {"offset_m": -1}}) == ("config: tracker.offset_m: must be > 0 and <= 20, got -1",)


BAD = [
    # (document, the key named, a fragment of the message)
    ({"trackr": {}}, "[trackr]", "unknown section"),
    ({"tracker": {"offset": 1.0}}, "tracker.offset", "unknown key"),
    ({"tracker": 3}, "tracker", "expected a table"),
    ({"tracker": {"offset_m": "far"}}, "tracker.offset_m", "expected a number, got string 'far'"),
    ({"tracker": {"offset_m": True}}, "tracker.offset_m", "expected a number, got boolean"),
    ({"tracker": {"offset_m": 0}}, "tracker.offset_m", "must be > 0"),
    ({"tracker": {"offset_m": float("nan")}}, "tracker.offset_m", "finite"),
    ({"tracker": {"offset_m": float("inf")}}, "tracker.offset_m", "finite"),
    ({"tracker": {"kind": "pid"}}, "tracker.kind", "one of svt, baseline"),
    ({"tracker": {"yaw_max_deg": 91}}, "tracker.yaw_max_deg", "must be >= 0 and <= 90"),
    ({"tracker": {"yaw_max_deg": -5}}, "tracker.yaw_max_deg", "must be >= 0 and <= 90"),
    ({"vehicle": {"id": "a/b"}}, "vehicle.id", "letters, digits"),
    ({"vehicle": {"id": "#"}}, "vehicle.id", "letters, digits"),
    ({"vehicle": {"id": ""}}, "vehicle.id", "letters, digits"),
    ({"vehicle": {"id": 7}}, "vehicle.id", "expected a string"),
    ({"autopilot": {"url": "udp://:14540"}}, "autopilot.url", "not a MAVSDK connection URL"),
    ({"autopilot": {"url": "udpin://0.0.0.0:99999"}}, "autopilot.url", "port must be 1-65535"),
    ({"autopilot": {"url": "/dev/ttyACM0"}}, "autopilot.url", "not a MAVSDK connection URL"),
    ({"autopilot": {"connect_timeout_s": 0}}, "autopilot.connect_timeout_s", "must be >= 0.5"),
    ({"camera": {"source": "/dev/video0"}}, "camera.source", "v4l2:DEVICE"),
    ({"camera": {"source": "tcp://localhost"}}, "camera.source", "tcp://HOST:PORT"),
    ({"camera": {"width": 640.5}}, "camera.width", "expected an integer"),
    ({"camera": {"width": 8}}, "camera.width", "must be >= 16"),
    ({"camera": {"fourcc": "MJPEG"}}, "camera.fourcc", "4 characters"),
    ({"camera": {"calibration": ""}}, "camera.calibration", "non-empty path"),
    ({"camera": {"mount_offset_body_m": [0, 0]}}, "camera.mount_offset_body_m", "array of 3 numbers"),
    ({"camera": {"mount_offset_body_m": 0.1}}, "camera.mount_offset_body_m", "expected an array"),
    ({"camera": {"mount_offset_body_m": [0, 0, 5]}}, "camera.mount_offset_body_m", "[2]: must be >= -2"),
    ({"marker": {"dictionary": "4X4_50"}}, "marker.dictionary", "ArUco dictionary"),
    ({"marker": {"marker_id": -1}}, "marker.marker_id", "must be >= 0"),
    # a marker that can never be detected: found in the config, not at the first frame in flight
    ({"marker": {"dictionary": "DICT_FOO"}}, "marker.dictionary", "unknown ArUco dictionary 'DICT_FOO'"),
    ({"marker": {"marker_id": 50}}, "marker.marker_id", "DICT_4X4_50 has ids 0..49"),
    ({"target_model": {"a_max_m_s2": [2, 2, -1]}}, "target_model.a_max_m_s2", "[2]: must be >= 0"),
    ({"target_model": {"t_recovery_s": 0}}, "target_model.t_recovery_s", "must be > 0"),
    ({"estimator": {"max_gate_rejections": 2.5}}, "estimator.max_gate_rejections", "expected an integer"),
    ({"shaper": {"dt_s": 0.01}}, "shaper.dt_s", "unknown key"),  # derived from control.rate_hz
    ({"tracker": {"lead_jerk_m_s3": 15}}, "tracker.lead_jerk_m_s3", "derived from shaper.j_max_m_s3"),
    ({"tracker": {"pursuer_a_max_m_s2": 3}}, "tracker.pursuer_a_max_m_s2", "derived from shaper.a_max_m_s2"),
    ({"supervisor": {"max_offboard_loss_s": 2}}, "supervisor.max_offboard_loss_s", "replaced by safety.blackout_s"),
    ({"shaper": {"j_max_m_s3": [1, 1, 0]}}, "shaper.j_max_m_s3", "[2]: must be > 0"),
    ({"safety": {"geofence": 1}}, "safety.geofence", "expected a table"),
    ({"safety": {"geofence": {"up_m": 1}}}, "safety.geofence.up_m", "unknown key"),
    ({"safety": {"geofence": {"alt_max_m": 0.2}}}, "safety.geofence.alt_max_m", "must be > safety.geofence.alt_min_m"),
    ({"safety": {"geofence": {"north_min_m": 3.0}}}, "safety.geofence.north_max_m", "must be >"),
    ({"safety": {"v_max_h_m_s": -1}}, "safety.v_max_h_m_s", "must be > 0"),
    ({"control": {"rate_hz": 1000}}, "control.rate_hz", "<= 250"),
    ({"mqtt": {"port": 0}}, "mqtt.port", "must be >= 1 and <= 65535"),
    ({"mqtt": {"port": "1883"}}, "mqtt.port", "expected an integer, got string"),
    ({"mqtt": {"prefix": "svt/#"}}, "mqtt.prefix", "no wildcards"),
    ({"mqtt": {"prefix": "/svt"}}, "mqtt.prefix", "no leading '/'"),
    ({"mqtt": {"commands_enabled": "yes"}}, "mqtt.commands_enabled", "expected true or false"),
    ({"mqtt": {"allowed_commands": ["start", "fly"]}}, "mqtt.allowed_commands", "one of start, stop"),
    ({"mqtt": {"allowed_commands": ["land", "land"]}}, "mqtt.allowed_commands", "duplicates"),
    ({"mqtt": {"status_rate_hz": 0}}, "mqtt.status_rate_hz", "must be >= 0.1"),
    ({"mqtt": {"tls": {"ca": "x"}}}, "mqtt.tls.ca", "unknown key"),
    ({"mqtt": {"password_file": "pw"}}, "mqtt.password_file", "mqtt.username is empty"),
    ({"mqtt": {"tls": {"enabled": True, "cert_file": "c.pem"}}}, "mqtt.tls.cert_file", "both cert_file and key_file"),
    ({"mqtt": {"tls": {"ca_file": "ca.pem"}}}, "mqtt.tls.enabled", "enabled = false"),
    ({"mqtt": {"reconnect_min_s": 5, "reconnect_max_s": 1}}, "mqtt.reconnect_min_s", "<= mqtt.reconnect_max_s"),
    ({"mqtt": {"status_rate_hz": 20}, "control": {"rate_hz": 10}}, "mqtt.status_rate_hz", "<= control.rate_hz"),
    ({"log": {"level": "verbose"}}, "log.level", "one of debug, info"),
    ({"supervisor": {"on_stop": "rtl"}}, "supervisor.on_stop", "one of hold, land"),
    ({"supervisor": {"auto_start": 1}}, "supervisor.auto_start", "expected true or false"),
    ({"supervisor": {"takeoff_alt_m": 2.9}}, "supervisor.takeoff_alt_m", "inside the geofence"),
]


@pytest.mark.parametrize(("doc", "key", "fragment"), BAD, ids=[b[1] + ":" + b[2][:20] for b in BAD])
def test_each_bad_key_or_value_is_one_line_naming_the_key(doc: dict[str, object], key: str, fragment: str) -> None:
    (msg,) = problems(doc)
    assert msg.startswith(f"config: {key}: "), msg
    assert fragment in msg, msg
    assert "\n" not in msg


def test_all_problems_are_reported_at_once() -> None:
    got = problems({"tracker": {"offset_m": -1, "kind": "x"}, "mqtt": {"port": 0}, "nope": {}})
    keys = sorted(re.match(r"config: ([^:]+):", p).group(1) for p in got)  # type: ignore[union-attr]
    assert keys == ["[nope]", "mqtt.port", "tracker.kind", "tracker.offset_m"]


def test_overrides_parse_toml_values_and_fall_back_to_strings() -> None:
    assert parse_override("tracker.offset_m=1.5") == (["tracker", "offset_m"], 1.5)
    assert parse_override("mqtt.port=1884") == (["mqtt", "port"], 1884)
    assert parse_override("mqtt.commands_enabled=true") == (["mqtt", "commands_enabled"], True)
    assert parse_override("target_model.a_max_m_s2=[1, 2, 3]") == (["target_model", "a_max_m_s2"], [1, 2, 3])
    assert parse_override("mqtt.host=ground.local") == (["mqtt", "host"], "ground.local")
    assert parse_override('vehicle.id="007"') == (["vehicle", "id"], "007")
    assert parse_override("autopilot.url=udpout://127.0.0.1:14580") == (
        ["autopilot", "url"],
        "udpout://127.0.0.1:14580",
    )
    assert parse_override("safety.geofence.alt_max_m=2.5") == (["safety", "geofence", "alt_max_m"], 2.5)
    assert parse_override("mqtt.host=") == (["mqtt", "host"], "")


@pytest.mark.parametrize("bad", ["tracker", "tracker.offset_m", "=1", "tracker..x=1", ".x=1", "a b.c=1"])
def test_malformed_overrides(bad: str) -> None:
    (msg,) = problems({}, bad)
    assert msg.startswith("config: --set ") and "section.key=value" in msg


def test_overrides_win_over_the_file_and_are_validated() -> None:
    doc = {"tracker": {"offset_m": 1.0}, "mqtt": {"host": "a"}}
    cfg = parse_config(doc, ["tracker.offset_m=2", "mqtt.host=b", "tracker.kind=baseline", "control.rate_hz=100"])
    assert cfg.tracker.offset_m == 2.0 and cfg.tracker.kind == "baseline" and cfg.mqtt.host == "b"
    assert cfg.shaper.dt_s == pytest.approx(0.01)
    assert doc == {"tracker": {"offset_m": 1.0}, "mqtt": {"host": "a"}}  # the parsed file is not mutated
    assert problems(doc, "tracker.offset_m=-3") == ("config: tracker.offset_m: must be > 0 and <= 20, got -3",)
    assert problems(doc, "tracker.bogus=1")[0].startswith("config: tracker.bogus: unknown key")
    assert problems(doc, "tracker.offset_m.x=1") == ("config: tracker.offset_m: is a value, not a table (in --set)",)
    cfg = parse_config({}, ["safety.geofence.alt_max_m=2.0", "supervisor.on_stop=land", "log.level=debug"])
    assert cfg.safety.geofence.alt_max_m == 2.0
    assert cfg.supervisor.on_stop is StopAction.LAND and cfg.log.level is LogLevel.DEBUG


def test_load_config_resolves_paths_relative_to_the_file(tmp_path: Path) -> None:
    p = write(tmp_path, '[camera]\ncalibration = "camera_info.yaml"\n[log]\ndir = "logs"\n')
    cfg = load_config(p)
    assert cfg.camera.calibration == tmp_path / "camera_info.yaml"
    assert cfg.log.dir == tmp_path / "logs"
    assert cfg.source_path == p


def test_load_config_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^config: .*missing.toml: file not found$"):
        load_config(tmp_path / "missing.toml")
    bad = write(tmp_path, "[tracker\noffset_m = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML") as ei:
        load_config(bad)
    assert len(ei.value.problems) == 1


def test_calibration_missing_or_mismatching_is_an_error(tmp_path: Path) -> None:
    p = write(tmp_path, '[camera]\ncalibration = "nope.yaml"\n')
    with pytest.raises(ConfigError, match=r"^config: camera.calibration: file not found: .*nope.yaml$"):
        load_config(p)
    load_config(p, check_files_exist=False)  # the file check can be left for later
    p = write(tmp_path, "[camera]\nwidth = 1280\nheight = 720\n")
    with pytest.raises(ConfigError, match=r"camera.calibration: .* is for 640x480, but .* is 1280x720"):
        load_config(p)
    (tmp_path / "broken.yaml").write_text("image_width: [\n")
    with pytest.raises(ConfigError, match=r"camera.calibration: .* not valid YAML"):
        load_config(p, ["camera.calibration=broken.yaml"])
    (tmp_path / "other.yaml").write_text("image_width: 640\nimage_height: 480\n")
    with pytest.raises(ConfigError, match=r"camera.calibration: .*other.yaml: missing key"):
        load_config(p, ["camera.calibration=other.yaml", "camera.width=640", "camera.height=480"])


def test_mqtt_secret_files_are_checked_only_when_mqtt_is_on(tmp_path: Path) -> None:
    text = '[mqtt]\nusername = "u"\npassword_file = "pw"\n[mqtt.tls]\nenabled = true\nca_file = "ca.crt"\n'
    p = write(tmp_path, text)
    cfg = load_config(p)  # host empty: no MQTT, nothing to open
    assert cfg.mqtt.password_file == tmp_path / "pw"
    with pytest.raises(ConfigError) as ei:
        load_config(p, ["mqtt.host=localhost"])
    assert ei.value.problems == (
        f"config: mqtt.password_file: file not found: {tmp_path / 'pw'}",
        f"config: mqtt.tls.ca_file: file not found: {tmp_path / 'ca.crt'}",
    )
    (tmp_path / "pw").write_text("secret\n")
    (tmp_path / "ca.crt").write_text("-----BEGIN CERTIFICATE-----\n")
    check_files(load_config(p, ["mqtt.host=localhost"]))


@pytest.mark.parametrize("name", ["drone.toml", "sim.toml"])
def test_examples_pass_check_config(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(EXAMPLES / name)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"OK {EXAMPLES / name}\n")
    assert "tracker    svt" in out


def test_example_contents() -> None:
    drone = load_config(EXAMPLES / "drone.toml")
    assert drone.camera.source.startswith("v4l2:")
    assert drone.autopilot.url.startswith(("serial://", "udpin://"))
    assert not drone.supervisor.auto_start and not drone.mqtt.commands_enabled
    sim = load_config(EXAMPLES / "sim.toml")
    assert sim.autopilot.url.startswith("udpout://127.0.0.1:")
    assert sim.camera.source.startswith("tcp://127.0.0.1:")
    assert sim.supervisor.auto_start and sim.supervisor.auto_takeoff


def test_check_config_bad_file_is_one_line_per_problem_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = write(tmp_path, "[tracker]\noffset_m = -1\n")
    assert main(["check-config", str(p)]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert cap.err == "config: tracker.offset_m: must be > 0 and <= 20, got -1\n"
    assert main(["check-config", str(p), "--set", "tracker.offset_m=2"]) == 0


def test_run_with_a_bad_config_exits_2_before_importing_the_service(tmp_path: Path) -> None:
    p = write(tmp_path, '[autopilot]\nurl = "udpin://0.0.0.0:14540"\n[mqtt]\nport = 70000\n')
    code = (
        "import sys\nfrom companion.cli import main\nrc = main(sys.argv[1:])\n"
        "assert 'companion.service' not in sys.modules and 'mavsdk' not in sys.modules\nsys.exit(rc)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, "run", "--config", str(p)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr == "config: mqtt.port: must be >= 1 and <= 65535, got 70000\n"
    assert r.stdout == ""


@pytest.mark.parametrize("where", ["a file", "under /proc"])
def test_run_with_a_log_dir_it_cannot_write_exits_2_before_connecting(tmp_path: Path, where: str) -> None:
    """The flight log's folder is checked before the autopilot link opens: not a traceback after the takeoff."""
    a_file = tmp_path / "not-a-dir"
    a_file.write_text("x")
    log_dir = a_file if where == "a file" else Path("/proc/svt-no-such-dir")
    # a link that opened would wait 600 s for the autopilot, past this subprocess's 60 s
    sets = ["--set", f"log.dir={log_dir}", "--set", "autopilot.connect_timeout_s=600"]
    r = subprocess.run(
        [sys.executable, "-m", "companion.cli", "run", "--config", str(EXAMPLES / "sim.toml"), *sets],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines()[-1].startswith(f"config: log.dir: cannot write flight logs in {log_dir}: ")
    assert "Traceback" not in r.stderr and a_file.read_text() == "x"


def test_cli_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as ei:
        main(["check-config"])
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as ei:
        main(["fly"])
    assert ei.value.code == 2


def test_every_key_is_documented() -> None:
    doc = (ROOT / "docs" / "configuration.md").read_text()
    cfg = CompanionConfig()
    missing = []
    for section in dataclasses.fields(cfg):
        if section.name == "source_path":
            continue
        value = getattr(cfg, section.name)
        for f in dataclasses.fields(value):
            if any(section.name == sec and f.name == key for sec, key, _ in DERIVED_KEYS):
                continue
            sub = getattr(value, f.name)
            if dataclasses.is_dataclass(sub):
                names = [f"{section.name}.{f.name}.{g.name}" for g in dataclasses.fields(sub)]
            else:
                names = [f"{section.name}.{f.name}"]
            missing += [n for n in names if f"`{n}`" not in doc]
    assert missing == []


def test_nested_tables_start_from_their_own_defaults() -> None:
    cfg = parse_config({}, ["target_model.arena.alt_max_m=4"])
    arena = cfg.target_model.arena
    assert arena is not None and arena.alt_max_m == 4.0
    # the rest is the arena's default (the room), not the safety geofence's
    assert (arena.north_min_m, arena.alt_min_m) == (TargetModelParamsDefault.north_min_m, 0.0)
    assert cfg.safety.geofence == Geofence()


def test_an_optional_table_can_be_switched_off() -> None:
    assert parse_config({"target_model": {"arena": "none"}}).target_model.arena is None
    (msg,) = problems({"target_model": {"arena": 3}})
    assert msg == 'config: target_model.arena: expected a table [target_model.arena] or "none", got number 3'


TargetModelParamsDefault = parse_config({}).target_model.arena or Geofence()


def test_run_hands_the_validated_config_to_the_service(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import types

    got: list[CompanionConfig] = []

    async def run_service(cfg: CompanionConfig) -> int:
        got.append(cfg)
        return 0

    fake = types.ModuleType("companion.service")
    fake.run_service = run_service  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "companion.service", fake)
    p = write(tmp_path, "[tracker]\noffset_m = 1.0\n")
    assert main(["run", "--config", str(p), "--set", "tracker.offset_m=2.0"]) == 0
    (cfg,) = got
    assert cfg.tracker.offset_m == 2.0 and cfg.source_path == p

    def failing_service(cfg: CompanionConfig) -> int:
        raise ConfigError(["config: mqtt.password_file: cannot read /x: Permission denied"])

    fake.run_service = failing_service  # type: ignore[attr-defined]
    assert main(["run", "--config", str(p)]) == 2
    assert capsys.readouterr().err == "config: mqtt.password_file: cannot read /x: Permission denied\n"


def test_calibration_is_validated_as_the_service_will_load_it(tmp_path: Path) -> None:
    """A file with the right size but a matrix the service would refuse (zero focal length) fails check-config too,
    before anything flies, with one line naming camera.calibration."""
    p = write(tmp_path, "")
    bad = re.sub(
        r"(camera_matrix:\s*\n\s*rows: 3\s*\n\s*cols: 3\s*\n\s*data: \[)\s*[-0-9.e+]+", r"\g<1>0.0", CAMERA_INFO
    )
    assert bad != CAMERA_INFO
    (tmp_path / "camera_info.yaml").write_text(bad)
    with pytest.raises(ConfigError, match=r"^config: camera.calibration: .*focal lengths must be > 0") as e:
        load_config(p)
    assert "\n" not in str(e.value)


def test_the_documented_defaults_and_ranges_are_the_models() -> None:
    """docs/configuration.md's default and range columns say what the models hold and check, key by key (the docs
    cannot drift from the code)."""

    def as_toml(v: object) -> object:  # a default as the file spells it
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, tuple):
            return [as_toml(x) for x in v]
        return "" if v is None else str(v) if isinstance(v, Path) else v

    rows = re.findall(r"^\| `([a-z0-9_.]+)` \| `?([^|`]*)`? \| ((?:[^|\\]|\\\|)*) \|", DOC, re.M)
    assert len(rows) == len(re.findall(r"^\| `[a-z]", DOC, re.M))  # every key row was read
    cfg = CompanionConfig()
    wrong = []
    for key, default, documented in rows:
        value: object = cfg
        for k in key.split("."):
            value = getattr(value, k)
        if parse_override(f"doc.default={default}")[1] != as_toml(value):
            wrong.append(f"{key}: documented default {default}, the model's {value!r}")
        want = limits(CompanionConfig, key.split(".")).replace(" and ", ", ")
        got = documented.strip().replace("\\|", "|")
        if got != want:
            wrong.append(f"{key}: documented range {got!r}, checked {want!r}")
    assert wrong == []


DOC = (ROOT / "docs" / "configuration.md").read_text()


@pytest.mark.parametrize("command", ["check-config", "run"])
def test_a_nul_in_a_path_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    """TOML can spell a NUL (\\u0000) that no file name holds: the OS refuses it with ValueError, which the log
    folder's check (catching OSError) let through as a traceback."""
    p = write(tmp_path, (EXAMPLES / "sim.toml").read_text())
    (tmp_path / "camera_info.yaml").write_text(CAMERA_INFO)
    before = p.read_bytes()
    args = [str(p)] if command == "check-config" else ["--config", str(p)]
    assert main([command, *args, "--set", 'log.dir="a\\u0000b"']) == 2
    assert capsys.readouterr().err == "config: log.dir: a path cannot hold a NUL character (\\u0000)\n"
    assert p.read_bytes() == before and sorted(q.name for q in tmp_path.iterdir()) == ["c.toml", "camera_info.yaml"]


def test_the_output_checks_name_a_nul_instead_of_raising() -> None:
    from companion.outputs import folder_problem, output_path_problems

    assert folder_problem(Path("a\0b")) == "embedded null byte"
    assert output_path_problems(["in\0.csv"], {"--plot": "x\0.png"}) == [
        "--plot 'x\\x00.png': a path cannot hold a NUL character"
    ]


@pytest.mark.parametrize("where", ["file", "--set"])
def test_values_nested_thousands_deep_are_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    """tomllib recurses once per nested array: thousands of them were a RecursionError traceback."""
    deep = "[" * 5000 + "]" * 5000
    if where == "file":
        p = write(tmp_path, f"[vehicle]\nid = {deep}\n")
        sets: list[str] = []
        want = f"config: {p}: not valid TOML: nested too deeply\n"
    else:
        p = write(tmp_path, "[tracker]\noffset_m = 1.0\n")
        sets = ["--set", f"vehicle.id={deep}"]
        want = "config: --set vehicle.id: the value is nested too deeply\n"
    before = p.read_bytes()
    assert main(["check-config", str(p), "--no-files", *sets]) == 2
    assert capsys.readouterr().err == want
    assert p.read_bytes() == before
