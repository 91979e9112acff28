"""The Pi's hardware libraries failing to import (issue 15, item 4): each failure is one
clear error naming the package and the fix, including simplejpeg's numpy ValueError."""
import sys

import pytest

from core.config import ButtonConfig, load_config
from core.errors import CameraError, HardwareError
from drivers.pi_imports import check_imports, explain_import_failure
from vision.camera_model import CameraModel

ABI = "numpy.dtype size changed, may indicate binary incompatibility. Expected 96 from C header, got 88 from PyObject"


@pytest.fixture
def broken_picamera2(tmp_path, monkeypatch):
    """A real package on sys.path whose import fails as apt's picamera2 does against numpy 2."""
    pkg = tmp_path / "site" / "picamera2"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(f"raise ValueError({ABI!r})\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    monkeypatch.delitem(sys.modules, "picamera2", raising=False)
    yield
    sys.modules.pop("picamera2", None)


def test_simplejpeg_numpy_abi_error_is_a_clear_camera_error(broken_picamera2, tmp_path):
    from drivers.camera_picamera2 import Picamera2Camera
    CameraModel.default(800, 600).save(tmp_path / "camera.yaml")
    cfg = load_config(None, {"camera": {"backend": "picamera2", "calibration": str(tmp_path / "camera.yaml"),
                                        "sensor_size": [1640, 1232]}})
    with pytest.raises(CameraError, match=r"venv.s numpy .*pi-install\.sh.*1\.24") as e:
        Picamera2Camera(cfg)
    assert isinstance(e.value.__cause__, ValueError)


def test_check_imports_reports_each_module_without_raising(broken_picamera2):
    res = {c.module: c for c in check_imports(["picamera2", "json", "no_such_pi_module"])}
    assert not res["picamera2"].ok and "pins numpy" in res["picamera2"].message
    assert res["json"].ok
    assert not res["no_such_pi_module"].ok and "apt install" in res["no_such_pi_module"].message


def test_missing_apt_packages_name_the_package():
    msg = explain_import_failure("lgpio", ImportError("No module named 'lgpio'"))
    assert "sudo apt install python3-lgpio" in msg and "--system-site-packages" in msg
    assert "python3-systemd" in explain_import_failure("systemd.journal", ImportError("x"))


def test_no_gpio_pin_library_names_lgpio(monkeypatch):
    import gpiozero
    from gpiozero.pins.mock import MockFactory  # noqa: F401  (gpiozero itself is there)

    from drivers.button import ButtonInput
    monkeypatch.setattr(gpiozero.Device, "pin_factory", None)
    monkeypatch.setenv("GPIOZERO_PIN_FACTORY", "no-such-factory")
    with pytest.raises(HardwareError, match="python3-lgpio"):
        ButtonInput(ButtonConfig(backend="gpio"))
