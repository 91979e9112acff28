"""Small hardware interfaces. Each has a real implementation and a simulated twin.

The daemon talks only to these; which implementation sits behind one is chosen by
``drivers.factory`` from the YAML ``backend`` keys. Hardware libraries are imported
inside the real drivers' constructors, so this module imports on any machine.
All timestamps are ``time.monotonic_ns()`` (``t_ns``), the clock the Pi camera's
``SensorTimestamp`` uses.
"""
from __future__ import annotations

import abc
import queue
from dataclasses import dataclass, field
from typing import Callable, Literal, Optional

import numpy as np


class Resource(abc.ABC):
    """Anything that holds a device, a thread or a file: closeable and a context manager."""

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- camera --------------------------------------------------------------
@dataclass
class Frame:
    seq: int                      # driver's frame counter (gaps = frames the sensor dropped)
    t_ns: int                     # sensor timestamp (start of exposure), monotonic_ns clock
    image: np.ndarray             # H x W x 3 BGR uint8
    exposure_us: float
    analogue_gain: float


class Camera(Resource):
    """Delivers timestamped frames at a fixed rate with fixed exposure."""

    width: int
    height: int

    @abc.abstractmethod
    def start(self) -> None:
        """Power up and begin streaming. Raises CameraError."""

    @abc.abstractmethod
    def capture(self, timeout_s: float) -> Frame:
        """Next frame; raises CameraStallError when none arrives within ``timeout_s``."""

    @abc.abstractmethod
    def camera_model(self):
        """The calibrated ``vision.camera_model.CameraModel`` of this camera."""


# ---- motor controller ------------------------------------------------------
@dataclass
class Odometry:
    t_ns: int                     # when the reply was received (monotonic_ns)
    speed_mps: float              # as the controller reports it (has scale error)
    distance_m: float             # travelled distance since controller reset
    motors_enabled: bool = True   # False once the controller's failsafe has stopped the motors


@dataclass
class CommandRecord:
    t_ns: int
    command: str                  # "set_speed", "stop", "odometry", "heartbeat", "reset"
    args: tuple = ()
    acked: bool = False


class MotorController(Resource):
    """A motor controller that acknowledges every command and stops itself on link loss."""

    @abc.abstractmethod
    def set_speed(self, speed_mps: float) -> None:
        """Command a wheel speed; raises MotorLinkLostError when not acknowledged."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Command zero speed immediately (acknowledged)."""

    @abc.abstractmethod
    def read_odometry(self) -> Odometry: ...

    @abc.abstractmethod
    def heartbeat(self) -> None:
        """Keep the controller's failsafe timer from expiring."""

    @property
    @abc.abstractmethod
    def history(self) -> list[CommandRecord]:
        """Timestamped history of every command sent (bounded)."""


# ---- operator input --------------------------------------------------------
OperatorAction = Literal["toggle", "start", "stop", "stop_now", "status", "help"]


@dataclass
class OperatorEvent:
    action: OperatorAction
    source: str                                   # "button", "console"
    t_ns: int
    reply: Optional[Callable[[str], None]] = field(default=None, repr=False)  # answer the operator


def drain(q: "queue.Queue") -> list:
    """Everything waiting in ``q`` now, without blocking (what a driver thread queued)."""
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


class OperatorInput(Resource):
    """Button or console; delivers operator events, never raises on bad input."""

    @abc.abstractmethod
    def start(self) -> None: ...

    @abc.abstractmethod
    def poll(self) -> list[OperatorEvent]:
        """Events since the last call (non-blocking)."""

    def notify(self, message: str) -> None:
        """Tell the operator something (console prints it; a button cannot)."""


# ---- pose -------------------------------------------------------------------
@dataclass
class Pose:
    t_ns: int
    x_m: float
    y_m: float
    heading_rad: float
    cam_tilt_deg: float
