"""Builds the daemon's devices from the config's ``backend`` keys.

The daemon sees only the interfaces of drivers/base.py. With ``motor.backend: sim``
a :class:`SimVehicle` is driven by a :class:`SimMotorControllerServer` on a
pseudo-terminal and the daemon talks to it through a real
:class:`SerialMotorController` on its device path, exactly as to hardware; the
same vehicle feeds the simulated camera (and the simulated IMU). Every device is
entered into the caller's ExitStack as soon as it is up, so a failure half-way
closes what was opened, in reverse order of start-up.
"""
from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, field
from typing import Callable

from drivers.base import Camera, MotorController, OperatorEvent, OperatorInput
from core.config import RoverConfig
from core.errors import ConfigError

log = logging.getLogger(__name__)


class OperatorInputs(OperatorInput):
    """Button and console seen as one operator input."""

    def __init__(self, inputs: list[OperatorInput]):
        self.inputs = list(inputs)

    def start(self) -> None:
        for i in self.inputs:
            i.start()

    def poll(self) -> list[OperatorEvent]:
        events: list[OperatorEvent] = []
        for i in self.inputs:
            events.extend(i.poll())
        return events

    def notify(self, message: str) -> None:
        for i in self.inputs:
            i.notify(message)

    def close(self) -> None:
        for i in reversed(self.inputs):
            i.close()


@dataclass
class SimParts:
    """Handles on the simulated world, for `rover drive --sim` and tests (the daemon never uses them)."""
    vehicle: object = None
    motor_server: object = None
    camera: object = None
    button: object = None
    console: object = None          # SimConsole: its operator side
    imu: object = None


@dataclass
class Hardware:
    camera: Camera
    motor: MotorController
    operator: OperatorInputs
    new_pose_estimator: Callable[[], object]
    sim: SimParts = field(default_factory=SimParts)


def _sim_vehicle(cfg: RoverConfig, sim: SimParts):
    if sim.vehicle is None:
        from drivers.sim.vehicle import SimVehicle
        sim.vehicle = SimVehicle(cfg.sim.motor, seed=cfg.sim.road.seed,
                                 max_length_m=max(cfg.sim.road.length_m, cfg.run.distance_m + 10.0))
    return sim.vehicle


def open_camera(cfg: RoverConfig, stack: contextlib.ExitStack, sim: SimParts) -> Camera:
    b = cfg.camera.backend
    if b == "sim":
        if cfg.motor.backend != "sim":
            raise ConfigError("key 'camera.backend': 'sim' needs motor.backend 'sim' (the simulated vehicle it films)")
        from drivers.camera_sim import SimCamera
        cam = SimCamera(cfg, _sim_vehicle(cfg, sim), pace=True)
        sim.camera = cam
    elif b == "picamera2":
        from drivers.camera_picamera2 import Picamera2Camera
        cam = Picamera2Camera(cfg)
    elif b == "replay":
        from drivers.camera_replay import ReplayCamera
        cam = ReplayCamera(cfg)
    else:
        raise ConfigError(f"key 'camera.backend': unknown backend {b!r}")
    stack.enter_context(cam)
    cam.start()
    log.info("camera up: %s %dx%d at %g fps", b, cfg.camera.width, cfg.camera.height, cfg.camera.fps)
    return cam


def open_motor(cfg: RoverConfig, stack: contextlib.ExitStack, sim: SimParts) -> MotorController:
    from drivers.motor_serial import SerialMotorController
    m = cfg.motor
    port = m.port
    if m.backend == "sim":
        from drivers.sim.motor_controller import SimMotorControllerServer
        server = SimMotorControllerServer(_sim_vehicle(cfg, sim), cfg.sim.motor,
                                          failsafe_timeout_s=m.failsafe_timeout_s, seed=cfg.sim.road.seed)
        stack.enter_context(server)
        sim.motor_server = server
        port = server.device_path
        log.info("simulated motor controller on %s", port)
    motor = SerialMotorController(port, m.baud, m.ack_timeout_s, m.retries)
    stack.enter_context(motor)
    return motor


def open_operator(cfg: RoverConfig, stack: contextlib.ExitStack, sim: SimParts) -> OperatorInputs:
    inputs: list[OperatorInput] = []
    b = cfg.operator.button
    if b.backend == "gpio":
        from drivers.button import ButtonInput
        inputs.append(ButtonInput(b))
    elif b.backend == "mock":
        from drivers.button import MockButtonInput
        sim.button = MockButtonInput(b)
        inputs.append(sim.button)
    c = cfg.operator.console
    if c.backend == "serial":
        from drivers.console import ConsoleInput
        inputs.append(ConsoleInput(c.port, c.baud))
    elif c.backend == "sim":
        from drivers.console import ConsoleInput, SimConsole
        sim.console = stack.enter_context(SimConsole())
        log.info("simulated operator console on %s", sim.console.device_path)
        inputs.append(ConsoleInput(sim.console.device_path, c.baud))
    ops = OperatorInputs(inputs)
    stack.enter_context(ops)
    ops.start()
    return ops


def pose_factory(cfg: RoverConfig, cam_tilt_deg: float, stack: contextlib.ExitStack,
                 sim: SimParts) -> Callable[[], object]:
    """A function giving a fresh PoseEstimator (one per run: the run frame starts at its first frame)."""
    from drivers.pose import PoseEstimator
    imu = None
    if cfg.pose.imu == "sim":
        if cfg.motor.backend != "sim":
            raise ConfigError("key 'pose.imu': 'sim' needs motor.backend 'sim' (the simulated vehicle it measures)")
        from drivers.sim.imu import SimImu
        imu = SimImu(_sim_vehicle(cfg, sim), seed=cfg.sim.road.seed)
        if hasattr(imu, "close"):
            stack.callback(imu.close)
        sim.imu = imu
    elif cfg.pose.imu == "bno055":
        from drivers.imu_bno055 import Bno055Imu      # imports the Adafruit driver only here
        imu = stack.enter_context(Bno055Imu.open(cfg.pose.imu_i2c_address))
    elif cfg.pose.imu == "bno08x":
        from drivers.imu_bno08x import I2C_ADDRESS, Bno08xImu   # imports the Adafruit driver only here
        address = I2C_ADDRESS if cfg.pose.imu_i2c_address == 0x28 else cfg.pose.imu_i2c_address
        imu = stack.enter_context(Bno08xImu.open(address))
    return lambda: PoseEstimator(cfg.pose, cam_tilt_deg, imu=imu)


def open_hardware(cfg: RoverConfig, stack: contextlib.ExitStack) -> Hardware:
    """Camera, then motor link, then operator input; all entered into ``stack``."""
    sim = SimParts()
    camera = open_camera(cfg, stack, sim)
    motor = open_motor(cfg, stack, sim)
    operator = open_operator(cfg, stack, sim)
    poses = pose_factory(cfg, camera.camera_model().tilt_deg, stack, sim)
    return Hardware(camera=camera, motor=motor, operator=operator, new_pose_estimator=poses, sim=sim)
