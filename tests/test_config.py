"""The shipped configs, and malformed configs refused before the daemon starts anything."""
import dataclasses
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from rover.cli import main as rover_main
from core.config import RoverConfig, load_config
from rover.config_doc import render

REPO = Path(__file__).resolve().parents[1]


def _leaf_keys(obj, prefix=""):
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from _leaf_keys(v, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}"


def test_shipped_default_config_documents_every_key():
    text = (REPO / "config" / "rover.yaml").read_text()
    cfg = load_config(REPO / "config" / "rover.yaml")
    assert cfg == RoverConfig(), "config/rover.yaml must hold the defaults: `python -m rover.config_doc > config/rover.yaml`"
    lines = text.splitlines()
    for key in _leaf_keys(RoverConfig()):
        name = key.rsplit(".", 1)[-1]
        hits = [ln for ln in lines if ln.strip().startswith(name + ":") and "#" in ln]
        assert hits, f"config/rover.yaml: key {key} missing or without a comment"
    assert text == render(), "regenerate: python -m rover.config_doc > config/rover.yaml"


def test_vehicle_config_selects_real_drivers():
    cfg = load_config(REPO / "config" / "pi.yaml")
    assert (cfg.camera.backend, cfg.motor.backend, cfg.operator.button.backend) == ("picamera2", "serial", "gpio")


BAD = {
    "unknown key": ("run:\n  speed_mps: 0.5\n  sped: 3\n", "run.sped"),
    "wrong type": ("camera:\n  fps: fast\n", "camera.fps"),
    "out of range": ("motor:\n  failsafe_timeout_s: 50\n", "motor.failsafe_timeout_s"),
    "bad choice": ("camera:\n  backend: webcam\n", "camera.backend"),
    "not a mapping": ("run: [1, 2]\n", "run"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_malformed_config_names_key_and_file(tmp_path, capsys, case):
    text, key = BAD[case]
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    assert rover_main(["run", "--config", str(p)]) == 1
    err = capsys.readouterr().err
    assert str(p) in err and f"'{key}'" in err, err


def test_malformed_yaml_and_missing_file(tmp_path, capsys):
    p = tmp_path / "broken.yaml"
    p.write_text("run: {speed_mps: 0.5\n")
    assert rover_main(["run", "--config", str(p)]) == 1
    assert "malformed YAML" in capsys.readouterr().err
    assert rover_main(["run", "--config", str(tmp_path / "absent.yaml")]) == 1
    assert "cannot read config file" in capsys.readouterr().err


def test_bad_command_line_override_is_refused(tmp_path, capsys):
    p = tmp_path / "ok.yaml"
    p.write_text("vehicle: {id: r7}\n")
    assert rover_main(["run", "--config", str(p), "--run.speed-mps", "9"]) == 1
    err = capsys.readouterr().err
    assert "'run.speed_mps'" in err and "maximum" in err


def test_daemon_with_bad_config_never_signals_ready(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("operator:\n  button:\n    pin: 99\n")
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.2)
    env = dict(os.environ, NOTIFY_SOCKET=sock_path)
    r = subprocess.run([sys.executable, "-m", "rover.cli", "run", "--config", str(p)],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode != 0
    assert "operator.button.pin" in r.stderr and str(p) in r.stderr
    with pytest.raises(socket.timeout):
        srv.recv(1000)
    srv.close()
