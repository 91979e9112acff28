"""The report's survey part: section chart, crack map by severity, width percentiles per section,
sortable section and crack tables (inline SVG and one inline script; nothing from the network)."""
from __future__ import annotations

import html

import numpy as np

SEV_COLOUR = {"L": "#e6b400", "M": "#ff7f0e", "H": "#d62728"}
APART_COLOUR = "#9a9a9a"
W, H = 900, 260


def _axes(x0: float, x1: float, y0: float, y1: float, ml=56, mr=56, mt=14, mb=40, h=H):
    w, hh = W - ml - mr, h - mt - mb
    sx = lambda x: ml + (x - x0) / max(x1 - x0, 1e-9) * w
    sy = lambda y: mt + hh - (y - y0) / max(y1 - y0, 1e-9) * hh
    return sx, sy, (ml, mt, w, hh)


def _ticks(out, sx, sy, box, x0, x1, y0, y1, ylabel, h=H, fmt="{:.1f}"):
    ml, mt, w, hh = box
    out.append(f'<rect x="{ml}" y="{mt}" width="{w}" height="{hh}" fill="#fafafa" stroke="#999"/>')
    for k in range(6):
        xv, yv = x0 + (x1 - x0) * k / 5, y0 + (y1 - y0) * k / 5
        out.append(f'<text x="{sx(xv):.1f}" y="{mt + hh + 16}" text-anchor="middle">{xv:.1f}</text>')
        out.append(f'<text x="{ml - 6}" y="{sy(yv) + 4:.1f}" text-anchor="end">{fmt.format(yv)}</text>')
        out.append(f'<line x1="{ml}" x2="{ml + w}" y1="{sy(yv):.1f}" y2="{sy(yv):.1f}" stroke="#e5e5e5"/>')
    out.append(f'<text x="{ml + w / 2}" y="{h - 6}" text-anchor="middle">chainage (m)</text>')
    out.append(f'<text x="14" y="{mt + hh / 2}" transform="rotate(-90 14 {mt + hh / 2})" text-anchor="middle">{ylabel}</text>')


def section_chart_svg(sections: list[dict]) -> str:
    """Cracking length per section stacked by severity (bars) and the partial PCI (line, right axis)."""
    if not sections:
        return '<svg xmlns="http://www.w3.org/2000/svg" width="900" height="60"><text x="10" y="30">no sections</text></svg>'
    x0, x1 = sections[0]["chainage_start_m"], sections[-1]["chainage_end_m"]
    sev = lambda s, k: sum(s[f"{o}_{k}_m"] for o in ("longitudinal", "transverse", "other"))
    top = max(max(sum(sev(s, k) for k in "LMH") for s in sections) * 1.1, 0.1)
    sx, sy, box = _axes(x0, x1, 0.0, top, mt=28)
    py = lambda p: box[1] + box[3] - p / 100.0 * box[3]
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="section-chart" width="{W}" height="{H}" role="img" '
           'aria-label="cracking per section by severity, and the partial PCI" font-family="sans-serif" font-size="11">']
    _ticks(out, sx, sy, box, x0, x1, 0.0, top, "cracking length (m)", fmt="{:.2f}")
    for s in sections:
        a, b = sx(s["chainage_start_m"]) + 1, sx(s["chainage_end_m"]) - 1
        base = 0.0
        for k in "LMH":
            v = sev(s, k)
            if v > 0:
                out.append(f'<rect class="sev-{k}" data-section="{s["section"]}" x="{a:.1f}" y="{sy(base + v):.1f}" '
                           f'width="{max(b - a, 1):.1f}" height="{sy(base) - sy(base + v):.1f}" fill="{SEV_COLOUR[k]}">'
                           f'<title>section {s["section"]}: {v:.2f} m of {k}</title></rect>')
                base += v
    pts = " ".join(f'{sx((s["chainage_start_m"] + s["chainage_end_m"]) / 2):.1f},{py(s["pci_lt_cracking_only"]):.1f}'
                   for s in sections)
    out.append(f'<polyline class="pci-line" fill="none" stroke="#1f4e9c" stroke-width="2" points="{pts}"/>')
    for s in sections:
        out.append(f'<circle cx="{sx((s["chainage_start_m"] + s["chainage_end_m"]) / 2):.1f}" cy="{py(s["pci_lt_cracking_only"]):.1f}" '
                   f'r="3" fill="#1f4e9c"><title>partial PCI {s["pci_lt_cracking_only"]:.1f}</title></circle>')
    ml, mt, w, hh = box
    for k in range(6):
        out.append(f'<text x="{ml + w + 6}" y="{py(20 * k) + 4:.1f}" fill="#1f4e9c">{20 * k}</text>')
    out.append(f'<text x="{W - 8}" y="{mt + hh / 2}" transform="rotate(90 {W - 8} {mt + hh / 2})" text-anchor="middle" '
               'fill="#1f4e9c">partial PCI (L&amp;T cracking only)</text>')
    out.append(_legend(ml, mt - 8))
    out.append("</svg>")
    return "\n".join(out)


def _legend(x: float, y: float) -> str:
    items = [(SEV_COLOUR[k], f"{k} severity") for k in "LMH"] + [(APART_COLOUR, "not counted")]
    return "".join(f'<rect x="{x + 110 * i}" y="{y - 9}" width="10" height="10" fill="{c}"/>'
                   f'<text x="{x + 110 * i + 14}" y="{y}">{html.escape(t)}</text>' for i, (c, t) in enumerate(items))


def crack_map_svg(geo: dict, sections: list[dict]) -> str:
    """Every crack's outline in the run frame, coloured by severity (grey: listed apart, not counted);
    the lateral axis is stretched to be readable (scale given on the axis)."""
    feats = [f for f in geo["features"] if f["properties"].get("kind") == "crack" and f["geometry"]["coordinates"]]
    if not feats:
        return '<svg xmlns="http://www.w3.org/2000/svg" width="900" height="60"><text x="10" y="30">no cracks</text></svg>'
    pts = np.array([p for f in feats for poly in f["geometry"]["coordinates"] for p in poly[0]], float)
    x0, x1 = (sections[0]["chainage_start_m"], sections[-1]["chainage_end_m"]) if sections else (pts[:, 0].min(), pts[:, 0].max())
    y0, y1 = float(pts[:, 1].min()) - 0.05, float(pts[:, 1].max()) + 0.05
    h = 234
    sx, sy, box = _axes(x0, x1, y0, y1, h=h, mt=28)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="crack-map" width="{W}" height="{h}" role="img" '
           'aria-label="crack map coloured by severity" font-family="sans-serif" font-size="11">']
    _ticks(out, sx, sy, box, x0, x1, y0, y1, "lateral (m, left +)", h=h, fmt="{:.2f}")
    for s in sections[1:]:
        out.append(f'<line x1="{sx(s["chainage_start_m"]):.1f}" x2="{sx(s["chainage_start_m"]):.1f}" y1="{box[1]}" '
                   f'y2="{box[1] + box[3]}" stroke="#888" stroke-dasharray="3,3"/>')
    for f in feats:
        p = f["properties"]
        col = SEV_COLOUR.get(p.get("severity"), "#d62728") if p.get("counted", True) else APART_COLOUR
        d = " ".join("M" + " L".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in ring) + " Z"
                     for poly in f["geometry"]["coordinates"] for ring in poly)
        out.append(f'<path class="crack-shape sev-{html.escape(str(p.get("severity")))}" data-crack="{p["id"]}" d="{d}" '
                   f'fill="{col}" stroke="{col}" stroke-width="0.8" fill-rule="evenodd"><title>crack {p["id"]}: '
                   f'{p["length_m"]:.2f} m, {p["mean_width_mm"]:.1f} mm, {html.escape(str(p.get("orientation")))}, '
                   f'{html.escape(str(p.get("severity")))}</title></path>')
    out.append(_legend(box[0], box[1] - 8))
    out.append("</svg>")
    return "\n".join(out)


def width_percentiles_svg(sections: list[dict]) -> str:
    """Per section: the 10-90 % band of crack width (length-weighted) and its median."""
    have = [s for s in sections if s.get("width_mm_p50") is not None]
    if not have:
        return '<svg xmlns="http://www.w3.org/2000/svg" width="900" height="60"><text x="10" y="30">no widths</text></svg>'
    x0, x1 = sections[0]["chainage_start_m"], sections[-1]["chainage_end_m"]
    top = max(s["width_mm_p90"] for s in have) * 1.15 or 1.0
    sx, sy, box = _axes(x0, x1, 0.0, top)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="width-chart" width="{W}" height="{H}" role="img" '
           'aria-label="crack width percentiles per section" font-family="sans-serif" font-size="11">']
    _ticks(out, sx, sy, box, x0, x1, 0.0, top, "crack width (mm)")
    for s in have:
        a, b = sx(s["chainage_start_m"]) + 2, sx(s["chainage_end_m"]) - 2
        out.append(f'<rect class="width-band" data-section="{s["section"]}" x="{a:.1f}" y="{sy(s["width_mm_p90"]):.1f}" '
                   f'width="{max(b - a, 1):.1f}" height="{sy(s["width_mm_p10"]) - sy(s["width_mm_p90"]):.1f}" fill="#9ecae1">'
                   f'<title>section {s["section"]}: 10 % {s["width_mm_p10"]:.1f}, median {s["width_mm_p50"]:.1f}, '
                   f'90 % {s["width_mm_p90"]:.1f} mm</title></rect>')
        out.append(f'<line x1="{a:.1f}" x2="{b:.1f}" y1="{sy(s["width_mm_p50"]):.1f}" y2="{sy(s["width_mm_p50"]):.1f}" '
                   'stroke="#08519c" stroke-width="2"/>')
    out.append("</svg>")
    return "\n".join(out)


def _cell(v) -> str:
    if v is None or v == "":
        return '<td data-v="">–</td>'
    if isinstance(v, bool):
        return f'<td data-v="{int(v)}">{"yes" if v else "no"}</td>'
    if isinstance(v, (int, float)):
        return f'<td data-v="{v}">{v:.3f}</td>' if isinstance(v, float) else f'<td data-v="{v}">{v}</td>'
    return f'<td data-v="{html.escape(str(v))}">{html.escape(str(v))}</td>'


def sortable_table(cls: str, columns: list[tuple[str, str]], rows: list[dict]) -> str:
    head = "".join(f'<th data-col="{i}" title="click to sort">{html.escape(t)}</th>' for i, (_, t) in enumerate(columns))
    body = "\n".join("<tr>" + "".join(_cell(r.get(k)) for k, _ in columns) + "</tr>" for r in rows)
    return f'<div style="overflow-x: auto"><table class="{cls} sortable"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


SECTION_COLUMNS = [("section", "#"), ("chainage_start_m", "From (m)"), ("chainage_end_m", "To (m)"),
                   ("surveyed_area_m2", "Surveyed (m²)"), ("cracks", "Cracks"), ("cracking_length_m", "Cracking (m)"),
                   ("longitudinal_L_m", "Long. L (m)"), ("longitudinal_M_m", "Long. M"), ("longitudinal_H_m", "Long. H"),
                   ("transverse_L_m", "Trans. L (m)"), ("transverse_M_m", "Trans. M"), ("transverse_H_m", "Trans. H"),
                   ("other_L_m", "Other L (m)"), ("other_M_m", "Other M"), ("other_H_m", "Other H"),
                   ("density_pct", "Density (m/100 m²)"), ("deduct_L", "DV L"), ("deduct_M", "DV M"), ("deduct_H", "DV H"),
                   ("corrected_deduct", "CDV"), ("pci_lt_cracking_only", "Partial PCI"),
                   ("width_mm_p10", "Width 10 % (mm)"), ("width_mm_p50", "median"), ("width_mm_p90", "90 %")]
CRACK_COLUMNS = [("id", "#"), ("chainage_start_m", "From (m)"), ("chainage_end_m", "To (m)"), ("length_m", "Length (m)"),
                 ("mean_width_mm", "Mean width (mm)"), ("max_width_mm", "Max width (mm)"), ("orientation", "Orientation"),
                 ("angle_deg", "Angle (°)"), ("zone", "Zone"), ("lane_y_m", "Lane position (m, left +)"),
                 ("severity", "Severity"), ("width_band", "Width band (mm)"), ("counted", "Counted"),
                 ("apart_reason", "Why not"), ("confidence", "Confidence"), ("confirmed", "Confirmed")]

SORT_SCRIPT = r"""
document.querySelectorAll('table.sortable').forEach(function (t) {
  t.querySelectorAll('th').forEach(function (th, i) {
    th.style.cursor = 'pointer';
    th.addEventListener('click', function () {
      var body = t.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var up = th.getAttribute('data-sort') !== 'up';
      t.querySelectorAll('th').forEach(function (o) { o.removeAttribute('data-sort'); });
      th.setAttribute('data-sort', up ? 'up' : 'down');
      rows.sort(function (a, b) {
        var x = a.cells[i].getAttribute('data-v'), y = b.cells[i].getAttribute('data-v');
        var nx = parseFloat(x), ny = parseFloat(y);
        var c = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : String(x).localeCompare(String(y));
        return up ? c : -c;
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
// report.html#sort=TABLE:COLUMN opens the page sorted (a link to a sorted view; the browser test uses it)
(function () {
  var m = /sort=([a-z]+):(\d+)/.exec(location.hash);
  var t = m && document.querySelector('table.sortable.' + m[1]);
  if (t && t.querySelectorAll('th')[+m[2]]) t.querySelectorAll('th')[+m[2]].click();
})();
"""


def survey_html(met: dict, geo: dict) -> str:
    """The survey sections of the page (empty when metrics.json has no survey)."""
    sv, secs = met.get("survey"), met.get("sections") or []
    if not sv:
        return ""
    e = html.escape
    rows = [("Cracks (the rule)", sv["count"]), ("Listed apart (not counted)", sv["listed_apart"]),
            ("Total length (m)", sv["total_length_m"]), ("Mean width (mm, length-weighted)", sv["mean_width_mm"])]
    rows += [(f"Length {k} (m)", v) for k, v in sv["length_by_orientation_m"].items()]
    rows += [(f"Length, severity {k} (m)", v) for k, v in sv["length_by_severity_m"].items()]
    rows += [(f"Length in zone {k} (m)", v) for k, v in sv["length_by_zone_m"].items()]
    rows += [(f"Length, width band {k} mm (m)", v) for k, v in sv["length_by_width_band_m"].items()]
    r = sv["rule"]
    return f"""
<h2>Survey</h2>
<p class="rule">One crack: crack pixels joined across gaps of at most {r['join_gap_mm']:g} mm, at least
{r['min_length_mm']:g} mm long and {r['min_width_mm']:g} mm wide (mean); the rest are listed apart, not counted.
Width: the crack's extent across its centreline, read from the strip's cross-profile below the pixel.
Orientation: longitudinal within {sv['orientation_tolerance_deg']:g}° of the direction of travel, transverse within
{sv['orientation_tolerance_deg']:g}° of across (AASHTO R 85). Zones: lane bands with the vehicle's path
{sv['vehicle_offset_m']:+.2f} m from the lane centre (left +).</p>
<table class="survey-summary">{''.join(f'<tr><th>{e(k)}</th><td>{_fmt(v)}</td></tr>' for k, v in rows)}</table>
<p class="severity-note"><strong>Severity</strong> (ASTM D6433, longitudinal and transverse cracking): L below
{sv['severity_mm'][0]:g} mm, M {sv['severity_mm'][0]:g}-{sv['severity_mm'][1]:g} mm, H above {sv['severity_mm'][1]:g} mm mean width.
{e(sv['severity_note'])}</p>
<h2>Sections ({sv['section_length_m']} m)</h2>
<p class="pci-label"><strong>{e(sv['pci_label'])}.</strong> Density is metres of cracking per 100 m² of the surveyed
strip (what the camera saw), not of the whole lane.</p>
{section_chart_svg(secs)}
{sortable_table('sections', SECTION_COLUMNS, secs)}
<p class="source">Deduct values: {e(sv['deduct_source'])}</p>
<h2>Crack map by severity</h2>
{crack_map_svg(geo, secs)}
<h2>Crack width per section (10 %, median, 90 %, length-weighted)</h2>
{width_percentiles_svg(secs)}
"""


def _fmt(v) -> str:
    if v is None:
        return "–"
    return f"{v:.3f}" if isinstance(v, float) else html.escape(str(v))
