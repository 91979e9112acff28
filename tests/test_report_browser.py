"""report.html rendered by a real headless Chromium: it renders, and every image loads.

Needs the Debian packages ``chromium`` (``apt-get install -y chromium chromium-driver``);
skipped with that message when no Chromium is installed.
"""
import re
import shutil
import subprocess

import pytest

from vision.backend.pipeline import HfrOptions, run_hfr

from hfr_synth import make_bundle

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium: apt-get install -y chromium chromium-driver")


def _dump_dom(page, tmp_path, fragment: str = "") -> str:
    profile = tmp_path / "profile"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--no-first-run", f"--user-data-dir={profile}", "--virtual-time-budget=5000", "--dump-dom",
           page.as_uri() + fragment]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


@pytest.mark.parametrize("crack", [True, False])
def test_report_renders_and_its_images_load(tmp_path, crack):
    b, _ = make_bundle(tmp_path / "20261214T060000Z_rover07", length_px=900, crack=crack)
    run_hfr(b, HfrOptions(progress=False, preview_max_px=500, preview_row_px=300), say=lambda m: None)
    page = b / "hfr" / "report.html"
    text = page.read_text()
    assert "http://" not in text.replace("http://www.w3.org/2000/svg", "") and "https://" not in text
    dom = _dump_dom(page, tmp_path)
    m = re.search(r'<body data-images="(\d+)/(\d+)"', dom)
    assert m, "the page's load script did not run"
    loaded, total = int(m.group(1)), int(m.group(2))
    assert total >= 2 and loaded == total                        # 500 preview px at 300 per row: 2 rows
    assert "rover07" in dom and "2026-12-14T06:00:00Z" in dom
    assert "<svg" in dom
    if crack:
        # the survey: section chart with the partial PCI line, crack map by severity, width percentiles,
        # sortable section and crack tables, the unseeable severity clauses and the PCI label stated
        for part in ('class="section-chart"', 'class="pci-line"', 'class="crack-map"', 'class="crack-shape sev-',
                     'class="width-chart"', 'class="width-band"', 'class="sections sortable"', 'class="cracks sortable"'):
            assert part in dom, part
        assert "cannot be seen by the rover" in dom and "partial PCI" in dom
        # sorting runs in the browser: opened as #sort=cracks:3, the crack table is sorted by length
        sorted_dom = _dump_dom(page, tmp_path, "#sort=cracks:3")
        table = sorted_dom[sorted_dom.index('class="cracks sortable"'):]
        table = table[:table.index("</table>")]
        assert re.search(r'<th data-col="3"[^>]*data-sort="up"', table)
        lengths = [float(v) for v in re.findall(r'<tr><td data-v="[^"]*">[^<]*</td><td data-v="[^"]*">[^<]*</td>'
                                                r'<td data-v="[^"]*">[^<]*</td><td data-v="([^"]+)">', table)]
        assert lengths and lengths == sorted(lengths)
    else:
        assert "No cracks found." in dom
