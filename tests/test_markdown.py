"""Report Markdown and its self-contained HTML."""

from __future__ import annotations

import base64

import cv2
import numpy as np

from colmask.reports.markdown import fmt, image, table, to_html


def test_table_formats_and_aligns():
    text = table(["name", "value"], [["a", 0.12345], ["b", None]])
    lines = text.splitlines()
    assert lines[1] == "| --- | ---: |"
    assert lines[2] == "| a | 0.123 |" and lines[3] == "| b | — |"
    assert fmt(3) == "3" and fmt(True) == "True"


def test_html_embeds_images_and_renders_tables(tmp_path):
    cv2.imwrite(str(tmp_path / "fig.png"), np.zeros((3, 3, 3), np.uint8))
    md = "\n".join(
        [
            "# Title",
            "",
            "Some `code` and **bold**.",
            "",
            table(["a", "b"], [[1, 2]]),
            "",
            image("fig.png", "a figure"),
            "",
            "- one",
            "- two <script>",
        ]
    )
    page = to_html(md, tmp_path)
    assert "<h1>Title</h1>" in page and "<code>code</code>" in page
    assert "<td>1</td><td>2</td>" in page and "<li>two &lt;script&gt;</li>" in page
    payload = base64.b64encode((tmp_path / "fig.png").read_bytes()).decode()
    assert f'src="data:image/png;base64,{payload}"' in page
    assert "fig.png" not in page.replace("alt=", "")  # no file reference left behind
