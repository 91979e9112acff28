"""Survey benchmark: rover-hfr's lengths, widths, counts, classes and sections on a simulated run,
against the same computed from the simulator's truth (its crack mask and synthetic crack list).

    .venv/bin/python -m bench.bench_survey --length 30 [--bundle DIR] [--reuse]

Renders a drive (synthetic crack widths 0.5-15 mm, the shipped photographs as surfaces), stitches
it and runs rover-hfr with the shipped detector, unless ``--bundle`` names one already rendered
(``--reuse`` also keeps its ``hfr/``). The truth is measured by the same code under the same rule
(vision.hfr.crack_index, vision.survey) on the simulator's mask over the strip's lateral band, with
widths from the true coverage: the synthetic cracks repainted from ``sim/cracks.json`` at their
exact widths (vision.survey.measure on an unblurred image of known depth), the photographs' cracks
from their masks. Detected and true cracks are paired through their skeleton cells (10 mm, within
``--match-mm``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from vision.hfr.crack_index import CrackIndex
from vision.survey.classify import classify_cracks
from vision.survey.config import SurveyConfig, load_survey_config
from vision.survey.sections import Coverage, section_edges, summarise

TILE = 1024
OV = 64
DEPTH = 0.5            # the truth image: road 200, crack 100 (relative darkening 0.5 at full coverage)


# a road a survey would rate: no long synthetic cracks, few photograph cracks kept (densities
# of a few to a few tens of m per 100 m2 of strip, inside the D6433 curves; the default road carries 440-830)
SPARSE = {"longitudinal_cracks": 0, "photo_crack_share": 0.02}


def road_overrides(seed: int | None = None, sparse: bool = False) -> dict:
    road = {"crack_width_mm": [0.5, 15.0], "longitudinal_cracks": 4}
    if sparse:
        road.update(SPARSE)
    if seed is not None:
        road["seed"] = seed
    return road


def render(out: Path, length_m: float, seed: int | None = None, sparse: bool = False) -> None:
    from drivers.sim.offline import render_bundle
    from core.config import load_config
    from vision.cli import stitch_bundle
    cfg = load_config(None, {"sim": {"road": {"length_m": length_m + 3, **road_overrides(seed, sparse)}}})
    render_bundle(cfg, out, length_m)
    stitch_bundle(out, progress=False)


def truth_cracks(bundle: Path, cfg: SurveyConfig):
    """The simulator's cracks over the surveyed strip (the pixels some frame saw), joined and
    measured by rover-hfr's own code.

    Widths: a synthetic crack's from its exact painted coverage (``sim/cracks.json``) on an image of
    known depth; a photograph's crack from its dark trace on the simulator's ground texture (the
    ground the camera looks at: 1 mm/px, no camera blur, noise or stitching), read by the same
    cross-profile measure. A photograph's CrackForest mask is thinner than that trace (the simulator
    itself removes a crack by its mask grown 4 px plus the dark pixels 12 px around it,
    drivers/sim/road.py), so the mask's own width (kept as ``mask_width_mm``) is not the crack's."""
    import math
    import cv2
    from drivers.sim.cracks import Crack as SimCrack, paint_cracks
    from drivers.sim.truth import load_truth
    from vision.strip_store import StripStore
    truth = load_truth(bundle / "sim")
    store = StripStore.open(bundle)
    u0, v0, u1, v1 = store.extent
    xy0, xy1 = store.pixel_to_run(np.array([[u0, v0], [u1, v1]], np.float64))
    x0, x1 = max(xy0[0], truth.x_range_m[0]), min(xy1[0], truth.x_range_m[1])
    tex, mask = truth.texture(x0, x1)
    r_mm = truth.meta["resolution_mm"]
    r = r_mm / 1000
    tv = truth.ground_to_texture_px(np.array([[x0, xy0[1]], [x0, xy1[1]]]), x0)[:, 1]
    b0, b1 = int(max(tv.min(), 0)), int(min(tv.max(), mask.shape[0]))
    c0 = int(math.floor((x0 - truth.meta["x_start_m"]) / r + 1e-9))
    xs0 = truth.meta["x_start_m"] + c0 * r
    half_w = truth.meta["width_m"] / 2
    sims = [SimCrack(np.array(c["xy_m"]), np.array(c["width_mm"]), c["depth"], c["parent"]) for c in truth.cracks]
    cover, _, _ = paint_cracks(sims, xs0, half_w, r_mm, mask.shape)
    cov = np.maximum(cover, mask & (cover < 0.05))          # photo cracks: their mask; synthetic: true coverage
    m, cov, cover = mask[b0:b1], cov[b0:b1], cover[b0:b1]
    grey = (200.0 * (1.0 - DEPTH * cov)).astype(np.float32)
    ground = cv2.cvtColor(tex[b0:b1], cv2.COLOR_BGR2GRAY).astype(np.float32)
    h, w = m.shape
    # the surveyed strip on the truth grid: a truth pixel counts where the strip holds data
    _, strip_valid = store.read_region(u0, v0, u1, v1)
    cols = xs0 + (np.arange(w) + 0.5) * r
    rows = half_w - (np.arange(h) + b0 + 0.5) * r
    uc = store.run_to_pixel(np.stack([cols, np.zeros(w)], 1))[:, 0]
    scale = np.interp(uc, store.mapping.knots_u, store.mapping.knots_scale)      # as RunMapping.run_to_pixel
    vi = np.round(-rows[:, None] / (store.mm_per_px / 1000 * scale[None, :])).astype(np.int64) - v0
    ui = np.broadcast_to(np.round(uc).astype(np.int64) - u0, vi.shape)
    inside = (vi >= 0) & (vi < strip_valid.shape[0]) & (ui >= 0) & (ui < strip_valid.shape[1])
    seen = np.zeros((h, w), bool)
    seen[inside] = strip_valid[vi[inside], ui[inside]]
    m = m & seen
    # a cell's centre (the mean of its skeleton pixels) can sit a pixel off a thin curved crack:
    # synthetic where the painted coverage is within 2 px
    near_syn = cv2.dilate(cover, np.ones((5, 5), np.uint8)) > 0.2
    gap = round(cfg.crack_rule.join_gap_mm / r_mm)
    known = CrackIndex(bin_px=round(10 / r_mm), gap_px=gap, min_length_px=0, depth=DEPTH)
    trace = CrackIndex(bin_px=round(10 / r_mm), gap_px=gap, min_length_px=0)
    for tu in range(0, (w + TILE - 1) // TILE):
        a, bcol = tu * TILE - OV, (tu + 1) * TILE + OV
        aa, bb = max(a, 0), min(bcol, w)
        win = np.zeros((h + 2 * OV, TILE + 2 * OV), bool)
        win[OV:OV + h, aa - a:bb - a] = m[:, aa:bb]
        core = (OV, OV + h, OV, OV + min(TILE, w - tu * TILE))
        photo = np.zeros_like(win)
        photo[OV:OV + h, aa - a:bb - a] = m[:, aa:bb] & ~near_syn[:, aa:bb]
        for idx, img, mk in ((known, grey, win), (trace, ground, photo)):
            gw = np.full(win.shape, 200.0, np.float32)
            gw[OV:OV + h, aa - a:bb - a] = img[:, aa:bb]
            idx.add_tile((tu, 0), a, -OV, mk, core, None, gw, None)
    to_run = lambda uv: np.stack([xs0 + (np.asarray(uv, float).reshape(-1, 2)[:, 0] + 0.5) * r,
                                  half_w - (np.asarray(uv, float).reshape(-1, 2)[:, 1] + b0 + 0.5) * r], 1)
    cracks = _photo_widths_from_trace(known.finish(), trace.finish(), near_syn)
    for c in cracks:
        c.confidence = 1.0          # a true crack is no speck, however short
    return cracks, to_run, r_mm, (x0, x1)


def _photo_widths_from_trace(known: list, trace: list, near_syn: np.ndarray) -> list:
    """The cracks of the known-depth rendering, their photograph cells' widths taken from the
    photograph cracks measured alone on the ground texture (each at its own depth: a photograph
    crack joined to a synthetic one is fainter than it): the nearest such cell within 7 px."""
    tc = np.concatenate([t.cells for t in trace if t.depth > 0 and len(t.cells)]) if trace else np.zeros((0, 4))
    g = _grid(tc, 7.0) if len(tc) else {}
    for c in known:
        u = np.clip(np.round(c.cells[:, 0]).astype(int), 0, near_syn.shape[1] - 1)
        v = np.clip(np.round(c.cells[:, 1]).astype(int), 0, near_syn.shape[0] - 1)
        syn = near_syn[v, u]
        L = c.cells[:, 2]
        c.synthetic = bool(len(syn) and np.average(syn, weights=L + 1e-9) >= 0.5)
        c.synthetic_length_px = float(L[syn].sum())
        c.mask_width_px = c.mean_width_px            # the old truth: the photograph's mask at known depth
        cells = c.cells.copy()
        for k in np.nonzero(~syn)[0]:
            x, y = cells[k, :2]
            best = _nearest(g, tc, x, y, 7.0)
            if best >= 0:
                cells[k, 3] = tc[best, 3]
        if L.sum() > 0:
            # the crack's mean moves by its photograph cells' change (the mean itself stays the
            # measure's own, over skeleton pixels)
            c.mean_width_px += float(((cells[:, 3] - c.cells[:, 3]) * L).sum() / L.sum())
            if (~syn).any():
                c.max_width_px = max(c.max_width_px if syn.any() else 0.0, float(cells[~syn, 3].max()))
        c.cells = cells
    return known


def _grid(cells: np.ndarray, size: float) -> dict:
    g: dict = {}
    for i, (x, y) in enumerate(cells[:, :2]):
        g.setdefault((int(x // size), int(y // size)), []).append(i)
    return g


def _nearest(g: dict, pts: np.ndarray, x: float, y: float, size: float) -> int:
    """Index of the point of ``pts`` (gridded by ``_grid(pts, size)``) nearest (x, y) within
    ``size``, -1 when none (a tie goes to the last one found)."""
    gx, gy = int(x // size), int(y // size)
    best, bd = -1, size
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for j in g.get((gx + dx, gy + dy), ()):
                d = float(np.hypot(pts[j, 0] - x, pts[j, 1] - y))
                if d <= bd:
                    best, bd = j, d
    return best


def strip_psf(bundle: Path, patch_px: int = 96, margin_px: int = 24) -> dict:
    """The strip's blur against the simulator's ground (1 mm/px, before the camera): per 96 px patch
    (every metre, five lateral positions), the Gaussian sigma (along and across travel, 0-3 px in
    0.2 px steps) that maps the ground best onto the strip (normalised cross-correlation over
    +-24 px of offset, so the stitch's drift does not matter). What vision.survey.measure reads from
    the strip itself (its hairlines) can be checked against it."""
    import cv2
    from drivers.sim.truth import load_truth
    from vision.strip_store import StripStore
    truth = load_truth(bundle / "sim")
    store = StripStore.open(bundle)
    _, _, u1, _ = store.extent
    x_end = float(store.pixel_to_run(np.array([[u1, 0.0]]))[0, 0])
    sig = np.arange(0, 3.01, 0.2)
    P, Mg = patch_px, margin_px
    got = []
    for x in np.arange(1.5, x_end - 1.0, 1.0):
        tex, _ = truth.texture(x - 0.2, x + 0.2)
        g = cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY).astype(np.float32)
        for y in (-0.3, -0.15, 0.0, 0.15, 0.3):
            u, v = np.round(store.run_to_pixel(np.array([[x, y]]))[0]).astype(int)
            s, val = store.read_region(u - P // 2, v - P // 2, u + P // 2, v + P // 2)
            s = cv2.cvtColor(s, cv2.COLOR_BGR2GRAY).astype(np.float32)
            gu, gv = np.round(truth.ground_to_texture_px(np.array([[x, y]]), x - 0.2)[0]).astype(int)
            gp = g[gv - P // 2 - Mg: gv + P // 2 + Mg, gu - P // 2 - Mg: gu + P // 2 + Mg]
            if not val.all() or s.std() < 4 or gp.shape != (P + 2 * Mg, P + 2 * Mg):
                continue
            ncc = np.array([[cv2.matchTemplate(gp if sx == sy == 0 else cv2.GaussianBlur(gp, (0, 0), max(sx, 1e-3), sigmaY=max(sy, 1e-3)),
                                               s, cv2.TM_CCOEFF_NORMED).max() for sy in sig] for sx in sig])
            i, j = np.unravel_index(np.argmax(ncc), ncc.shape)
            got.append((sig[i], sig[j], ncc.max()))
    if not got:
        return {"patches": 0}
    a = np.array(got)
    return {"patches": len(a), "sigma_along_px_median": round(float(np.median(a[:, 0])), 2),
            "sigma_across_px_median": round(float(np.median(a[:, 1])), 2),
            "sigma_across_px_q10_q90": [round(float(v), 2) for v in np.quantile(a[:, 1], [0.1, 0.9])],
            "ncc_median": round(float(np.median(a[:, 2])), 3)}


def register(true_recs, det_recs, window_m: float = 1.0, reach_m: float = 0.03, rounds: int = 3) -> dict:
    """Shift the true cracks' cells onto the strip, one rigid shift per ``window_m`` of chainage.

    The strip's run frame drifts from the simulator's world by the stitch's error (laterally up to
    12 mm by 30 m on the default road, 33 mm on seed 11): matching at 10 mm in the world frame then
    calls a crack the rover traced exactly "missed" (bench_stitch measures that drift; this bench
    measures the survey). Per window: the median offset from each true cell to its nearest
    detected cell within ``reach_m``, where 20 or more have one; windows without take their
    neighbours'; ``rounds`` times, each from the last one's shift (an offset near ``reach_m`` is
    first read short). Chainage errors are still read on the unshifted truth. Returns the shifts (mm)."""
    cells = [c for r in det_recs if r.counted for c in r.cells[:, :2]]
    det = np.array(cells).reshape(-1, 2)
    allx = np.concatenate([t.cells[:, 0] for t in true_recs]) if true_recs else np.zeros(0)
    if not len(allx) or not len(det):
        return {"windows": 0}
    g = _grid(det, reach_m)
    edges = np.arange(allx.min(), allx.max() + window_m, window_m)
    for t in true_recs:
        t.cells_world = t.cells.copy()
    total = None
    for _ in range(rounds):
        acc: dict[int, list] = {}
        for t in true_recs:
            for x, y in t.cells[:, :2]:
                best = _nearest(g, det, x, y, reach_m)
                if best >= 0:
                    acc.setdefault(int((x - edges[0]) // window_m), []).append(det[best] - (x, y))
        have = sorted(k for k, v in acc.items() if len(v) >= 20)
        if not have:
            break
        mid = np.array([edges[0] + (k + 0.5) * window_m for k in have])
        sh = np.array([np.median(np.array(acc[k]), axis=0) for k in have])
        for t in true_recs:
            xw = t.cells_world[:, 0]
            t.cells = t.cells.copy()
            t.cells[:, 0] += np.interp(xw, mid, sh[:, 0])
            t.cells[:, 1] += np.interp(xw, mid, sh[:, 1])
        step = (mid, sh)
        total = step if total is None else (mid, np.column_stack([np.interp(mid, *[total[0], total[1][:, 0]]),
                                                                   np.interp(mid, *[total[0], total[1][:, 1]])]) + sh)
    if total is None:
        return {"windows": 0}
    mid, sh = total
    mag = np.hypot(sh[:, 0], sh[:, 1]) * 1000
    return {"window_m": window_m, "windows": len(mid), "rounds": rounds, "median_mm": round(float(np.median(mag)), 1),
            "max_mm": round(float(mag.max()), 1),
            "lateral_mm_by_window": [round(float(v) * 1000, 1) for v in sh[:, 1]]}


def match(true_recs, det_recs, match_m: float) -> list[tuple[int, int, int]]:
    """(true record index, true cell index, detected record index or -1) for every true cell."""
    cells = [(j, k, c) for j, r in enumerate(det_recs) if r.counted for k, c in enumerate(r.cells)]
    det = np.array([c[2][:2] for c in cells]).reshape(-1, 2)
    owner = np.array([c[0] for c in cells], int)
    g = _grid(det, match_m) if len(det) else {}
    out = []
    for i, t in enumerate(true_recs):
        if not t.counted:
            continue
        for k, (x, y) in enumerate(t.cells[:, :2]):
            best = _nearest(g, det, x, y, match_m)
            out.append((i, k, int(owner[best]) if best >= 0 else -1))
    return out


def compare(true_recs, det_recs, pairs, true_secs, det_secs) -> dict:
    tl = sum(r.length_m for r in true_recs if r.counted)
    dl = sum(r.length_m for r in det_recs if r.counted)
    wmean = lambda recs: sum(r.mean_width_mm * r.length_m for r in recs if r.counted) / max(sum(r.length_m for r in recs if r.counted), 1e-9)
    res = {"truth": {"count": sum(r.counted for r in true_recs), "total_length_m": round(tl, 3),
                     "mean_width_mm": round(wmean(true_recs), 3)},
           "rover": {"count": sum(r.counted for r in det_recs), "total_length_m": round(dl, 3),
                     "mean_width_mm": round(wmean(det_recs), 3)}}
    res["rover"]["count_confirmed"] = sum(r.counted and r.confirmed for r in det_recs)
    res["length_error_pct"] = round(100 * (dl - tl) / max(tl, 1e-9), 1)
    res["mean_width_error_mm"] = round(res["rover"]["mean_width_mm"] - res["truth"]["mean_width_mm"], 3)
    res["count_error_pct"] = round(100 * (res["rover"]["count"] - res["truth"]["count"]) / max(res["truth"]["count"], 1), 1)
    # per true crack: the detected crack holding most of its matched cells
    by_true: dict[int, list] = {}
    for i, k, j in pairs:
        by_true.setdefault(i, []).append((k, j))
    w_err, ch_err, found_long, long_n = [], [], 0, 0
    w_err_syn, w_err_mask = [], []
    agree = {"orientation": [0.0, 0.0], "severity": [0.0, 0.0], "width_band": [0.0, 0.0]}
    cell_err, cell_w, cell_syn = [], [], []
    matched_len = 0.0
    for i, lst in by_true.items():
        t = true_recs[i]
        hits = [(k, j) for k, j in lst if j >= 0]
        share = sum(t.cells[k, 2] for k, _ in hits) / max(t.cells[:, 2].sum(), 1e-9)
        if t.length_m >= 0.3:
            long_n += 1
        if not hits:
            continue
        js, cnt = np.unique([j for _, j in hits], return_counts=True)
        d = det_recs[int(js[np.argmax(cnt)])]
        w_err.append(d.mean_width_mm - t.mean_width_mm)
        w_err_mask.append(d.mean_width_mm - getattr(t, "mask_width_mm", t.mean_width_mm))
        if getattr(t, "synthetic", False):
            w_err_syn.append(d.mean_width_mm - t.mean_width_mm)
        for k, j in hits:
            L = t.cells[k, 2]
            matched_len += L
            dj = det_recs[j]
            for key in agree:
                agree[key][0] += L * (getattr(dj, key) == getattr(t, key))
                agree[key][1] += L
            jc = np.argmin(np.hypot(dj.cells[:, 0] - t.cells[k, 0], dj.cells[:, 1] - t.cells[k, 1]))
            cell_err.append(dj.cells[jc, 3] - t.cells[k, 3])
            cell_w.append(L)
            cell_syn.append(bool(getattr(t, "synthetic", False)))
        if t.length_m >= 0.3 and share >= 0.5:
            found_long += 1
            tx = getattr(t, "cells_world", t.cells)[[k for k, _ in hits], 0]
            # the detected extent along the true crack against the true one (same cells)
            dx = np.array([det_recs[j].cells[np.argmin(np.hypot(det_recs[j].cells[:, 0] - t.cells[k, 0],
                                                                det_recs[j].cells[:, 1] - t.cells[k, 1])), 0] for k, j in hits])
            ch_err.append(max(abs(dx.min() - tx.min()), abs(dx.max() - tx.max())))
    tot_true_cells = sum(r.cells[:, 2].sum() for r in true_recs if r.counted)
    res["true_length_matched_pct"] = round(100 * matched_len / max(tot_true_cells, 1e-9), 1)
    res["per_crack_width_error_mm"] = {"median_abs": round(float(np.median(np.abs(w_err))), 3) if w_err else None,
                                       "median": round(float(np.median(w_err)), 3) if w_err else None, "pairs": len(w_err),
                                       "synthetic_median_abs": round(float(np.median(np.abs(w_err_syn))), 3) if w_err_syn else None,
                                       "synthetic_median": round(float(np.median(w_err_syn)), 3) if w_err_syn else None,
                                       "synthetic_pairs": len(w_err_syn),
                                       # against the photographs' CrackForest masks instead of their traces
                                       "vs_mask_median_abs": round(float(np.median(np.abs(w_err_mask))), 3) if w_err_mask else None}
    if cell_err:
        from vision.survey.sections import weighted_quantile
        ce = np.abs(np.array(cell_err))
        cw, syn = np.array(cell_w), np.array(cell_syn)
        res["per_cell_width_error_mm"] = {"median_abs": round(weighted_quantile(ce, cw, 0.5), 3),
                                          "median": round(weighted_quantile(np.array(cell_err), cw, 0.5), 3)}
        for name, sel in (("synthetic", syn), ("photo", ~syn)):
            if sel.any():
                res["per_cell_width_error_mm"][f"{name}_median_abs"] = round(weighted_quantile(ce[sel], cw[sel], 0.5), 3)
                res["per_cell_width_error_mm"][f"{name}_median"] = round(
                    weighted_quantile(np.array(cell_err)[sel], cw[sel], 0.5), 3)
                res["per_cell_width_error_mm"][f"{name}_matched_m"] = round(float(cw[sel].sum()), 2)
    res["true_cracks_ge_0.3m"] = long_n
    res["found_ge_0.3m"] = found_long
    res["chainage_error_m"] = {"median": round(float(np.median(ch_err)), 4) if ch_err else None,
                               "max": round(float(np.max(ch_err)), 4) if ch_err else None,
                               "within_2cm": int(sum(e <= 0.02 for e in ch_err))}
    for key, (a, n) in agree.items():
        res[f"{key}_agreement_pct_of_matched_length"] = round(100 * a / max(n, 1e-9), 1)
    res["sections"] = [{"section": t.index, "from_m": round(t.start_m, 2), "to_m": round(t.end_m, 2),
                        "truth_m": round(t.total_length_m, 2), "rover_m": round(d.total_length_m, 2),
                        "truth_by_severity_m": {s: round(sum(t.length_m[o][s] for o in t.length_m), 2) for s in "LMH"},
                        "rover_by_severity_m": {s: round(sum(d.length_m[o][s] for o in d.length_m), 2) for s in "LMH"},
                        "truth_pci": t.pci_cracking_only, "rover_pci": d.pci_cracking_only,
                        "truth_dv": t.deduct, "rover_dv": d.deduct}
                       for t, d in zip(true_secs, det_secs)]
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--length", type=float, default=30.0)
    ap.add_argument("--bundle", type=Path, default=None, help="a rendered bundle (default: render one in a temp dir)")
    ap.add_argument("--reuse", action="store_true", help="keep the bundle's hfr/ (do not run rover-hfr again)")
    ap.add_argument("--match-mm", type=float, default=10.0)
    ap.add_argument("--survey", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=None, help="the simulated road's seed (default: the config's, 7)")
    ap.add_argument("--sparse", action="store_true",
                    help=f"a sparsely cracked road ({SPARSE}): section densities inside the D6433 curves")
    ap.add_argument("--join-gap-mm", type=float, default=None,
                    help="rover-hfr's --join-gap-mm for this run (aligned fragments this far apart are one crack; "
                         "default: rover-hfr's own); not with --reuse, whose re-measure joins as rover-hfr's default does")
    a = ap.parse_args(argv)
    if a.reuse and a.join_gap_mm is not None:
        ap.error("--join-gap-mm needs a fresh rover-hfr run: leave out --reuse")
    import tempfile
    cfg = load_survey_config(a.survey)
    tmp = None
    b = a.bundle
    t0 = time.perf_counter()
    if b is None:
        tmp = tempfile.TemporaryDirectory()
        b = Path(tmp.name) / "20261215T060000Z_sim30"
        render(b, a.length, a.seed, a.sparse)
    out = {"bundle": str(b), "render_s": round(time.perf_counter() - t0, 1),
           # a bundle given: its own road (the seed is in its sim/road.json), not these options
           "road": road_overrides(a.seed, a.sparse) if a.bundle is None else "as rendered"}
    if not (a.reuse and (b / "hfr" / "metrics.json").exists()):
        from vision.backend.pipeline import HfrOptions, run_hfr
        join = {} if a.join_gap_mm is None else {"join_gap_mm": a.join_gap_mm}
        res = run_hfr(b, HfrOptions(progress=False, survey=cfg, **join), say=lambda m: print(m, file=sys.stderr))
        out["hfr_s"] = round(res.seconds, 1)
        from vision.strip_store import StripStore
        store = StripStore.open(b)
        det_recs = classify_cracks(res.cracks, store.pixel_to_run, store.mm_per_px, cfg)
    else:
        det_recs, out["rover_psf_sigma_px"] = _det_records(b, cfg)
    out["strip_psf_vs_ground"] = strip_psf(b)
    met = json.loads((b / "hfr" / "metrics.json").read_text())
    out["seeds"] = met.get("seeds")
    from shapely.geometry import shape
    geo = json.loads((b / "hfr" / "cracks.geojson").read_text())
    polys = [shape(f["geometry"]) for f in geo["features"] if f["properties"]["kind"] == "crack"]
    out["polygons"] = {"cracks": len(polys), "valid": sum(p.is_valid for p in polys),
                       "holes": sum(len(g.interiors) for p in polys for g in p.geoms)}
    try:
        import pyogrio
        out["polygons"]["geopackage_features"] = int(pyogrio.read_info(b / "hfr" / "cracks.gpkg", layer="cracks")["features"])
    except ImportError:
        pass
    tc, to_run, r_mm, (x0, x1) = truth_cracks(b, cfg)
    true_recs = classify_cracks(tc, to_run, r_mm, cfg)
    for t, c in zip(true_recs, tc):
        t.synthetic = c.synthetic
        t.mask_width_mm = c.mask_width_px * r_mm
    out["truth_registration"] = register(true_recs, det_recs)
    pairs = match(true_recs, det_recs, a.match_mm / 1000)
    cov = _strip_coverage(b)
    cx, ca = cov
    edges = section_edges(float(cx.min()), float(cx.max()), cfg)
    out.update(compare(true_recs, det_recs, pairs, summarise(true_recs, cx, ca, edges), summarise(det_recs, cx, ca, edges)))
    out["rover_metrics_run"] = met["run"]
    print(json.dumps(out, indent=1))
    if tmp is not None:
        tmp.cleanup()
    return 0


def _det_records(b: Path, cfg: SurveyConfig):
    """rover-hfr's cracks re-measured from its own mask tiles and the strip (the same code as the run:
    the records with their cells are not written to disk), and the strip's blur the measure read (px)."""
    import cv2
    from vision.backend.pipeline import HfrOptions
    from vision.crack_joining import JoinRule
    from vision.strip_store import StripStore
    store = StripStore.open(b)
    T = store.tile_px
    mm = store.mm_per_px
    opts = HfrOptions()                          # the run's own join of aligned fragments (rover-hfr's default)
    join = JoinRule(gap_px=opts.join_gap_mm / mm, max_angle_deg=opts.join_angle_deg) if opts.join_gap_mm > 0 else None
    idx = CrackIndex(bin_px=max(1, round(10 / mm)), gap_px=round(cfg.crack_rule.join_gap_mm / mm), min_length_px=0,
                     join=join)
    masks = {}
    for tu, tv in store.tile_keys:
        p = b / "hfr" / "tiles" / f"u{tu:+05d}_v{tv:+05d}.png"
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is not None:
            masks[(tu, tv)] = m > 0
    for tu, tv in store.tile_keys:
        bgr, valid = store.read_region(tu * T - OV, tv * T - OV, (tu + 1) * T + OV, (tv + 1) * T + OV)
        win = np.zeros(valid.shape, bool)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                m = masks.get((tu + du, tv + dv))
                if m is None:
                    continue
                ya, xa = OV + dv * T, OV + du * T
                ys, xs = slice(max(ya, 0), min(ya + T, win.shape[0])), slice(max(xa, 0), min(xa + T, win.shape[1]))
                win[ys, xs] = m[ys.start - ya:ys.stop - ya, xs.start - xa:xs.stop - xa]
        from vision.no_data import reflect_no_data
        grey = cv2.cvtColor(reflect_no_data(bgr, valid), cv2.COLOR_BGR2GRAY).astype(np.float32)
        idx.add_tile((tu, tv), tu * T - OV, tv * T - OV, win, (OV, OV + T, OV, OV + T), None, grey, valid)
    cracks = idx.finish()
    sigma = round(float(idx.psf_sigma_px), 3)          # the blur the measure read from the strip
    # the detector's confidence is not in the mask tiles: each crack takes the run's nearest one
    met = json.loads((b / "hfr" / "metrics.json").read_text())["cracks"]
    num = lambda v: np.nan if v is None else float(v)
    key = np.array([[num(m["chainage_start_m"]), num(m["chainage_end_m"]), num(m["lateral_m"])] for m in met]).reshape(-1, 3)
    for c, r in zip(cracks, classify_cracks(cracks, store.pixel_to_run, mm, cfg)):
        if len(key):
            d = np.abs(key - [r.chainage_start_m, r.chainage_end_m, r.lateral_m]).sum(1)
            c.confidence = float(met[int(np.argmin(np.where(np.isfinite(d), d, np.inf)))]["confidence"])
    return classify_cracks(cracks, store.pixel_to_run, mm, cfg), sigma


def _strip_coverage(b: Path):
    from vision.strip_store import StripStore
    store = StripStore.open(b)
    T = store.tile_px
    cov = Coverage()
    for tu, tv in store.tile_keys:
        _, valid = store.read_region(tu * T, tv * T, (tu + 1) * T, (tv + 1) * T)
        cov.add(tu * T, valid)
    return cov.by_chainage(store.pixel_to_run, store.mm_per_px)


if __name__ == "__main__":
    sys.exit(main())
