"""The survey on a real simulated run: valid polygons, the GeoPackage, tables that add up, CLI errors."""
import csv
import json

import pytest
import shapely
from shapely.geometry import shape

from tools import hfr as H


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    from drivers.sim.offline import render_bundle
    from core.config import load_config
    cfg = load_config(None, {"sim": {"road": {"length_m": 4.5, "crack_width_mm": [0.5, 15.0], "longitudinal_cracks": 3}},
                             "camera": {"fps": 5.0}})
    b = render_bundle(cfg, tmp_path_factory.mktemp("sim") / "20261215T060000Z_sim02", 2.5)
    assert H.main([str(b), "--quiet", "--variant", "hfr-only", "--section-length-m", "1"]) == 0
    return b


def test_polygons_are_valid_and_the_geopackage_holds_them(sim_run):
    geo = json.loads((sim_run / "hfr" / "cracks.geojson").read_text())
    cracks = [f for f in geo["features"] if f["properties"]["kind"] == "crack"]
    assert len(cracks) >= 3
    geoms = [shape(f["geometry"]) for f in cracks]
    assert all(g.is_valid and not g.is_empty and g.geom_type == "MultiPolygon" for g in geoms)
    pyogrio = pytest.importorskip("pyogrio")
    _, _, wkb, fields = pyogrio.raw.read(sim_run / "hfr" / "cracks.gpkg", layer="cracks")
    assert len(wkb) == len(cracks) and all(shapely.from_wkb(w).is_valid for w in wkb)


def test_tables_add_up_and_classes_are_filled(sim_run):
    met = json.loads((sim_run / "hfr" / "metrics.json").read_text())
    sv = met["survey"]
    with (sim_run / "hfr" / "cracks.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(met["cracks"])
    counted = [r for r in rows if r["counted"] == "True"]
    assert len(counted) == sv["count"] == met["run"]["count"]
    assert sum(float(r["length_m"]) for r in counted) == pytest.approx(sv["total_length_m"], abs=0.01)
    assert {r["orientation"] for r in rows} <= {"longitudinal", "transverse", "other"}
    assert {r["severity"] for r in rows} <= {"L", "M", "H"}
    assert all(r["zone"] for r in rows) and all(r["width_band"] for r in rows)
    with (sim_run / "hfr" / "sections.csv").open() as fh:
        secs = list(csv.DictReader(fh))
    assert len(secs) >= 2 and sv["section_length_m"] == 1.0
    # every crack's length shared among the sections it crosses, never twice
    assert sum(float(s["cracking_length_m"]) for s in secs) == pytest.approx(sv["total_length_m"], abs=0.01)
    for s in secs:
        assert 0 <= float(s["pci_lt_cracking_only"]) <= 100 and float(s["surveyed_area_m2"]) > 0


def test_cli_refuses_bad_survey_settings_naming_the_key(sim_run, tmp_path, capsys):
    assert H.main([str(sim_run), "--quiet", "--variant", "hfr-only", "--section-length-m", "50"]) == 1
    err = capsys.readouterr().err
    assert "section_length_m" in err and "longer than the run" in err
    assert "0 tile(s)" not in err and not (sim_run / ".hfr.tmp").exists()   # refused before any tile
    bad = tmp_path / "survey.yaml"
    bad.write_text("lane:\n  bands:\n  - {zone: a, from_m: -1, to_m: 0.3}\n  - {zone: b, from_m: 0.2, to_m: 1}\n")
    assert H.main([str(sim_run), "--quiet", "--survey", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "survey.yaml" in err and "lane.bands[1]" in err
    assert (sim_run / "hfr" / "metrics.json").exists()             # the earlier result is kept


def test_cli_ends_with_a_summary_paragraph(sim_run, capsys):
    assert H.main([str(sim_run), "--quiet", "--variant", "hfr-only"]) == 0
    out = capsys.readouterr().out
    assert "crack(s) under the rule" in out and "partial PCI (L&T cracking only)" in out
