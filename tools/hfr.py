"""`rover-hfr BUNDLE`: refine, measure and report the cracks of a whole run.

The strip is processed tile by tile with an overlap (memory does not grow with run
length); a crack crossing tiles stays one crack (vision.hfr.crack_index). Writes
``BUNDLE/hfr/`` (docs/hfr.md): mask tiles aligned with the strip tiles, ``cracks.geojson``,
``metrics.json`` and ``report.html``. The new folder is built aside and swapped in at the
end, so a failed run never destroys an earlier result.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from core.errors import RoverError
from vision.backend.pipeline import (VARIANTS, OUT_DIR, HfrOptions, HfrResult, cracks_geojson,  # noqa: F401
                                     metrics_json, run_hfr)
from vision.backend.lock import BUSY_EXIT, BundleBusyError
from vision.hfr.refine import HfrConfig, load_hfr_config
from vision.survey.config import load_survey_config
from vision.survey.tabulate import summary_paragraph


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rover-hfr", description=__doc__.split("\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--variant", default="yolo+hfr", choices=VARIANTS)
    ap.add_argument("--config", type=Path, default=None, help="HFR parameters (default: the calibrated ones shipped)")
    ap.add_argument("--overlap-px", type=int, default=64, help="tile overlap, px")
    ap.add_argument("--no-stitch", action="store_true", help="never run the stitcher for a bundle without a strip")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--join-gap-mm", type=float, default=HfrOptions.join_gap_mm,
                    help="fragments whose ends line up across a gap this long are one crack (0 = off)")
    ap.add_argument("--edge-mm", type=float, default=HfrOptions.edge_mm,
                    help="report nothing this close to the strip's no-data edge (0 = off)")
    ap.add_argument("--speck-mm", type=float, default=HfrOptions.speck_mm,
                    help="cracks shorter than this and below --speck-confidence are listed but not confirmed")
    ap.add_argument("--speck-confidence", type=float, default=HfrOptions.speck_confidence,
                    help="detection confidence that confirms a short crack")
    ap.add_argument("--survey", type=Path, default=None,
                    help="survey settings YAML: crack rule, orientation, severity and width bands, lane bands, sections "
                         "(docs/hfr.md, Survey; default: the documented defaults)")
    ap.add_argument("--lane-offset-m", type=float, default=None,
                    help="this run: the vehicle's path, m left of the lane centre (survey key lane.vehicle_offset_m)")
    ap.add_argument("--section-length-m", type=float, default=None,
                    help="section length, m (survey key section_length_m; default 10 or the whole run if shorter)")
    ap.add_argument("--model", type=Path, default=None,
                    help="detect afresh with this detector ONNX file (with its <model>.decode.json), not the "
                         "bundle's on-board detections.jsonl (default: those, else the shipped model)")
    ap.add_argument("--detect-afresh", action="store_true",
                    help="detect on the strip even when the bundle holds the on-board detections.jsonl")
    ap.add_argument("-v", "--verbose", action="store_true", help="per-crack lines (DEBUG) on stderr")
    ap.add_argument("--engine", choices=("local", "ray"), default="local",
                    help="local: this process (default); ray: the tiles as Ray tasks (pip install '.[fleet]')")
    ap.add_argument("--address", default=None,
                    help="engine ray: the cluster (auto or HOST:PORT); none = start a local Ray, stop it at the end")
    ap.add_argument("--workers", type=int, default=None,
                    help="engine ray: tile workers (default: 1 for a local Ray, every CPU of a named cluster)")
    a = ap.parse_args(argv)
    if a.verbose:
        logging.basicConfig(level=logging.DEBUG, format="%(name)s: %(message)s", stream=sys.stderr)
    say = (lambda m: None) if a.quiet else (lambda m: print(f"rover-hfr: {m}", file=sys.stderr))
    engine = None
    try:
        cfg = load_hfr_config(a.config)
        if a.model is not None:        # a model asked for by name must exist: no silent seedless run
            from vision.model_files import resolve_model
            resolve_model(a.model)
        over = {k: v for k, v in (("section_length_m", a.section_length_m),) if v is not None}
        if a.lane_offset_m is not None:
            over["lane"] = {"vehicle_offset_m": a.lane_offset_m}
        survey = load_survey_config(a.survey, over)
        if a.engine == "ray" or a.address is not None or a.workers is not None:
            from vision.backend.ray_engine import engine_from_args
            # connected before anything is written: a cluster that does not answer leaves no trace
            engine = engine_from_args(a.engine, a.address, a.workers)
        res = run_hfr(a.bundle, HfrOptions(a.variant, a.overlap_px, not a.no_stitch, not a.quiet,
                                             join_gap_mm=a.join_gap_mm, edge_mm=a.edge_mm, speck_mm=a.speck_mm,
                                             speck_confidence=a.speck_confidence, survey=survey, model=a.model,
                                             detect_afresh=a.detect_afresh or a.model is not None),
                      cfg, say, engine=engine)
    except BundleBusyError as e:       # another run holds it: a queue tries again later, not a failure
        print(f"rover-hfr: error: {e}", file=sys.stderr)
        return BUSY_EXIT
    except RoverError as e:
        print(f"rover-hfr: error: {e}", file=sys.stderr)
        return 1
    finally:
        if engine is not None:
            engine.close()
    s = res.summary
    print(f"rover-hfr: {s.count} crack(s) over {res.tiles} tile(s) in {res.seconds:.1f} s -> {res.out_dir}")
    for n in res.notes:
        print(f"rover-hfr: note: {n}")
    try:
        print("rover-hfr: " + summary_paragraph(json.loads((res.out_dir / "metrics.json").read_text())))
    except (OSError, ValueError) as e:
        print(f"rover-hfr: note: no summary ({e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
