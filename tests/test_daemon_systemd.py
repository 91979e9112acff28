"""systemd/rover.service: Type=notify with watchdog, restart on failure, unprivileged and hardened."""
import configparser
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "rover.service"


def _unit():
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str
    # DeviceAllow= repeats; configparser keeps the last, so read those lines separately
    cp.read_string("\n".join(ln for ln in UNIT.read_text().splitlines() if not ln.startswith("DeviceAllow=")))
    devices = [ln.split("=", 1)[1] for ln in UNIT.read_text().splitlines() if ln.startswith("DeviceAllow=")]
    return cp, devices


def test_service_contract():
    cp, devices = _unit()
    s = cp["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert int(s["WatchdogSec"]) > 0 and s["Restart"] == "on-failure"
    assert "rover run --config" in s["ExecStart"]
    assert "OPENBLAS_NUM_THREADS=1" in s["Environment"].split()        # no spinning BLAS thread on the Pi
    assert s["User"] == "rover" and set(s["SupplementaryGroups"].split()) == {"dialout", "video", "gpio"}
    for key, value in {"ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
                       "NoNewPrivileges": "yes", "DevicePolicy": "closed"}.items():
        assert s[key] == value, key
    assert "rover/runs" in s["StateDirectory"].split()
    assert any(d.startswith("/dev/ttyAMA0") for d in devices)          # motor controller
    assert any("gpiochip" in d for d in devices)                        # button
    assert any("video4linux" in d for d in devices)                     # camera
    assert cp["Install"]["WantedBy"] == "multi-user.target"


def test_pi_config_writes_where_the_unit_allows():
    from core.config import load_config
    cfg = load_config(UNIT.parents[1] / "config" / "pi.yaml")
    cp, _ = _unit()
    # a StateDirectory (created at start) and not a ReadWritePaths (which must exist already)
    assert str(cfg.run.out_dir) in ["/var/lib/" + d for d in cp["Service"]["StateDirectory"].split()]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verifies_the_unit(tmp_path):
    text = "\n".join("ExecStart=/bin/true" if ln.startswith("ExecStart=") else ln
                     for ln in UNIT.read_text().splitlines())
    unit = tmp_path / "rover.service"
    unit.write_text(text + "\n")
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
