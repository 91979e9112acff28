"""The rover's configuration schema: one source of truth for YAML, validation and CLIs.

Sections are validated dataclasses (see :mod:`core.configschema`). Load with
:func:`load_config`; unknown keys, wrong types and out-of-range values raise
:class:`~core.errors.ConfigError` naming the key and the file.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

from core.configschema import from_dict, load_yaml, opt, to_dict
from core.errors import ConfigError


@dataclass
class VehicleConfig:
    id: str = opt("rover01", help="vehicle identifier, used in bundle names and uploads")


@dataclass
class CameraConfig:
    backend: Literal["sim", "picamera2", "replay"] = opt("sim", help="camera driver")
    width: int = opt(800, min=64, max=4056, help="frame width, px")
    height: int = opt(600, min=48, max=3040, help="frame height, px")
    fps: float = opt(10.0, min=0.5, max=120.0, help="capture rate, frames per second")
    exposure_us: int = opt(2000, min=10, max=200000, help="fixed exposure time, microseconds")
    analogue_gain: float = opt(2.0, min=1.0, max=16.0, help="fixed analogue gain")
    calibration: Optional[Path] = opt(None, help="camera.yaml with K, dist, tilt_deg, height_m (picamera2)")
    replay_bundle: Optional[Path] = opt(None, help="bundle to play back (replay backend)")
    replay_realtime: bool = opt(True, help="replay at the recorded frame times")
    stall_timeout_s: float = opt(2.0, min=0.1, max=60.0, help="no frame within this time = camera stall")
    sensor_size: tuple[int, int] = opt((0, 0), help="picamera2: sensor mode to pin, px (e.g. 1640 1232 on an IMX219); 0 0 = not pinned, refused by the picamera2 driver")
    scaler_crop: tuple[int, int, int, int] = opt((0, 0, 0, 0), help="picamera2: the ScalerCrop (x y w h, sensor px) the calibration was made with; all 0 = not checked")
    colour_gains: tuple[float, float] = opt((0.0, 0.0), help="picamera2: fixed red, blue colour gains; 0 0 = let AWB settle at start, then lock it")
    jpeg_quality: int = opt(92, min=50, max=100, help="JPEG quality of stored frames")


@dataclass
class SimRoadConfig:
    seed: int = opt(7, help="seed of the virtual road")
    length_m: float = opt(200.0, min=1.0, max=10000.0, help="length of the virtual road, m")
    width_m: float = opt(3.0, min=0.5, max=20.0, help="width of the virtual road, m")
    resolution_mm: float = opt(1.0, min=0.25, max=5.0, help="texture resolution, mm per pixel")
    photos_dir: Optional[Path] = opt(None, help="folder of road photographs (default: the ones shipped in the repo)")
    photo_mm_per_px: float = opt(1.0, min=0.2, max=5.0, help="ground size of one photograph pixel, mm")
    longitudinal_cracks: int = opt(3, min=0, max=100, help="synthetic long longitudinal cracks")
    crack_width_mm: tuple[float, float] = opt((1.0, 4.0), help="range of synthetic crack widths, mm")
    photo_crack_share: float = opt(0.2, min=0.0, max=1.0, help="share of photo tiles that keep their real crack (the rest are inpainted clean)")


@dataclass
class SimCameraConfig:
    model: Optional[Path] = opt(None, help="camera.yaml of the simulated camera (default: built-in)")
    tilt_deg: float = opt(30.0, min=0.0, max=70.0, help="camera tilt from straight down, toward travel")
    height_m: float = opt(0.6, min=0.1, max=3.0, help="camera height above ground, m")
    hfov_deg: float = opt(70.0, min=20.0, max=150.0, help="horizontal field of view")
    noise_sigma: float = opt(2.0, min=0.0, max=50.0, help="sensor noise, DN (0-255)")
    motion_blur: bool = opt(True, help="blur from speed x exposure")
    exposure_drift: float = opt(0.08, min=0.0, max=0.9, help="relative amplitude of slow exposure changes")
    shadows: bool = opt(False, help="mottled shadows (trees) over the road")
    vibration_pitch_deg: float = opt(0.3, min=0.0, max=5.0, help="pitch vibration amplitude, degrees")
    vibration_height_mm: float = opt(2.0, min=0.0, max=50.0, help="height vibration amplitude, mm")


@dataclass
class SimMotorConfig:
    odometry_scale_bias: float = opt(0.015, min=-0.1, max=0.1, help="relative scale error of simulated odometry")
    odometry_noise_mps: float = opt(0.005, min=0.0, max=0.5, help="speed noise of simulated odometry")
    accel_mps2: float = opt(0.5, min=0.05, max=10.0, help="acceleration limit of the simulated vehicle")
    lateral_wander_m: float = opt(0.01, min=0.0, max=0.5, help="slow lateral wander of the true path")
    heading_wander_deg: float = opt(0.2, min=0.0, max=10.0, help="slow heading wander of the true path")


@dataclass
class SimConfig:
    road: SimRoadConfig = field(default_factory=SimRoadConfig)
    camera: SimCameraConfig = field(default_factory=SimCameraConfig)
    motor: SimMotorConfig = field(default_factory=SimMotorConfig)
    truth_dir: Optional[Path] = opt(None, help="where the simulator writes its ground truth")


@dataclass
class MotorConfig:
    backend: Literal["serial", "sim"] = opt("sim", help="'serial' = a real controller on `port`; 'sim' = simulated controller on a pty")
    port: str = opt("/dev/ttyAMA0", help="serial device of the motor controller")
    baud: int = opt(115200, min=1200, max=3000000, help="serial baud rate")
    failsafe_timeout_s: float = opt(0.3, min=0.05, max=5.0, help="controller stops motors when no valid packet arrives in this time")
    ack_timeout_s: float = opt(0.1, min=0.01, max=2.0, help="wait for an acknowledgement")
    retries: int = opt(3, min=0, max=20, help="retransmissions before the link counts as lost")
    heartbeat_hz: float = opt(10.0, min=1.0, max=100.0, help="heartbeat / odometry polling rate")
    reconnect_s: float = opt(10.0, min=0.0, max=600.0, help="a lost link is retried with back-off this long (motors stopped by the controller failsafe meanwhile) before the run faults; 0 = fault at once")
    main_loop_stale_s: float = opt(5.0, min=0.5, max=120.0, help="heartbeats are withheld (so the controller failsafe stops the motors) once the main loop is silent this long; raised to 2 x camera.stall_timeout_s + 1 where that is longer")


@dataclass
class ButtonConfig:
    backend: Literal["gpio", "mock", "none"] = opt("mock", help="'gpio' = gpiozero on a real pin; 'mock' = gpiozero MockFactory")
    pin: int = opt(17, min=0, max=40, help="BCM pin of the start/stop button")
    hold_s: float = opt(3.0, min=0.5, max=30.0, help="hold this long = stop now")
    bounce_s: float = opt(0.05, min=0.0, max=1.0, help="debounce time")


@dataclass
class ConsoleConfig:
    backend: Literal["serial", "sim", "none"] = opt("sim", help="'serial' = `port`; 'sim' = a pty whose path is logged")
    port: str = opt("/dev/ttyGS0", help="serial device of the operator console")
    baud: int = opt(115200, min=1200, max=3000000)


@dataclass
class OperatorConfig:
    button: ButtonConfig = field(default_factory=ButtonConfig)
    console: ConsoleConfig = field(default_factory=ConsoleConfig)


@dataclass
class PoseConfig:
    imu: Literal["none", "sim", "bno055", "bno08x"] = opt("none", help="heading source; 'none' = the fixed heading, 'bno055' = a Bosch BNO055 on I2C, 'bno08x' = a BNO080/085/086 on I2C")
    imu_i2c_address: int = opt(0x28, min=0x08, max=0x77, help="I2C address of the IMU: BNO055 0x28 (0x29 with ADR high); BNO08x 0x4a (0x4b), where the default 0x28 means 0x4a")
    fixed_heading_rad: float = opt(0.0, min=-3.1416, max=3.1416, help="heading when no IMU is configured")
    sim_imu_bias_drift_rad_per_s: float = opt(2e-4, min=0.0, max=0.1, help="simulated IMU: gyro bias (heading drift rate)")
    sim_imu_noise_rad: float = opt(1e-3, min=0.0, max=0.5, help="simulated IMU: white heading noise")


@dataclass
class RunConfig:
    speed_mps: float = opt(0.5, min=0.05, max=3.0, help="fixed driving speed")
    distance_m: float = opt(0.0, min=0.0, max=100000.0, help="stop after this odometry distance; 0 = until stopped")
    out_dir: Path = opt(Path("runs"), help="folder that receives one bundle per run")
    min_free_mb: float = opt(200.0, min=0.0, max=1e6, help="stop the run when free space falls below this")
    max_run_mb: float = opt(0.0, min=0.0, max=1e7, help="stop the run when the bundle exceeds this size; 0 = no limit")
    vision_queue: int = opt(8, min=1, max=1000, help="frames waiting for vision before new ones are dropped")
    autostart: bool = opt(False, help="start a run as soon as the hardware is up")


@dataclass
class StitchConfig:
    enabled: bool = opt(True, help="build the strip map during the run")
    mm_per_px: float = opt(1.0, min=0.1, max=10.0, help="ground resolution of the bird's-eye view and strip")
    footprint_far_m: float = opt(0.55, min=0.1, max=5.0, help="bird's-eye view reaches this far ahead of the camera, m")
    half_width_m: float = opt(0.4, min=0.05, max=3.0, help="bird's-eye view half width (cropped further to what the frame sees), m")
    paint_near_m: float = opt(0.10, min=0.0, max=5.0, help="frames paint the strip from this ground distance ahead...")
    paint_far_m: float = opt(0.40, min=0.05, max=5.0, help="...to this one (best-resolved part of the footprint), m")
    enhance_sigma_px: float = opt(0.8, min=0.0, max=5.0, help="Gaussian smoothing of each frame, px")
    enhance_sharpen: float = opt(0.5, min=0.0, max=5.0, help="weight of the Laplacian sharpening term")
    register_scale: float = opt(0.4, min=0.1, max=1.0, help="SIFT runs on the bird's-eye view resized by this factor")
    sift_features: int = opt(500, min=50, max=5000, help="SIFT keypoints per frame")
    keyframe_m: float = opt(0.3, min=0.0, max=2.0, help="frames register to a keyframe until it lies this far behind (fewer links in the chain = less drift)")
    min_inliers: int = opt(20, min=6, max=1000, help="fewer RANSAC inliers = rejected registration, odometry used")
    max_disagreement_mm: float = opt(25.0, min=1.0, max=500.0, help="registration further than this from the odometry prediction is rejected")
    blend_sigma_px: float = opt(6.0, min=0.5, max=100.0, help="width of the Gaussian alpha ramp at the stitching frontier")
    pyramid_levels: int = opt(0, min=0, max=6, help="Laplacian-pyramid blending of the overlap; 0 = alpha only")
    ba_every: int = opt(5, min=0, max=1000, help="windowed bundle adjustment every N frames; 0 = off")
    ba_window: int = opt(10, min=3, max=100, help="frames in the bundle-adjustment window")
    ba_window_keyframes: int = opt(0, min=0, max=10, help="the adjustment window also reaches back to hold this many keyframes (up to 60 frames): at 0.2 m/s a keyframe is 15-17 frames back, and a window of ba_window frames then never holds a keyframe link (a window starts after any frame whose link leaves it). Rule BW on two fresh roads: jumps within 5 mm on 16 -> 20 of 24 rows, but rows within 2 cm 20 -> 19, so off (bench/RESULTS.md, Stitching, session 17); 0 = ba_window frames only")
    ba_smoothness: float = opt(0.05, min=0.0, max=100.0, help="weight of the smoothness term on consecutive motions")
    odometry_scale_sigma: float = opt(0.015, min=0.0001, max=1.0, help="relative scale uncertainty of odometry")
    bev_scale_sigma: float = opt(0.003, min=0.0001, max=1.0, help="relative scale uncertainty of the calibrated bird's-eye view")
    tile_px: int = opt(1024, min=64, max=8192, help="strip tile size, px")
    cache_tiles: int = opt(8, min=2, max=256, help="strip tiles held in memory")
    stretch_px: int = opt(1024, min=64, max=100000, help="finished strip handed to the detector in stretches of this many columns")
    flush_every: int = opt(50, min=1, max=100000, help="write tiles, strip.json and trajectory.csv every N frames")
    mount_solve: bool = opt(True, help="solve each frame's mount pitch and height (vision/mount.py) while the gate mount_min_frames_per_keyframe holds: single-frame jumps of the camera track from vibration 7.4 -> 3.0 mm (median of 16 simulated roads; the default since session 11, bench/RESULTS.md, Stitching)")
    mount_mean_hold: float = opt(10.0, min=0.0, max=10000.0, help="with mount_solve: the window's mean pitch and height are held at the calibration this many times as stiffly as its frames' own priors hold it (left free, the common offset drifted 0.9 mrad / 0.9 mm and the chain came out 0.2 % short: bench/RESULTS.md, Stitching, session 11); 0 = off")
    cross_links: int = opt(2, min=0, max=10, help="a new keyframe is also registered to this many of the frames between it and the old keyframe (a second measure of the rotation between keyframes, the chain's weakest link): the default since session 14, by rule X on two fresh roads, largest error summed over 24 rows 455.2 -> 407.9 mm (bench/RESULTS.md, Stitching, session 14); 0 = off")
    cross_links_tracked: bool = opt(True, help="with cross_links: each cross link is tracked too (keyframe_link_track_px, corners followed by patch alignment from the keypoint match), so it measures the rotation between the keyframes as finely as the keyframe link does; the frames between keep their BEV while in the window. The default since session 17, by rule XT on two fresh roads: largest error summed over 24 rows 452.2 -> 355.5 mm, rows within 2 cm 16 -> 18, CPU -2.6 % (bench/RESULTS.md, Stitching, session 17); false = keypoint cross links, as before")
    chain_min_frames_per_keyframe: float = opt(3.0, min=0.0, max=100.0, help="fine_keyframe_link applies only while the measured motion leaves at least this many frames per keyframe (below 3 it cost more than it gained: bench/RESULTS.md, Stitching, session 9); 0 = always")
    mount_min_frames_per_keyframe: float = opt(0.0, min=0.0, max=100.0, help="mount_solve applies only while the measured motion leaves at least this many frames per keyframe; 0 = always (the default since session 14, with keyframe_link_track_ungated: at 4 fps and at 1 m/s the largest error 211.7 -> 65.3 mm over 4 fresh held-out rows, 369 -> 160 mm over 8 before, under 50 ms a frame: bench/RESULTS.md, Stitching, session 14)")
    dense_link_mount: bool = opt(False, help="with mount_solve: a frame linked by the dense matcher (weak texture) has its mount solved too, from the keystone of a homography alignment (vision/weak_texture.py): its single-frame jumps go, but where dense frames are many the chain lost 10-25 mm on held-out roads (bench/RESULTS.md, Stitching, session 13)")
    fine_keyframe_link: bool = opt(True, help="register each new keyframe to the old one again on finer keypoints: half the rotation noise per link (0.13 against 0.28 mrad), the chain's lateral drift with it (bench/RESULTS.md, Stitching, session 9); one more SIFT pass per keyframe")
    keyframe_link_track_px: int = opt(25, min=0, max=99, help="the keyframe link tracked: corners of the new keyframe followed into the old one by patch alignment (Lucas-Kanade, this window in px), seeded by the fine link, with the link's own keystone fitted (or with mount_solve, the frame's mount): half the fine link's rotation noise (0.06 against 0.14 mrad); 0 = off")
    keyframe_link_track_ungated: bool = opt(True, help="below the fine link's gate (chain_min_frames_per_keyframe) the keyframe link is still tracked (keyframe_link_track_px), seeded by the keyframe match instead of the fine link: the tracked link's heading at low frame rates without the fine pass's cost (the default since session 14; false = untracked there, as before)")
    dense_keyframe_track: bool = opt(False, help="a dense-linked frame that becomes the keyframe (weak texture) has its link tracked too (keyframe_link_track_px), seeded by the dense match, and its mount fitted on the tracked pairs: on held-out roads from 69.5 to 7.7 mm on one low-texture row, and from 18.0 to 70.6 on another (few corners: bench/RESULTS.md, Stitching, session 13)")
    dense_keyframe_track_min_pairs: int = opt(0, min=0, max=100000, help="with dense_keyframe_track: a tracked link of fewer pairs than this is not used (the dense link stays); 0 = min_inliers")
    dense_link_keypoint_mount: bool = opt(False, help="with mount_solve: a frame linked by the dense matcher (weak texture) takes its mount pitch and height from its keypoint pairs (at least min_inliers of them; fitted as on any keypoint link, held near the calibration by the same prior) and its rigid motion from the dense link with that mount taken out; without it a dense frame keeps the calibrated mount and its along-track position carries the vibration's pitch (4-7 mm single-frame jumps on slow rows). On 10 dev rows: rows with a jump over 5 mm 4 -> 1, but the largest errors summed 167.5 -> 189.0 mm (heading): off (bench/RESULTS.md, Stitching, session 17)")
    weak_link_inliers: int = opt(0, min=0, max=100000, help="a keypoint link with fewer RANSAC inliers than this is weak texture: the frame is linked densely to the keyframe instead (vision/weak_texture.py), which keeps rotation but not the frame's mount; 0 = 3 x min_inliers (the default since session 7; 40 or 20 cost the heading on a low-texture row, 27.6 -> 89.9 and 118.7 mm: bench/RESULTS.md, Stitching, session 17)")


@dataclass
class DetectConfig:
    enabled: bool = opt(True, help="run the crack detector during the run")
    model: Path = opt(Path("package:crack-yolov8n-seg.onnx"),
                      help="YOLOv8-seg ONNX model: a path, or package:NAME for one shipped with the software "
                           "(crack-yolov8n-seg.onnx float, crack-yolov8n-seg.int8.onnx for the Pi)")
    confidence: float = opt(0.3, min=0.0, max=1.0, help="minimum instance confidence (calibrated by the model's <model>.decode.json when it has one)")
    min_length_mm: float = opt(20.0, min=0.0, max=10000.0, help="instances shorter than this are not reported (specks, not cracks)")
    edge_mm: float = opt(4.0, min=0.0, max=1000.0, help="nothing is reported this close to the strip's no-data edge (it reads as a crack)")
    threads: int = opt(1, min=1, max=16, help="onnxruntime intra-op threads of the on-board detector")
    queue_size: int = opt(4, min=1, max=100, help="strip stretches waiting for the detector before new ones are dropped")
    multiscale: bool = opt(False, help="decode at the scales the model's decode settings were fitted for (several "
                                       "passes per stretch, their mask probabilities averaged: vision.multiscale); "
                                       "false = one pass, as a Pi can afford while driving")


@dataclass
class VisionConfig:
    enabled: bool = opt(True, help="run on-board vision (stitching, detection)")
    stitch: StitchConfig = field(default_factory=StitchConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)


@dataclass
class RoverConfig:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    motor: MotorConfig = field(default_factory=MotorConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    run: RunConfig = field(default_factory=RunConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def validate(self) -> None:
        if self.camera.backend == "replay" and self.camera.replay_bundle is None:
            raise ConfigError("key 'camera.replay_bundle': required when camera.backend is 'replay'")
        if self.camera.backend == "picamera2" and self.camera.calibration is None:
            raise ConfigError("key 'camera.calibration': required when camera.backend is 'picamera2'")


def load_config(path: str | Path | None, overrides: dict | None = None) -> RoverConfig:
    """Load and validate a rover config; ``None`` gives the defaults."""
    data = load_yaml(path) if path is not None else {}
    if data is None:
        data = {}
    source = str(path) if path else "<defaults>"
    if not isinstance(data, dict):       # a merge with the overrides must not turn a list into a config
        raise ConfigError(f"{source}: key '<top level>': expected a mapping, got {type(data).__name__}")
    if overrides:
        data = _merge(data, overrides, source)
    return from_dict(RoverConfig, data, source=str(path) if path else "<defaults>")


def _merge(a: dict, b: dict, source: str = "", prefix: str = "") -> dict:
    out = dict(a)
    for k, v in b.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            old = out.get(k, {})
            if not isinstance(old, dict):     # `run: 5` plus --run.x: refuse, do not drop the 5
                raise ConfigError(f"{source}: key '{key}': expected a mapping, got {type(old).__name__}")
            out[k] = _merge(old, v, source, key + ".")
        else:
            out[k] = v
    return out


def config_to_dict(cfg: RoverConfig) -> dict:
    return to_dict(cfg)
