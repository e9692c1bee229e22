"""colmask compare end to end on crane-small: real runs, calibrated SfM, fast MVS (slow)."""

from __future__ import annotations

import json

import pytest

from colmask import plugins, synth
from colmask.cli import main

# every method is a full `colmask run`: the module's first test also builds the comparison
pytestmark = [pytest.mark.slow, pytest.mark.timeout(3600)]


def _calibrated(crane):
    # known intrinsics, as the demo runs: an estimated focal length on this short, flat
    # sequence registers anything from 11 to 24 images depending on the thread count
    return ["--sfm-preset", "calibrated", "--camera-params", synth.calibration(crane / "gt")[1]]


@pytest.fixture(scope="module")
def compared(crane_small, tmp_path_factory):
    """``colmask compare`` with none, gt (and geometry when installed), fast MVS."""
    segmenters = ["none", "gt"] + (["geometry"] if "geometry" in plugins.names("segmenter")
                                   else [])
    report = tmp_path_factory.mktemp("compare") / "report"
    code = main([
        "compare", str(crane_small / "images"), "-o", str(report),
        "--segmenters", ",".join(segmenters), "--gt", str(crane_small / "gt"),
        *_calibrated(crane_small), "--mvs-preset", "fast",
    ])
    return report, segmenters, code


def test_every_method_runs_and_every_table_has_its_rows(compared):
    report, segmenters, code = compared
    summary = json.loads((report / "compare.json").read_text())
    assert code == 0, [m["reason"] for m in summary["methods"]]
    assert [m["label"] for m in summary["methods"]] == segmenters
    assert {m["status"] for m in summary["methods"]} == {"ok"}
    tables = summary["tables"]
    for name in ("masks", "sparse", "graph", "runtime", "dense"):
        assert [r["method"] for r in tables[name]["rows"]] == segmenters, name
    masks = {r["method"]: r for r in tables["masks"]["rows"]}
    # gt masks are the ground truth after the shared post-processing; none masks nothing
    assert masks["gt"]["mIoU"] > 0.8
    assert masks["none"]["mRecall"] == 0.0
    sparse = {r["method"]: r for r in tables["sparse"]["rows"]}
    assert sparse["gt"]["registered_images"] >= 20
    assert sparse["gt"]["center_error_rel"] < 0.05
    runtime = {r["method"]: r for r in tables["runtime"]["rows"]}
    assert all(r["depth"] > 0 and r["fusion"] > 0 for r in runtime.values())
    # identical settings: every method ran the same presets, each in its own work folder
    options = [m["options"] for m in summary["methods"]]
    assert len({(o["sfm_preset"], o["mvs_preset"], o["backend"]) for o in options}) == 1
    for m in summary["methods"]:
        assert (report / m["work"] / "sfm" / "database.db").is_file()


def test_report_files_and_figures(compared):
    report, _, _ = compared
    text = (report / "report.md").read_text()
    for figure in ("masks.png", "two_view_graph.png", "clouds.png", "runtime_total.png"):
        assert f"](figures/{figure})" in text
        assert (report / "figures" / figure).stat().st_size > 1000
    html = (report / "report.html").read_text()
    assert 'src="figures/' not in html and html.count("data:image/png;base64,") >= 4


def test_a_rerun_reuses_every_finished_method(compared, crane_small):
    report, segmenters, _ = compared
    before = {p: p.stat().st_mtime_ns for p in report.glob("methods/*/cloud.ply")}
    code = main([
        "compare", str(crane_small / "images"), "-o", str(report),
        "--segmenters", ",".join(segmenters), "--gt", str(crane_small / "gt"),
        *_calibrated(crane_small), "--mvs-preset", "fast",
    ])
    assert code == 0
    summary = json.loads((report / "compare.json").read_text())
    assert {m["status"] for m in summary["methods"]} == {"reused"}
    assert {p: p.stat().st_mtime_ns for p in report.glob("methods/*/cloud.ply")} == before
    # other settings on the same report are refused, naming the setting
    assert main(["compare", str(crane_small / "images"), "-o", str(report),
                 "--segmenters", "none", "--sfm-preset", "fast", "--mvs-preset", "fast"]) == 2
