"""The unit file is valid and hardened (static checks; systemd need not be PID 1)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "edge.service"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


def test_unit_runs_the_daemon_as_notify_service_with_watchdog():
    text = UNIT.read_text()
    assert "Type=notify" in text
    assert "WatchdogSec=" in text
    assert "ExecStart=/opt/edge/venv/bin/edge run -c /etc/edge/config.yaml" in text
    assert "RestartPreventExitStatus=2" in text  # a config error does not restart-loop


@needs_analyze
def test_unit_verifies_clean(tmp_path):
    root = tmp_path
    (root / "usr/lib/systemd").mkdir(parents=True)
    (root / "etc/systemd/system").mkdir(parents=True)
    shutil.copytree("/usr/lib/systemd/system", root / "usr/lib/systemd/system", symlinks=True)
    exe = root / "opt/edge/venv/bin/edge"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    shutil.copy(UNIT, root / "etc/systemd/system/edge.service")
    res = subprocess.run([ANALYZE, "verify", f"--root={root}", "edge.service"],
                         capture_output=True, text=True)
    out = (res.stdout + res.stderr).strip()
    assert res.returncode == 0
    assert out == "", out  # verify only warns about unknown keys: any output is a failure


@needs_analyze
def test_unit_exposure_is_low():
    res = subprocess.run([ANALYZE, "security", "--offline=yes", "--threshold=20", str(UNIT)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-2000:]
