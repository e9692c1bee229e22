"""Table 4 / Figure 4 diagnosis of a database's two-view graph."""

from __future__ import annotations

import sqlite3
from contextlib import closing

import cv2
import numpy as np
import pycolmap
import pytest

from colmask.sparse.two_view_graph import diagnose, plot_boundaries


def graph_database(path, names, edges):
    """Images ``names`` and two-view geometries ``{(i, j): (matches, inliers, config)}``
    (0-based indices into ``names``), written straight into an empty COLMAP database."""
    pycolmap.Database.open(str(path)).close()
    with closing(sqlite3.connect(path)) as conn:
        conn.execute("INSERT INTO cameras VALUES (1, 1, 100, 100, NULL, 0)")
        # insert out of temporal order: the diagnosis must sort by name, not by id
        for image_id, name in sorted(enumerate(names, start=1), key=lambda t: -t[0]):
            conn.execute("INSERT INTO images (image_id, name, camera_id) VALUES (?, ?, 1)",
                         (image_id, name))
        for (i, j), (n_matches, n_inliers, config) in edges.items():
            pair_id = pycolmap.image_pair_to_pair_id(i + 1, j + 1)
            conn.execute("INSERT INTO matches VALUES (?, ?, 2, ?)",
                         (pair_id, n_matches, np.zeros((n_matches, 2), np.uint32).tobytes()))
            conn.execute(
                "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config) "
                "VALUES (?, ?, 2, ?, ?)",
                (pair_id, n_inliers, np.zeros((n_inliers, 2), np.uint32).tobytes(), config))
        conn.commit()
    return path


NAMES = [f"frame{k}.jpg" for k in (1, 2, 3, 10, 11, 12)]  # natural order, not string order


@pytest.fixture()
def two_halves(tmp_path):
    # frames 0-2 and 3-5 are well connected; one weak edge (1, 4) bridges them;
    # (2, 3) is a degenerate geometry and (0, 5) has too few inliers: neither counts
    edges = {
        (0, 1): (100, 90, 2), (1, 2): (100, 80, 2), (0, 2): (50, 40, 3),
        (3, 4): (100, 95, 2), (4, 5): (100, 85, 2),
        (1, 4): (100, 20, 3),
        (2, 3): (100, 50, 1),
        (0, 5): (100, 10, 2),
    }
    return graph_database(tmp_path / "g.db", NAMES, edges)


def test_counts_components_and_weighted_ratio(two_halves):
    d = diagnose(two_halves)
    assert d["images"] == 6 and d["components"] == 1 and d["largest_component"] == 6
    assert d["verified_edges"] == 6
    inliers, matches = 90 + 80 + 40 + 95 + 85 + 20, 100 + 100 + 50 + 100 + 100 + 100
    assert d["weighted_inlier_ratio"] == pytest.approx(inliers / matches, abs=1e-6)


def test_cross_boundary_edges_and_weakest_boundary(two_halves):
    d = diagnose(two_halves)
    by_index = {b["index"]: b for b in d["boundaries"]}
    assert [b["after"] for b in d["boundaries"]] == NAMES[:-1]
    # boundary 2 (frame3 | frame10) is crossed only by the weak bridge (1, 4)
    assert by_index[2]["verified_edges"] == 1
    assert by_index[2]["weighted_inlier_ratio"] == pytest.approx(0.2)
    # boundary 0 (frame1 | frame2): (0, 1) and (0, 2)
    assert by_index[0]["verified_edges"] == 2
    assert by_index[0]["weighted_inlier_ratio"] == pytest.approx(130 / 150, abs=1e-6)
    # candidate pairs across boundary 2: (1, 4), (2, 3) and (0, 5); one of them verified
    assert by_index[2]["matched_pairs"] == 3
    assert by_index[2]["support"] == pytest.approx(0.2 / 3, abs=1e-6)
    assert d["weakest_boundary"]["index"] == 2


def test_weakest_boundary_is_not_the_end_of_the_sequence(tmp_path):
    """A chain with overlap 2 has fewer cross edges at its ends than in the middle;
    the weak link is the middle boundary whose pairs barely verify."""
    names = [f"f{k:02d}.jpg" for k in range(10)]
    edges = {}
    for i in range(10):
        for j in (i + 1, i + 2):
            if j < 10:
                weak = i <= 4 < j
                edges[(i, j)] = (100, 20 if weak and j == i + 2 else 60 if weak else 90, 2)
    d = diagnose(graph_database(tmp_path / "g.db", names, edges))
    assert d["boundaries"][0]["verified_edges"] < d["boundaries"][4]["verified_edges"]
    assert d["weakest_boundary"]["index"] == 4


def test_without_the_bridge_the_graph_splits(tmp_path):
    edges = {(0, 1): (100, 90, 2), (1, 2): (100, 80, 2), (3, 4): (100, 95, 2)}
    d = diagnose(graph_database(tmp_path / "g.db", NAMES, edges))
    assert d["components"] == 2 and d["largest_component"] == 3
    assert d["images"] == 5  # frame 12 has no verified edge
    assert d["weakest_boundary"]["verified_edges"] == 0
    assert d["weakest_boundary"]["weighted_inlier_ratio"] is None


def test_figure_4_plot(tmp_path, two_halves):
    d = diagnose(two_halves)
    out = plot_boundaries({"without mask": d, "with mask": d}, tmp_path / "fig4.png",
                          size=(800, 400))
    image = cv2.imread(str(out))
    assert image.shape == (400, 800, 3)
    assert (image < 250).any()  # something was drawn
