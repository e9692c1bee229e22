"""The SfM focal guard (colmask.sparse.reconstruct._map): a focal length that ran away, or a
model that misses images, makes the mapping run again with the focal length held."""

from __future__ import annotations

from dataclasses import replace

import pycolmap
import pytest
from toy_dense_scene import build

from colmask.sparse import reconstruct as sparse


def _model(root, n_views: int, focal_scale: float = 1.0) -> pycolmap.Reconstruction:
    build(root, size=(160, 120), n_views=n_views, box=False)
    cameras = root / "sparse" / "cameras.txt"
    fields = cameras.read_text().split()
    fx, fy = float(fields[4]) * focal_scale, float(fields[5]) * focal_scale
    cameras.write_text(" ".join(fields[:4] + [str(fx), str(fy)] + fields[6:]) + "\n")
    return pycolmap.Reconstruction(str(root / "sparse"))


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("guard")
    return {
        "images": (root / "good") / "images",
        "good": _model(root / "good", 5),
        "telephoto": _model(root / "tele", 5, focal_scale=6.0),  # 5.4 x the longer side
        "split": _model(root / "split", 4),
    }


def _mapper(monkeypatch, refined, fixed):
    calls = []

    def incremental(database, images, scratch, options):
        calls.append(options.refine_focal_length)
        return [refined if options.refine_focal_length else fixed]

    monkeypatch.setattr(sparse, "_incremental", incremental)
    return calls


def test_runaway_focal_maps_again_with_the_focal_held(models, monkeypatch, tmp_path):
    calls = _mapper(monkeypatch, models["telephoto"], models["good"])
    out = sparse._map(tmp_path / "db", models["images"], tmp_path, sparse.PRESETS["paper"])
    assert calls == [True, False]
    guard = out["focal_guard"]
    assert guard["adopted"] == "fixed" and "focal length 5.40" in guard["reason"]
    written = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    assert sparse.focal_ratio(written) == pytest.approx(0.9)


def test_plausible_complete_model_is_kept_without_a_second_mapping(models, monkeypatch,
                                                                   tmp_path):
    calls = _mapper(monkeypatch, models["good"], models["telephoto"])
    out = sparse._map(tmp_path / "db", models["images"], tmp_path, sparse.PRESETS["paper"])
    assert calls == [True]
    assert out["focal_guard"] == {"reason": None, "adopted": "refined"}
    assert out["models"] == [5]


@pytest.mark.parametrize(("fixed", "adopted"), [("split", "refined"), ("good", "fixed")])
def test_split_model_takes_the_second_mapping_only_if_it_registers_more(
        models, monkeypatch, tmp_path, fixed, adopted):
    _mapper(monkeypatch, models["split"], models[fixed])
    out = sparse._map(tmp_path / "db", models["images"], tmp_path, sparse.PRESETS["paper"])
    assert out["focal_guard"]["reason"] == "largest model registers 4 of 5"
    assert out["focal_guard"]["adopted"] == adopted


def test_given_intrinsics_are_not_guarded(models, monkeypatch, tmp_path):
    calls = _mapper(monkeypatch, models["telephoto"], models["good"])
    options = replace(sparse.PRESETS["paper"], camera_params="100,100,80,60")
    out = sparse._map(tmp_path / "db", models["images"], tmp_path, options)
    assert calls == [True] and out["focal_guard"]["adopted"] == "refined"
    assert sparse._focal_trouble([models["telephoto"]], 5, sparse.PRESETS["calibrated"]) == \
        (False, None)
