"""The real camera: a Raspberry Pi camera module through picamera2 (libcamera).

picamera2 is imported in the constructor only, so this module imports anywhere. Exposure
and gain are fixed (``AeEnable`` off) to bound motion blur; the frame rate is pinned with
``FrameDurationLimits``. Every completed request is released in ``finally``, or libcamera
runs out of buffers and the stream stops.

Timestamps: libcamera's ``SensorTimestamp`` (monotonic clock, ns) is when the first line was
read out; that line started exposing ``ExposureTime`` microseconds earlier, so
``Frame.t_ns = SensorTimestamp - 1000 * ExposureTime`` is the exposure start the rest of the
system expects (the simulated camera uses the same convention).
"""
from __future__ import annotations

from drivers.base import Camera, Frame
from rover.config import RoverConfig
from rover.errors import BundleError, CameraError, CameraStallError
from vision.camera_model import CameraModel

BUFFERS = 4


class Picamera2Camera(Camera):
    def __init__(self, cfg: RoverConfig):
        self.cfg = cfg
        cc = cfg.camera
        self.width, self.height = cc.width, cc.height
        if cc.calibration is None:
            raise CameraError("picamera2 camera: camera.calibration (a camera.yaml) is required")
        try:
            model = CameraModel.load(cc.calibration)
        except BundleError as e:
            raise CameraError(f"picamera2 camera: calibration {cc.calibration}: {e}") from e
        self._model = model if (model.width, model.height) == (cc.width, cc.height) else model.scaled(cc.width, cc.height)
        try:
            from picamera2 import Picamera2        # hardware library: only here
        except ImportError as e:
            raise CameraError("picamera2 camera: the picamera2 module is not installed "
                              "(on Raspberry Pi OS: apt install python3-picamera2)") from e
        try:
            self._cam = Picamera2()
        except Exception as e:                     # libcamera raises plain RuntimeError/IndexError
            raise CameraError(f"picamera2 camera: cannot open the camera: {e}") from e
        self._seq = 0
        self._last_ts: int | None = None
        self._period_ns = 1e9 / cc.fps
        self._started = False
        self._closed = False

    def start(self) -> None:
        if self._closed:
            raise CameraError("picamera2 camera: start after close")
        if self._started:
            return
        cc = self.cfg.camera
        period_us = int(round(1e6 / cc.fps))
        if cc.exposure_us > period_us:
            raise CameraError(f"picamera2 camera: exposure {cc.exposure_us} us does not fit a frame period "
                              f"of {period_us} us at {cc.fps} fps")
        controls = {"AeEnable": False, "ExposureTime": int(cc.exposure_us), "AnalogueGain": float(cc.analogue_gain),
                    "FrameDurationLimits": (period_us, period_us)}
        try:
            # "RGB888" is libcamera's name for bytes in B, G, R order: OpenCV's BGR
            config = self._cam.create_video_configuration(main={"size": (cc.width, cc.height), "format": "RGB888"},
                                                          buffer_count=BUFFERS, controls=controls)
            self._cam.configure(config)
            self._cam.set_controls(controls)
            self._cam.start()
        except Exception as e:
            raise CameraError(f"picamera2 camera: cannot start streaming: {e}") from e
        self._started = True

    def camera_model(self) -> CameraModel:
        return self._model

    def capture(self, timeout_s: float) -> Frame:
        if not self._started:
            raise CameraError("picamera2 camera: capture before start")
        try:
            job = self._cam.capture_request(wait=False)
            request = self._cam.wait(job, timeout=timeout_s)
        except TimeoutError as e:
            raise CameraStallError(f"picamera2 camera: no frame within {timeout_s:.2f} s") from e
        except Exception as e:
            raise CameraError(f"picamera2 camera: capture failed: {e}") from e
        try:
            image = request.make_array("main")
            md = request.get_metadata()
            ts = md["SensorTimestamp"]
            exposure_us = float(md.get("ExposureTime", self.cfg.camera.exposure_us))
            gain = float(md.get("AnalogueGain", self.cfg.camera.analogue_gain))
        except KeyError as e:
            raise CameraError("picamera2 camera: request metadata has no SensorTimestamp") from e
        except Exception as e:
            raise CameraError(f"picamera2 camera: cannot read the completed request: {e}") from e
        finally:
            request.release()
        if image.ndim != 3 or image.shape[0] != self.height or image.shape[1] != self.width:
            raise CameraError(f"picamera2 camera: frame of shape {image.shape}, expected "
                              f"({self.height}, {self.width}, 3)")
        if image.shape[2] == 4:                    # XRGB formats: drop the padding byte
            image = image[:, :, :3]
        ts = int(ts)
        if self._last_ts is not None:
            # no sequence number in the metadata: a gap of k periods means k - 1 dropped frames
            periods = round((ts - self._last_ts) / self._period_ns)
            self._seq += max(periods, 1) - 1
        self._last_ts = ts
        frame = Frame(seq=self._seq, t_ns=ts - int(round(exposure_us * 1000)), image=image,
                      exposure_us=exposure_us, analogue_gain=gain)
        self._seq += 1
        return frame

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._started:
                self._cam.stop()
        except Exception as e:
            raise CameraError(f"picamera2 camera: stop failed: {e}") from e
        finally:
            self._cam.close()
