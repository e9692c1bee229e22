"""A mask folder -> one self-contained HTML page to check every mask before MVS.

Each image is embedded as a downscaled JPEG data URI with its occluders tinted
red (the common border, ``camera_mask.png``, grey), its occluder share and what
the segmenter said about it (``prompts.json``: screening verdict, ``warnings``,
``scene_explained``, ``abstained``; ``masks_report.json``: the sequence's counts).

Worst first: images the segmenter abstained on, then those whose mask screening
rejected (``too_large``, ``edge_dominated``), then those with warnings, then the
rest; within each group, the largest occluder share first, then name order.

Keys: left/right or j/k move the selection, Enter zooms it, Escape closes the zoom.
``review.html?selftest=1`` checks in the browser that every image loaded and that
the keys move the selection, and writes the result into ``#selftest`` (the test
reads it with headless Chromium's ``--dump-dom``).
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.files import refuse_existing_file, write_text
from colmask.images import list_images, read_image
from colmask.io.mask_files import CAMERA_MASK, find_masks, read_mask
from colmask.progress import progress

#: screening verdicts that threw the segmenter's mask away (postprocess.screen); ``empty``
#: is not among them: a frame without occluders is the common case
REJECTED = ("too_large", "edge_dominated")
OCCLUDER_BGR = (40, 40, 230)
BORDER_BGR = (128, 128, 128)


@dataclass(frozen=True, kw_only=True)
class ReviewOptions:
    """How the page is drawn."""

    max_side: int = 480  # px, longest side of each embedded frame (300 frames ~ 10 MB)
    jpeg_quality: int = 80  # OpenCV JPEG quality, 0-100
    tint: float = 0.5  # opacity of the occluder tint, 0-1


@dataclass(kw_only=True)
class ReviewItem:
    """One image's row of the gallery."""

    name: str
    occluder_share: float  # share of the image's pixels that are occluder (border excluded)
    screening: str = "accepted"
    warnings: list[str] = field(default_factory=list)
    abstained: str | None = None
    scene_explained: float | None = None
    data_uri: str = ""

    @property
    def tier(self) -> int:
        """0 abstained, 1 rejected by screening, 2 warnings, 3 nothing said."""
        if self.abstained:
            return 0
        if self.screening in REJECTED:
            return 1
        return 2 if self.warnings else 3


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ColmaskError(f"cannot read {path}: {exc}") from exc
    return data if isinstance(data, dict) else {}


def overlay(rgb: np.ndarray, occluder: np.ndarray, border: np.ndarray, tint: float) -> np.ndarray:
    """[H x W x 3] BGR uint8: ``rgb`` with ``occluder`` tinted red and outlined, ``border``
    tinted grey. ``occluder``, ``border``: [H x W] bool."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.float32)
    for area, colour in ((border, BORDER_BGR), (occluder, OCCLUDER_BGR)):
        bgr[area] = (1 - tint) * bgr[area] + tint * np.float32(colour)
    out = bgr.astype(np.uint8)
    contours, _ = cv2.findContours(occluder.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    thickness = max(1, round(max(rgb.shape[:2]) / 400))
    cv2.drawContours(out, contours, -1, OCCLUDER_BGR, thickness)
    return out


def _data_uri(bgr: np.ndarray, options: ReviewOptions) -> str:
    height, width = bgr.shape[:2]
    scale = min(1.0, options.max_side / max(height, width))
    if scale < 1.0:
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
    ok, buffer = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, options.jpeg_quality])
    if not ok:
        raise ColmaskError("could not encode a review frame as JPEG")
    return "data:image/jpeg;base64," + base64.b64encode(buffer.tobytes()).decode("ascii")


def sort_worst_first(items: list[ReviewItem]) -> list[ReviewItem]:
    """Abstained, then rejected, then warned, then the rest; larger occluder share first."""
    return sorted(items, key=lambda it: (it.tier, -it.occluder_share))


def collect(
    masks: str | Path, images: str | Path, options: ReviewOptions | None = None
) -> tuple[list[ReviewItem], dict[str, Any]]:
    """The gallery's items, worst first, and ``masks_report.json`` ({} without one)."""
    options = options or ReviewOptions()
    masks, images = Path(masks), Path(images)
    sequence = list_images(images, allow_mixed_sizes=True)
    report = _read_json(masks / "masks_report.json")
    fmt = report.get("format", "colmap") if report.get("format") in ("colmap", "openmvs") else (
        "colmap"
    )
    paths = find_masks(masks, sequence.names, fmt)
    per_image = {
        p.get("image"): p
        for p in _read_json(masks / "prompts.json").get("images", [])
        if isinstance(p, dict)
    }
    border_path = masks / CAMERA_MASK
    items = []
    for name, size, path in progress(
        list(zip(sequence.names, sequence.sizes, paths, strict=True)), desc="review"
    ):
        invalid = ~read_mask(path, size)
        border = np.zeros_like(invalid)
        if border_path.is_file():
            common = ~read_mask(border_path)
            if common.shape == invalid.shape:
                border = common
        occluder = invalid & ~border
        info = per_image.get(name, {})
        warnings = info.get("warnings") or []
        explained = info.get("scene_explained")
        items.append(ReviewItem(
            name=name,
            occluder_share=float(occluder.mean()),
            screening=str(info.get("screening", "accepted")),
            warnings=[str(w) for w in warnings] if isinstance(warnings, list) else [],
            abstained=str(info["abstained"]) if info.get("abstained") else None,
            scene_explained=float(explained) if isinstance(explained, int | float) else None,
            data_uri=_data_uri(overlay(read_image(images / name), occluder, border,
                                       options.tint), options),
        ))
    return sort_worst_first(items), report


def write(
    masks: str | Path,
    images: str | Path,
    out: str | Path,
    *,
    options: ReviewOptions | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the review page of ``masks`` (for ``images``) to ``out``; returns ``out``."""
    out = refuse_existing_file(out, overwrite=overwrite)
    items, report = collect(masks, images, options)
    return write_text(out, render(items, report, title=f"colmask review: {Path(masks).name}"))


def _caption(item: ReviewItem) -> str:
    parts = [f"occluder {item.occluder_share:.1%}"]
    if item.scene_explained is not None:
        parts.append(f"scene explained {item.scene_explained:.2f}")
    if item.screening != "accepted":
        parts.append(f"screening: {item.screening}")
    if item.abstained:
        parts.append(f"abstained: {item.abstained}")
    if item.warnings:
        parts.append("warnings: " + ", ".join(item.warnings))
    return " · ".join(parts)


def render(items: list[ReviewItem], report: dict[str, Any], *, title: str) -> str:
    """The page: one ``figure.item`` per image in the given order, CSS and JS inline."""
    e = html.escape
    figures = []
    for index, item in enumerate(items):
        figures.append(
            f'<figure class="item tier{item.tier}" tabindex="-1" data-index="{index}" '
            f'data-name="{e(item.name, quote=True)}">'
            f'<img src="{item.data_uri}" alt="{e(item.name, quote=True)}">'
            f"<figcaption><b>{e(item.name)}</b><br>{e(_caption(item))}</figcaption></figure>"
        )
    summary = [f"{len(items)} images"]
    if report.get("segmenter"):
        summary.append(f"segmenter {report['segmenter']}")
    if isinstance(report.get("warnings"), dict) and report["warnings"]:
        summary.append("warnings " + ", ".join(f"{k} {v}" for k, v in report["warnings"].items()))
    if report.get("abstained"):
        summary.append(f"abstained {len(report['abstained'])}")
    return _PAGE.format(
        title=e(title), summary=e(" · ".join(summary)), figures="\n".join(figures)
    )


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>{title}</title>
<style>
body {{ font: 13px system-ui, sans-serif; margin: 12px; background: #f4f4f4; }}
header {{ margin-bottom: 8px; }}
#gallery {{ display: grid; grid-template-columns: repeat(auto-fill, minmax(240px, 1fr));
  gap: 8px; }}
figure.item {{ margin: 0; padding: 4px; background: #fff; border: 3px solid transparent;
  cursor: pointer; }}
figure.item img {{ width: 100%; display: block; }}
figure.item figcaption {{ overflow-wrap: anywhere; margin-top: 3px; }}
figure.tier0 {{ background: #fdd; }} figure.tier1 {{ background: #fec; }}
figure.tier2 {{ background: #ffd; }}
figure.selected {{ border-color: #06c; }}
figure.zoomed {{ position: fixed; inset: 0; z-index: 9; margin: 0; overflow: auto;
  background: #222; color: #eee; }}
figure.zoomed img {{ width: auto; max-width: 100%; max-height: 90vh; margin: auto; }}
</style></head>
<body>
<header><b>{title}</b> · {summary} · worst first (abstained, rejected, warnings, then
largest occluder share) · keys: ← → or j k to move, Enter to zoom, Esc to close</header>
<main id="gallery">
{figures}
</main>
<pre id="selftest"></pre>
<script>
(function () {{
  const items = Array.from(document.querySelectorAll("figure.item"));
  let selected = -1;
  function select(i) {{
    if (!items.length) return;
    i = Math.max(0, Math.min(items.length - 1, i));
    const zoomed = selected >= 0 && items[selected].classList.contains("zoomed");
    if (selected >= 0) items[selected].classList.remove("selected", "zoomed");
    selected = i;
    items[i].classList.add("selected");
    if (zoomed) items[i].classList.add("zoomed");
    items[i].scrollIntoView({{block: "nearest"}});
    document.body.dataset.selected = String(i);
  }}
  function onKey(ev) {{
    if (ev.key === "ArrowRight" || ev.key === "j") select(selected + 1);
    else if (ev.key === "ArrowLeft" || ev.key === "k") select(selected - 1);
    else if (ev.key === "Enter" && selected >= 0) items[selected].classList.toggle("zoomed");
    else if (ev.key === "Escape" && selected >= 0) items[selected].classList.remove("zoomed");
    else return;
    ev.preventDefault();
  }}
  document.addEventListener("keydown", onKey);
  items.forEach((fig, i) => fig.addEventListener("click", () => select(i)));
  select(0);
  function selftest() {{
    const imgs = Array.from(document.images);
    const loaded = imgs.filter(im => im.complete && im.naturalWidth > 0).length;
    const press = key => document.dispatchEvent(new KeyboardEvent("keydown", {{key: key}}));
    const trail = [selected];
    for (const key of ["ArrowRight", "j", "ArrowLeft", "k", "j"]) {{
      press(key); trail.push(selected);
    }}
    press("Enter");
    const zoomed = selected >= 0 && items[selected].classList.contains("zoomed");
    press("Escape");
    document.getElementById("selftest").textContent = JSON.stringify({{
      images: imgs.length, loaded: loaded, trail: trail, zoomed: zoomed,
      names: items.map(f => f.dataset.name)
    }});
  }}
  if (new URLSearchParams(location.search).get("selftest") === "1") {{
    if (document.readyState === "complete") selftest();
    else window.addEventListener("load", selftest);
  }}
}})();
</script>
</body></html>
"""
