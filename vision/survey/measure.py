"""Measure a crack below the strip's pixel: its width from the image's cross-profile.

A crack darkens the road by its depth D over its width w; blur and resampling spread that
darkening but keep its integral across the crack, A = D * w. At each skeleton pixel the grey
profile is sampled along the normal of the local centreline (the skeleton's own direction over
``tangent_px``), the background B is read beyond the mask on both sides, and A is the integral
of the relative darkening (B - I) / B inside. The width is A / D, so everything rests on D, the
crack's full depth, read where the crack is wide enough to reach it.

The strip is blurred (its point-spread function, about a Gaussian of 1.2-1.4 mm on the
simulator's strips): a crack's centre darkening p falls short of D until the crack is several
sigma wide, and A / D read with p for D comes out wide (a 3 mm crack read 4.5 mm). So:

* **The strip's blur is measured from the strip itself**: a hairline's darkening, once blurred,
  is the PSF itself, whose A / p is sqrt(2 pi) sigma; no crack reads narrower. sigma is the low
  envelope (``PSF_QUANTILE``) of the observed widths A / p of a run's profiles (:func:`psf_sigma`).
* **The depth is deblurred**: a crack of width w (a flat-bottomed opening) blurred by sigma has
  A / p = w / erf(w / (2 sqrt 2 sigma)); inverted for w, D = A / w (:func:`deblurred_depth`).
  Only profiles wide enough to show their depth (A / p at least ``RESOLVED`` hairlines) vote.
* **The depth is local**: a crack joined from pieces of different darkness (a faint crack run into
  a deep one) has one depth per ``BLOCK_PX`` block of strip, from the profiles in it, or its
  neighbours, or the whole crack's (vision.hfr.crack_index).

Each block keeps a 2-D histogram of (observed width, centre darkening) of its profiles
(:func:`profile_histogram`), so sigma and the depths are read once the whole run is seen. A crack
with too few resolved profiles never shows its depth: it takes the run's typical depth (cracks
of one road are alike), or the 90 % quantile of its own darkening where that is deeper. Where no
background can be read (crowded cracks, the strip's edge) the distance-transform width
(2 dt - 1) is kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PEAK_BINS = 64            # centre darkening, 0..1
WOBS_BINS = 64            # observed width A / p, log-spaced from WOBS_MIN_PX to WOBS_MAX_PX (8 % apart)
WOBS_MIN_PX, WOBS_MAX_PX = 0.5, 64.0
DEPTH_QUANTILE = 0.5      # the crack's full depth: the median deblurred depth of its resolved profiles
RESOLVED = 1.5            # a profile shows its depth when A / p is at least this many hairlines (sqrt(2 pi) sigma)
MIN_WIDE = 20             # fewer resolved profiles than this, or under MIN_SHARE of them: a block takes
MIN_SHARE = 0.5           #   its neighbours' depth, a crack the run's (a thin crack's noisiest profiles read wide)
PSF_QUANTILE = 0.02       # the strip's blur: this low quantile of A / p (the hairlines) is sqrt(2 pi) sigma
PSF_MIN_PEAK = 0.08       # profiles this dark or darker set the blur (fainter ones are noise-borne)
PSF_SIGMA_PX = (0.3, 3.0)  # the blur is clipped to this range (px); a run without a profile: the low end
BLOCK_PX = 200            # a crack's depth is local to blocks of this many strip pixels
MIN_DEPTH = 0.04          # below this relative darkening no profile is trusted
SAMPLES = 49              # points along each cross-profile
INNER_PX = 2.0            # darkening integrated over the mask and this far beyond it


@dataclass
class Profiles:
    """Per skeleton pixel: darkening integral (px), peak darkening, tangent angle (rad, image axes)."""
    area_px: np.ndarray
    peak: np.ndarray
    angle_rad: np.ndarray
    ok: np.ndarray          # a background could be read and the crack is darker than it


def tangent_angles(skel: np.ndarray, ys: np.ndarray, xs: np.ndarray, tangent_px: int = 7) -> np.ndarray:
    """Direction of the skeleton around each of its pixels (ys, xs), from the second moments of
    the skeleton pixels within ``tangent_px``; radians, image axes (x right, y down)."""
    s = skel.astype(np.float64)
    h, w = s.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    k = (2 * tangent_px + 1, 2 * tangent_px + 1)
    box = lambda a: cv2.boxFilter(a, cv2.CV_64F, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    # moments about each pixel's own position keep the numbers small
    n = box(s)[ys, xs]
    sx, sy = box(s * xx)[ys, xs] - n * xs, box(s * yy)[ys, xs] - n * ys
    sxx = box(s * xx * xx)[ys, xs] - 2 * xs * (sx + n * xs) + n * xs * xs
    syy = box(s * yy * yy)[ys, xs] - 2 * ys * (sy + n * ys) + n * ys * ys
    sxy = box(s * xx * yy)[ys, xs] - xs * (sy + n * ys) - ys * (sx + n * xs) + n * xs * ys
    n = np.maximum(n, 1.0)
    cxx, cyy, cxy = sxx / n - (sx / n) ** 2, syy / n - (sy / n) ** 2, sxy / n - (sx / n) * (sy / n)
    return 0.5 * np.arctan2(2 * cxy, cxx - cyy)


def cross_profiles(grey: np.ndarray, dist: np.ndarray, skel: np.ndarray, ys: np.ndarray, xs: np.ndarray,
                   valid: np.ndarray | None = None, tangent_px: int = 7) -> Profiles:
    """Sample the image across the centreline at each skeleton pixel (ys, xs) of a window."""
    g = grey.astype(np.float32)
    ang = tangent_angles(skel, ys, xs, tangent_px)
    if ys.size == 0:
        z = np.zeros(0)
        return Profiles(z, z, z, z.astype(bool))
    half = dist[ys, xs].astype(np.float64)                  # mask half width, px
    reach = 2.0 * half + 5.0                                 # background well beyond the mask
    s = np.linspace(-1.0, 1.0, SAMPLES)
    t = reach[:, None] * s[None, :]
    nx, ny = -np.sin(ang), np.cos(ang)
    mx = (xs[:, None] + t * nx[:, None]).astype(np.float32)
    my = (ys[:, None] + t * ny[:, None]).astype(np.float32)
    prof = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    outer = np.abs(s) >= 0.75
    # the crack and its blur: the mask plus INNER_PX either side (not the wider shading around it)
    inside = np.abs(t) <= (half + INNER_PX)[:, None]
    inside_ok = np.ones(prof.shape, bool)
    if valid is not None:
        vm = cv2.remap(valid.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        inside_ok = vm > 0.5
    usable = (prof >= 0) & inside_ok
    left, right = usable & outer[None, :] & (s < 0)[None, :], usable & outer[None, :] & (s > 0)[None, :]
    bl = _masked_median(prof, left)
    br = _masked_median(prof, right)
    # the brighter side is the road where a neighbour crack or a stain darkens the other
    bg = np.where(np.isfinite(bl) & np.isfinite(br), np.maximum(bl, br), np.where(np.isfinite(bl), bl, br))
    ok = np.isfinite(bg) & (bg > 1.0) & (usable | ~inside).all(axis=1)
    bg = np.where(ok, bg, 1.0)
    # unclipped: road noise either side of the background cancels in the integral
    dark = np.minimum((bg[:, None] - prof) / bg[:, None], 1.0) * inside
    step = reach * (s[1] - s[0])
    area = np.maximum(dark.sum(axis=1) * step, 0.0)
    # the darkening at the centre, averaged over a pixel across: a maximum over noisy samples
    # reads the depth too deep, and every width too narrow with it
    centre = np.abs(t) <= 0.5 + 1e-9
    peak = np.clip((dark * centre).sum(axis=1) / np.maximum(centre.sum(axis=1), 1), 0.0, 1.0)
    ok &= peak >= MIN_DEPTH
    return Profiles(area, peak, ang, ok)


def _masked_median(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    v = np.where(m, a, np.nan)
    out = np.full(a.shape[0], np.nan)
    has = m.any(axis=1)
    if has.any():
        out[has] = np.nanmedian(v[has], axis=1)
    return out


_LOG_W = np.log(WOBS_MIN_PX), np.log(WOBS_MAX_PX)
_W_EDGES = np.exp(np.linspace(_LOG_W[0], _LOG_W[1], WOBS_BINS + 1))
W_CENTRES = np.sqrt(_W_EDGES[:-1] * _W_EDGES[1:])                  # px, geometric bin centres
P_CENTRES = (np.arange(PEAK_BINS) + 0.5) / PEAK_BINS
HAIRLINE = float(np.sqrt(2 * np.pi))                               # A / p of a blurred hairline, in sigmas


def profile_histogram(area_px: np.ndarray, peak: np.ndarray) -> np.ndarray:
    """(WOBS_BINS, PEAK_BINS) counts of profiles by observed width A / p and centre darkening p."""
    idx, cnt = sparse_histogram(area_px, peak)
    return dense_histogram([(idx, cnt)])


def sparse_histogram(area_px: np.ndarray, peak: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same as flat bin indices and counts of the bins that hold a profile (what a block keeps)."""
    a, p = np.asarray(area_px, np.float64), np.asarray(peak, np.float64)
    wobs = a / np.maximum(p, 1e-9)
    wb = np.clip(((np.log(np.maximum(wobs, 1e-9)) - _LOG_W[0]) / (_LOG_W[1] - _LOG_W[0]) * WOBS_BINS).astype(int),
                 0, WOBS_BINS - 1)
    pb = np.clip((p * PEAK_BINS).astype(int), 0, PEAK_BINS - 1)
    idx, cnt = np.unique(wb * PEAK_BINS + pb, return_counts=True)
    return idx.astype(np.int32), cnt.astype(np.float32)


def dense_histogram(parts) -> np.ndarray:
    """Sum of sparse histograms [(idx, cnt), ...] as (WOBS_BINS, PEAK_BINS)."""
    h = np.zeros(WOBS_BINS * PEAK_BINS, np.float64)
    for idx, cnt in parts:
        np.add.at(h, idx, cnt)
    return h.reshape(WOBS_BINS, PEAK_BINS)


def psf_sigma(hist: np.ndarray | None) -> float:
    """The strip's blur (Gaussian sigma, px) from a run's profile histogram: no crack reads
    narrower than a blurred hairline, A / p = sqrt(2 pi) sigma; its low envelope is read at
    ``PSF_QUANTILE`` of the profiles at least ``PSF_MIN_PEAK`` dark."""
    lo, hi = PSF_SIGMA_PX
    if hist is None:
        return lo
    row = np.asarray(hist, np.float64)[:, int(PSF_MIN_PEAK * PEAK_BINS):].sum(axis=1)
    if row.sum() < MIN_WIDE:
        return lo
    k = int(np.searchsorted(np.cumsum(row) / row.sum(), PSF_QUANTILE))
    return float(np.clip(W_CENTRES[min(k, WOBS_BINS - 1)] / HAIRLINE, lo, hi))


def box_width(wobs_px: np.ndarray, sigma_px: float) -> np.ndarray:
    """True width w of a flat-bottomed crack whose blurred profile reads A / p = ``wobs_px``:
    w / erf(w / (2 sqrt 2 sigma)) = wobs (bisection; wobs at or below a hairline's: 0)."""
    from math import erf
    wo = np.asarray(wobs_px, np.float64)
    erf_v = np.vectorize(erf, otypes=[float])
    lo, hi = np.zeros_like(wo), wo.copy()
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        f = np.where(mid > 0, mid / np.maximum(erf_v(mid / (2 * np.sqrt(2) * max(sigma_px, 1e-6))), 1e-12),
                     HAIRLINE * sigma_px)
        too_wide = f > wo
        hi = np.where(too_wide, mid, hi)
        lo = np.where(too_wide, lo, mid)
    return 0.5 * (lo + hi)


def deblurred_depth(hist: np.ndarray, sigma_px: float) -> tuple[float, float]:
    """(depth, resolved profiles) of a histogram: the median over its resolved profiles (A / p at
    least RESOLVED hairlines) of A / w, w the blur-inverted width (:func:`box_width`). Fewer than
    MIN_WIDE resolved, or under MIN_SHARE of all: (0, 0), the depth does not show."""
    h = np.asarray(hist, np.float64)
    res = W_CENTRES >= RESOLVED * HAIRLINE * sigma_px
    n = float(h[res].sum())
    if n < max(MIN_WIDE, MIN_SHARE * h.sum()):
        return 0.0, 0.0
    wo = W_CENTRES[res]
    gain = wo / np.maximum(box_width(wo, sigma_px), 1e-9)              # p -> D
    d = (gain[:, None] * P_CENTRES[None, :]).ravel()
    wts = h[res].ravel()
    order = np.argsort(d)
    c = np.cumsum(wts[order])
    return float(max(d[order][int(np.searchsorted(c / c[-1], DEPTH_QUANTILE))], MIN_DEPTH)), n


def own_depth(hist: np.ndarray) -> float:
    """The 90 % quantile of a crack's own centre darkening (a crack too thin to show its depth)."""
    row = np.asarray(hist, np.float64).sum(axis=0)
    total = row.sum()
    if total <= 0:
        return 0.0
    b = int(np.searchsorted(np.cumsum(row) / total, 0.9))
    return max((b + 0.5) / PEAK_BINS, MIN_DEPTH)


def crack_depth(hist: np.ndarray, run_depth: float = 0.0, sigma_px: float | None = None) -> float:
    """The crack's full relative depth: the deblurred median of its resolved profiles. A crack with
    too few never shows its depth (its darkening is spread by the blur): it takes the run's typical
    depth ``run_depth`` (cracks of one road are alike), or the 90 % quantile of its own profiles'
    darkening where that is deeper. ``sigma_px``: the strip's blur (default: read from ``hist``)."""
    sigma = psf_sigma(hist) if sigma_px is None else sigma_px
    d, n = deblurred_depth(hist, sigma)
    if n >= MIN_WIDE:
        return d
    own = own_depth(hist)
    return max(own, run_depth) if own > 0 else 0.0


def run_depth(hists: list[np.ndarray], sigma_px: float) -> float:
    """The median depth of the cracks wide enough to show it (0 when none is)."""
    d = [deblurred_depth(h, sigma_px) for h in hists]
    d = [v for v, n in d if n >= MIN_WIDE]
    return float(np.median(d)) if d else 0.0


def width_px(area_px: np.ndarray | float, depth: float, fallback_px: np.ndarray | float) -> np.ndarray:
    """Width A / D where a depth is known, else the fallback."""
    a = np.asarray(area_px, np.float64)
    if depth <= 0:
        return np.asarray(fallback_px, np.float64) * np.ones_like(a)
    return a / depth
