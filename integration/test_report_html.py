"""``REPORT/report.html`` of ``colmask compare`` in headless Chromium (Debian ``chromium``).

The page must load with nothing beside it: every ``<img>`` decoded
(``complete && naturalWidth > 0``, written into the title by a probe script
added to a copy of the page) and a screenshot that is not blank.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.integration

PROBE = (
    "<script>window.addEventListener('load', () => {"
    "const imgs = [...document.images];"
    "const ok = imgs.filter(i => i.complete && i.naturalWidth > 0);"
    "document.title = 'images:' + imgs.length + ' loaded:' + ok.length;});</script>"
)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def chromium() -> str:
    found = shutil.which("chromium") or (
        "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None)
    if found is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return found


def _chromium(binary: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([binary, *FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=120, check=False)


def check_renders(binary: str, html: Path, tmp_path: Path) -> int:
    """Assert the page loads every image and paints; returns the image count."""
    probe = tmp_path / "probe.html"
    probe.write_text(html.read_text().replace("</body>", PROBE + "</body>"))
    dom = _chromium(binary, tmp_path / "profile", "--dump-dom", probe.as_uri()).stdout
    title = dom.split("<title>")[1].split("</title>")[0]
    n = int(title.split()[0].split(":")[1])
    assert title == f"images:{n} loaded:{n}", title
    shot = tmp_path / "shot.png"
    _chromium(binary, tmp_path / "profile", f"--screenshot={shot}", "--window-size=1200,1600",
              "--hide-scrollbars", html.as_uri())
    pixels = cv2.imread(str(shot))
    assert pixels is not None, "chromium wrote no screenshot"
    not_white = np.any(pixels < 235, axis=-1).mean()
    assert not_white > 0.02, f"screenshot is blank ({not_white:.4f} of pixels painted)"
    return n


def test_report_html_renders_with_every_image(chromium, crane_small, tmp_path):
    from colmask.compare import methods as compare
    from colmask.compare import report as compare_report
    from colmask.masks import generate as masks
    from colmask.pipeline.state import RunOptions

    images, gt = crane_small / "images", crane_small / "gt"
    report = tmp_path / "report"
    statuses = []
    # only the mask stage runs: the report must render with whatever the methods reached
    for method in compare.plan(["none", "gt"], RunOptions(), gt=gt):
        o = method.options
        masks.generate(images, report / "methods" / method.slug / "masks", segmenter=o.segmenter,
                       segmenter_options=o.segmenter_options)
        statuses.append({"label": method.label, "slug": method.slug,
                         "work": f"methods/{method.slug}", "status": "failed",
                         "reason": "stopped after the mask stage",
                         "options": json.loads(json.dumps(vars(o), default=str))})
    built = compare_report.build(images, report, statuses, gt=gt, ablation=None,
                                 tolerances=None)
    assert "figures/masks.png" in built["figures"]
    n = check_renders(chromium, report / "report.html", tmp_path)
    assert n == len(built["figures"]) >= 1


def test_a_missing_image_is_caught(chromium, tmp_path):
    # the check itself must be able to fail
    page = tmp_path / "page.html"
    page.write_text("<!DOCTYPE html><html><head><title>t</title></head><body><h1>x</h1>"
                    '<img src="missing.png"></body></html>')
    with pytest.raises(AssertionError, match="images:1 loaded:0"):
        check_renders(chromium, page, tmp_path)
