"""The two-view graph of a COLMAP database, diagnosed as in the paper's Table 4 and Figure 4.

Nodes are images, edges are *verified* pairs: a two-view geometry of a
usable configuration (not UNDEFINED/DEGENERATE/WATERMARK) with at least
``min_inliers`` inlier matches, the mapper's own ``min_num_matches`` (15) for
building its correspondence graph. The weighted inlier ratio is
sum(inliers) / sum(raw matches) over the verified edges, i.e. the per-edge
inlier ratios weighted by their match counts.

A *boundary* k sits between frames k and k+1 in temporal (name) order; its
cross-boundary edges are the verified pairs (i, j) with i <= k < j. A
sequence that the mapper splits in two usually splits at the boundary with the
fewest and least consistent cross edges (Scene C's frames 192-193); the
weakest boundary is the one of least support, the share of the matcher's
candidate pairs across it that verified times their weighted inlier ratio.
"""

from __future__ import annotations

from contextlib import closing
from pathlib import Path

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.files import write_image
from colmask.images import natural_key
from colmask.sparse.database import _connect, _database_errors, pair_id_to_images

#: pycolmap.TwoViewGeometryConfiguration values that give the mapper no usable geometry
UNUSABLE_CONFIGS = {0, 1, 8}  # UNDEFINED, DEGENERATE, WATERMARK
#: IncrementalPipelineOptions.min_num_matches default
MIN_INLIERS = 15


def _components(nodes: list[int], edges: list[tuple[int, int]]) -> list[int]:
    """Sizes of the connected components, largest first (union-find)."""
    parent = {n: n for n in nodes}

    def root(n: int) -> int:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for a, b in edges:
        parent[root(a)] = root(b)
    sizes: dict[int, int] = {}
    for n in nodes:
        sizes[root(n)] = sizes.get(root(n), 0) + 1
    return sorted(sizes.values(), reverse=True)


def _ratio(inliers: int, matches: int) -> float | None:
    return round(inliers / matches, 6) if matches else None


def _check_rows(rows: list[tuple], table: str, database: Path, text_last: bool = False) -> None:
    """Every value a non-negative integer (the last a string with ``text_last``)."""
    for row in rows:
        numbers = row[:-1] if text_last else row
        if not all(type(v) is int and v >= 0 for v in numbers) or (
                text_last and not isinstance(row[-1], str)):
            raise ColmaskError(f"corrupt COLMAP database {database}: {table} row {row!r:.80}")


def diagnose(database: str | Path, *, min_inliers: int = MIN_INLIERS) -> dict:
    """Table 4 of the paper for ``database``: graph size, connectivity, per-boundary edges.

    Returns ``images`` (with at least one verified edge), ``components``,
    ``largest_component``, ``verified_edges``, ``weighted_inlier_ratio`` and
    ``boundaries``: one entry per consecutive-frame boundary with ``after``
    (frame k's name), ``index`` (k, 0-based), ``verified_edges`` and
    ``weighted_inlier_ratio`` of the edges crossing it, ``matched_pairs`` (the
    matcher's candidate pairs crossing it) and ``support`` = verified_edges /
    matched_pairs * weighted_inlier_ratio. ``weakest_boundary`` is the entry of
    least support: raw edge counts always dip at the ends of a sequence, where
    fewer pairs can cross, so they alone would point at the first frame.
    """
    database = Path(database)
    with closing(_connect(database)) as conn, _database_errors(database):
        images = conn.execute("SELECT image_id, name FROM images").fetchall()
        match_rows = conn.execute("SELECT pair_id, rows FROM matches").fetchall()
        geometries = conn.execute(
            "SELECT pair_id, rows, config FROM two_view_geometries"
        ).fetchall()
    # sqlite keeps any value in any column: a damaged record can hold text, a blob or NULL
    _check_rows(images, "images", database, text_last=True)
    _check_rows(match_rows, "matches", database)
    _check_rows(geometries, "two_view_geometries", database)
    names, raw = dict(images), dict(match_rows)
    order = sorted(names, key=lambda i: natural_key(names[i]))
    position = {image_id: k for k, image_id in enumerate(order)}
    edges, inliers, matches = [], [], []
    for pair_id, n_inliers, config in geometries:
        if config in UNUSABLE_CONFIGS or n_inliers < min_inliers:
            continue
        id1, id2 = pair_id_to_images(pair_id)
        if id1 not in position or id2 not in position:
            continue
        edges.append((id1, id2))
        inliers.append(n_inliers)
        # a geometry always comes from matches; a database without them (pruned) counts inliers
        matches.append(max(raw.get(pair_id, n_inliers), n_inliers))
    graph_nodes = sorted({i for e in edges for i in e})
    sizes = _components(graph_nodes, edges)

    n = len(order)
    # cross counts per boundary via difference arrays: edge (a < b) crosses boundaries a..b-1
    cross_edges = np.zeros(n + 1, np.int64)
    cross_inl = np.zeros(n + 1, np.int64)
    cross_matches = np.zeros(n + 1, np.int64)
    for (id1, id2), inl, m in zip(edges, inliers, matches, strict=True):
        a, b = sorted((position[id1], position[id2]))
        for arr, v in ((cross_edges, 1), (cross_inl, inl), (cross_matches, m)):
            arr[a] += v
            arr[b] -= v
    cross_pairs = np.zeros(n + 1, np.int64)
    for pair_id in set(raw) | {g[0] for g in geometries}:
        id1, id2 = pair_id_to_images(pair_id)
        if id1 in position and id2 in position:
            a, b = sorted((position[id1], position[id2]))
            cross_pairs[a] += 1
            cross_pairs[b] -= 1
    cross_edges, cross_inl, cross_matches, cross_pairs = (
        np.cumsum(a)[: max(n - 1, 0)] for a in (cross_edges, cross_inl, cross_matches, cross_pairs)
    )
    boundaries = []
    for k in range(max(n - 1, 0)):
        ratio = _ratio(int(cross_inl[k]), int(cross_matches[k]))
        pairs = int(cross_pairs[k])
        support = (ratio or 0.0) * int(cross_edges[k]) / pairs if pairs else 0.0
        boundaries.append({
            "index": k, "after": names[order[k]], "verified_edges": int(cross_edges[k]),
            "weighted_inlier_ratio": ratio, "matched_pairs": pairs, "support": round(support, 6),
        })
    weakest = min(boundaries, key=lambda b: (b["support"], b["verified_edges"]), default=None)
    return {
        "images": len(graph_nodes),
        "database_images": n,
        "components": len(sizes),
        "largest_component": sizes[0] if sizes else 0,
        "verified_edges": len(edges),
        "weighted_inlier_ratio": _ratio(sum(inliers), sum(matches)),
        "min_inliers": min_inliers,
        "weakest_boundary": weakest,
        "boundaries": boundaries,
    }


# ---------------------------------------------------------------- Figure 4 plot
# matplotlib is not a dependency; the figure is two panels drawn with OpenCV.

_COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214)]  # BGR, tab10


def _panel(img, box, series, key, label, y_max, shade, fmt):
    x0, y0, x1, y1 = box
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    n = max(len(next(iter(series.values()))), 1)

    def px(k: float) -> int:
        return int(x0 + (k + 0.5) / n * (x1 - x0))

    def py(v: float) -> int:
        return int(y1 - v / y_max * (y1 - y0)) if y_max > 0 else y1

    if shade is not None:
        half = max((x1 - x0) / n / 2, 2)
        overlay = img.copy()
        cv2.rectangle(overlay, (int(max(px(shade) - half, x0 + 1)), y0 + 1),
                      (int(min(px(shade) + half, x1 - 1)), y1 - 1),
                      (200, 200, 200), -1)
        cv2.addWeighted(overlay, 0.6, img, 0.4, 0, dst=img)
    for t in range(5):
        v = y_max * t / 4
        cv2.line(img, (x0 - 4, py(v)), (x0, py(v)), (0, 0, 0), 1)
        cv2.putText(img, fmt(v), (x0 - 60, py(v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, label, (x0, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    for colour, values in zip(_COLOURS, series.values(), strict=False):
        points = [(px(k), py(v)) for k, v in enumerate(values) if v is not None]
        if len(points) > 1:
            cv2.polylines(img, [np.array(points, np.int32)], False, colour, 2, cv2.LINE_AA)
        elif points:
            cv2.circle(img, points[0], 3, colour, -1)


def plot_boundaries(diagnoses: dict[str, dict], path: str | Path, *, shade: int | None = None,
                    size: tuple[int, int] = (1000, 560)) -> Path:
    """Figure 4: cross-boundary verified edges (top) and weighted inlier ratio (bottom).

    ``diagnoses`` maps a condition label ("without mask", "with mask") to a
    :func:`diagnose` result over the same images. ``shade`` = boundary index to
    highlight; default: the weakest boundary of the first condition.
    """
    if not diagnoses:
        raise ValueError("nothing to plot")
    width, height = size
    img = np.full((height, width, 3), 255, np.uint8)
    edges = {k: [b["verified_edges"] for b in d["boundaries"]] for k, d in diagnoses.items()}
    ratios = {k: [None if b["weighted_inlier_ratio"] is None else 100 * b["weighted_inlier_ratio"]
                  for b in d["boundaries"]] for k, d in diagnoses.items()}
    if shade is None:
        weakest = next(iter(diagnoses.values()))["weakest_boundary"]
        shade = weakest["index"] if weakest else None
    left, right, mid = 80, width - 20, height // 2
    e_max = max([v for vs in edges.values() for v in vs] + [1])
    _panel(img, (left, 60, right, mid - 20), edges, "verified_edges",
           "cross-boundary verified edges", e_max * 1.1, shade, lambda v: f"{v:.0f}")
    _panel(img, (left, mid + 20, right, height - 40), ratios, "weighted_inlier_ratio",
           "boundary weighted inlier ratio (%)", 100.0, shade, lambda v: f"{v:.0f}%")
    n = len(next(iter(edges.values())))
    cv2.putText(img, f"temporal boundary k | k+1 (0..{max(n - 1, 0)})", (left, height - 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (colour, label) in enumerate(zip(_COLOURS, diagnoses, strict=False)):
        x = right - 170 * (len(diagnoses) - i)
        cv2.line(img, (x, 20), (x + 30, 20), colour, 2)
        cv2.putText(img, label, (x + 36, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return write_image(path, img)
