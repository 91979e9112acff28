"""rover-hfr against hostile bundles (issue 16): detection boxes far beyond the strip, and a strip
that cannot be stitched (a failed run, never "0 crack(s)" with exit 0)."""
from __future__ import annotations

import json
import shutil

import pytest

from core.errors import RoverError
from tools import hfr as H
from vision.backend.pipeline import HfrOptions, run_hfr
from vision.hfr.bundle_seeds import DetectionSeeds

from hfr_synth import make_bundle


@pytest.mark.parametrize("bbox", [[0, 0, 1e6, 1e6], [0, 0, 1e300, 5], [0, 0, float("inf"), 5],
                                  [100000, 0, 100020, 20]])
def test_a_detection_box_too_large_or_off_the_strip_is_skipped_before_allocation(tmp_path, bbox):
    b, _ = make_bundle(tmp_path / "run", length_px=300)
    good = (b / "detections.jsonl").read_text().splitlines()
    hostile = json.dumps({"event": "detection", "bbox_px": bbox, "confidence": 0.9,
                          "mask": {"polygon": [[0, 0], [10, 0], [10, 10]]}})
    (b / "detections.jsonl").write_text("\n".join([hostile, *good]) + "\n")
    src = DetectionSeeds.load(b / "detections.jsonl")
    assert src.skipped_lines == 1 and len(src) == len([g for g in good if g.strip()])


def test_a_failed_stitch_is_a_failed_run(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=300)
    shutil.rmtree(b / "strip")
    rows = (b / "frames.csv").read_text().splitlines()
    (b / "frames.csv").write_text("\n".join([rows[0], *reversed(rows[1:])]) + "\n")   # stitching must fail
    with pytest.raises(RoverError, match="stitching failed"):
        run_hfr(b, HfrOptions(progress=False), say=lambda m: None)
    assert H.main([str(b), "--quiet"]) != 0
    assert not (b / "hfr" / "metrics.json").exists()
