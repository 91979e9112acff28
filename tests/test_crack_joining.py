"""Fragments of one crack across gaps: joined when their ends line up, kept apart otherwise."""
import cv2
import numpy as np

from vision import metrics as M
from vision.crack_joining import JoinRule, aligned_pairs, crack_ends


def line(mask, p, q, width=3):
    cv2.line(mask, p, q, 1, width)
    return mask


def test_collinear_pieces_across_a_30px_gap_are_one_crack():
    m = np.zeros((200, 600), np.uint8)
    line(m, (20, 100), (250, 110))
    line(m, (280, 111), (560, 125))       # same direction, 30 px gap
    assert M.logical_crack_count(m, gap_px=5) == 2
    assert M.logical_crack_count(m, gap_px=5, join=JoinRule(gap_px=40)) == 1
    assert M.logical_crack_count(m, gap_px=5, join=JoinRule(gap_px=20)) == 2


def test_parallel_or_side_by_side_cracks_stay_apart():
    m = np.zeros((200, 600), np.uint8)
    line(m, (20, 60), (560, 60))
    line(m, (20, 90), (560, 90))          # parallel, 30 px apart: ends do not point at each other
    assert M.logical_crack_count(m, gap_px=5, join=JoinRule(gap_px=40)) == 2
    t = np.zeros((200, 600), np.uint8)
    line(t, (20, 100), (250, 100))
    line(t, (280, 20), (280, 180))        # a crossing one 30 px beyond the end: not aligned
    assert M.logical_crack_count(t, gap_px=5, join=JoinRule(gap_px=40)) == 2


def test_end_directions_point_outwards():
    m = line(np.zeros((100, 200), np.uint8), (20, 50), (180, 50))
    skel = M.skeletonize(m > 0)
    ends = crack_ends(skel, skel.astype(np.int32))
    assert len(ends) == 2
    left, right = sorted(ends.tolist(), key=lambda e: e[2])
    assert left[4] < -0.9 and right[4] > 0.9          # d_col: left end points left, right end right
    assert aligned_pairs(ends) == []                   # one fragment never pairs with itself


def _index_cracks(join):
    from vision.hfr.crack_index import CrackIndex
    strip = np.zeros((256, 512), np.uint8)
    line(strip, (20, 120), (240, 126))       # ends 30 px before the tile border at u = 256 ...
    line(strip, (270, 127), (500, 133))      # ... and the next piece starts 14 px after it
    idx = CrackIndex(bin_px=10, gap_px=5, min_length_px=20, join=join)
    for tu in (0, 1):
        idx.add_tile((tu, 0), tu * 256, 0, strip[:, tu * 256:(tu + 1) * 256] > 0, (0, 256, 0, 256))
    return idx.finish()


def test_crack_index_joins_aligned_pieces_across_a_tile_border():
    assert len(_index_cracks(None)) == 2
    cracks = _index_cracks(JoinRule(gap_px=40))
    assert len(cracks) == 1
    assert cracks[0].length_px > 440
