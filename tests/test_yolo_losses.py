"""The training losses (needs the optional ``train`` extra; skipped where torch is absent)."""
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("ultralytics")
F = torch.nn.functional

from tools import yolo_losses as L  # noqa: E402


def _loss_object(options):
    obj = L.CrackSegLoss.__new__(L.CrackSegLoss)   # no model needed for the mask term
    obj.options = options
    obj.kernels = L.oriented_line_kernels(options.orient_kernels)
    return obj


def _case(n_targets=5, repeats=8, size=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    gts = torch.zeros(n_targets, size, size)
    boxes = []
    for j in range(n_targets):
        x0, y0 = torch.randint(0, size - 45, (2,), generator=g).tolist()
        x1, y1 = x0 + 10 + 5 * j, y0 + 4 + 7 * j
        gts[j, y0:y1, x0:x1] = (torch.rand(y1 - y0, x1 - x0, generator=g) > 0.6).float()
        boxes.append([x0 - 0.3, y0 + 0.4, x1 + 0.2, y1 - 0.5])
    idx = torch.arange(n_targets).repeat_interleave(repeats)
    return (gts[idx], torch.tensor(boxes)[idx], torch.rand(len(idx), generator=g) * 0.1 + 0.01,
            torch.randn(len(idx), 32, generator=g), torch.randn(32, size, size, generator=g))


def test_per_target_cropped_losses_equal_the_full_image_definition():
    gt, xyxy, area, pred, proto = _case()
    opts = L.LossOptions(width_dice_alpha=1.0, orient_proto_weight=1.0)
    got = _loss_object(opts).single_mask_loss(gt, pred, proto, xyxy, area)
    # the definition, written plainly over the whole prototype grid for every anchor
    logits = torch.einsum("in,nhw->ihw", pred, proto)
    bce = F.binary_cross_entropy_with_logits(logits, gt, reduction="none")
    want = (L.crop_mask(bce, xyxy).mean(dim=(1, 2)) / area).sum()
    inside = L.box_indicator(tuple(gt.shape), xyxy)
    prob, gin = torch.sigmoid(logits) * inside, gt * inside
    w = L.width_weights(gt, 1.0) * inside
    dice = 1 - (2 * (w * prob * gin).sum((1, 2)) + 1) / ((w * prob).sum((1, 2)) + (w * gin).sum((1, 2)) + 1)
    k = L.oriented_line_kernels(8)
    rp, rg = F.conv2d(prob[:, None], k, padding=4), F.conv2d(gin[:, None], k, padding=4)
    orient = ((rp - rg).abs() * inside[:, None]).sum((1, 2, 3)) / (inside.sum((1, 2)).clamp(min=1) * 8)
    want = want + dice.sum() + (orient / area.clamp(min=1e-3) ** 0.5).sum()
    assert got.item() == pytest.approx(want.item(), rel=1e-5)


def test_presence_target_sets_assigned_scores_to_one():
    def assigner(*a, **k):
        scores = torch.tensor([[[0.0], [0.12], [0.4]]])
        return None, None, scores, scores[..., 0] > 0, None
    _, _, scores, fg, _ = L._PresenceAssigner(assigner)()
    assert scores.flatten().tolist() == [0.0, 1.0, 1.0]
    assert fg.flatten().tolist() == [False, True, True]


def test_camera_colour_augmentation_changes_colours_not_geometry():
    import numpy as np
    img = np.full((64, 96, 3), 128, np.uint8)
    img[30:34, :] = 40                                        # a dark crack across
    out = L.RandomCameraColour(p=1.0, seed=4)({"img": img.copy()})["img"]
    assert out.shape == img.shape and out.dtype == np.uint8
    assert not np.array_equal(out, img)
    centre, corner = out[16, 48].astype(int), out[0, 0].astype(int)
    assert (corner <= centre).all()                            # vignetting darkens the corners
    assert (out[31, :, :].mean() < out[16, :, :].mean())       # the crack stays darker than the road
    assert L.RandomCameraColour(p=0.0)({"img": img})["img"] is img
