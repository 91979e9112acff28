"""Joining the fragments of one logical crack across gaps.

A real crack seen by a detector (or drawn by an annotator) breaks where it fades under dirt,
a shadow or a worn patch: the pieces line up, end to end, with gaps of a few centimetres. A
pavement engineer counts such a run as one crack. Two fragments are joined when an end of one
and an end of the other are within ``gap_px`` and both ends point at each other (each end's
outward direction within ``max_angle_deg`` of the line joining them). Ends closer than
``touch_px`` are joined whatever their directions (the plain bridging of :mod:`vision.metrics`).

Ends are skeleton pixels with one neighbour; an end's outward direction is the end minus the mean
of its fragment's skeleton pixels within ``reach_px``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vision.metrics import neighbour_count


@dataclass(frozen=True)
class JoinRule:
    gap_px: float = 40.0          # largest gap bridged between aligned ends
    max_angle_deg: float = 35.0   # each end must point at the other within this angle
    touch_px: float = 5.0         # ends this close are joined regardless of direction
    reach_px: int = 8             # skeleton neighbourhood that sets an end's direction


def crack_ends(skel: np.ndarray, labels: np.ndarray, reach_px: int = 8,
               where: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """(N, 5) float array of ends: label, row, col, d_row, d_col (unit outward direction).

    ``labels`` gives each skeleton pixel its fragment (0 = none). ``where`` = (r0, r1, c0, c1)
    keeps only the ends inside that window (the core of a tile); directions still use the
    whole skeleton, so an end is never invented where a window cuts a crack.
    """
    s = skel.astype(bool)
    ys, xs = np.nonzero(neighbour_count(s) == 1)
    if where is not None:
        r0, r1, c0, c1 = where
        keep = (ys >= r0) & (ys < r1) & (xs >= c0) & (xs < c1)
        ys, xs = ys[keep], xs[keep]
    out = []
    h, w = s.shape
    for y, x in zip(ys.tolist(), xs.tolist()):
        lab = labels[y, x]
        if lab == 0:
            continue
        y0, y1, x0, x1 = max(0, y - reach_px), min(h, y + reach_px + 1), max(0, x - reach_px), min(w, x + reach_px + 1)
        win = s[y0:y1, x0:x1] & (labels[y0:y1, x0:x1] == lab)
        wy, wx = np.nonzero(win)
        dy, dx = y - (wy.mean() + y0), x - (wx.mean() + x0)
        n = math.hypot(dy, dx)
        if n < 1e-6:
            continue
        out.append((float(lab), float(y), float(x), dy / n, dx / n))
    return np.array(out, np.float64).reshape(-1, 5)


def aligned_pairs(ends: np.ndarray, rule: JoinRule = JoinRule()) -> list[tuple[int, int]]:
    """Label pairs (a, b), a != b, whose ends satisfy ``rule`` (ends from :func:`crack_ends`,
    any coordinates as long as all share them). Bucketed by ``gap_px``: linear in the ends."""
    if len(ends) < 2:
        return []
    cell = max(rule.gap_px, rule.touch_px, 1.0)
    buckets: dict[tuple[int, int], list[int]] = {}
    keys = np.floor(ends[:, 1:3] / cell).astype(np.int64)
    for i, (ky, kx) in enumerate(keys.tolist()):
        buckets.setdefault((ky, kx), []).append(i)
    cos_max = math.cos(math.radians(rule.max_angle_deg))
    pairs: set[tuple[int, int]] = set()
    for (ky, kx), members in buckets.items():
        near = [j for dy in (-1, 0, 1) for dx in (-1, 0, 1) for j in buckets.get((ky + dy, kx + dx), ())]
        cand = ends[near]
        for i in members:
            e = ends[i]
            d = cand[:, 1:3] - e[1:3]
            dist = np.hypot(d[:, 0], d[:, 1])
            other = cand[:, 0] != e[0]
            with np.errstate(invalid="ignore", divide="ignore"):
                u = d / dist[:, None]
            cos_a = u @ e[3:5]                          # this end points at the other
            cos_b = -(u * cand[:, 3:5]).sum(1)           # the other end points back
            ok = other & ((dist <= rule.touch_px) |
                          ((dist <= rule.gap_px) & (cos_a >= cos_max) & (cos_b >= cos_max)))
            for lab in cand[ok, 0].tolist():
                a, b = int(e[0]), int(lab)
                pairs.add((min(a, b), max(a, b)))
    return sorted(pairs)


class UnionFind:
    """Disjoint sets of integer labels; a set is named by its smallest label."""

    def __init__(self) -> None:
        self.parent: dict[int, int] = {}

    def find(self, a: int) -> int:
        self.parent.setdefault(a, a)
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def join_labels(labels: np.ndarray, pairs: list[tuple[int, int]]) -> np.ndarray:
    """Relabel so joined fragments share the smallest label of their group (0 stays 0)."""
    if not pairs:
        return labels
    uf = UnionFind()
    for a, b in pairs:
        uf.union(a, b)
    roots = np.array([uf.find(i) for i in range(int(labels.max()) + 1)])
    return roots[labels]
