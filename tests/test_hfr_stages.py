"""Each HFR stage on synthetic pavement with a crack of known geometry."""
import cv2
import numpy as np
import pytest

from core.configschema import from_dict, load
from core.errors import ConfigError, VisionError
from vision import metrics as M
from vision.hfr import morphology, watershed
from vision.hfr.membership import MembershipParams, geometry, membership
from vision.hfr.refine import HfrConfig, grey, load_hfr_config, refine
from vision.hfr.seeds import Instance, SeedParams, merge_instances, seeds_from_mask
from vision.hfr.windows import WindowParams, local_statistics, place_windows

from hfr_synth import coarse_seed, scene


def _stages(img, seed, cfg=None):
    cfg = cfg or HfrConfig()
    phi = grey(img, cfg.smooth_sigma_px)
    geo = geometry(phi, cfg.membership)
    land = watershed.directional_gradient(geo.gx, geo.gy, geo.theta)
    stats = local_statistics(phi, seed, land, cfg.windows)
    return phi, geo, land, stats, membership(phi, stats, geo, cfg.membership)


def test_merge_instances_weights_confidence_and_drops_low_ones():
    a = np.zeros((20, 20), bool)
    a[5:10, 2:18] = True
    low = Instance(0, 0, np.ones((20, 20), bool), 0.2)      # below 0.3: never seeds
    hi = Instance(0, 0, a, 0.9)
    seed, conf = merge_instances([low, hi], (20, 20), SeedParams(min_area_px=0))
    assert (seed == a).all()
    assert conf[7, 7] == pytest.approx(0.9)
    # a confident instance disagreeing with a weak one wins where they overlap
    b = Instance(0, 0, ~a, 0.35)
    seed, _ = merge_instances([hi, b], (20, 20), SeedParams(min_area_px=0))
    assert seed[7, 7] and not seed[0, 0]          # 0.35 * 0.35/1.25 share < 0.3
    # crops off the image edge are clipped, not an error
    seed, _ = merge_instances([Instance(15, 15, np.ones((10, 10), bool), 0.8)], (20, 20), SeedParams(min_area_px=0))
    assert seed.sum() == 25



def test_a_groups_box_does_not_outvote_a_separate_crack_inside_it():
    # a tiled detector's merged group: a long crack along the top of a wide box, and a separate,
    # less confident crack in the box's far corner that no member of the group looked at
    group = np.zeros((60, 200), bool)
    group[2:5, :] = True
    other = Instance(150, 40, np.ones((15, 4), bool), 0.62)
    insts = [Instance(0, 0, group, 0.67), other]
    box, _ = merge_instances(insts, (60, 200), SeedParams(min_area_px=0))
    assert not box[45, 151]                       # 0.62 * 0.62 / 1.29 = 0.30: under the floor
    near, conf = merge_instances(insts, (60, 200), SeedParams(min_area_px=0, support_px=16))
    assert near[45, 151] and conf[45, 151] == pytest.approx(0.62)
    assert (near[2:5, :] == box[2:5, :]).all()     # the group's own crack is as before
    # beside its own mask the group still votes: a duplicate of its crack one row wider is thinned
    wider = Instance(0, 0, np.pad(np.ones((4, 200), bool), ((2, 54), (0, 0))), 0.35)
    seed, _ = merge_instances([Instance(0, 0, group, 0.67), wider], (60, 200), SeedParams(min_area_px=0, support_px=16))
    assert seed[3, 50] and not seed[5, 50]

def test_windows_move_toward_the_crack_boundary():
    img, truth = scene()
    seed = np.roll(truth, 6, axis=0)                           # seed 6 px below the crack
    phi, geo, land, _, _ = _stages(img, truth)
    fixed = place_windows(seed, land, WindowParams(search_px=0))
    moved = place_windows(seed, land, WindowParams(search_px=6))
    def truth_in(wins):
        return sum(truth[y0:y1, x0:x1].sum() for x0, y0, x1, y1 in wins)
    assert truth_in(moved) > truth_in(fixed)


def test_local_statistics_measure_crack_and_background():
    img, truth = scene(depth=60)
    _, _, _, stats, _ = _stages(img, coarse_seed(truth, gap=None))
    inside = stats.roi & truth
    assert stats.roi.any() and inside.sum() > 0.9 * truth.sum()
    assert (stats.background[inside] - stats.crack_mean[inside]).mean() > 25
    assert stats.roi.mean() < 0.6                             # windows stay near the seed


def test_membership_higher_on_crack_than_background():
    img, truth = scene()
    _, _, _, stats, mem = _stages(img, coarse_seed(truth, gap=None))
    band = stats.roi & ~truth
    for w in (mem.lambda1, mem.lambda2):
        p = mem.p(w)
        assert p[truth & stats.roi].mean() > 0.6 > p[band].mean()
    assert ((mem.lambda1 >= 0) & (mem.lambda1 <= 1)).all()


@pytest.mark.parametrize("growth", ["along", "ridge"])
def test_dilation_raises_recall_erosion_raises_precision(growth):
    img, truth = scene()
    thin = truth.copy()
    thin[:, 136:164] = False                                   # seed missing a piece
    cfg = HfrConfig()
    cfg.morphology.grow_steps = 40
    cfg.morphology.growth = growth
    _, _, _, stats, mem = _stages(img, thin, cfg)
    c1 = morphology.dilate_phase(thin, mem, stats.roi, cfg.morphology)
    assert (c1 >= thin).all()
    gap = truth[:, 136:164]
    if growth == "along":
        assert M.pixel_scores(c1, truth)["recall"] > M.pixel_scores(thin, truth)["recall"] + 0.03
        assert (c1[:, 136:164] & gap).sum() > 0.4 * gap.sum()     # the missing piece grows back (window reach)
    else:   # a one-pixel centreline bridges the gap: the crack is whole again
        assert (c1[:, 136:164] & gap).any(axis=0).all()
        assert M.pixel_scores(c1, truth)["recall"] > M.pixel_scores(thin, truth)["recall"] + 0.01
        n, _ = cv2.connectedComponents(c1.astype(np.uint8), connectivity=8)
        assert n - 1 == 1
    assert M.pixel_scores(c1, truth)["precision"] > 0.9       # and nothing else did
    fat = coarse_seed(truth, gap=None)
    _, _, _, stats, mem = _stages(img, fat, cfg)
    c2, _ = morphology.erode_phase(fat, mem, cfg.morphology)
    assert (c2 <= fat).all()
    assert M.pixel_scores(c2, truth)["precision"] > M.pixel_scores(fat, truth)["precision"] + 0.3


def test_entropy_feedback_tightens_pruning_on_chaos():
    rng = np.random.default_rng(1)
    img = rng.integers(60, 200, (120, 160), dtype=np.uint8)   # pure noise: no crack anywhere
    seed = np.zeros((120, 160), bool)
    seed[40:80, 20:140] = True
    cfg = HfrConfig()
    cfg.morphology.max_entropy_bits = 1.0
    _, _, _, _, mem = _stages(img, seed, cfg)
    c2, k2 = morphology.erode_phase(seed, mem, cfg.morphology)
    assert k2 > cfg.morphology.k2
    cfg.morphology.max_entropy_bits = 20.0                   # feedback off
    c2_loose, k2_off = morphology.erode_phase(seed, mem, cfg.morphology)
    assert k2_off == cfg.morphology.k2 and c2.sum() < c2_loose.sum()


def test_watershed_finds_the_crack_edges_between_markers():
    img, truth = scene(width_px=5, depth=70)
    core = M.skeletonize(truth)
    band = coarse_seed(truth, grow_px=6, gap=None)
    _, geo, land, _, _ = _stages(img, band)
    out = watershed.flood(core, band, land)
    assert (out <= band).all() and (out >= core).all()
    assert M.pixel_scores(out, truth)["iou"] > 0.7
    assert not watershed.flood(np.zeros_like(core), band, land).any()


def test_full_refinement_beats_the_coarse_seed():
    img, truth = scene()
    seed = coarse_seed(truth)
    r = refine(img, seed, HfrConfig())
    before, after = M.pixel_scores(seed, truth), M.pixel_scores(r.mask, truth)
    assert after["f1"] > before["f1"] + 0.2
    assert after["iou"] > before["iou"] + 0.2
    for stages in ("dilation", "erosion"):
        assert refine(img, seed, HfrConfig(), stages).mask.any()


def test_refine_bad_input_and_empty_seed():
    img, truth = scene()
    with pytest.raises(VisionError, match="shape"):
        refine(img, truth[:10])
    with pytest.raises(VisionError, match="channels"):
        refine(np.zeros((10, 10, 2), np.uint8), np.zeros((10, 10), bool))
    with pytest.raises(VisionError, match="shape"):
        refine(np.zeros((2, 10, 10, 3), np.uint8), np.zeros((10, 10), bool))
    r = refine(img, np.zeros(truth.shape, bool))
    assert not r.mask.any()
    bgra = np.dstack([img, np.full(truth.shape, 255, np.uint8)])
    assert refine(bgra, coarse_seed(truth)).mask.any()
    s, _ = seeds_from_mask(truth.astype(np.uint8) * 255)
    assert s.sum() == truth.sum()


def test_config_validated_and_calibrated_file_loads(tmp_path):
    with pytest.raises(ConfigError, match="k2"):
        from_dict(HfrConfig, {"morphology": {"k1": 0.6, "k2": 0.5}}, source="x.yaml")
    p = tmp_path / "hfr.yaml"
    p.write_text("morphology:\n  k3: 1\n")
    with pytest.raises(ConfigError, match=r"hfr.yaml.*morphology.k3"):
        load(HfrConfig, p)
    cfg = load_hfr_config()
    assert cfg.morphology.k2 > cfg.morphology.k1


def test_growth_along_the_crack_extends_ends_without_fattening():
    from vision.hfr.membership import Membership
    h, w = 40, 80
    seed = np.zeros((h, w), bool)
    seed[20, 20:50] = True                              # a 1 px horizontal crack
    ones = np.ones((h, w), np.float32)
    mem = Membership(ones, ones, ones, ones, theta=np.zeros((h, w), np.float32))  # everything allowed, all horizontal
    roi = np.ones((h, w), bool)
    p = morphology.MorphologyParams(k1=0.1, k2=0.5, grow_steps=3, growth="along")
    along = morphology.dilate_phase(seed, mem, roi, p)
    assert along[20, 17:53].all() and along.sum() == 36          # 3 px longer at each end, still 1 px wide
    p.growth = "ring"
    ring = morphology.dilate_phase(seed, mem, roi, p)
    assert ring[17:24, 17:53].all() and ring.sum() == 7 * 36     # the ring fattens it to 7 px


def _branch_scene():
    """A seeded main crack and a faint 1 px branch leaving it, which no seed covers."""
    img, truth = scene(depth=60)
    branch = np.zeros(truth.shape, np.uint8)
    ys = int(np.nonzero(truth[:, 200])[0].mean())
    cv2.line(branch, (200, ys), (260, ys + 55), 255, 1)
    branch = (branch > 0) & ~truth
    g = img[..., 0].astype(np.float32) - 100 * cv2.GaussianBlur(branch.astype(np.float32), (0, 0), 0.5)
    img = cv2.cvtColor(np.clip(g, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    return img, truth, branch


def test_ridge_growth_follows_a_thin_branch_without_fattening():
    img, truth, branch = _branch_scene()
    cfg = HfrConfig()
    cfg.morphology.growth = "ridge"
    cfg.morphology.k1 = 0.05            # the branch is fainter than the crack the windows measured
    cfg.morphology.ridge_min = 16.0
    _, _, _, stats, mem = _stages(img, truth, cfg)
    c1 = morphology.dilate_phase(truth, mem, stats.roi, cfg.morphology)
    added = c1 & ~truth
    near_branch = cv2.dilate(branch.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    reach = branch & stats.roi
    assert (added & near_branch).sum() > 0.6 * reach.sum()        # the branch is followed...
    assert (added & ~near_branch).sum() < 0.2 * added.sum()       # ...and little else (the junction)
    assert added.sum() < 2 * reach.sum()          # one pixel wide (a 4-connected staircase on the diagonal)
    # where the detector says "not a crack" (probability below prior_min), nothing grows
    prob = np.where(truth, 0.99, 0.1).astype(np.float32)
    assert not (morphology.dilate_phase(truth, mem, stats.roi, cfg.morphology, prob) & ~truth).any()
    prob[near_branch] = 0.9
    assert (morphology.dilate_phase(truth, mem, stats.roi, cfg.morphology, prob) & near_branch & ~truth).any()


def test_erosion_keeps_what_the_detector_is_sure_of():
    from vision.hfr.membership import Membership
    h, w = 30, 60
    c1 = np.zeros((h, w), bool)
    c1[10:13, 5:55] = True
    low = np.full((h, w), 0.01, np.float32)          # the image says "not crack" everywhere
    mem = Membership(low, low, low, low)
    p = morphology.MorphologyParams(k1=0.05, k2=0.1, min_area_px=5)
    assert not morphology.erode_phase(c1, mem, p)[0].any()
    sure = np.zeros((h, w), bool)
    sure[11, 5:55] = True
    kept, _ = morphology.erode_phase(c1, mem, p, sure)
    assert (kept == sure).all()
    # through refine(): a probability at or above protect_min protects the seed pixels
    img, truth = scene()
    prob = np.where(truth, 0.99, 0.0).astype(np.float32)
    cfg = HfrConfig()
    cfg.morphology.k1, cfg.morphology.k2 = 0.8, 0.95               # prune almost everything
    bare = refine(img, truth, cfg, "erosion").mask
    guarded = refine(img, truth, cfg, "erosion", probability=prob).mask
    assert guarded.sum() == truth.sum() > bare.sum()
    with pytest.raises(VisionError, match="probability shape"):
        refine(img, truth, cfg, probability=prob[:10])
    with pytest.raises(VisionError, match=r"\[0, 1\]"):
        refine(img, truth, cfg, probability=prob * 255)
    bad = prob.copy()
    bad[5, 5] = np.nan
    with pytest.raises(VisionError, match="NaN"):
        refine(img, truth, cfg, probability=bad)
    with pytest.raises(VisionError, match="probability shape"):       # even with nothing to refine
        refine(img, np.zeros_like(truth), cfg, probability=prob[:10])


def test_probability_map_merges_instances_or_says_unknown():
    from vision.hfr.seeds import probability_map
    a = Instance(0, 0, np.ones((4, 4), bool), 0.9, np.full((4, 4), 0.6, np.float32))
    b = Instance(2, 2, np.ones((4, 4), bool), 0.8, np.full((4, 4), 0.95, np.float32))
    p = probability_map([a, b], (8, 8))
    assert p[0, 0] == pytest.approx(0.6) and p[3, 3] == pytest.approx(0.95) and p[7, 7] == 0
    low = Instance(0, 0, np.ones((8, 8), bool), 0.1)                 # below the floor: ignored
    assert (probability_map([a, b, low], (8, 8)) == p).all()
    # an instance stored without one counts as sure of its mask, beside those with one...
    bare = Instance(6, 0, np.ones((2, 2), bool), 0.9)
    q = probability_map([a, bare], (8, 8))
    assert q[0, 6] == 1 and q[0, 0] == pytest.approx(0.6) and q[7, 7] == 0
    # ...and when none has one, the probability is unknown
    assert probability_map([bare, Instance(0, 0, np.ones((2, 2), bool), 0.9)], (8, 8)) is None
