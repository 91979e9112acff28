"""The real camera: a Raspberry Pi camera module through picamera2 (libcamera).

picamera2 is imported in the constructor only, so this module imports anywhere. What
the calibration and stitching rely on is pinned and then checked on the running camera:

- the sensor mode (``camera.sensor_size``): picamera2 otherwise picks mode and crop from
  the output size, and intrinsics scaled across a different crop are silently wrong; the
  ScalerCrop is compared with ``camera.scaler_crop``, and a calibration of another aspect
  ratio (so another crop) is refused rather than rescaled;
- exposure and gain, fixed to bound motion blur: ``ExposureTimeMode``/``AnalogueGainMode``
  Manual where libcamera has them (current libcamera ignores ``AeEnable``), ``AeEnable``
  off on older ones; the first frame's metadata must show the requested exposure;
- colour: AWB settles for a few frames at start and is then locked at the gains it found
  (or ``camera.colour_gains``), so colour does not drift between frames of one strip;
- the frame rate, with ``FrameDurationLimits``.

Every completed request is released in ``finally``, or libcamera runs out of buffers and
the stream stops.

Timestamps: libcamera's ``SensorTimestamp`` (monotonic clock, ns) is when the first line was
read out; that line started exposing ``ExposureTime`` microseconds earlier, so
``Frame.t_ns = SensorTimestamp - 1000 * ExposureTime`` is the exposure start the rest of the
system expects (the simulated camera uses the same convention).
"""
from __future__ import annotations

from drivers.base import Camera, Frame
from core.config import RoverConfig
from core.errors import BundleError, CameraError, CameraStallError
from drivers.pi_imports import explain_import_failure
from vision.camera_model import CameraModel

BUFFERS = 4
AWB_SETTLE_FRAMES = 15          # frames AWB gets to converge before it is locked
EXPOSURE_SETTLE_FRAMES = 5      # frames before manual exposure shows in the metadata
EXPOSURE_TOLERANCE = 0.05       # sensors quantise exposure to whole lines
ASPECT_TOLERANCE = 0.005
MANUAL = 1                      # libcamera ExposureTimeModeManual / AnalogueGainModeManual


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
        if (model.width, model.height) != (cc.width, cc.height):
            if abs(model.width / model.height - cc.width / cc.height) > ASPECT_TOLERANCE * cc.width / cc.height:
                raise CameraError(f"picamera2 camera: calibration {cc.calibration} is {model.width}x{model.height}, "
                                  f"frames are {cc.width}x{cc.height}: another aspect ratio is another crop, "
                                  "so its intrinsics cannot be rescaled; calibrate at this size")
            model = model.scaled(cc.width, cc.height)
        self._model = model
        if tuple(cc.sensor_size) == (0, 0):
            raise CameraError("picamera2 camera: camera.sensor_size is not set: pin the sensor mode the "
                              "calibration was made in (e.g. 1640 1232 on an IMX219; `rover doctor` lists the modes)")
        self.sensor_mode: dict | None = None      # as configured, for `rover doctor`
        self.scaler_crop: tuple | None = None
        self.colour_gains: tuple | None = None
        try:
            from picamera2 import Picamera2        # hardware library: only here
        except ImportError as e:
            raise CameraError("picamera2 camera: the picamera2 module is not installed: "
                              + explain_import_failure("picamera2", e)) from e
        except ValueError as e:                    # simplejpeg against another numpy ABI
            raise CameraError("picamera2 camera: " + explain_import_failure("picamera2", e)) from e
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
        controls = {**self._exposure_controls(), "ExposureTime": int(cc.exposure_us),
                    "AnalogueGain": float(cc.analogue_gain), "FrameDurationLimits": (period_us, period_us)}
        fixed_gains = tuple(cc.colour_gains) != (0.0, 0.0)
        controls.update({"AwbEnable": False, "ColourGains": tuple(map(float, cc.colour_gains))} if fixed_gains
                        else {"AwbEnable": True})
        try:
            # "RGB888" is libcamera's name for bytes in B, G, R order: OpenCV's BGR
            config = self._cam.create_video_configuration(
                main={"size": (cc.width, cc.height), "format": "RGB888"},
                sensor={"output_size": tuple(cc.sensor_size), "bit_depth": 10},
                buffer_count=BUFFERS, controls=controls)
            self._cam.configure(config)
            self.sensor_mode = dict(self._cam.camera_configuration().get("sensor") or {})
            self._cam.set_controls(controls)
            self._cam.start()
        except Exception as e:
            raise CameraError(f"picamera2 camera: cannot start streaming: {e}") from e
        self._started = True
        if tuple(self.sensor_mode.get("output_size", ())) != tuple(cc.sensor_size):
            raise CameraError(f"picamera2 camera: sensor mode {self.sensor_mode.get('output_size')} instead of "
                              f"camera.sensor_size {tuple(cc.sensor_size)}")
        self._check_running(fixed_gains)

    def _exposure_controls(self) -> dict:
        available = getattr(self._cam, "camera_controls", {}) or {}
        if "ExposureTimeMode" in available:         # libcamera >= 0.5: AeEnable is ignored
            return {"ExposureTimeMode": MANUAL, "AnalogueGainMode": MANUAL}
        return {"AeEnable": False}

    def _check_running(self, fixed_gains: bool) -> None:
        """Crop and exposure as asked; AWB settled, then locked."""
        cc = self.cfg.camera
        try:
            # controls take a few frames to reach the sensor; AWB needs more to converge
            for _ in range(EXPOSURE_SETTLE_FRAMES if fixed_gains else AWB_SETTLE_FRAMES):
                md = self._cam.capture_metadata()
            if not fixed_gains:
                self.colour_gains = tuple(float(g) for g in md["ColourGains"])
                self._cam.set_controls({"AwbEnable": False, "ColourGains": self.colour_gains})
            else:
                self.colour_gains = tuple(map(float, cc.colour_gains))
        except KeyError as e:
            raise CameraError(f"picamera2 camera: frame metadata lacks {e.args[0]}") from e
        except Exception as e:
            raise CameraError(f"picamera2 camera: cannot read frame metadata: {e}") from e
        crop = md.get("ScalerCrop")
        self.scaler_crop = tuple(int(v) for v in crop) if crop is not None else None
        if tuple(cc.scaler_crop) != (0, 0, 0, 0) and self.scaler_crop != tuple(cc.scaler_crop):
            raise CameraError(f"picamera2 camera: ScalerCrop {self.scaler_crop} is not camera.scaler_crop "
                              f"{tuple(cc.scaler_crop)}: the calibration was made on another crop")
        got = float(md.get("ExposureTime", 0))
        if abs(got - cc.exposure_us) > EXPOSURE_TOLERANCE * cc.exposure_us + 1:
            raise CameraError(f"picamera2 camera: exposure {got:g} us, asked for {cc.exposure_us} us: "
                              "manual exposure was not applied (auto exposure still on?)")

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
