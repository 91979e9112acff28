"""`rover doctor`: can a run start on this machine with this config? (docs/install-pi.md)

Each check gives ``ok``, ``warn`` (worth knowing, does not stop a run) or ``FAIL`` (a run
would not start, or would start wrong). Checks that concern hardware the config does not
use are skipped, so the simulated config passes on a development machine. Paths of the
system (boot files, devices, the timesync flag) are parameters, so tests point them at
real files of their own.
"""
from __future__ import annotations

import grp
import os
import pwd
import re
import shutil
import stat
import time
from dataclasses import dataclass
from pathlib import Path

from core.config import RoverConfig
from core.errors import ConfigError, RoverError
from rover.notify import check_watchdog_margin

OK, WARN, FAIL = "ok", "warn", "FAIL"
SERVICE_USER = "rover"
INSTALLED_UNIT = Path("/etc/systemd/system/rover.service")


@dataclass(frozen=True)
class Check:
    name: str
    status: str
    message: str


@dataclass
class System:
    """Where the doctor looks; the defaults are a Raspberry Pi's."""
    boot_dirs: tuple[Path, ...] = (Path("/boot/firmware"), Path("/boot"))
    model_file: Path = Path("/proc/device-tree/model")
    dev: Path = Path("/dev")
    timesync_flag: Path = Path("/run/systemd/timesync/synchronized")
    unit: Path | None = None


def _user_groups(user: str) -> set[str] | None:
    try:
        pw = pwd.getpwnam(user)
    except KeyError:
        return None
    names = {g.gr_name for g in grp.getgrall() if user in g.gr_mem}
    try:
        names.add(grp.getgrgid(pw.pw_gid).gr_name)
    except KeyError:
        pass
    return names


def check_imports_for(cfg: RoverConfig) -> list[Check]:
    from drivers.pi_imports import check_imports
    wanted = []
    if cfg.camera.backend == "picamera2":
        wanted += ["libcamera", "simplejpeg", "picamera2"]
    if cfg.operator.button.backend == "gpio":
        wanted += ["gpiozero", "lgpio"]
    out = [Check("imports", OK if c.ok else FAIL, c.message) for c in check_imports(wanted)] if wanted else []
    journal = check_imports(["systemd.journal"])[0]
    out.append(Check("imports", OK if journal.ok else WARN,
                     journal.message if journal.ok else journal.message + " (logs go to stderr instead)"))
    return out


def check_camera(cfg: RoverConfig) -> list[Check]:
    cc = cfg.camera
    if cc.backend == "sim":
        return [Check("camera", OK, "simulated camera")]
    if cc.backend == "replay":
        ok = cc.replay_bundle is not None and Path(cc.replay_bundle).is_dir()
        return [Check("camera", OK if ok else FAIL, f"replay of {cc.replay_bundle}")]
    from drivers.camera_picamera2 import Picamera2Camera
    try:
        cam = Picamera2Camera(cfg)          # calibration, aspect, pinned mode: checked here
    except RoverError as e:
        return [Check("camera", FAIL, str(e))]
    out = []
    try:
        modes = getattr(cam._cam, "sensor_modes", None) or []
        sizes = sorted({tuple(m.get("size", ())) for m in modes if m.get("size")})
        if sizes and tuple(cc.sensor_size) not in sizes:
            out.append(Check("camera", FAIL, f"camera.sensor_size {tuple(cc.sensor_size)} is not a mode of this "
                                             f"sensor: {', '.join(f'{w}x{h}' for w, h in sizes)}"))
            return out
        cam.start()                         # mode, crop, exposure and AWB checked on the running camera
        out.append(Check("camera", OK, f"sensor mode {cam.sensor_mode.get('output_size')}, ScalerCrop "
                                       f"{cam.scaler_crop}, exposure {cc.exposure_us} us at gain "
                                       f"{cc.analogue_gain:g}, AWB locked at {cam.colour_gains}"))
        if tuple(cc.scaler_crop) == (0, 0, 0, 0):
            out.append(Check("camera", WARN, f"camera.scaler_crop not set: the crop {cam.scaler_crop} is not "
                                             "compared with the calibration's"))
    except RoverError as e:
        out.append(Check("camera", FAIL, str(e)))
    finally:
        try:
            cam.close()
        except RoverError as e:
            out.append(Check("camera", WARN, f"closing: {e}"))
    return out


def _boot_file(system: System, name: str) -> Path | None:
    for d in system.boot_dirs:
        if (d / name).is_file():
            return d / name
    return None


def _config_lines(p: Path) -> list[str]:
    return [ln.split("#", 1)[0].strip() for ln in p.read_text(errors="replace").splitlines()]


def check_uart(cfg: RoverConfig, system: System) -> list[Check]:
    if cfg.motor.backend != "serial":
        return [Check("uart", OK, "simulated motor controller")]
    port = Path(cfg.motor.port)
    if not port.exists():
        hint = " (a by-id link appears once the USB controller is plugged in)" if "by-id" in str(port) else ""
        return [Check("uart", FAIL, f"motor.port {port} does not exist{hint}")]
    real = port.resolve()
    st = os.stat(real)
    if not stat.S_ISCHR(st.st_mode):
        return [Check("uart", FAIL, f"motor.port {port} -> {real} is not a character device")]
    out = []
    try:
        group = grp.getgrgid(st.st_gid).gr_name
    except KeyError:
        group = str(st.st_gid)
    users = _user_groups(SERVICE_USER)
    if users is not None and group not in users and st.st_mode & 0o006 != 0o006:
        out.append(Check("uart", FAIL, f"{real} belongs to group {group}, which user {SERVICE_USER} is not in"))
    else:
        out.append(Check("uart", OK, f"motor.port {port} -> {real} (group {group})"))
    if real.name.startswith("ttyAMA") or real.name == "ttyS0" or port.name == "serial0":
        out += _check_uart_overlay(real, system)
    return out


def _check_uart_overlay(real: Path, system: System) -> list[Check]:
    cfg_txt, cmdline = _boot_file(system, "config.txt"), _boot_file(system, "cmdline.txt")
    if cfg_txt is None:
        return [Check("uart", WARN, "no config.txt found: UART overlay not checked (not a Raspberry Pi?)")]
    lines = _config_lines(cfg_txt)
    model = system.model_file.read_text(errors="replace") if system.model_file.is_file() else ""
    out = []
    if real.name == "ttyS0":
        out.append(Check("uart", FAIL, f"the motor link is on the mini UART {real} (baud follows the core clock): "
                                       f"add dtoverlay=disable-bt to {cfg_txt} so serial0 is the PL011 ttyAMA0"))
    if "Raspberry Pi 5" in model:
        if real.name == "ttyAMA0" and not any(re.fullmatch(r"dtparam=uart0(=on)?", ln) for ln in lines):
            out.append(Check("uart", FAIL, f"Pi 5: /dev/ttyAMA0 is the header UART only with dtparam=uart0=on in "
                                           f"{cfg_txt}"))
    elif real.name == "ttyAMA0" and not any(re.fullmatch(r"dtoverlay=(disable-bt|miniuart-bt)(,.*)?", ln)
                                            for ln in lines):
        out.append(Check("uart", FAIL, f"/dev/ttyAMA0 is the Bluetooth modem's UART unless {cfg_txt} has "
                                       "dtoverlay=disable-bt (then also: systemctl disable hciuart)"))
    if not any(ln == "enable_uart=1" for ln in lines) and "Raspberry Pi 5" not in model:
        out.append(Check("uart", FAIL, f"enable_uart=1 missing from {cfg_txt}"))
    if cmdline is not None:
        text = cmdline.read_text(errors="replace")
        if re.search(r"console=(serial0|ttyAMA0|ttyS0)\b", text):
            out.append(Check("uart", FAIL, f"{cmdline} puts the kernel console on the motor UART: remove "
                                           "console=serial0,115200"))
    return out or [Check("uart", OK, f"UART overlay in {cfg_txt} fits {real.name}")]


def check_console(cfg: RoverConfig) -> list[Check]:
    c = cfg.operator.console
    if c.backend != "serial":
        return [Check("console", OK, f"console backend {c.backend}")]
    if Path(c.port).exists():
        return [Check("console", OK, f"operator console {c.port}")]
    # the gadget's ttyGS0 exists whenever g_serial is loaded, cable or not; a hang-up later is survived
    return [Check("console", FAIL, f"operator.console.port {c.port} absent (USB gadget serial not configured: "
                                   "dtoverlay=dwc2, modules-load=dwc2,g_serial): the daemon cannot start")]


def check_gpio(cfg: RoverConfig, system: System) -> list[Check]:
    if cfg.operator.button.backend != "gpio":
        return [Check("gpio", OK, f"button backend {cfg.operator.button.backend}")]
    chips = sorted(system.dev.glob("gpiochip*"))
    if not chips:
        return [Check("gpio", FAIL, f"no {system.dev}/gpiochip*: no GPIO character device")]
    bad = []
    for chip in chips:
        st = os.stat(chip)
        try:
            group = grp.getgrgid(st.st_gid).gr_name
        except KeyError:
            group = str(st.st_gid)
        if not (group == "gpio" and st.st_mode & 0o060 == 0o060) and st.st_mode & 0o006 != 0o006:
            bad.append(f"{chip} (group {group}, mode {stat.filemode(st.st_mode)})")
    if bad:
        return [Check("gpio", FAIL, "not read-writable by the gpio group: " + ", ".join(bad))]
    return [Check("gpio", OK, f"{len(chips)} GPIO chip(s), group gpio")]


def check_groups(cfg: RoverConfig) -> list[Check]:
    need = set()
    if cfg.motor.backend == "serial" or cfg.operator.console.backend == "serial":
        need.add("dialout")
    if cfg.camera.backend == "picamera2":
        need.add("video")
    if cfg.operator.button.backend == "gpio":
        need.add("gpio")
    if not need:
        return [Check("groups", OK, "no device groups needed by this config")]
    have = _user_groups(SERVICE_USER)
    if have is None:
        return [Check("groups", FAIL, f"user {SERVICE_USER} does not exist (scripts/pi-install.sh creates it)")]
    missing = sorted(need - have)
    if missing:
        return [Check("groups", FAIL, f"user {SERVICE_USER} is not in {', '.join(missing)}: "
                                      f"usermod -a -G {','.join(missing)} {SERVICE_USER}")]
    return [Check("groups", OK, f"user {SERVICE_USER} in {', '.join(sorted(need))}")]


def check_model(cfg: RoverConfig) -> list[Check]:
    if not (cfg.vision.enabled and cfg.vision.detect.enabled):
        return [Check("model", OK, "on-board detection off")]
    from vision.yolo_seg import YoloSegModel
    try:
        m = YoloSegModel(cfg.vision.detect.model, threads=1)
    except RoverError as e:
        return [Check("model", FAIL, f"{e} (the run would record without detection)")]
    return [Check("model", OK, f"detector {getattr(m, 'path', cfg.vision.detect.model)} loads")]


def check_disk(cfg: RoverConfig) -> list[Check]:
    p = Path(cfg.run.out_dir).absolute()
    while not p.exists():
        p = p.parent
    free_mb = shutil.disk_usage(p).free / 1e6
    if free_mb < cfg.run.min_free_mb:
        return [Check("disk", FAIL, f"{free_mb:.0f} MB free at {p}, below run.min_free_mb = {cfg.run.min_free_mb:g}")]
    return [Check("disk", OK, f"{free_mb:.0f} MB free at {p} (run.min_free_mb = {cfg.run.min_free_mb:g})")]


def check_clock(system: System, now_s: float | None = None) -> list[Check]:
    year = time.gmtime(time.time() if now_s is None else now_s).tm_year
    if year < 2025:
        return [Check("clock", FAIL, f"the clock says {year}: not set (no RTC, no NTP yet); bundle names and "
                                     "UTC stamps would be wrong")]
    if system.timesync_flag.exists():
        return [Check("clock", OK, "synchronised (systemd-timesyncd)")]
    return [Check("clock", WARN, f"not known to be synchronised ({system.timesync_flag} absent): UTC stamps may "
                                 "drift until NTP is reached")]


def _unit_values(text: str, key: str) -> list[str]:
    return [ln.split("=", 1)[1].strip() for ln in text.splitlines() if ln.strip().startswith(key + "=")]


def parse_timespan_s(raw: str) -> float:
    """systemd time span ('5', '5s', '500ms', '1min 30s') in seconds."""
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "": 1.0}
    total, found = 0.0, False
    for num, unit in re.findall(r"([\d.]+)\s*([a-z]*)", raw.strip()):
        if unit not in units:
            raise ConfigError(f"WatchdogSec={raw!r}: unknown unit {unit!r}")
        total += float(num) * units[unit]
        found = True
    if not found:
        raise ConfigError(f"WatchdogSec={raw!r}: not a time span")
    return total


def check_unit(cfg: RoverConfig, system: System) -> list[Check]:
    unit = system.unit or (INSTALLED_UNIT if INSTALLED_UNIT.is_file() else None)
    if unit is None:
        return [Check("unit", WARN, f"no rover.service installed ({INSTALLED_UNIT}); paths and watchdog not checked")]
    text = Path(unit).read_text()
    out = []
    state = {"/var/lib/" + d for v in _unit_values(text, "StateDirectory") for d in v.split()}
    out_dir = str(Path(cfg.run.out_dir))
    if out_dir not in state and not any(out_dir.startswith(s + "/") for s in state):
        out.append(Check("unit", FAIL, f"run.out_dir {out_dir} is not under the unit's StateDirectory "
                                       f"({', '.join(sorted(state)) or 'none'}): under ProtectSystem=strict it is "
                                       "read-only"))
    for v in _unit_values(text, "ReadWritePaths"):
        for p in v.split():
            if not p.startswith("-") and p not in state and not Path(p).exists():
                out.append(Check("unit", FAIL, f"ReadWritePaths={p} does not exist: the start fails with 226/NAMESPACE"))
    wd = _unit_values(text, "WatchdogSec")
    if wd:
        try:
            check_watchdog_margin(cfg.camera.stall_timeout_s, parse_timespan_s(wd[-1]))
            out.append(Check("unit", OK, f"WatchdogSec={wd[-1]} leaves room for camera.stall_timeout_s = "
                                         f"{cfg.camera.stall_timeout_s:g} s"))
        except ConfigError as e:
            out.append(Check("unit", FAIL, str(e)))
    if not any(c.status == FAIL for c in out):
        out.append(Check("unit", OK, f"{unit}: state folders cover {out_dir}"))
    return out


def run_checks(cfg: RoverConfig, system: System | None = None) -> list[Check]:
    system = system or System()
    checks: list[Check] = []
    for fn in (lambda: check_imports_for(cfg), lambda: check_camera(cfg), lambda: check_uart(cfg, system),
               lambda: check_console(cfg), lambda: check_gpio(cfg, system), lambda: check_groups(cfg),
               lambda: check_model(cfg), lambda: check_disk(cfg), lambda: check_clock(system),
               lambda: check_unit(cfg, system)):
        try:
            checks += fn()
        except (OSError, RoverError) as e:      # one broken check must not hide the others
            checks.append(Check("doctor", FAIL, f"{type(e).__name__}: {e}"))
    return checks
