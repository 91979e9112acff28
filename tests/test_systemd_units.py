"""Every unit in systemd/ starts on a first boot (issue 15, item 3): nothing it needs to be
writable or present is missing on a fresh system, and `systemd-analyze verify` accepts it."""
import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[1] / "systemd"


def _sections(path: Path) -> dict[str, dict[str, list[str]]]:
    """Unit file as {section: {key: [values]}} (keys may repeat)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for ln in path.read_text().splitlines():
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        if ln.startswith("["):
            section = out.setdefault(ln.strip("[]"), {})
        else:
            k, v = ln.split("=", 1)
            section.setdefault(k, []).append(v)
    return out


def _state_dirs(svc: dict[str, list[str]]) -> set[str]:
    return {"/var/lib/" + d for v in svc.get("StateDirectory", []) for d in v.split()}


@pytest.mark.parametrize("name", ["rover.service", "rover-upload.service", "rover-ingest.service"])
def test_writable_paths_exist_on_first_boot(name):
    unit = _sections(UNITS / name)
    svc = unit["Service"]
    created = _state_dirs(svc)
    for v in svc.get("ReadWritePaths", []):
        for p in v.split():
            # a missing ReadWritePaths= folder fails the start with 226/NAMESPACE; '-' makes it optional
            assert p.startswith("-") or p in created or not p.startswith("/var/lib/"), \
                f"{name}: ReadWritePaths={p} is not created by StateDirectory= ({sorted(created)})"
    wd = svc.get("WorkingDirectory", [None])[0]
    assert wd is None or wd in created, f"{name}: WorkingDirectory={wd} not created by StateDirectory="
    for cond in unit["Unit"].get("ConditionPathIsDirectory", []):
        assert not cond.startswith("/var/lib/"), f"{name}: condition on a state folder nobody may have created yet"


def test_daemon_and_uploader_share_the_runs_folder():
    from core.config import load_config
    out_dir = str(load_config(UNITS.parent / "config" / "pi.yaml").run.out_dir)
    for name in ("rover.service", "rover-upload.service"):
        assert out_dir in _state_dirs(_sections(UNITS / name)["Service"]), name
    assert out_dir in " ".join(_sections(UNITS / "rover-upload.service")["Service"]["ExecStart"])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("name", ["rover.service", "rover-upload.service", "rover-ingest.service",
                                  "rover-upload.timer"])
def test_systemd_analyze_verify(tmp_path, name):
    # the units name /opt/rover/venv; verify checks that the executables exist, so point them
    # at this environment's entry points (the same console scripts)
    venv = Path(sys.executable).parent.parent
    for unit in UNITS.iterdir():
        (tmp_path / unit.name).write_text(unit.read_text().replace("/opt/rover/venv", str(venv)))
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(tmp_path / name)],
                       capture_output=True, text=True, timeout=60)
    problems = [ln for ln in r.stderr.splitlines() if "/opt/rover/docs" not in ln]
    assert r.returncode == 0 and not problems, r.stderr
