"""The Raspberry Pi's hardware libraries, and what to do when one does not import.

picamera2 (with libcamera's Python bindings), lgpio and systemd-python come from apt on
Raspberry Pi OS: libcamera's bindings are not on PyPI, so the venv is made with
``--system-site-packages`` (scripts/pi-install.sh). Then the venv must keep apt's numpy:
simplejpeg and picamera2 are built against it, and a pip numpy of another ABI (2.x on
Bookworm's 1.24) makes ``import picamera2`` raise ValueError ("numpy.dtype size changed,
may indicate binary incompatibility"), not ImportError. Each failure is turned into one
message that names the package and the fix.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

INSTALL = "scripts/pi-install.sh (docs/install-pi.md)"

# module -> (apt package, what needs it)
PI_MODULES: dict[str, tuple[str, str]] = {
    "libcamera": ("python3-libcamera", "the camera (picamera2's bindings to libcamera)"),
    "simplejpeg": ("python3-simplejpeg", "picamera2"),
    "picamera2": ("python3-picamera2", "the camera"),
    "lgpio": ("python3-lgpio", "the start/stop button (gpiozero's pin factory on a Pi 5)"),
    "gpiozero": ("python3-gpiozero", "the start/stop button"),
    "systemd.journal": ("python3-systemd", "logging to journald"),
}


def _numpy_version() -> str:
    try:
        import numpy
        return numpy.__version__
    except Exception:           # numpy itself broken: say so in the message below
        return "unknown"


def explain_import_failure(module: str, exc: BaseException) -> str:
    """One line: what failed to import, why, and the command that fixes it."""
    apt, needed_by = PI_MODULES.get(module, (module, "the rover"))
    text = str(exc)
    if isinstance(exc, ValueError) and ("dtype size changed" in text or "binary incompatib" in text):
        return (f"{module} cannot load ({text}): the venv's numpy {_numpy_version()} is not the numpy apt's "
                f"{apt} was built for; reinstall with {INSTALL}, which pins numpy to the system's "
                f"(Bookworm: 1.24)")
    if isinstance(exc, ImportError):
        return (f"{module} is not importable ({text}), needed for {needed_by}: `sudo apt install {apt}`, and the "
                f"venv must see apt's packages (python3 -m venv --system-site-packages; {INSTALL})")
    return f"{module} failed to import: {type(exc).__name__}: {text} (needed for {needed_by})"


@dataclass(frozen=True)
class ImportCheck:
    module: str
    ok: bool
    message: str


def check_imports(modules: list[str] | None = None) -> list[ImportCheck]:
    """Import each Pi module; never raises (a broken binary module raises odd types)."""
    out = []
    for name in modules or list(PI_MODULES):
        try:
            mod = importlib.import_module(name)
        except Exception as e:              # ImportError, the numpy ABI ValueError, OSError of a .so
            out.append(ImportCheck(name, False, explain_import_failure(name, e)))
            continue
        out.append(ImportCheck(name, True, f"{name} {getattr(mod, '__version__', '')}".strip()))
    return out
