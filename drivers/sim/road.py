"""The virtual road: a metric pavement texture with its crack ground truth, built lazily.

World = run frame: x forward (metres), y to the left; the road spans y in
[-width_m/2, width_m/2] and x from ``X_START_M`` (-2 m) to ``length_m``.

Texture grid (resolution r = ``resolution_mm`` / 1000 m per pixel): global column ``c`` and
row ``v`` have their pixel *centre* at

    x = X_START_M + (c + 0.5) r,      y = width_m / 2 - (v + 0.5) r

so columns run forward along the road and row 0 is the left edge. ``texture(x0, x1)``
returns columns ``c0 = floor((x0 - X_START_M) / r)`` up to ``ceil((x1 - X_START_M) / r)``;
``ground_to_texture_px(xy, x0)`` gives coordinates in that image.

The texture is a mosaic of real road photographs (square crops with random flips and
rotations, background flattened and brightness matched, seams feathered) carrying their
real crack masks, plus long synthetic cracks (``drivers.sim.cracks``). Everything is a
deterministic function of the seed; sections of ``SECTION_M`` are generated on demand and
kept in a small LRU cache, so memory does not grow with road length.
"""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.sim.cracks import Crack, generate_cracks, paint_cracks
from core.config import SimRoadConfig
from core.errors import ConfigError

X_START_M = -2.0
SECTION_M = 1.0
SHIPPED_PHOTOS = Path(__file__).resolve().parent / "photos" / "images"
ROAD_MEAN_DN = 128.0            # brightness every photo is matched to
ROAD_STD_DN = 14.0
STRIP_ROWS = 512                # sections are generated in strips of rows (bounded temporaries)
STRIP_MARGIN = 8                # rows of overlap for the crack halo blur


@dataclass
class _Photo:
    clean: np.ndarray           # uint8 BGR, flattened and brightness matched, crack inpainted
    cracked: np.ndarray         # same, with the real crack
    mask: np.ndarray            # uint8 0/1 crack mask


def _load_photos(photos_dir: Path, scale: float) -> list[_Photo]:
    photos_dir = Path(photos_dir).resolve()
    key = (str(photos_dir), float(scale))
    hit = _PHOTO_CACHE.get(key)
    if hit is None:
        hit = _PHOTO_CACHE[key] = _read_photos(photos_dir, scale)
        while len(_PHOTO_CACHE) > 3:
            _PHOTO_CACHE.pop(next(iter(_PHOTO_CACHE)))
    return hit


# prepared photo sets, shared by every road of a process (roads only read them)
_PHOTO_CACHE: dict[tuple[str, float], list[_Photo]] = {}


def _read_photos(photos_dir: Path, scale: float) -> list[_Photo]:
    masks_dir = photos_dir.parent / "masks"
    files = sorted(p for p in photos_dir.glob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not photos_dir.is_dir() or not files:
        raise ConfigError(f"key 'sim.road.photos_dir': {photos_dir} holds no road photographs (.jpg/.png)")
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise ConfigError(f"key 'sim.road.photos_dir': {f} is not a readable image")
        mpath = next((m for m in (masks_dir / (f.stem + ".png"), masks_dir / (f.stem + ".jpg")) if m.is_file()), None)
        if mpath is None:
            raise ConfigError(f"key 'sim.road.photos_dir': no crack mask for {f.name} in {masks_dir}")
        mask = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE)
        if mask is None or mask.shape != img.shape[:2]:
            raise ConfigError(f"key 'sim.road.photos_dir': mask {mpath} unreadable or not the size of {f.name}")
        crack = mask > 127
        clean = remove_crack(img, crack)
        # flatten the photo's illumination (vignetting, shade) and match its contrast,
        # measured on the crack-free pixels, so tiles from different photos sit together
        f_clean = clean.astype(np.float32)
        low = cv2.GaussianBlur(f_clean, (0, 0), 25)
        std = float((f_clean - low)[~crack].std()) + 1e-3
        gain = ROAD_STD_DN / std
        norm = [np.clip((x.astype(np.float32) - low) * gain + ROAD_MEAN_DN, 0, 255) for x in (clean, img)]
        if scale != 1.0:
            size = (max(8, round(img.shape[1] * scale)), max(8, round(img.shape[0] * scale)))
            interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
            norm = [cv2.resize(x, size, interpolation=interp) for x in norm]
            m = cv2.resize(crack.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
            m = (m >= 0.35).astype(np.float32)   # keep thin cracks after shrinking
        else:
            m = crack.astype(np.float32)
        # kept as uint8: a quarter of the memory, and tiles are weighted into float anyway
        out.append(_Photo(*(cv2.convertScaleAbs(x) for x in norm), m.astype(np.uint8)))
    return out


def remove_crack(img: np.ndarray, crack: np.ndarray) -> np.ndarray:
    """The photo with its crack inpainted, the hole given back asphalt grain from elsewhere."""
    # CFD masks are thinner than the visible dark trace: also take the dark pixels near them
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    dark = gray.astype(np.int16) < cv2.medianBlur(gray, 21).astype(np.int16) - 10
    c8 = crack.astype(np.uint8)
    hole = cv2.dilate(c8, np.ones((9, 9), np.uint8)) | (cv2.dilate(c8, np.ones((25, 25), np.uint8)) & dark)
    hole = cv2.dilate(hole.astype(np.uint8), np.ones((3, 3), np.uint8))
    smooth = cv2.inpaint(img, hole, 4, cv2.INPAINT_TELEA).astype(np.float32)
    f = img.astype(np.float32)
    grain = f - cv2.GaussianBlur(f, (0, 0), 3)
    fill = np.zeros_like(grain)
    todo = hole.astype(bool)
    for dy, dx in ((37, 53), (-61, 29), (23, -71), (-45, -83), (89, 11)):
        src_ok = ~np.roll(hole.astype(bool), (dy, dx), axis=(0, 1))
        take = todo & src_ok
        fill[take] = np.roll(grain, (dy, dx), axis=(0, 1))[take]
        todo &= ~take
    out = np.where(hole.astype(bool)[..., None], smooth + fill, f)
    return np.clip(out, 0, 255).astype(np.uint8)


def _dihedral(a: np.ndarray, k: int) -> np.ndarray:
    a = np.rot90(a, k % 4)
    return a[:, ::-1] if k >= 4 else a


class VirtualRoad:
    """Deterministic, lazily generated road texture with crack ground truth."""

    CACHE_SECTIONS = 5

    def __init__(self, cfg: SimRoadConfig | None = None):
        self.cfg = cfg or SimRoadConfig()
        c = self.cfg
        self.r_m = c.resolution_mm / 1000.0
        self.width_m = c.width_m
        self.x_start_m = X_START_M
        self.x_end_m = c.length_m
        self.rows = int(round(c.width_m / self.r_m))
        self.section_cols = int(round(SECTION_M / self.r_m))
        self.n_sections = int(math.ceil((self.x_end_m - X_START_M) / (self.section_cols * self.r_m)))
        photos_dir = c.photos_dir if c.photos_dir is not None else SHIPPED_PHOTOS
        self._photos = _load_photos(photos_dir, c.photo_mm_per_px / c.resolution_mm)
        self.tile_px = min(min(p.clean.shape[:2]) for p in self._photos)
        self.overlap_px = max(4, self.tile_px // 8)
        self.pitch_px = self.tile_px - self.overlap_px
        ramp = np.clip((np.arange(self.tile_px) + 0.5) / self.overlap_px, 0, 1)
        ramp = np.minimum(ramp, ramp[::-1])
        ramp = ramp * ramp * (3 - 2 * ramp)          # smoothstep feather
        self._feather = (ramp[:, None] * ramp[None, :]).astype(np.float32) + 1e-4
        self.cracks: list[Crack] = generate_cracks(c.seed, c.longitudinal_cracks, X_START_M + 0.5,
                                                   self.x_end_m, c.width_m, tuple(c.crack_width_mm))
        self._markers: list[tuple[float, float, float, tuple[int, int, int]]] = []
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._lock = threading.RLock()      # renderer, prefetcher and truth exporter share sections
        self._building: dict[int, threading.Event] = {}

    # ---- mapping ---------------------------------------------------------
    def column_of(self, x_m: float) -> int:
        """Global texture column whose left edge is at or before ``x_m``."""
        return int(math.floor((x_m - X_START_M) / self.r_m + 1e-9))

    def ground_to_texture_px(self, xy_m: np.ndarray, x0_m: float | None = None) -> np.ndarray:
        """World (N,2) metres to continuous pixel coordinates (u, v) of ``texture(x0_m, ...)``.

        Integer (u, v) is a pixel centre; default ``x0_m`` = the road start (global columns).
        """
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        c0 = 0 if x0_m is None else self.column_of(x0_m)
        u = (xy[:, 0] - X_START_M) / self.r_m - 0.5 - c0
        v = (self.width_m / 2 - xy[:, 1]) / self.r_m - 0.5
        return np.stack([u, v], axis=1)

    def texture_px_to_ground(self, uv: np.ndarray, x0_m: float | None = None) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        c0 = 0 if x0_m is None else self.column_of(x0_m)
        x = X_START_M + (uv[:, 0] + c0 + 0.5) * self.r_m
        y = self.width_m / 2 - (uv[:, 1] + 0.5) * self.r_m
        return np.stack([x, y], axis=1)

    # ---- content -----------------------------------------------------------
    def paint_disc(self, xy_m: tuple[float, float], radius_m: float, bgr: tuple[int, int, int] = (255, 255, 255)) -> None:
        """Paint a flat disc (a survey marker) on the road; it is not a crack."""
        with self._lock:
            self._markers.append((float(xy_m[0]), float(xy_m[1]), float(radius_m), tuple(int(v) for v in bgr)))
            self._cache.clear()

    def section(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Section ``k`` (global columns ``k*section_cols`` onward): BGR uint8 and bool crack mask."""
        if not 0 <= k < self.n_sections:
            raise IndexError(f"road section {k} outside 0..{self.n_sections - 1}")
        with self._lock:
            hit = self._cache.get(k)
            if hit is not None:
                self._cache.move_to_end(k)
                return hit
            done = self._building.get(k)
            mine = done is None
            if mine:
                done = self._building[k] = threading.Event()
        if not mine:                      # another thread is building it: wait, do not duplicate
            done.wait()
            return self.section(k)
        # built outside the lock: the renderer keeps using cached sections meanwhile
        out = None
        try:
            out = self._build_section(k)
        finally:
            with self._lock:
                if out is not None:
                    self._cache[k] = out
                    while len(self._cache) > self.CACHE_SECTIONS:
                        self._cache.popitem(last=False)
                del self._building[k]
            done.set()
        return out

    def texture(self, x0_m: float, x1_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Texture and crack mask of the stretch [x0_m, x1_m] (see the module doc for the grid)."""
        if x1_m <= x0_m:
            raise ValueError(f"texture: empty stretch [{x0_m}, {x1_m}]")
        c0 = max(self.column_of(x0_m), 0)
        c1 = min(int(math.ceil((x1_m - X_START_M) / self.r_m - 1e-9)), self.n_sections * self.section_cols)
        if c1 <= c0:
            raise ValueError(f"texture: stretch [{x0_m}, {x1_m}] is outside the road")
        n = self.section_cols
        imgs, masks = [], []
        for k in range(c0 // n, (c1 - 1) // n + 1):
            img, m = self.section(k)
            a, b = max(c0 - k * n, 0), min(c1 - k * n, n)
            imgs.append(img[:, a:b])
            masks.append(m[:, a:b])
        return np.concatenate(imgs, axis=1), np.concatenate(masks, axis=1)

    # ---- generation --------------------------------------------------------
    def _tile(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray | None, float]:
        """Views into a photo (no copies): image, crack mask (None = clean), brightness jitter."""
        rng = np.random.default_rng([self.cfg.seed, i, j, 99])
        ph = self._photos[int(rng.integers(len(self._photos)))]
        h, w = ph.clean.shape[:2]
        oy = int(rng.integers(0, h - self.tile_px + 1))
        ox = int(rng.integers(0, w - self.tile_px + 1))
        keep_crack = rng.random() < self.cfg.photo_crack_share
        src = ph.cracked if keep_crack else ph.clean
        sl = (slice(oy, oy + self.tile_px), slice(ox, ox + self.tile_px))
        k = int(rng.integers(8))
        jitter = float(rng.uniform(0.96, 1.04))                      # patchy asphalt
        mask = _dihedral(ph.mask[sl], k) if keep_crack else None
        return _dihedral(src[sl], k), mask, jitter

    def _build_section(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        n, rows = self.section_cols, self.rows
        bgr = np.empty((rows, n, 3), np.uint8)
        mask = np.empty((rows, n), bool)
        # in strips of rows: the float temporaries of a whole 3 m section would be ~120 MB
        for s0 in range(0, rows, STRIP_ROWS):
            s1 = min(s0 + STRIP_ROWS, rows)
            bgr[s0:s1], mask[s0:s1] = self._build_strip(k, s0, s1)
        c_lo = k * n
        for (mx, my, rad, col) in self._markers:
            uv = self.ground_to_texture_px(np.array([[mx, my]]))[0] - (c_lo, 0)
            if -rad / self.r_m - 2 < uv[0] < n + rad / self.r_m + 2:
                cv2.circle(bgr, (int(round(uv[0] * 16)), int(round(uv[1] * 16))), int(round(rad / self.r_m * 16)),
                           col, -1, cv2.LINE_AA, 4)
        return bgr, mask

    def _build_strip(self, k: int, s0: int, s1: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows s0..s1 of section k."""
        n, P, T = self.section_cols, self.pitch_px, self.tile_px
        c_lo, h = k * n, s1 - s0
        acc = np.zeros((h, n, 3), np.float32)
        macc = np.zeros((h, n), np.float32)
        wsum = np.zeros((h, n), np.float32)
        for i in range(max(0, (c_lo - T) // P), (c_lo + n) // P + 1):
            for j in range(max(0, (s0 - T) // P), s1 // P + 1):
                a0, b0 = i * P - c_lo, j * P - s0  # tile origin in strip pixels
                ua, ub = max(a0, 0), min(a0 + T, n)
                va, vb = max(b0, 0), min(b0 + T, h)
                if ua >= ub or va >= vb:
                    continue
                img, mask, jitter = self._tile(i, j)
                ts = (slice(va - b0, vb - b0), slice(ua - a0, ub - a0))
                w = self._feather[ts]
                # the jitter scales the image, not the weight, so normalising keeps it
                acc[va:vb, ua:ub] += img[ts] * (w * np.float32(jitter))[..., None]
                if mask is not None:
                    macc[va:vb, ua:ub] += mask[ts] * w
                wsum[va:vb, ua:ub] += w
        np.reciprocal(wsum, out=wsum)
        photo_mask = macc * wsum >= 0.5
        x0 = X_START_M + c_lo * self.r_m
        # cracks painted with a margin of rows, so the halo blur is seamless across strips
        e0, e1 = max(s0 - STRIP_MARGIN, 0), min(s1 + STRIP_MARGIN, self.rows)
        cover, dark, centre = paint_cracks(self.cracks, x0, self.width_m / 2 - e0 * self.r_m,
                                           self.cfg.resolution_mm, (e1 - e0, n))
        # soft crack edges: a halo of the blurred darkening around the sharp core
        soft = np.maximum(dark, cv2.GaussianBlur(dark, (0, 0), 1.2) * 0.6)
        crop = slice(s0 - e0, s0 - e0 + h)
        acc *= (wsum * (1.0 - soft[crop]))[..., None]         # 1/weights x crack shading, in place
        bgr = cv2.convertScaleAbs(acc)                        # rounds and saturates to uint8
        return bgr, photo_mask | (cover[crop] >= 0.5) | centre[crop]

    def cracks_in(self, x0_m: float, x1_m: float) -> list[Crack]:
        """Synthetic cracks that touch the stretch [x0_m, x1_m]."""
        return [c for c in self.cracks if c.bbox_m[1] >= x0_m and c.bbox_m[0] <= x1_m]
