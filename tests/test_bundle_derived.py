"""Derived folders (hfr/) stay out of the manifest that seals what the rover recorded."""
from vision.backend.pipeline import HfrOptions, run_hfr

from hfr_synth import make_bundle

OPTS = HfrOptions(progress=False)


def test_the_refinement_leaves_the_recorded_bundle_sound(tmp_path):
    """hfr/ is derived, rewritten by every refinement: the manifest (what the rover recorded)
    leaves it out, so `rover bundle check` still passes after rover-hfr."""
    from core.bundle import content_files
    from rover.bundle_check import check_bundle
    from rover.bundle_repair import repair_bundle
    b, _ = make_bundle(tmp_path / "run", length_px=600, tile_px=256)
    repair_bundle(b)
    assert check_bundle(b) == []
    run_hfr(b, OPTS, say=lambda m: None)
    assert (b / "hfr" / "metrics.json").is_file()
    assert check_bundle(b) == []
    assert not any(p.relative_to(b).parts[0] == "hfr" for p in content_files(b))
    (b / "strip" / "strip.json").write_text("{}")          # a recorded file changed: still found
    assert any("sha256 differs" in p for p in check_bundle(b))
