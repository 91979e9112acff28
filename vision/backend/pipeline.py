"""The backend's work on one bundle (docs/hfr.md): open the strip (stitching it if needed), seed and
refine it tile by tile with an overlap (memory does not grow with run length), join cracks across
tiles (vision.hfr.crack_index), measure and write ``BUNDLE/hfr/``: mask tiles aligned with the strip
tiles, ``cracks.geojson``, ``metrics.json`` and ``report.html``. The new folder is built aside and
swapped in at the end, so a failed run never destroys an earlier result.

tools/hfr.py keeps only the command line; the engines (vision.backend.engine, ray_engine) run step 3,
and the report is vision.report's.
"""
from __future__ import annotations

import contextlib
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from core.errors import BundleError, RoverError, VisionError
from vision import metrics as M
from vision.crack_measure import SPECK_CONFIDENCE, SPECK_MM, is_speck
from vision.hfr.bundle_seeds import SeedSource
from vision.backend.lock import BundleLock
from vision.crack_joining import JoinRule
from vision.hfr.crack_index import Crack, CrackIndex
from vision.hfr.refine import HfrConfig, load_hfr_config, refine
from vision.no_data import inner, reflect_no_data
from vision.refine_variants import VARIANT_PLAN
from vision.report.inspection import gather_facts, write_report
from vision.survey.config import SurveyConfig
from vision.survey.export import crack_polygon, geojson_geometry
from vision.survey.sections import Coverage, section_edges

VARIANTS = ("yolo", *VARIANT_PLAN)
OUT_DIR = "hfr"


@dataclass
class HfrOptions:
    variant: str = "yolo+hfr"
    overlap_px: int = 64
    stitch_if_missing: bool = True
    progress: bool = True
    preview_max_px: int = 6000
    preview_row_px: int = 1600
    bin_mm: float = 10.0
    min_length_mm: float = 0.0         # kept for the crack index; what counts is survey.crack_rule
    # aligned fragments this far apart are one crack, beside the crack rule (pixels within
    # survey.crack_rule.join_gap_mm): a crack the detector loses for a few centimetres is counted
    # once, as an engineer counts a crack that fades under dirt (rule J, bench/RESULTS.md, Survey,
    # session 14: count error on a held-out road +11.8 -> +7.9 %); 0 = the crack rule alone
    join_gap_mm: float = 50.0
    join_angle_deg: float = 35.0
    edge_mm: float = 4.0               # nothing is reported this close to the strip's no-data edge
    # a crack is "confirmed" when at least speck_mm long or detected with at least speck_confidence:
    # the short, unsure rest are mostly texture specks (bench/RESULTS.md, HFR); they are still listed
    speck_mm: float = SPECK_MM                 # vision.crack_measure: the rover's rule too
    speck_confidence: float = SPECK_CONFIDENCE
    survey: SurveyConfig = field(default_factory=SurveyConfig)   # the crack rule, classes, sections
    # the detector ONNX file (with its decode settings) when seeds are detected afresh; None = the shipped one
    model: Path | None = None
    # detect afresh even when the bundle holds the on-board detections (a newer detector over an old bundle)
    detect_afresh: bool = False


@dataclass
class HfrResult:
    out_dir: Path
    cracks: list[Crack]
    summary: M.RunSummary
    notes: list[str] = field(default_factory=list)
    tiles: int = 0
    seconds: float = 0.0


def _open_strip(bundle: Path, opts: HfrOptions, say: Callable[[str], None], notes: list[str]):
    from vision.strip_store import StripStore
    strip_json = bundle / "strip" / "strip.json"
    if not strip_json.exists() and opts.stitch_if_missing:
        msg = f"{bundle}: no strip map yet; running `rover stitch {bundle}` first"
        say(msg)
        notes.append(msg)
        from vision.cli import stitch_bundle
        try:
            stitch_bundle(bundle, progress=opts.progress)
        except RoverError as e:
            # no strip means no result: a failed run (non-zero exit, a failed ingest job), never "0 cracks"
            raise VisionError(f"{bundle}: stitching failed, nothing to analyse: {e}") from e
    try:
        # a window spans 3 x 3 tiles; keep a few columns of them
        return StripStore.open(bundle, cache_tiles=12)
    except BundleError as e:
        notes.append(str(e))
        say(str(e))
        return None


def _tile_name(pattern: str, tu: int, tv: int) -> str:
    return Path(pattern.format(tu=tu, tv=tv)).name


TILE_PATTERN = "u{tu:+05d}_v{tv:+05d}.png"


@dataclass
class TileJob:
    """The per-tile step's input: strip tile (tu, tv) grown by the overlap, its no-data filled;
    ``seeds``: the detections near it when the driver holds them (engine: ray), else None."""
    tu: int
    tv: int
    wu0: int
    wv0: int
    bgr: np.ndarray
    valid: np.ndarray
    seeds: SeedSource | None = None


@dataclass
class TileOut:
    """The per-tile step's output: the refined mask over the window and its seed confidence."""
    mask: np.ndarray
    conf: np.ndarray


@dataclass(frozen=True)
class TileStep:
    """Seed and refine one window: a pure function of (source, job), run wherever the engine puts it."""
    cfg: HfrConfig
    stages: str | None
    edge_px: float

    def __call__(self, source: SeedSource, job: TileJob) -> TileOut:
        seed, conf, prob = source(job.wu0, job.wv0, job.bgr, job.valid)
        if self.stages and seed.any():
            mask = refine(job.bgr, seed, self.cfg, self.stages, probability=prob).mask & job.valid
        else:
            mask = seed & job.valid
        mask &= inner(job.valid, self.edge_px)
        return TileOut(mask, conf)


@dataclass
class RunPlan:
    """Everything the steps of one run share: inputs, the open strip, the join state, the output folder."""
    bundle: Path
    opts: HfrOptions
    cfg: HfrConfig
    work: Path
    notes: list[str]
    facts: dict
    store: object | None
    mm: float
    index: CrackIndex
    t0: float
    keys: list[tuple[int, int]] = field(default_factory=list)
    preview: np.ndarray | None = None
    scale: float = 1.0
    origin: tuple[int, int] = (0, 0)
    seeds_desc: str = "none"
    n_tiles: int = 0
    coverage: Coverage = field(default_factory=Coverage)        # surveyed strip pixels per column
    survey: dict = field(default_factory=dict)                  # vision.survey.tabulate's result

    @property
    def step(self) -> TileStep:
        return TileStep(self.cfg, VARIANT_PLAN.get(self.opts.variant, (None, None))[1], self.opts.edge_mm / self.mm)


def open_run(bundle: str | Path, opts: HfrOptions, cfg: HfrConfig, say: Callable[[str], None]) -> RunPlan:
    """Step 1: check the inputs, open the strip (stitching it first if needed), set up the join."""
    if opts.variant not in VARIANTS:
        raise RoverError(f"unknown variant {opts.variant!r} (known: {', '.join(VARIANTS)})")
    bundle = Path(bundle)
    if not bundle.is_dir():
        raise BundleError(f"{bundle}: not a bundle folder")
    t0 = time.perf_counter()
    notes: list[str] = []
    facts = gather_facts(bundle, notes)
    work = bundle / f".{OUT_DIR}.tmp"
    shutil.rmtree(work, ignore_errors=True)
    (work / "tiles").mkdir(parents=True)
    store = _open_strip(bundle, opts, say, notes)
    mm = store.mm_per_px if store else 1.0
    join = JoinRule(gap_px=opts.join_gap_mm / mm, max_angle_deg=opts.join_angle_deg) if opts.join_gap_mm > 0 else None
    index = CrackIndex(bin_px=max(1, round(opts.bin_mm / mm)), gap_px=round(opts.survey.crack_rule.join_gap_mm / mm),
                       min_length_px=opts.min_length_mm / mm, join=join)
    plan = RunPlan(bundle, opts, cfg, work, notes, facts, store, mm, index, t0)
    if store is not None:
        plan.keys = list(store.tile_keys)
        if not plan.keys:
            notes.append("the strip is empty (nothing was painted): empty result")
        else:
            u0e, v0e, u1e, v1e = store.extent
            # a section longer than the run is refused now, before an hour of refinement
            ends = store.pixel_to_run(np.array([[u0e, v0e], [u1e, v0e]], np.float64))
            try:
                section_edges(float(ends[0, 0]), float(ends[1, 0]), opts.survey)
            except RoverError:
                shutil.rmtree(work, ignore_errors=True)
                raise
            plan.scale = min(1.0, opts.preview_max_px / max(u1e - u0e, 1))
            plan.origin = (u0e, v0e)
            plan.preview = np.zeros((max(1, round((v1e - v0e) * plan.scale)), max(1, round((u1e - u0e) * plan.scale)), 3),
                                    np.uint8)
    return plan


def tile_jobs(plan: RunPlan, say: Callable[[str], None], bar) -> Iterator[TileJob]:
    """Step 2: the windows, one at a time in strip order (the strip is never held whole)."""
    store, T, ov = plan.store, plan.store.tile_px, plan.opts.overlap_px
    for tu, tv in plan.keys:
        try:
            bgr, valid = _read_window(store, tu, tv, ov, plan.notes)
        except BundleError as e:
            # a torn tile of a crashed run: skip it, keep the rest
            plan.notes.append(f"strip tile ({tu}, {tv}) skipped: {e}")
            say(plan.notes[-1])
            bar.update(1)
            continue
        # black no-data is a dark "crack" to any detector, and a flat fill a seam it draws along:
        # the road mirrored across the edge (vision.no_data)
        bgr = reflect_no_data(bgr, valid)
        yield TileJob(tu, tv, tu * T - ov, tv * T - ov, bgr, valid)


def join_tile(plan: RunPlan, job: TileJob, out: TileOut) -> None:
    """Step 4 (serial, in strip order): join the tile's cracks, write its mask tile, paint the preview."""
    T, ov = plan.store.tile_px, plan.opts.overlap_px
    core = (ov, ov + T, ov, ov + T)
    # the grey window gives the widths their cross-profile (vision.survey.measure)
    grey = cv2.cvtColor(job.bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    plan.index.add_tile((job.tu, job.tv), job.wu0, job.wv0, out.mask, core, out.conf, grey, job.valid)
    plan.coverage.add(job.tu * T, job.valid[ov:ov + T, ov:ov + T])
    core_mask = out.mask[ov:ov + T, ov:ov + T]
    if not cv2.imwrite(str(plan.work / "tiles" / _tile_name(TILE_PATTERN, job.tu, job.tv)),
                       core_mask.astype(np.uint8) * 255):
        raise BundleError(f"{plan.work / 'tiles'}: cannot write mask tile")
    _paint_preview(plan.preview, job.bgr[ov:ov + T, ov:ov + T], job.valid[ov:ov + T, ov:ov + T], core_mask,
                   job.tu * T - plan.origin[0], job.tv * T - plan.origin[1], plan.scale)
    plan.n_tiles += 1


def finish_run(plan: RunPlan) -> HfrResult:
    """Step 5: measure the joined cracks, write geojson, metrics and report, swap the folder in."""
    opts, cfg, mm, store, work = plan.opts, plan.cfg, plan.mm, plan.store, plan.work
    from vision.survey.tabulate import tabulate
    cracks = plan.index.finish()
    to_run = store.pixel_to_run if store else (lambda uv: np.asarray(uv, float).reshape(-1, 2) * [mm / 1000, -mm / 1000])
    extent = (0.0, 0.0)
    if store is not None and plan.keys:
        u0e, v0e, u1e, v1e = store.extent
        ends = to_run(np.array([[u0e, v0e], [u1e, v0e]], np.float64))
        extent = (float(ends[0, 0]), float(ends[1, 0]))
    plan.survey = tabulate(cracks, plan.coverage, to_run, mm, extent, opts.survey, work, opts.speck_mm,
                           opts.speck_confidence)
    counted = {r.id for r in plan.survey["records"] if r.counted}
    # Table 5 over the cracks the rule counts; every crack is still listed (counted or apart)
    summary = M.summarize([c.measure() for c in cracks if c.id in counted])
    seconds = time.perf_counter() - plan.t0
    meta = {"variant": opts.variant, "seeds": plan.seeds_desc, "mm_per_px": mm, "tiles": plan.n_tiles,
            "overlap_px": opts.overlap_px, "seconds": round(seconds, 3), "notes": plan.notes,
            "k1": cfg.morphology.k1, "k2": cfg.morphology.k2,
            "speck_mm": opts.speck_mm, "speck_confidence": opts.speck_confidence, "edge_mm": opts.edge_mm}
    geo = cracks_geojson(cracks, to_run, mm, opts, plan.survey["polygons"])
    _add_classes(geo, plan.survey["records"])
    met = metrics_json(summary, geo, mm, meta)
    met["survey"] = plan.survey["summary"]
    met["sections"] = [s.row() for s in plan.survey["sections"]]
    (work / "cracks.geojson").write_text(json.dumps(geo))
    (work / "metrics.json").write_text(json.dumps(met, indent=1))
    write_report(work / "report.html", plan.facts, met, geo, plan.preview, plan.scale, plan.origin, to_run, mm,
                 opts.preview_row_px)
    if store is None:
        (work / "tiles").rmdir()
    final = plan.bundle / OUT_DIR
    old = plan.bundle / f".{OUT_DIR}.old"
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        final.rename(old)
    work.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return HfrResult(final, cracks, summary, plan.notes, plan.n_tiles, seconds)


def run_hfr(bundle: str | Path, opts: HfrOptions | None = None, cfg: HfrConfig | None = None,
            say: Callable[[str], None] = print,
            detector: Callable[[str], Callable] | None = None, engine=None) -> HfrResult:
    """Refine the whole strip of ``bundle`` and write ``bundle/hfr/``. ``engine`` runs step 3 (seed
    and refine each tile): None = in this process (vision.backend.engine.LocalEngine); the other
    steps run here whatever the engine, so every engine writes the same files."""
    from vision.backend.engine import LocalEngine
    opts = opts or HfrOptions()
    cfg = cfg or load_hfr_config()
    # one run per bundle at a time, taken before anything of a running one is touched
    with BundleLock(bundle) if Path(bundle).is_dir() else contextlib.nullcontext():
        plan = open_run(bundle, opts, cfg, say)
        try:
            if plan.keys:
                engine = engine or LocalEngine()
                plan.seeds_desc = engine.open_seeds(plan, say, detector)
                bar = _progress(len(plan.keys), opts.progress)
                try:
                    for job, out in engine.map(plan, tile_jobs(plan, say, bar)):
                        join_tile(plan, job, out)
                        bar.set_postfix_str(_so_far(plan, job), refresh=False)
                        bar.update(1)
                finally:
                    bar.close()
                    engine.close_seeds()
            return finish_run(plan)
        except BaseException:
            shutil.rmtree(plan.work, ignore_errors=True)      # nothing half-written is left behind
            raise


def _so_far(plan: RunPlan, job: TileJob) -> str:
    # the progress line: how far along the run, how many crack pieces so far (joined into cracks at the end)
    x = float(plan.store.pixel_to_run(np.array([[(job.tu + 1) * plan.store.tile_px, 0.0]]))[0, 0])
    return f"{x:.1f} m, {sum(1 for f in plan.index.fragments.values() if f.area_px)} crack pieces"


def _read_window(store, tu: int, tv: int, ov: int, notes: list[str]):
    """Tile (tu, tv) grown by ``ov``; if a neighbour is unreadable, the tile alone, zero-padded."""
    T = store.tile_px
    try:
        return store.read_region(tu * T - ov, tv * T - ov, (tu + 1) * T + ov, (tv + 1) * T + ov)
    except BundleError:
        bgr, valid = store.read_region(tu * T, tv * T, (tu + 1) * T, (tv + 1) * T)
        notes.append(f"strip tile ({tu}, {tv}) refined without overlap (a neighbouring tile is unreadable)")
        return (np.pad(bgr, ((ov, ov), (ov, ov), (0, 0))), np.pad(valid, ov))


def _progress(total: int, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, unit="tile", desc="rover-hfr", disable=not enabled, file=sys.stderr)


def _paint_preview(preview, bgr, valid, mask, du, dv, scale) -> None:
    img = bgr.copy()
    img[~valid] = (40, 40, 40)
    img[mask] = (0, 0, 255)
    if scale < 1.0:
        # the red overlay survives INTER_AREA better when thickened first
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=max(0, int(0.5 / scale)))
        img[grown > 0] = (0, 0, 255)
    x0, y0 = round(du * scale), round(dv * scale)
    x1, y1 = round((du + bgr.shape[1]) * scale), round((dv + bgr.shape[0]) * scale)
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x1, preview.shape[1]), min(y1, preview.shape[0])
    if xb <= xa or yb <= ya:
        return
    small = cv2.resize(img, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    preview[ya:yb, xa:xb] = small[ya - y0:yb - y0, xa - x0:xb - x0]


def cracks_geojson(cracks: list[Crack], to_run, mm_per_px: float, opts: HfrOptions | None = None,
                   polygons: list | None = None) -> dict:
    """One Feature per crack (MultiPolygon, run frame metres, valid Simple Features: holes kept,
    vision.survey.export) plus its centreline LineString."""
    opts = opts or HfrOptions()
    feats = []
    for i, c in enumerate(cracks):
        poly = polygons[i] if polygons is not None else crack_polygon(c.outlines, c.holes, to_run, points=c.cells)
        centre = to_run(c.profile[:, :2]) if len(c.profile) else np.zeros((0, 2))
        line = [[round(float(x), 4), round(float(y), 4)] for x, y in centre]
        if len(line) == 1:
            line = line * 2
        ends = to_run(np.array([[c.u_min, 0.0], [c.u_max + 1, 0.0]]))
        props = {"id": c.id, "length_m": round(c.length_px * mm_per_px / 1000, 4),
                 "mean_width_mm": round(c.mean_width_px * mm_per_px, 3),
                 "max_width_mm": round(c.max_width_px * mm_per_px, 3), "branches": c.branches,
                 "confidence": round(float(c.confidence), 3),
                 # a speck by its own pixels, not the gaps it is joined across (as the survey counts it)
                 "confirmed": not is_speck((c.length_px - c.gap_px) * mm_per_px, c.confidence, opts.speck_mm,
                                           opts.speck_confidence),
                 "chainage_start_m": round(float(ends[0, 0]), 4), "chainage_end_m": round(float(ends[1, 0]), 4),
                 "lateral_m": round(float(np.mean(centre[:, 1])), 4) if len(centre) else None,
                 "centreline": line,
                 "width_profile": [[round(float(ch), 4), round(float(w * mm_per_px), 3)]
                                   for ch, w in zip(centre[:, 0], c.profile[:, 2])]}
        feats.append({"type": "Feature", "geometry": geojson_geometry(poly),
                      "properties": {"kind": "crack", **props}})
        if len(line) >= 2:
            feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": line},
                          "properties": {"kind": "centreline", "id": c.id}})
    return {"type": "FeatureCollection", "name": "cracks", "crs_note": "run frame, metres: x chainage forward, y left",
            "features": feats}


CLASS_KEYS = ("counted", "apart_reason", "orientation", "angle_deg", "zone", "lane_y_m", "severity", "width_band",
              "width_source")


def _add_classes(geo: dict, records: list) -> None:
    """The survey's classes of each crack into its Feature's properties (same order as the cracks)."""
    feats = [f for f in geo["features"] if f["properties"]["kind"] == "crack"]
    for f, r in zip(feats, records):
        f["properties"].update({k: getattr(r, k) for k in CLASS_KEYS})


def metrics_json(summary: M.RunSummary, geo: dict, mm_per_px: float, meta: dict) -> dict:
    """The method's Table 5 columns for the run and per crack."""
    k = mm_per_px
    run = {"count": summary.count, "total_length_m": round(summary.total_length_px * k / 1000, 4),
           "mean_width_mm": round(summary.mean_width_px * k, 3), "max_width_mm": round(summary.max_width_px * k, 3),
           "sci": round(summary.sci, 4), "continuity_m": round(summary.continuity_px * k / 1000, 4),
           "branches": summary.branches}
    per = [{key: f["properties"][key] for key in ("id", "length_m", "mean_width_mm", "max_width_mm", "branches",
                                                   "confidence", "confirmed", "chainage_start_m", "chainage_end_m",
                                                   "lateral_m", *CLASS_KEYS) if key in f["properties"]}
           for f in geo["features"] if f["properties"]["kind"] == "crack"]
    sure = [c for c in per if c["confirmed"] and c.get("counted", True)]
    run["count_confirmed"] = len(sure)
    run["total_length_confirmed_m"] = round(sum(c["length_m"] for c in sure), 4)
    return {"format": "rover-hfr-metrics", "version": 1, **meta, "run": run, "cracks": per}

