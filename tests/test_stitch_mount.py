"""Mount pitch and height per frame (vision.mount), solved in the links and the windowed adjustment,
and the finer keyframe-to-keyframe link (issue 12)."""
import csv
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.config import RoverConfig
from vision.bundle_adjust import Link, adjust_window, adjust_window_mounts, pose_to_matrix
from vision.camera_model import CameraModel
from vision.mount import MountModel, MountPrior, fit_link
from vision.rectify import Rectifier
from vision.register import apply_h, fit_rigid
from vision.weak_texture import DenseParams, reduce, register_dense

from stitch_support import counted_tracking, drive


@pytest.fixture(scope="module")
def model():
    cam = CameraModel.default(800, 600, 70.0, 30.0, 0.6)
    return MountModel(cam, Rectifier(cam, 1.0, 0.55, 0.4))


def _pair(model, rng, mount_new, mount_ref, pose, n=150, noise_px=0.2):
    """Raw BEV px pairs of one ground patch seen by two frames with the given mounts."""
    rect = model.rect
    src = np.stack([rng.uniform(200, rect.width - 10, n), rng.uniform(10, rect.height - 10, n)], 1)
    true_new = apply_h(model.correction(*mount_new), src)           # where that ground truly is, new frame
    true_ref = apply_h(pose, true_new)                               # in the older frame's true BEV
    dst = apply_h(np.linalg.inv(model.correction(*mount_ref)), true_ref)
    return src + rng.normal(0, noise_px, src.shape), dst + rng.normal(0, noise_px, dst.shape)


def test_flows_are_the_derivative_of_the_exact_correction(model):
    px = np.array([[20.0, 400.0], [500.0, 50.0], [260.0, 700.0]])
    fp, fh = model.flows(px)
    d = 2e-3
    assert np.allclose(apply_h(model.correction(d, 0.0), px) - px, d * fp, atol=0.02)
    assert np.allclose(apply_h(model.correction(0.0, d), px) - px, d * fh, atol=0.02)
    # pitch moves the far edge more than the near one; height scales about the nadir
    assert abs(fp[1, 0]) > abs(fp[0, 0]) > 100 and abs(fh[1, 0]) > abs(fh[0, 0])


def test_link_fit_recovers_pitch_height_and_the_true_motion(model):
    rng = np.random.default_rng(3)
    pose = pose_to_matrix(np.array([4e-4, 180.0, -2.0]))
    src, dst = _pair(model, rng, (math.radians(0.25), 0.0015), (math.radians(-0.1), -0.001), pose)
    f = fit_link(model, src, dst, fit_rigid(src, dst), math.radians(-0.1), -0.001)
    assert f.pitch_rad == pytest.approx(math.radians(0.25), abs=0.6e-3)
    assert f.height_m == pytest.approx(0.0015, abs=0.4e-3)
    origin = model.rect.origin_bev[None, :2]
    # the camera nadir lands where it truly is; the rigid fit of the raw points is millimetres off
    assert np.linalg.norm(apply_h(f.rigid, origin) - apply_h(pose, origin)) < 0.6
    assert np.linalg.norm(apply_h(fit_rigid(src, dst), origin) - apply_h(pose, origin)) > 3.0


def test_link_fit_keeps_the_mount_at_zero_when_both_frames_are_calibrated(model):
    rng = np.random.default_rng(4)
    pose = pose_to_matrix(np.array([-2e-4, 120.0, 1.0]))
    src, dst = _pair(model, rng, (0.0, 0.0), (0.0, 0.0), pose)
    f = fit_link(model, src, dst, fit_rigid(src, dst), 0.0, 0.0)
    assert abs(f.pitch_rad) < 0.5e-3 and abs(f.height_m) < 0.3e-3
    assert np.linalg.norm(apply_h(f.rigid, model.rect.origin_bev[None, :2]) -
                          apply_h(pose, model.rect.origin_bev[None, :2])) < 0.5


def test_window_adjustment_solves_every_frames_mount(model):
    """A window whose frames vibrate: with the mounts solved the camera track is sub-pixel; the
    rigid-only adjustment keeps millimetre errors that change from frame to frame (the jumps)."""
    rng = np.random.default_rng(5)
    n = 8
    mounts = np.stack([rng.normal(0, math.radians(0.2), n), rng.normal(0, 0.0015, n)], 1)
    mounts[0] = 0.0
    true = [pose_to_matrix(np.array([1e-4 * k, 50.0 * k, 0.1 * k])) for k in range(n)]
    links = []
    for i in range(1, n):
        for j in {0, max(0, i - 1), 3 * ((i - 1) // 3)}:
            if j >= i:
                continue
            rel = np.linalg.inv(true[j]) @ true[i]
            src, dst = _pair(model, rng, mounts[i], mounts[j], rel, n=60)
            links.append(Link(i, j, src, dst, np.stack(model.flows(src), -1), np.stack(model.flows(dst), -1)))
    start = [true[0]] + [pose_to_matrix(np.array([1e-4 * k, 50.0 * k + 2, 0.1 * k - 1])) for k in range(1, n)]
    mp = MountPrior()
    w = (mp.point_sigma_px / mp.pitch_sigma_rad, mp.point_sigma_px / mp.height_sigma_m)
    poses, est = adjust_window_mounts(start, np.zeros((n, 2)), np.arange(n) * 0.1, links, 0.05, w)
    o = model.rect.origin_bev[None, :2]
    err = [float(np.linalg.norm(apply_h(P, o) - apply_h(T, o))) for P, T in zip(poses, true)]
    assert max(err) < 0.6
    assert np.abs(est[1:, 0] - mounts[1:, 0]).max() < math.radians(0.05)
    rigid_only = adjust_window(start, np.arange(n) * 0.1, links, 0.05)
    err0 = [float(np.linalg.norm(apply_h(P, o) - apply_h(T, o))) for P, T in zip(rigid_only, true)]
    assert max(err0) > 2.0


def test_the_windows_mean_mount_is_held_at_the_calibration(model):
    """The frames' own priors let each frame's vibration through and hardly hold their common
    offset (on simulated roads the solve settled 0.9 mrad / 0.9 mm off and the chain came out 0.2 %
    short). Links that agree on a common pitch offset (which a pair shows only faintly): free, the
    solve follows them part way; with the mean held, the window's mean stays at the calibration and
    each frame's own vibration is still seen."""
    rng = np.random.default_rng(6)
    n = 8
    vib = np.stack([rng.normal(0, math.radians(0.2), n), rng.normal(0, 0.0015, n)], 1)
    vib -= vib.mean(axis=0)
    mounts = vib + [6e-3, 0.0]
    true = [pose_to_matrix(np.array([1e-4 * k, 50.0 * k, 0.1 * k])) for k in range(n)]
    links = []
    for i in range(1, n):
        for j in {max(0, i - 1), 3 * ((i - 1) // 3)}:
            rel = np.linalg.inv(true[j]) @ true[i]
            src, dst = _pair(model, rng, mounts[i], mounts[j], rel, n=300, noise_px=0.05)
            links.append(Link(i, j, src, dst, np.stack(model.flows(src), -1), np.stack(model.flows(dst), -1)))
    mp = MountPrior()
    w = (mp.point_sigma_px / mp.pitch_sigma_rad, mp.point_sigma_px / mp.height_sigma_m)
    t = np.arange(n) * 0.1
    _, free = adjust_window_mounts(true, np.zeros((n, 2)), t, links, 0.05, w, iterations=6)
    held_w = tuple(10.0 * np.sqrt(n) * np.array(w))
    _, held = adjust_window_mounts(true, np.zeros((n, 2)), t, links, 0.05, w, iterations=6, mean_weights=held_w)
    assert free.mean(axis=0)[0] > 2e-3                                  # followed part way
    assert np.abs(held.mean(axis=0)).max() < 0.3e-3                     # held at the calibration
    assert np.corrcoef(held[:, 0], vib[:, 0])[0, 1] > 0.9                # each frame's vibration still seen


# ---- on a simulated drive -------------------------------------------------------------------
@pytest.fixture(scope="module")
def vibrating(tmp_path_factory):
    from drivers.sim.conditions import Conditions
    from drivers.sim.offline import render_bundle
    cfg = RoverConfig()
    cfg.sim.road.length_m = 6.0
    return Path(render_bundle(cfg, tmp_path_factory.mktemp("vib"), 2.5, conditions=Conditions("vib", vibration_scale=2.0)))


def _truth(bundle):
    with (bundle / "sim" / "frames.csv").open() as fh:
        return {int(r["t_ns"]): (float(r["x_m"]), float(r["y_m"])) for r in csv.DictReader(fh)}


def test_pitch_vibration_gives_no_single_frame_jump(vibrating):
    """0.6 deg pitch and 4 mm height vibration (x2): before the mount was solved, the camera track
    jumped by 8-14 mm between frames; now every step of its error stays under 5 mm."""
    from vision.cli import stitch_bundle
    cfg = RoverConfig()
    cfg.vision.stitch.mount_solve = True
    counts = stitch_bundle(vibrating, cfg)
    assert counts["fallback"] == 0
    traj = np.loadtxt(vibrating / "strip" / "trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
    truth = _truth(vibrating)
    err = traj[:, 2:4] - np.array([truth[int(t)] for t in traj[:, 1]])
    steps = np.hypot(*np.diff(err, axis=0).T)
    assert steps.max() < 0.005, steps.max()
    assert np.hypot(*err.T).max() < 0.01


def _observe(k, st, pl, before, new_kf, track_calls):
    """What the drive tests below look at, taken from the stitcher after frame k; ``track_calls``
    (pairs per register.track call) is emptied into this frame's record."""
    ref = st._ref
    last = st.chain.frames[-1] if st.chain.frames else None
    reg = st.last_registration
    return dict(
        k=k, index=pl.index, rung=pl.rung, pitch=pl.pitch_rad, before=before, new_kf=new_kf,
        inliers=pl.inliers, reg_inliers=reg[1].inliers if reg is not None and reg[1] is not None else None,
        fine_finer=st.fine.params.scale > st.registrar.params.scale,
        ref_fine=None if ref is None or ref.fine is None else len(ref.fine.xy),
        ref_features=None if ref is None else len(ref.features.xy),
        ref_gray=None if ref is None or ref.gray is None else ref.gray.shape,
        bev_shape=(st.rect.height, st.rect.width), min_inliers=st.cfg.min_inliers,
        links=[] if last is None else [(j, len(src)) for j, src, *_ in last.links],
        tracked=_take(track_calls))


def _take(items: list) -> list:
    out = list(items)
    items.clear()
    return out


class Drives:
    """Each stitch configuration of the vibrating road driven once for the whole module (a drive
    is seconds): the frames' observations and the output folder, by name."""

    CONFIGS = {
        "default": {},                                                  # mount solve, fine + tracked link, gate 3
        "gate8": {"chain_min_frames_per_keyframe": 8.0,                 # gates above the 6 frames per keyframe,
                  "mount_min_frames_per_keyframe": 8.0,                 # nothing tracked below them
                  "keyframe_link_track_ungated": False},
        "untracked_cross": {"keyframe_link_track_px": 0, "cross_links": 2},
        "keypoint_cross": {"cross_links_tracked": False},               # cross links as before session 17
        "track_ungated": {"chain_min_frames_per_keyframe": 8.0},        # the fine link gated off, the link
                                                                        # still tracked (the default)
        "mount_only": {"chain_min_frames_per_keyframe": 8.0,            # the fine link gated off, the mount
                       "mount_min_frames_per_keyframe": 0.0},           # solved at any motion (the default)
    }

    def __init__(self, bundle: Path, root: Path):
        self.bundle, self.root, self._seen = bundle, root, {}

    def __call__(self, name: str) -> tuple[list[dict], Path]:
        if name not in self._seen:
            out = self.root / name
            with counted_tracking() as calls:
                obs = [_observe(*step, calls) for step in drive(self.bundle, out, **self.CONFIGS[name])]
            self._seen[name] = (obs, out)
        return self._seen[name]


@pytest.fixture(scope="module")
def drives(vibrating, tmp_path_factory):
    return Drives(vibrating, tmp_path_factory.mktemp("drives"))


def test_keyframe_links_use_the_finer_keypoints(drives):
    obs, _ = drives("default")
    assert all(o["fine_finer"] for o in obs)
    promoted = [o for o in obs if o["new_kf"] and o["rung"] == "keyframe"]
    for o in promoted:
        assert o["ref_fine"] is not None and o["ref_fine"] > o["ref_features"]
    finer = sum(int(o["inliers"] > o["reg_inliers"]) for o in promoted)
    assert len(promoted) >= 5 and finer >= 0.8 * len(promoted)


def test_link_fit_with_the_mount_held_corrects_only_the_older_frame(model):
    rng = np.random.default_rng(6)
    pose = pose_to_matrix(np.array([3e-4, 150.0, 1.5]))
    ref = (math.radians(0.3), 0.002)
    src, dst = _pair(model, rng, (0.0, 0.0), ref, pose)
    f = fit_link(model, src, dst, fit_rigid(src, dst), *ref, free=False)
    assert f.pitch_rad == 0.0 and f.height_m == 0.0
    o = model.rect.origin_bev[None, :2]
    assert np.linalg.norm(apply_h(f.rigid, o) - apply_h(pose, o)) < 0.5
    # ignoring the older frame's mount would leave millimetres
    assert np.linalg.norm(apply_h(fit_rigid(src, dst), o) - apply_h(pose, o)) > 2.0


def test_mount_solve_is_gated_by_frames_per_keyframe(drives):
    """0.5 m/s at 10 fps leaves 6 frames per 0.3 m keyframe: a gate of 8 solves the mounts only
    while the rover speeds up from rest (the first second) and holds them after; the default
    (no gate since session 14) solves them all the way."""
    held_pitch = np.array([o["pitch"] for o in drives("gate8")[0]])
    solved_pitch = np.array([o["pitch"] for o in drives("default")[0]])
    assert np.abs(held_pitch[1:8]).max() > 1e-4            # speeding up: many frames per keyframe
    assert not held_pitch[30:].any()                       # at 0.5 m/s: held
    assert (np.abs(solved_pitch[30:]) > 1e-4).mean() > 0.5


def test_the_mount_solve_has_a_gate_of_its_own(drives):
    """mount_min_frames_per_keyframe 0 solves the mounts all the way while the fine link's gate (8)
    keeps the fine link off at 0.5 m/s."""
    obs = drives("mount_only")[0]
    pitch = np.array([o["pitch"] for o in obs])
    assert (np.abs(pitch[30:]) > 1e-4).mean() > 0.5
    assert not [o for o in obs if o["k"] >= 30 and o["new_kf"] and o["ref_fine"] is not None]


def test_below_the_fine_links_gate_the_keyframe_link_can_still_be_tracked(drives):
    """keyframe_link_track_ungated: with the fine link gated off (8 frames per keyframe needed, 6 at
    0.5 m/s) each keyframe keeps its BEV and the next keyframe's link is tracked from the keyframe
    match; without it, nothing is tracked there."""
    obs = [o for o in drives("track_ungated")[0] if o["k"] >= 30]
    kfs = [o for o in obs if o["new_kf"] and o["rung"] == "keyframe"]
    assert len(kfs) >= 3 and all(o["ref_fine"] is None and o["ref_gray"] == o["bev_shape"] for o in kfs)
    calls = [n for o in obs for n in o["tracked"]]
    assert len(calls) >= len(kfs) - 1 and min(calls) >= 300
    gated = [o for o in drives("gate8")[0] if o["k"] >= 30]
    assert not any(o["tracked"] for o in gated) and all(o["ref_gray"] is None for o in gated)


def _pitched_views(model):
    """Two BEV views of a random texture, the new one moved by ``pose`` and pitched 0.3 deg against the
    old: (old, new, pose, pitch, nadir px, centre px)."""
    rect = model.rect
    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur(rng.normal(128, 40, (rect.height, rect.width + 400)).astype(np.float32), (0, 0), 3)
    tex = np.clip((tex - 128) * 3 + 128, 0, 255).astype(np.uint8)
    old = tex[:, :rect.width].copy()
    pitch = math.radians(0.3)
    pose = pose_to_matrix(np.array([2e-4, 120.0, 1.0]))
    new = cv2.warpPerspective(tex, pose @ model.correction(pitch, 0.0), (rect.width, rect.height),
                              flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    return old, new, pose, pitch, rect.origin_bev[None, :2], (float(rect.width / 2), float(rect.height / 2))


def test_a_dense_link_keeps_the_keystone_for_the_mount_fit(model):
    """The dense matcher's rigid motion cannot hold a pitch difference between the frames, which
    then lands the new frame millimetres off along the track; its keystone pairs (a homography
    ECC) let the mount fit take the pitch out."""
    old, new, pose, pitch, o, centre = _pitched_views(model)
    fits = {}
    for keystone in (False, True):
        p = DenseParams(keystone=keystone)
        d = register_dense(reduce(new, p.scale), reduce(old, p.scale), pose, centre, p)
        assert d.ok, d.reason
        assert (d.src_keystone is not None) == keystone
        f = fit_link(model, d.src_keystone if keystone else d.src, d.dst, d.rigid, 0.0, 0.0, free=True)
        fits[keystone] = (f.pitch_rad, float(np.linalg.norm(apply_h(f.rigid, o) - apply_h(pose, o))))
        # the keystone pairs carry the Euclidean match's rotation (the homography's is the noisier)
        assert fit_rigid(d.src_keystone if keystone else d.src, d.dst)[1, 0] == pytest.approx(d.rigid[1, 0], abs=2e-5)
    assert abs(fits[False][0]) < 1e-4 and fits[False][1] > 3.0           # rigid pairs: no pitch, the nadir 4 px off
    assert fits[True][0] == pytest.approx(pitch, rel=0.25) and fits[True][1] < 1.0


def test_a_new_keyframe_is_also_linked_to_the_frames_between(drives):
    """stitch.cross_links: a keyframe's window entry carries its link to the old keyframe and
    links to frames between the two (registered, so inlier pairs of overlapping views)."""
    new = [o for o in drives("untracked_cross")[0] if o["new_kf"]]
    crossed = 0
    for o in new:
        older = {j for j, _ in o["links"]}
        assert o["before"] in older                      # the keyframe-to-keyframe link stays
        crossed += int(len(older) == 3 and all(o["before"] < j < o["index"] for j in older - {o["before"]}))
        assert all(n >= o["min_inliers"] // 2 for _, n in o["links"])
    assert len(new) >= 5 and crossed >= 0.8 * len(new)


def test_cross_links_can_be_tracked_like_the_keyframe_link(drives):
    """stitch.cross_links_tracked: a new keyframe's links to the frames between carry tracked corner
    pairs (more than a keypoint link keeps, LINK_POINTS), one tracking call per cross link beside the
    keyframe link's (the default since session 17); off, they are keypoint links."""
    from vision.stitch import LINK_POINTS
    assert RoverConfig().vision.stitch.cross_links_tracked
    for name, tracked in (("default", True), ("keypoint_cross", False)):
        new = [o for o in drives(name)[0] if o["new_kf"] and o["k"] >= 30]
        cross = [(o, n) for o in new for j, n in o["links"] if o["before"] < j < o["index"]]
        assert len(cross) >= len(new), name                    # about two a keyframe
        if tracked:
            assert sum(n > LINK_POINTS for _, n in cross) >= 0.8 * len(cross)
            assert all(len(o["tracked"]) >= 1 + sum(n > LINK_POINTS for oo, n in cross if oo is o) for o in new)
        else:
            assert all(n <= LINK_POINTS for _, n in cross)


def test_the_gate_switches_the_fine_link_off_at_few_frames_per_keyframe(drives):
    for name, expect_fine in (("gate8", False), ("default", True)):
        fine = [o["ref_fine"] is not None for o in drives(name)[0]
                if o["k"] >= 30 and o["new_kf"]]                 # a keyframe at 0.5 m/s
        assert fine and all(f == expect_fine for f in fine), (name, fine)


def test_frames_between_keyframes_are_not_hoarded(vibrating, tmp_path):
    """A stop holds the keyframe for many frames: the frames kept for cross links stay bounded by the
    adjustment window, and none are kept when cross links are off."""
    from core.bundle import BundleReader
    from vision.stitch import Stitcher
    rd = BundleReader(vibrating)
    rec = rd.frames()[40]
    img = rd.read_image(rec)
    window = RoverConfig().vision.stitch.ba_window
    for links, most in ((0, 0), (2, window)):
        cfg = RoverConfig().vision.stitch
        cfg.cross_links = links
        with Stitcher(cfg, CameraModel.load(rd.camera_yaml), tmp_path / f"x{links}") as st:
            for k in range(window + 10):             # standing still: the same view, the same odometry
                st.add(k, rec.t_ns + k * 100_000_000, img, 1.0)
            assert len(st._between) == most


def test_keyframe_links_are_tracked_and_keep_the_track(drives, vibrating):
    """stitch.keyframe_link_track_px: every fine keyframe link is tracked from the new keyframe's
    corners, the keyframe keeps its BEV for it (and only then), the adjustment gets the tracked pairs,
    and the camera track holds its lateral place."""
    import vision.stitch as stitch_mod
    obs, out = drives("default")
    fine = 0
    for o in obs:
        if o["new_kf"] and o["rung"] == "keyframe":
            fine += 1
            assert o["ref_gray"] == o["bev_shape"]
        if o["tracked"]:                              # this frame's link was tracked: the adjustment has its pairs
            # (the keyframe link's call comes first; its cross links' follow)
            assert o["links"][0][1] == min(o["tracked"][0], stitch_mod.TRACK_LINK_POINTS)
    calls = [n for o in obs for n in o["tracked"]]
    assert fine >= 5 and len(calls) >= fine - 1
    assert min(calls) >= 300                          # textured road: many more pairs than keypoint inliers
    off, _ = drives("untracked_cross")
    assert all(o["ref_gray"] is None for o in off) and not any(o["tracked"] for o in off)
    traj = np.loadtxt(out / "strip" / "trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
    truth = _truth(vibrating)
    err = traj[:, 2:4] - np.array([truth[int(t)] for t in traj[:, 1]])
    # along the track the vibration's jumps stay (the frames' mount is not solved), across it the chain holds
    assert np.abs(err[:, 1]).max() < 0.003 and np.hypot(*err.T).max() < 0.02


def test_a_dense_link_with_a_known_mount_lands_the_frame_where_it_is(model):
    """vision.mount.mounted_rigid_link (stitch.dense_link_keypoint_mount): given the new frame's
    pitch (from its keypoints), the dense match's rigid motion loses the pitch shift along the track,
    keeps its rotation, and its pairs carry that pitch for the adjustment (fit_link reads it back)."""
    from vision.mount import mounted_rigid_link
    old, new, pose, pitch, o, centre = _pitched_views(model)
    p = DenseParams()
    d = register_dense(reduce(new, p.scale), reduce(old, p.scale), pose, centre, p)
    assert d.ok, d.reason
    off = float(np.linalg.norm(apply_h(d.rigid, o) - apply_h(pose, o)))
    rigid, src = mounted_rigid_link(model, d.src, d.dst, d.rigid, pitch, 0.0, 0.0, 0.0)
    on = float(np.linalg.norm(apply_h(rigid, o) - apply_h(pose, o)))
    assert off > 3.0 and on < 1.0, (off, on)
    assert rigid[1, 0] == d.rigid[1, 0] and rigid[0, 0] == d.rigid[0, 0]
    f = fit_link(model, src, d.dst, rigid, 0.0, 0.0, free=True)
    assert f.pitch_rad == pytest.approx(pitch, rel=0.25)      # under the mount prior, as any link
    assert float(np.linalg.norm(apply_h(f.rigid, o) - apply_h(pose, o))) < 1.0
