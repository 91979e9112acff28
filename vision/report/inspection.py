"""The inspection report: one self-contained HTML page (no network at all).

Strip preview with the crack overlay (embedded JPEG data URIs, split into readable
rows), the table of cracks, a width-along-chainage plot drawn as inline SVG, the run's
facts (date, vehicle, distance, frames, flagged seams) and every note about the input.
An inline script records on ``<body data-images="loaded/total">`` whether all images
decoded, which the headless-browser test reads.
"""
from __future__ import annotations

import base64
import csv
import html
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from core.bundle import BundleReader
from core.errors import BundleError, RoverError

ROW_PX = 1600           # preview rows: at most this wide
PLOT_W, PLOT_H = 900, 260
COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def gather_facts(bundle: Path, notes: list[str]) -> dict:
    """Date, vehicle, distance, frames, flagged seams; each unreadable item becomes a note."""
    facts: dict = {"bundle": bundle.name, "date": None, "vehicle": None, "distance_m": None,
                   "frames": None, "flagged_seams": None, "stop_reason": None}
    try:
        rd = BundleReader(bundle)
    except BundleError as e:
        notes.append(f"partial bundle: {e}")
        rd = None
    if rd is not None:
        for key, fn in (("frames", lambda: len(rd.frames())),
                        ("distance_m", lambda: float(rd.speed()["distance_m"][-1]) if len(rd.speed()) else 0.0)):
            try:
                facts[key] = fn()
            except (RoverError, OSError, IndexError) as e:
                notes.append(f"partial bundle: {e}")
        try:
            man = rd.manifest()
        except BundleError as e:
            man = None
            notes.append(str(e))
        if man is None:
            notes.append(f"{bundle / 'manifest.json'}: missing: the run did not close cleanly (crashed?); "
                         "results cover what was recorded")
        else:
            facts["date"] = man.get("start_utc")
            facts["vehicle"] = man.get("vehicle")
            facts["stop_reason"] = man.get("stop_reason")
    if facts["vehicle"] is None and "_" in bundle.name:
        facts["vehicle"] = bundle.name.split("_", 1)[1]
    if facts["date"] is None and len(bundle.name) >= 16 and bundle.name[8:9] == "T":
        n = bundle.name
        facts["date"] = f"{n[0:4]}-{n[4:6]}-{n[6:8]}T{n[9:11]}:{n[11:13]}:{n[13:15]}Z"
    placements = bundle / "strip" / "placements.csv"
    if placements.exists():
        try:
            with placements.open(newline="") as fh:
                facts["flagged_seams"] = sum(1 for r in csv.DictReader(fh) if (r.get("fallback") or "0").strip() == "1")
        except (OSError, csv.Error) as e:
            notes.append(f"{placements}: unreadable: {e}")
    return facts


def _data_uri(img: np.ndarray) -> str:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise RoverError("cannot encode the preview image")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _preview_rows(preview: np.ndarray | None, row_px: int) -> list[str]:
    if preview is None or preview.size == 0:
        return []
    return [_data_uri(preview[:, x:x + row_px]) for x in range(0, preview.shape[1], row_px)]


def width_plot_svg(geo: dict) -> str:
    """Width (mm) along chainage (m), one polyline per crack, as inline SVG."""
    series = [(f["properties"]["id"], np.array(f["properties"]["width_profile"], float).reshape(-1, 2))
              for f in geo["features"] if f["properties"].get("kind") == "crack"]
    series = [(i, s) for i, s in series if len(s)]
    ml, mr, mt, mb = 56, 16, 14, 40
    w, h = PLOT_W - ml - mr, PLOT_H - mt - mb
    if not series:
        return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{PLOT_W}" height="80" role="img">'
                '<text x="10" y="40">no cracks: no width profile</text></svg>')
    allp = np.vstack([s for _, s in series])
    x0, x1 = float(allp[:, 0].min()), float(allp[:, 0].max())
    if x1 - x0 < 1e-6:
        x0, x1 = x0 - 0.5, x1 + 0.5
    y1 = float(allp[:, 1].max()) * 1.1 or 1.0
    sx = lambda x: ml + (x - x0) / (x1 - x0) * w
    sy = lambda y: mt + h - y / y1 * h
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{PLOT_W}" height="{PLOT_H}" role="img" '
           'aria-label="crack width along chainage" font-family="sans-serif" font-size="11">',
           f'<rect x="{ml}" y="{mt}" width="{w}" height="{h}" fill="#fafafa" stroke="#999"/>']
    for k in range(6):
        xv = x0 + (x1 - x0) * k / 5
        yv = y1 * k / 5
        out.append(f'<text x="{sx(xv):.1f}" y="{mt + h + 16}" text-anchor="middle">{xv:.2f}</text>')
        out.append(f'<text x="{ml - 6}" y="{sy(yv) + 4:.1f}" text-anchor="end">{yv:.1f}</text>')
        out.append(f'<line x1="{ml}" x2="{ml + w}" y1="{sy(yv):.1f}" y2="{sy(yv):.1f}" stroke="#e5e5e5"/>')
    out.append(f'<text x="{ml + w / 2}" y="{PLOT_H - 6}" text-anchor="middle">chainage (m)</text>')
    out.append(f'<text x="14" y="{mt + h / 2}" transform="rotate(-90 14 {mt + h / 2})" text-anchor="middle">width (mm)</text>')
    for i, s in series:
        col = COLOURS[(i - 1) % len(COLOURS)]
        pts = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in s)
        out.append(f'<polyline class="crack-width" data-crack="{i}" fill="none" stroke="{col}" stroke-width="1.5" points="{pts}"/>')
    out.append("</svg>")
    return "\n".join(out)


def _fmt(v, nd=2) -> str:
    if v is None:
        return "–"
    return f"{v:.{nd}f}" if isinstance(v, float) else html.escape(str(v))


def write_report(path: Path, facts: dict, met: dict, geo: dict, preview: np.ndarray | None, scale: float,
                 origin: tuple[int, int], to_run: Callable, mm_per_px: float, row_px: int = ROW_PX) -> None:
    e = html.escape
    run = met["run"]
    rows = _preview_rows(preview, row_px)
    fact_rows = [("Date (UTC)", facts.get("date")), ("Vehicle", facts.get("vehicle")), ("Bundle", facts.get("bundle")),
                 ("Distance (odometry)", f"{facts['distance_m']:.2f} m" if facts.get("distance_m") is not None else None),
                 ("Frames", facts.get("frames")), ("Flagged seams", facts.get("flagged_seams")),
                 ("Stop reason", facts.get("stop_reason")), ("Variant", met.get("variant")), ("Seeds", met.get("seeds")),
                 ("Strip resolution", f"{mm_per_px:g} mm/px"), ("Tiles refined", met.get("tiles"))]
    start_m = float(to_run(np.array([[origin[0], 0.0]]))[0, 0]) if rows else 0.0
    from vision.report.survey import CRACK_COLUMNS, SORT_SCRIPT, sortable_table, survey_html
    survey = survey_html(met, geo)
    table = "\n".join(
        f"<tr><td>{c['id']}</td><td>{c['chainage_start_m']:.3f}</td><td>{c['chainage_end_m']:.3f}</td>"
        f"<td>{c['length_m']:.3f}</td><td>{c['mean_width_mm']:.2f}</td><td>{c['max_width_mm']:.2f}</td>"
        f"<td>{_fmt(c['lateral_m'], 3)}</td><td>{c['branches']}</td><td>{c['confidence']:.2f}</td>"
        f"<td>{'yes' if c.get('confirmed', True) else 'speck?'}</td></tr>"
        for c in met["cracks"])
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'">
<title>Crack inspection report: {e(str(facts.get('bundle')))}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; }}
table {{ border-collapse: collapse; margin: .5em 0 1.5em; }}
td, th {{ border: 1px solid #bbb; padding: 3px 8px; text-align: right; }}
th {{ background: #eee; }} th[data-sort=up]::after {{ content: " \\25B2"; }} th[data-sort=down]::after {{ content: " \\25BC"; }}
td:first-child, th:first-child {{ text-align: left; }}
.preview img {{ display: block; max-width: 100%; margin-bottom: 4px; border: 1px solid #888; }}
.notes li {{ color: #8a4b00; }}
</style></head>
<body data-images="pending">
<h1>Crack inspection report</h1>
<h2>Run</h2>
<table class="facts">{''.join(f'<tr><th>{e(k)}</th><td>{_fmt(v)}</td></tr>' for k, v in fact_rows)}</table>
<h2>Summary (method's Table 5)</h2>
<table class="summary"><tr><th>Cracks</th><th>Confirmed</th><th>Total length (m)</th><th>Mean width (mm)</th><th>Max width (mm)</th>
<th>SCI</th><th>Continuity (m)</th><th>Branches</th></tr>
<tr><td>{run['count']}</td><td>{run.get('count_confirmed', run['count'])}</td><td>{run['total_length_m']:.3f}</td><td>{run['mean_width_mm']:.2f}</td>
<td>{run['max_width_mm']:.2f}</td><td>{run['sci']:.3f}</td><td>{run['continuity_m']:.3f}</td><td>{run['branches']}</td></tr></table>
{survey}
{('<h2>Notes</h2><ul class="notes">' + ''.join(f'<li>{e(n)}</li>' for n in met.get('notes', [])) + '</ul>') if met.get('notes') else ''}
<h2>Cracks</h2>
{(sortable_table('cracks', CRACK_COLUMNS, [{**c, 'confirmed': 'yes' if c.get('confirmed', True) else 'speck?'}
                                             for c in met['cracks']]) + '<p>Every crack is listed; "Counted" ones meet the crack rule. '
  f'Confirmed: at least {met.get("speck_mm", 80):g} mm long or detected with confidence {met.get("speck_confidence", 0.6):g} '
  'or more. Click a column heading to sort.</p>') if met['cracks'] and survey else
 ('<table class="cracks"><tr><th>#</th><th>Chainage from (m)</th><th>to (m)</th><th>Length (m)</th><th>Mean width (mm)</th>'
  '<th>Max width (mm)</th><th>Lateral (m, left +)</th><th>Branches</th><th>Confidence</th><th>Confirmed</th></tr>'
  + table + f'</table><p>Confirmed: at least {met.get("speck_mm", 80):g} mm long or detected with confidence '
  f'{met.get("speck_confidence", 0.6):g} or more; the short, unsure rest are mostly texture specks.</p>')
  if met['cracks'] else '<p class="empty">No cracks found.</p>'}
{'' if survey else '<h2>Width along chainage</h2>' + width_plot_svg(geo)}
<h2>Strip with cracks (red)</h2>
<p>Chainage grows to the right from {start_m:.2f} m; each row is {row_px / max(scale, 1e-9) * mm_per_px / 1000:.2f} m of strip
at {1 / max(scale, 1e-9) * mm_per_px:.2f} mm per preview pixel; the top of each row is the vehicle's left.</p>
<div class="preview">{''.join(f'<img alt="strip preview part {i + 1}" src="{u}">' for i, u in enumerate(rows)) or '<p>No strip.</p>'}</div>
<script>
{SORT_SCRIPT if survey else ''}
window.addEventListener('load', function () {{
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++;
  document.body.setAttribute('data-images', ok + '/' + imgs.length);
}});
</script>
</body></html>
"""
    path.write_text(page, encoding="utf-8")
