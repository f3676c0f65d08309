"""The systemd unit passes `systemd-analyze verify` without a single warning, and has the parts the drone needs."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "svt-companion.service"
EXEC = "/opt/svt-companion/.venv/bin/svt-companion"
ANALYZE = shutil.which("systemd-analyze")

needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed (Debian package systemd)")


def settings(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def verify(tmp_path: Path, text: str) -> subprocess.CompletedProcess[str]:
    """systemd-analyze verify on a copy whose ExecStart binary exists on this machine."""
    venv_bin = Path(sys.executable).parent / "svt-companion"
    binary = str(venv_bin) if venv_bin.exists() else "/bin/true"
    unit = tmp_path / "svt-companion.service"
    unit.write_text(text.replace(EXEC, binary))
    return subprocess.run(
        [str(ANALYZE), "verify", str(unit)], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )


@needs_analyze
def test_unit_verifies_without_warnings(tmp_path: Path) -> None:
    r = verify(tmp_path, UNIT.read_text())
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip() == "", r.stderr  # unknown keys only warn: any line here is a failure


@needs_analyze
def test_the_check_catches_an_unknown_key(tmp_path: Path) -> None:
    """The test above can fail: a misspelt key only warns, and the warning is on stderr."""
    text = UNIT.read_text().replace("NoNewPrivileges=yes", "NoNewPrivileges=yes\nProtectSystm=strict")
    r = verify(tmp_path, text)
    assert "ProtectSystm" in r.stderr


def test_unit_contents() -> None:
    s = settings(UNIT.read_text())
    assert s["Type"] == ["notify"]
    assert s["Restart"] == ["on-failure"]
    assert s["User"] == ["svt"]
    assert set(s["SupplementaryGroups"][0].split()) == {"video", "dialout"}
    assert s["ExecStart"] == [f"{EXEC} run --config /etc/svt-companion/drone.toml"]
    assert re.fullmatch(r"\d+(ms|s)?", s["WatchdogSec"][0])
    for key, value in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
    }.items():
        assert s[key] == [value], key
    assert "/var/log/svt-companion" in s["ReadWritePaths"]
    assert "2" in s["RestartPreventExitStatus"][0].split()  # a bad config is not retried
    assert s["NotifyAccess"] == ["main"]
