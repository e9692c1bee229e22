"""``WORK/.run_state.json`` of another shape: valid JSON that is not the record
``colmask run`` writes (hand-edited, cut by another tool, another version's) is one
ColmaskError naming the file and the way out, not a KeyError or TypeError deep in the
resume logic. tests/test_fuzz_readers_more.py covers files that are no JSON at all.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from colmask.errors import ColmaskError
from colmask.files import INCOMPLETE
from colmask.pipeline import layout
from colmask.pipeline import runner as pipeline
from colmask.pipeline.state import RunOptions

FINISHED = {"options": {}, "finished": True}

#: JSON objects that are not a run state record, and the field each gets wrong
WRONG_SHAPES = {
    "no stages": ({}, "stages"),
    "stages a list": ({"stages": []}, "stages"),
    "stage a number": ({"stages": {"masks": 3}}, "stages.masks"),
    "no options": ({"stages": {"masks": {"finished": True}}}, "stages.masks.options"),
    "options a list": ({"stages": {"sfm": {"options": [1], "finished": False}}},
                       "stages.sfm.options"),
    "finished a string": ({"stages": {"depth": {"options": {}, "finished": "yes"}}},
                          "stages.depth.finished"),
    "finished null": ({"stages": {"masks": FINISHED, "fusion": {"options": {},
                                                                "finished": None}}},
                      "stages.fusion.finished"),
    "unknown stage": ({"stages": {"masks": FINISHED, "mesh": FINISHED}}, "'mesh'"),
}


@pytest.fixture
def images(flat_images) -> Path:
    return flat_images


def _interrupted(tmp_path: Path, state: dict) -> Path:
    """A WORK left by a killed run, resumed from its record ``state``."""
    work = tmp_path / "work"
    work.mkdir()
    (work / INCOMPLETE).touch()
    (work / layout.RUN_STATE).write_text(json.dumps(state))
    return work


@pytest.mark.parametrize("case", sorted(WRONG_SHAPES))
def test_run_refuses_a_state_record_of_another_shape(images, tmp_path, case):
    state, field = WRONG_SHAPES[case]
    work = _interrupted(tmp_path, state)
    with pytest.raises(ColmaskError) as exc:
        pipeline.run(images, work, RunOptions(segmenter="none"))
    message = str(exc.value)
    assert "\n" not in message, message
    assert str(work / layout.RUN_STATE) in message, message
    assert field in message and "--overwrite" in message, message
    assert not (work / "masks").exists()  # refused before any stage ran


def test_overwrite_starts_again_and_its_own_record_resumes(images, tmp_path):
    """The way out the message names works, and the record colmask then writes passes."""
    work = _interrupted(tmp_path, {"stages": {"masks": 3}})
    with pytest.raises(ColmaskError, match="--overwrite"):
        pipeline.run(images, work, RunOptions(segmenter="none"))
    for overwrite in (True, False):  # starts again; then resumes from its own record
        # flat frames: SfM finds nothing, after the masks stage has finished and recorded
        with pytest.raises(ColmaskError, match="SfM registered no images"):
            pipeline.run(images, work, RunOptions(segmenter="none"), overwrite=overwrite)
        stages = json.loads((work / layout.RUN_STATE).read_text())["stages"]
        assert stages["masks"]["finished"] and not stages["sfm"]["finished"], stages
