"""Cracks of a whole strip, measured tile by tile: a crack crossing tiles stays one crack.

Each tile's refined mask is measured on its core only (the overlap around it gives the
skeleton and distance transform their context), as *fragments*: one per gap-bridged
connected component. Fragments touching across a tile border (within the bridging gap),
and, with a join rule, fragments whose ends line up across a longer gap
(:mod:`vision.crack_joining`), are joined with a union-find at the end. Memory holds per fragment only sums, a
chainage profile binned every ``bin_px`` and simplified outlines, never pixels.

Given the window's grey image, widths come from its cross-profile (:mod:`vision.survey.measure`):
each fragment keeps the darkening integral per skeleton pixel and, per block of
``measure.BLOCK_PX`` strip pixels, a histogram of its profiles (observed width, centre
darkening), so the strip's blur, the crack's local depths, and so its widths, are read once the
whole run is seen and the fragments are joined.
``cells`` keep the skeleton binned in 2-D (``bin_px`` squares: centre, length, width sums) for
what needs the crack's shape: orientation, lane zone, the split at section boundaries.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vision import metrics as M
from vision.crack_joining import JoinRule, UnionFind, aligned_pairs, crack_ends
from vision.crack_measure import bridged_gap_lengths, skeleton_pixel_lengths
from vision.survey import measure as W

# cells: n, sum_u, sum_v, length, sum of profile areas (ok pixels), ok pixels, sum of dt widths (other pixels)
CELL_COLS = 7


@dataclass
class Fragment:
    area_px: int = 0
    length_px: float = 0.0
    gap_px: float = 0.0                # of length_px, the gaps the pieces are joined across
    width_sum: float = 0.0
    width_n: int = 0
    width_max: float = 0.0
    branches: int = 0
    conf_sum: float = 0.0
    u_min: int = 2 ** 62
    u_max: int = -2 ** 62
    bins: dict[int, list[float]] = field(default_factory=dict)     # bin -> [n, sum_v, sum_w, max_w, sum_a, n_ok, sum_w_other]
    outlines: list[np.ndarray] = field(default_factory=list)      # (N, 2) strip px polygons
    holes: list[np.ndarray] = field(default_factory=list)         # (N, 2) strip px, holes inside the outlines
    cells: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)   # (ub, vb) -> CELL_COLS sums
    # (bu, bv) block -> sparse profile histograms (measure.sparse_histogram) of the block's profiles
    blocks: dict[tuple[int, int], list] = field(default_factory=dict)

    def absorb(self, o: "Fragment") -> None:
        self.area_px += o.area_px
        self.length_px += o.length_px
        self.gap_px += o.gap_px
        self.width_sum += o.width_sum
        self.width_n += o.width_n
        self.width_max = max(self.width_max, o.width_max)
        self.branches += o.branches
        self.conf_sum += o.conf_sum
        self.u_min, self.u_max = min(self.u_min, o.u_min), max(self.u_max, o.u_max)
        for b, acc in o.bins.items():
            mine = self.bins.setdefault(b, [0.0] * 7)
            for i in (0, 1, 2, 4, 5, 6):
                mine[i] += acc[i]
            mine[3] = max(mine[3], acc[3])
        self.outlines.extend(o.outlines)
        self.holes.extend(o.holes)
        for k, v in o.cells.items():
            if k in self.cells:
                self.cells[k] = self.cells[k] + v
            else:
                self.cells[k] = v
        for k, parts in o.blocks.items():
            self.blocks.setdefault(k, []).extend(parts)


@dataclass
class Crack:
    id: int
    area_px: int
    length_px: float
    mean_width_px: float
    max_width_px: float
    branches: int
    confidence: float
    u_min: int
    u_max: int
    profile: np.ndarray            # (K, 4): u_px, v_px, mean width px, max width px along chainage
    outlines: list[np.ndarray]
    # (K, 4): u_px, v_px, skeleton length px, mean width px of each 2-D cell of the skeleton
    cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    depth: float = 0.0             # full relative darkening of the crack (0: width from the distance map)
    holes: list[np.ndarray] = field(default_factory=list)
    gap_px: float = 0.0            # of length_px, the gaps it is joined across (its pixels alone: length_px - gap_px)

    def measure(self) -> M.CrackMeasure:
        return M.CrackMeasure(self.id, self.area_px, self.length_px, self.mean_width_px, self.max_width_px,
                              self.branches, (self.u_min, 0, self.u_max + 1, 0))


class CrackIndex:
    def __init__(self, bin_px: int = 10, gap_px: int = 5, min_length_px: float = 20.0,
                 join: JoinRule | None = None, depth: float | None = None):
        # depth: the cracks' full relative darkening when known (a rendering of a simulator's truth);
        # None: each crack's own, read from its profiles
        self.depth = depth
        self.bin_px = max(1, int(bin_px))
        self.gap_px = gap_px
        self.min_length_px = min_length_px
        self.join = join
        self._ends: list[np.ndarray] = []          # (N, 5) per tile, strip px (see crack_ends)
        self.fragments: dict[int, Fragment] = {}
        self._borders: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self._next = 1
        self.psf_sigma_px = 0.0                    # the strip's blur read by finish() (measure.psf_sigma)

    def add_tile(self, key: tuple[int, int], u0: int, v0: int, mask: np.ndarray,
                 core: tuple[int, int, int, int], confidence: np.ndarray | None = None,
                 grey: np.ndarray | None = None, valid: np.ndarray | None = None) -> None:
        """Measure the refined ``mask`` of a window at strip (u0, v0); ``core`` = (r0, r1, c0, c1)
        is the tile itself inside the window, the only part that is counted. With the window's
        ``grey`` image (and its ``valid`` pixels) widths are read from the cross-profile."""
        r0, r1, c0, c1 = core
        m = mask.astype(bool)
        bridge = m
        if self.gap_px > 0:
            r = (self.gap_px + 1) // 2
            bridge = cv2.dilate(m.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) > 0
        n, lab_b = cv2.connectedComponents(bridge.astype(np.uint8), connectivity=8)
        ids = np.zeros(n, np.int64)
        core_lab_b = lab_b[r0:r1, c0:c1]
        present = np.unique(core_lab_b[m[r0:r1, c0:c1]])
        present = present[present > 0]
        for i in present:
            ids[i] = self._next
            self.fragments[self._next] = Fragment()
            self._next += 1
        gl_b = ids[core_lab_b]                                  # bridged labels, global ids (core)
        self._borders[key] = {"top": gl_b[0].copy(), "bottom": gl_b[-1].copy(),
                              "left": gl_b[:, 0].copy(), "right": gl_b[:, -1].copy()}
        if present.size == 0:
            return
        skel = M.skeletonize(m)
        if self.join is not None:
            ends = crack_ends(skel, np.where(skel, ids[lab_b], 0), self.join.reach_px, where=core)
            if len(ends):
                ends[:, 1] += v0
                ends[:, 2] += u0
                self._ends.append(ends)
        dist = M.distance_map(m)
        weights = M.length_weights(skel)
        nb = M.neighbour_count(skel)
        sl = (slice(r0, r1), slice(c0, c1))
        mc, sk, d, w, nbc = m[sl], skel[sl], dist[sl], weights[sl], nb[sl]
        gl = np.where(mc, gl_b, 0)
        conf = confidence[sl] if confidence is not None else np.zeros(mc.shape, np.float32)
        ys, xs = np.nonzero(mc)
        lab = gl[ys, xs]
        us = xs + u0 + c0
        self._accumulate(lab, "area_px", np.ones(lab.size))
        self._accumulate(lab, "conf_sum", conf[ys, xs])
        for f_id, umin, umax in zip(*_group_minmax(lab, us)):
            f = self.fragments[f_id]
            f.u_min, f.u_max = min(f.u_min, umin), max(f.u_max, umax)
        sy, sx = np.nonzero(sk)
        slab = gl[sy, sx]
        length = skeleton_pixel_lengths(w[sy, sx], d[sy, sx], nbc[sy, sx])     # the one definition
        # and the gaps it is joined across (the whole window's pieces; each gap on the end it starts from)
        gaps = bridged_gap_lengths(m, skel, dist, self.gap_px)[sy + r0, sx + c0]
        length = length + gaps
        self._accumulate(slab, "gap_px", gaps)
        widths = np.maximum(2 * d[sy, sx] - 1, 1.0)
        if grey is not None:
            pr = W.cross_profiles(grey, dist, skel, sy + r0, sx + c0, valid)
            area_ok, ok = np.where(pr.ok, pr.area_px, 0.0), pr.ok.astype(np.float64)
            bk = np.stack([slab, (sx + u0 + c0) // W.BLOCK_PX, (sy + v0 + r0) // W.BLOCK_PX], 1)[pr.ok]
            if len(bk):
                uk, inv = np.unique(bk, axis=0, return_inverse=True)
                inv = inv.ravel()
                a_ok, p_ok = pr.area_px[pr.ok], pr.peak[pr.ok]
                for i, (f_id, bu, bv) in enumerate(uk.tolist()):
                    sel = inv == i
                    self.fragments[int(f_id)].blocks.setdefault((bu, bv), []).append(
                        W.sparse_histogram(a_ok[sel], p_ok[sel]))
        else:
            area_ok, ok = np.zeros(slab.size), np.zeros(slab.size)
        w_other = widths * (1.0 - ok)
        self._accumulate(slab, "length_px", length)
        self._accumulate(slab, "width_sum", widths)
        self._accumulate(slab, "width_n", np.ones(slab.size))
        for f_id, _, wmax in zip(*_group_minmax(slab, widths)):
            self.fragments[f_id].width_max = max(self.fragments[f_id].width_max, float(wmax))
        su = sx + u0 + c0
        sv = sy + v0 + r0
        bins = su // self.bin_px
        for (f_id, b), n_, vsum, wsum, wmax, asum, nok, wo in _group_bins(slab, bins, sv, widths, area_ok, ok, w_other):
            acc = self.fragments[f_id].bins.setdefault(int(b), [0.0] * 7)
            acc[0] += n_
            acc[1] += vsum
            acc[2] += wsum
            acc[3] = max(acc[3], wmax)
            acc[4] += asum
            acc[5] += nok
            acc[6] += wo
        cols = np.stack([np.ones(slab.size), su, sv, length, area_ok, ok, w_other], 1)
        keys = np.stack([slab, su // self.bin_px, sv // self.bin_px], 1)
        for (f_id, ub, vb), sums in _group_sums(keys, cols):
            cells = self.fragments[f_id].cells
            cells[(ub, vb)] = cells[(ub, vb)] + sums if (ub, vb) in cells else sums
        junction = (sk & (nbc >= 3)).astype(np.uint8)
        if junction.any():
            nj, jl = cv2.connectedComponents(junction, connectivity=8)
            jy, jx = np.nonzero(jl)
            first = {}
            for lbl, y, x in zip(jl[jy, jx], jy, jx):
                first.setdefault(int(lbl), gl[y, x])
            for f_id in first.values():
                if f_id:
                    self.fragments[int(f_id)].branches += 1
        for f_id in np.unique(lab):
            part = (gl == f_id).astype(np.uint8)
            # two levels: outer boundaries and the holes inside them (kept as holes in the polygons)
            contours, hier = cv2.findContours(part, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
            for c, h in zip(contours, hier[0] if hier is not None else []):
                c = cv2.approxPolyDP(c, 0.7, True).reshape(-1, 2)
                if len(c) >= 3:
                    f = self.fragments[int(f_id)]
                    (f.outlines if h[3] < 0 else f.holes).append(c + np.array([u0 + c0, v0 + r0]))

    def _accumulate(self, lab: np.ndarray, attr: str, values: np.ndarray) -> None:
        if lab.size == 0:
            return
        u, inv = np.unique(lab, return_inverse=True)
        sums = np.bincount(inv, weights=values)
        for f_id, s in zip(u, sums):
            f = self.fragments[int(f_id)]
            setattr(f, attr, type(getattr(f, attr))(getattr(f, attr) + s))

    def _join_borders(self) -> UnionFind:
        uf = UnionFind()
        for (tu, tv), b in self._borders.items():
            for other, mine_side, their_side in (((tu + 1, tv), "right", "left"), ((tu, tv + 1), "bottom", "top")):
                o = self._borders.get(other)
                if o is None:
                    continue
                a, c = b[mine_side], o[their_side]
                for shift in (-1, 0, 1):                          # 8-connectivity across the border
                    aa = a[max(shift, 0): len(a) + min(shift, 0)]
                    cc = c[max(-shift, 0): len(c) + min(-shift, 0)]
                    for x, y in set(zip(aa[(aa > 0) & (cc > 0)].tolist(), cc[(aa > 0) & (cc > 0)].tolist())):
                        uf.union(x, y)
            for other, mine, theirs in (((tu + 1, tv + 1), ("bottom", -1), ("top", 0)),
                                        ((tu + 1, tv - 1), ("top", -1), ("bottom", 0))):
                o = self._borders.get(other)
                if o is not None and b[mine[0]][mine[1]] > 0 and o[theirs[0]][theirs[1]] > 0:
                    uf.union(int(b[mine[0]][mine[1]]), int(o[theirs[0]][theirs[1]]))
        return uf

    def finish(self) -> list[Crack]:
        """Cracks joined across tiles, shorter ones dropped, numbered along chainage."""
        uf = self._join_borders()
        if self.join is not None and self._ends:
            for a, b in aligned_pairs(np.concatenate(self._ends), self.join):
                uf.union(a, b)
        merged: dict[int, Fragment] = {}
        for f_id, f in self.fragments.items():
            if f.area_px == 0:
                continue
            root = uf.find(f_id)
            if root in merged:
                merged[root].absorb(f)
            else:
                merged[root] = f
        cracks = []
        # the strip's blur from every profile of the run, then each crack's depth per block
        # (vision.survey.measure): its own, its neighbours', the crack's, the run's typical depth
        block_h = {r: {k: W.dense_histogram(v) for k, v in f.blocks.items()} for r, f in merged.items()}
        crack_h = {r: sum(bh.values()) for r, bh in block_h.items() if bh}
        sigma = W.psf_sigma(sum(crack_h.values()) if crack_h else None)
        self.psf_sigma_px = sigma
        run_depth = W.run_depth(list(crack_h.values()), sigma)
        for root, f in sorted(merged.items(), key=lambda kv: kv[1].u_min):
            if f.length_px < self.min_length_px:
                continue
            depth = W.crack_depth(crack_h[root], run_depth, sigma) if root in crack_h else 0.0
            if self.depth is not None and root in crack_h:
                depth = self.depth
            if depth > 0:
                blk_d = _block_depths(block_h[root], depth, sigma) if self.depth is None else {}
                bd = lambda c: blk_d.get((int(np.floor(c[1] / c[0])) // W.BLOCK_PX, int(np.floor(c[2] / c[0])) // W.BLOCK_PX), depth)
                # widths from the cross-profile where it was readable, the distance map elsewhere
                cell_w = lambda c: (c[4] / bd(c) + c[6]) / c[0]
                by_u: dict[int, list[float]] = {}
                for (ub, _), c in f.cells.items():
                    acc = by_u.setdefault(ub, [0.0, 0.0, 0.0])
                    acc[0] += c[0]
                    acc[1] += c[2]
                    acc[2] += c[4] / bd(c) + c[6]
                prof = np.array([[(b + 0.5) * self.bin_px, acc[1] / acc[0], acc[2] / acc[0], acc[2] / acc[0]]
                                 for b, acc in sorted(by_u.items())]).reshape(-1, 4)
                n_all = sum(acc[0] for acc in by_u.values())
                mean_w = sum(acc[2] for acc in by_u.values()) / max(n_all, 1)
                max_w = float(prof[:, 2].max()) if len(prof) else 0.0
            else:
                prof = np.array([[(b + 0.5) * self.bin_px, acc[1] / acc[0], acc[2] / acc[0], acc[3]]
                                 for b, acc in sorted(f.bins.items())]).reshape(-1, 4)
                cell_w = _dt_cell_width
                mean_w, max_w = f.width_sum / max(f.width_n, 1), f.width_max
            cells = np.array([[c[1] / c[0], c[2] / c[0], c[3], cell_w(c)]
                              for _, c in sorted(f.cells.items())]).reshape(-1, 4)
            cracks.append(Crack(len(cracks) + 1, f.area_px, f.length_px, mean_w, max_w, f.branches,
                                f.conf_sum / max(f.area_px, 1), f.u_min, f.u_max, prof, f.outlines, cells, depth, f.holes, f.gap_px))
        return cracks


def _block_depths(hists: dict, crack_depth: float, sigma_px: float) -> dict:
    """Depth per block of one crack: the block's own resolved profiles, else the 3 x 3 blocks
    around it pooled, else (absent from the result) the crack's ``crack_depth``."""
    out = {}
    for (bu, bv), h in hists.items():
        d, n = W.deblurred_depth(h, sigma_px)
        if n < W.MIN_WIDE:
            near = [hists[(bu + i, bv + j)] for i in (-1, 0, 1) for j in (-1, 0, 1) if (bu + i, bv + j) in hists]
            d, n = W.deblurred_depth(sum(near), sigma_px)
        if n >= W.MIN_WIDE:
            out[(bu, bv)] = d
    return out


def _group_minmax(lab: np.ndarray, values: np.ndarray):
    if lab.size == 0:
        return [], [], []
    order = np.argsort(lab, kind="stable")
    l, v = lab[order], values[order]
    starts = np.r_[0, np.nonzero(np.diff(l))[0] + 1]
    return l[starts].tolist(), np.minimum.reduceat(v, starts).tolist(), np.maximum.reduceat(v, starts).tolist()


def _group_bins(lab, bins, v, w, *more):
    if lab.size == 0:
        return []
    keys = np.stack([lab, bins], 1)
    uk, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = np.bincount(inv)
    vs = np.bincount(inv, weights=v)
    ws = np.bincount(inv, weights=w)
    wm = np.zeros(len(uk))
    np.maximum.at(wm, inv, w)
    extra = [np.bincount(inv, weights=m, minlength=len(uk)) for m in more]
    return [((int(k[0]), int(k[1])), float(n[i]), float(vs[i]), float(ws[i]), float(wm[i]), *(float(e[i]) for e in extra))
            for i, k in enumerate(uk)]


def _group_sums(keys: np.ndarray, cols: np.ndarray):
    """Column sums of ``cols`` grouped by the rows of integer ``keys``: [(key tuple, sums row)]."""
    if keys.size == 0:
        return []
    uk, inv = np.unique(keys.astype(np.int64), axis=0, return_inverse=True)
    inv = inv.ravel()
    sums = np.stack([np.bincount(inv, weights=cols[:, j], minlength=len(uk)) for j in range(cols.shape[1])], 1)
    return [(tuple(int(x) for x in k), sums[i]) for i, k in enumerate(uk)]


def _dt_cell_width(c: np.ndarray) -> float:
    # no depth known for the crack: the distance-map width is the one there is (stored for non-profile pixels)
    return float(c[6] / c[0]) if c[0] else 0.0
