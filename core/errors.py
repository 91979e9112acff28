"""The one exception tree of the rover software.

Every error we raise is a ``RoverError``; each subclass also inherits the builtin
that a caller would naturally catch (``ValueError`` for bad input, ``OSError`` for
devices and files, ``TimeoutError`` for stalls), so generic handlers keep working.
Wrap lower-level exceptions with ``raise ... from e``.
"""
from __future__ import annotations


class RoverError(Exception):
    """Base of every error raised by this project."""


class ConfigError(RoverError, ValueError):
    """Configuration file is malformed, has unknown keys or bad values."""


class HardwareError(RoverError, OSError):
    """A device (camera, motor controller, operator input) failed."""


class SerialLinkError(HardwareError):
    """A serial link is down or the peer stopped answering."""


class ProtocolError(RoverError, ValueError):
    """Bytes on a link do not form a valid packet / command."""


class CameraError(HardwareError):
    """The camera failed to start or to deliver a frame."""


class CameraStallError(CameraError, TimeoutError):
    """No frame arrived within the configured stall time."""


class SerialStallError(SerialLinkError, TimeoutError):
    """A serial port took no byte for a whole write timeout: nobody reads the other end."""

    def __init__(self, message: str, written: int = 0):
        super().__init__(message)
        self.written = written          # bytes that went out before the stall


class MotorLinkLostError(SerialLinkError, TimeoutError):
    """The motor controller stopped acknowledging packets."""


class DiskFullError(RoverError, OSError):
    """Free space on the run folder fell below the configured minimum."""


class BundleError(RoverError, ValueError):
    """A session bundle is missing files, inconsistent or corrupt."""


class ModelError(RoverError, ValueError):
    """A detector model is missing, unreadable or incompatible."""


class VisionError(RoverError, RuntimeError):
    """A vision step could not process its input."""


class UploadError(RoverError, ConnectionError):
    """Upload to the backend failed or was not confirmed."""


class AuthError(UploadError, PermissionError):
    """The backend refused our credentials."""


class StateError(RoverError, RuntimeError):
    """An operation is not allowed in the current daemon state."""


class ClusterError(RoverError, ConnectionError):
    """The compute cluster (Ray) cannot be reached, or lost the work it was given."""
