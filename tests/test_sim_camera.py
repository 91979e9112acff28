"""The simulated camera: geometry against CameraModel, blur, noise, pacing, faults, truth."""
from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np
import pytest

from drivers.camera_sim import SimCamera
from drivers.sim.render import CameraPose, GroundRenderer
from drivers.sim.road import VirtualRoad
from drivers.sim.sensor import ShadowField
from drivers.sim.truth import load_truth
from drivers.sim.vehicle import SimVehicle
from core.config import RoverConfig, load_config
from core.errors import CameraError, CameraStallError
from vision.camera_model import CameraModel


class Clock:
    def __init__(self):
        self.t_ns = 5_000_000_000

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, s: float) -> None:
        self.t_ns += int(s * 1e9)


def make_cfg(tmp_path=None, **cam) -> RoverConfig:
    over = {"camera": {"width": 320, "height": 240, "fps": 20.0},
            "sim": {"road": {"length_m": 8.0, "width_m": 2.0, "resolution_mm": 2.0, "seed": 5},
                    "camera": {"noise_sigma": 0.0, "vibration_pitch_deg": 0.0, "vibration_height_mm": 0.0,
                               "exposure_drift": 0.0, "motion_blur": False, **cam},
                    "motor": {"accel_mps2": 10.0}}}
    if tmp_path is not None:
        over["sim"]["truth_dir"] = str(tmp_path / "truth")
    return load_config(None, over)


@pytest.fixture(scope="module")
def road() -> VirtualRoad:
    return VirtualRoad(make_cfg().sim.road)


def magenta_centroid(img: np.ndarray) -> np.ndarray:
    b, g, r = (img[..., i].astype(float) for i in range(3))
    w = np.clip((b + r) / 2 - g - 40, 0, None)
    assert w.sum() > 0, "marker not visible"
    ys, xs = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


def expected_pixel(model: CameraModel, pose, xy) -> np.ndarray:
    return model.project_ground(np.array([xy]), (pose.x_m, pose.y_m, pose.z_m), pose.heading_rad,
                                pose.pitch_deg - model.tilt_deg)[0]


@pytest.mark.parametrize("vibrate", [False, True])
def test_painted_marker_lands_at_project_ground_pixel(vibrate):
    cfg = make_cfg(vibration_pitch_deg=1.0 if vibrate else 0.0, vibration_height_mm=10.0 if vibrate else 0.0)
    road = VirtualRoad(cfg.sim.road)
    clock = Clock()
    vehicle = SimVehicle(cfg.sim.motor, seed=1, clock=clock)
    markers = [(0.45, 0.06), (0.25, -0.15), (0.8, 0.3)]
    for xy in markers:
        road.paint_disc(xy, 0.008, (255, 0, 255))
    with SimCamera(cfg, vehicle, clock=clock, pace=False, road=road) as cam:
        cam.start()
        vehicle.command_speed(0.3)
        for _ in range(3):
            clock.advance(0.05)
            frame = cam.capture(1.0)
        pose = cam.history[-1].pose
        assert pose.x_m > 0.0 and (not vibrate or abs(pose.pitch_deg - 30.0) > 1e-3)
        for xy in markers:
            exp = expected_pixel(cam.camera_model(), pose, xy)
            half = 14
            u, v = int(round(exp[0])), int(round(exp[1]))
            patch = frame.image[v - half:v + half + 1, u - half:u + half + 1]
            found = magenta_centroid(patch) + (u - half, v - half)
            assert np.linalg.norm(found - exp) < 1.0, (xy, found, exp)


def test_motion_blur_grows_with_speed(road):
    cfg = make_cfg()
    model = CameraModel.default(320, 240)
    renderer = GroundRenderer(model, road)
    pose = CameraPose(1.0, 0.0, 0.6, 0.0, 30.0)
    ratios = []
    for speed in (0.0, 1.0, 2.5):                     # 0, 4 and 10 texture px in an 8 ms exposure
        gray = cv2.cvtColor(renderer.render(pose, speed, 0.008), cv2.COLOR_BGR2GRAY).astype(float)
        along = np.abs(np.diff(gray, axis=0)).mean()  # travel runs up the image
        across = np.abs(np.diff(gray, axis=1)).mean()
        ratios.append(along / across)
    assert ratios[0] > ratios[1] > ratios[2]
    assert ratios[2] < 0.7 * ratios[0]
    # the camera passes the vehicle's true speed and its exposure to the renderer
    cfg = make_cfg(motion_blur=True)
    # exposure x gain as nominal, so the frame is exactly the optical image times the vignetting
    cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, exposure_us=4000, analogue_gain=1.0))
    clock = Clock()
    vehicle = SimVehicle(cfg.sim.motor, clock=clock)
    vehicle.command_speed(2.5)
    clock.advance(1.0)
    with SimCamera(cfg, vehicle, clock=clock, pace=False, road=road) as cam:
        cam.start()
        img = cam.capture(1.0).image
        pose = cam.history[-1].pose
    assert vehicle.state_at(clock()).speed_mps == pytest.approx(2.5)
    sharp = GroundRenderer(model, road).render(pose, 0.0, 0.004)
    blurred = GroundRenderer(model, road).render(pose, 2.5, 0.004)
    vig = renderer.vignette[..., None]
    err_blurred = np.abs(img.astype(float) - blurred * vig).mean()
    err_sharp = np.abs(img.astype(float) - sharp * vig).mean()
    assert err_blurred < 1.0 < err_sharp


def test_sensor_noise_has_the_configured_sigma(road):
    stats = {}
    for sigma in (0.0, 5.0):
        cfg = make_cfg(noise_sigma=sigma)
        clock = Clock()
        with SimCamera(cfg, SimVehicle(cfg.sim.motor, clock=clock), clock=clock, pace=False, road=road) as cam:
            cam.start()
            a = cam.capture(1.0).image.astype(float)
            clock.advance(0.05)
            b = cam.capture(1.0).image.astype(float)
        stats[sigma] = (a - b).std()
    assert stats[0.0] == 0.0                       # standing still, no noise: identical frames
    assert 5.0 * np.sqrt(2) * 0.85 < stats[5.0] < 5.0 * np.sqrt(2) * 1.15


def test_real_clock_pacing_timestamps_and_late_reader(road):
    cfg = make_cfg()
    vehicle = SimVehicle(cfg.sim.motor)
    with SimCamera(cfg, vehicle, road=road) as cam:
        cam.start()
        cam.capture(1.0)                                                       # builds the road window
        frames = [cam.capture(1.0) for _ in range(5)]
        seqs = np.array([f.seq for f in frames])
        steps = np.diff(seqs)
        # each frame is a new slot; how many a reader misses depends on how loaded the machine is
        # (a starved CI box misses most), so only order and the slot grid are asserted here
        assert (steps >= 1).all()
        assert list(np.diff([f.t_ns for f in frames])) == list(steps * 50_000_000)   # slots at 1/fps
        for rec in list(cam.history)[-4:]:
            assert rec.delivered_ns >= rec.t_ns + cfg.camera.exposure_us * 1000   # never before it exists
        time.sleep(0.3)                                                        # nobody reads: sensor moves on
        late = cam.capture(1.0)
        assert late.seq - frames[-1].seq >= 4
        assert late.image.shape == (240, 320, 3) and late.image.dtype == np.uint8


def test_faults_drop_and_corrupt(road):
    cfg = make_cfg()
    clock = Clock()                               # virtual clock: slots are exact, no scheduling noise
    with SimCamera(cfg, SimVehicle(cfg.sim.motor, clock=clock), clock=clock, pace=False, road=road) as cam:
        cam.start()
        first = cam.capture(1.0)
        cam.drop_next(2)
        after_drop = cam.capture(1.0)
        assert after_drop.seq == first.seq + 3
        assert after_drop.t_ns - first.t_ns == 3 * 50_000_000
        cam.corrupt_next()
        bad = cam.capture(1.0)
        good = cam.capture(1.0)
        assert cam.history[-2].corrupt and not cam.history[-1].corrupt
        assert np.abs(bad.image.astype(int) - good.image.astype(int)).mean() > 30
        assert [h.seq for h in cam.history] == [0, 3, 4, 5]


def test_stall_on_the_real_clock(road):
    cfg = make_cfg()
    with SimCamera(cfg, SimVehicle(cfg.sim.motor), road=road) as cam:
        cam.start()
        good = cam.capture(1.0)
        cam.stall(0.5)
        t = time.monotonic()
        with pytest.raises(CameraStallError):
            cam.capture(0.15)
        assert time.monotonic() - t >= 0.14                                     # it waited its timeout
        resumed = cam.capture(1.0)
        assert resumed.seq >= good.seq + 10                                     # 0.5 s of slots are gone
        assert resumed.t_ns >= good.t_ns + 500_000_000
        assert cam.history[-1].seq == resumed.seq


def test_offline_stall_on_a_virtual_clock(road):
    cfg = make_cfg()
    clock = Clock()
    with SimCamera(cfg, SimVehicle(cfg.sim.motor, clock=clock), clock=clock, pace=False, road=road) as cam:
        cam.start()
        cam.capture(1.0)
        cam.stall(2.0)
        with pytest.raises(CameraStallError):
            cam.capture(0.5)
        clock.advance(1.8)
        assert cam.capture(0.5).seq == 40                                       # first slot after the stall


def test_capture_before_start_is_an_error(road):
    cfg = make_cfg()
    with SimCamera(cfg, SimVehicle(cfg.sim.motor), road=road) as cam:
        with pytest.raises(CameraError, match="before start"):
            cam.capture(0.1)


def test_camera_model_from_yaml(tmp_path, road):
    m = CameraModel.default(640, 480, hfov_deg=60, tilt_deg=25, height_m=0.5)
    m.save(tmp_path / "cam.yaml")
    cfg = make_cfg(model=str(tmp_path / "cam.yaml"))
    with SimCamera(cfg, SimVehicle(cfg.sim.motor), road=road) as cam:
        got = cam.camera_model()
        assert (got.width, got.height) == (320, 240)             # scaled to the configured frame size
        assert got.tilt_deg == 25 and got.height_m == 0.5
        assert np.allclose(got.K[0, 0], m.K[0, 0] / 2)


def test_truth_files(tmp_path, road):
    cfg = make_cfg(tmp_path)
    clock = Clock()
    vehicle = SimVehicle(cfg.sim.motor, clock=clock)
    cam = SimCamera(cfg, vehicle, clock=clock, pace=False, road=road)
    with cam:
        cam.start()
        vehicle.command_speed(0.5)
        seqs = []
        for _ in range(6):
            clock.advance(0.05)
            seqs.append(cam.capture(1.0).seq)
        # the true-pose log is flushed per frame, readable while the camera runs
        lines = (tmp_path / "truth" / "frames.csv").read_text().splitlines()
        assert len(lines) == 7
    truth = load_truth(tmp_path / "truth")
    assert list(truth.frames["seq"]) == seqs
    assert np.allclose(truth.frames["x_m"], [h.pose.x_m for h in cam.history], atol=1e-6)
    lo, hi = truth.x_range_m
    assert lo <= 0.0 and hi >= 1.0
    tex, mask = truth.texture(0.0, 1.0)
    rtex, rmask = road.texture(0.0, 1.0)
    assert np.array_equal(mask, rmask)
    assert np.abs(tex.astype(int) - rtex.astype(int)).mean() < 3             # JPEG of the same texture


def test_shadow_field_is_world_fixed_and_mottled(road):
    a = ShadowField(road, seed=5)
    b = ShadowField(road, seed=5)
    found = None
    for k in range(road.n_sections - 1):
        w = a.window(k, k + 1)
        if w.min() < 0.6:
            found = k
            break
    assert found is not None, "no tree shadow on the road"
    assert np.array_equal(a.window(found, found + 1), b.window(found, found + 1))
    w = a.window(found, found + 1)
    assert w.max() == pytest.approx(1.0) and 0.4 < w.min() < 0.5
    cfg = make_cfg(shadows=True)
    clock = Clock()
    vehicle = SimVehicle(cfg.sim.motor, clock=clock)
    with SimCamera(cfg, vehicle, clock=clock, pace=False, road=road) as cam:
        cam.start()
        assert cam.capture(1.0).image.shape == (240, 320, 3)


def test_marker_with_heading_and_lateral_offset(road):
    r = VirtualRoad(make_cfg().sim.road)
    xy = (1.6, 0.55)
    r.paint_disc(xy, 0.008, (255, 0, 255))
    model = CameraModel.default(320, 240)
    pose = CameraPose(1.0, 0.35, 0.6, 0.3, 31.0)          # 17 degrees off the road axis
    img = GroundRenderer(model, r).render(pose)
    exp = expected_pixel(model, pose, xy)
    u, v = int(round(exp[0])), int(round(exp[1]))
    found = magenta_centroid(img[v - 14:v + 15, u - 14:u + 15]) + (u - 14, v - 14)
    assert np.linalg.norm(found - exp) < 1.0


def test_steep_tilt_sees_the_sky_above_the_horizon(road):
    model = CameraModel.default(320, 240, hfov_deg=90, tilt_deg=70)
    img = GroundRenderer(model, road).render(CameraPose(1.0, 0.0, 0.6, 0.0, 70.0))
    top = img[:5].reshape(-1, 3)
    assert (top == (205, 200, 190)).all(axis=1).mean() > 0.9           # sky at the top
    assert not (img[-5:].reshape(-1, 3) == (205, 200, 190)).all(axis=1).any()


def test_prefetched_windows_render_the_same_frames(road):
    model = CameraModel.default(160, 120)
    a = GroundRenderer(model, road, prefetch=True)
    b = GroundRenderer(model, road, prefetch=False)
    try:
        for i in range(12):                                   # 2.4 m: crosses window changes
            pose = CameraPose(0.2 * i, 0.01, 0.6, 0.002, 30.0)
            d = np.abs(a.render(pose, 0.5, 0.002).astype(int) - b.render(pose, 0.5, 0.002).astype(int))
            # windows starting at other sections: only the 1/32 px fixed-point map rounding differs
            assert d.max() <= 1 and d.mean() < 0.01
        assert a._next is not None                            # the next window is on its way
    finally:
        a.close()
    assert a._pool is None and a._next is None


def test_far_rows_show_the_ground_where_the_camera_looks():
    # the far rows blend the texture pyramid's coarser levels; cv2.pyrDown centres level-l pixel i
    # on level-0 pixel i * 2**l, and sampling them with the pixel-area convention put that part
    # of the frame 0.5-1.5 texture px behind and left of the truth: the stitched track then
    # drifted to the right by ~0.7 mm per metre on every simulated run (issue 12)
    from vision.rectify import Rectifier
    cfg = load_config(None, {"sim": {"road": {"length_m": 5.0, "width_m": 2.0, "seed": 3}}})
    road = VirtualRoad(cfg.sim.road)
    model = CameraModel.default(800, 600)
    rect = Rectifier(model, 1.0, 0.55, 0.4)
    ren = GroundRenderer(model, road, prefetch=False)
    x0 = 2.0
    img = ren.render(CameraPose(x0, 0.0, model.height_m, 0.0, model.tilt_deg), motion_blur=False)
    bev = cv2.cvtColor(rect.warp(img), cv2.COLOR_BGR2GRAY).astype(np.float32)
    c, r = np.meshgrid(np.arange(rect.width, dtype=np.float64), np.arange(rect.height, dtype=np.float64))
    ground = rect.bev_px_to_ground(np.stack([c.ravel(), r.ravel()], 1)) + (x0, 0.0)
    tex, _ = road.texture(x0 - 0.5, x0 + 1.0)
    uv = road.ground_to_texture_px(ground, x0 - 0.5).reshape(rect.height, rect.width, 2).astype(np.float32)
    true = cv2.remap(cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY), uv[..., 0], uv[..., 1], cv2.INTER_LINEAR).astype(np.float32)
    far = slice(rect.width - 192, rect.width)                   # 0.36-0.55 m ahead: the coarse levels' rows
    win = cv2.createHanningWindow((192, 192), cv2.CV_32F)
    shifts = np.array([cv2.phaseCorrelate(true[r0:r0 + 192, far], bev[r0:r0 + 192, far], win)[0]
                       for r0 in range(20, rect.height - 212, 96)])
    assert np.abs(shifts.mean(axis=0)).max() < 0.08, shifts     # the area convention: ~0.3 px in both
