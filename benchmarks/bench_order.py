"""How alike adjacent frames look, in temporal order and shuffled: the order test behind the
``geometry`` segmenter's "are the images in temporal order?" line.

    COLMASK_DATA=DATA python benchmarks/bench_order.py --data OUT --suite tune|held-out

Per sequence, the ratio of the mean grey difference of adjacent frames' thumbnails to that
of frames 2-4 apart (``sequence.SequenceReport._note_likeness``, the segmenter's own code):
for the whole sequence in temporal order, the largest over its 12-frame windows (every 6th
frame on), and the smallest over 5 random shuffles (seeded). The line is said only above
``UNORDERED_LIKENESS``. DAVIS (``$COLMASK_DATA/davis``) and the crane renders (seed 0: tune,
1: held out), as ``bench_masks.py --suite`` splits them.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from colmask.masks.segmenters.geometry.sequence import UNORDERED_LIKENESS, SequenceReport

sys.path.insert(0, str(Path(__file__).parent))


class _Likeness(SequenceReport):
    """The segmenter's order test alone, fed frames in a given order."""

    def __init__(self, frames: list[np.ndarray]) -> None:
        self._likeness, self._thumbs = Counter(), {}
        for k, frame in enumerate(frames):
            self._note_likeness(k, frame, True)


def frames(images: Path) -> list[np.ndarray]:
    """The folder's images at the segmenter's working size (640 px longest side), RGB."""
    out = []
    for path in sorted(p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".png")):
        image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        h, w = image.shape[:2]
        s = min(1.0, 640 / max(h, w))
        out.append(cv2.resize(image, (round(w * s), round(h * s)),
                              interpolation=cv2.INTER_AREA))
    return out


def main() -> None:
    import bench_masks
    import mask_data

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="render cache folder")
    parser.add_argument("--suite", choices=("tune", "held-out"), default="tune")
    args = parser.parse_args()
    cases = []
    root = mask_data.data_root()
    if root is not None:
        names = mask_data.DAVIS_TUNE if args.suite == "tune" else mask_data.DAVIS_HELD_OUT
        found = mask_data.davis_sets(root, names)
        cases += [(f"davis {n}", p / "images") for n, p in found.items()]
    seed = 0 if args.suite == "tune" else 1
    cases += [(f"{p} seed {seed}", bench_masks.synth_case(args.data, p, seed) / "images")
              for p in bench_masks.SYNTH_PRESETS]
    rng = np.random.default_rng(0)
    print(f"line said above {UNORDERED_LIKENESS}")
    print("| sequence | frames | in order | 12-frame windows, largest | shuffled, smallest |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, images in cases:
        seq = frames(images)
        windows = [_Likeness(seq[a:a + 12])._likeness_ratio()
                   for a in range(0, len(seq) - 11, 6)]
        shuffled = [_Likeness([seq[i] for i in rng.permutation(len(seq))])._likeness_ratio()
                    for _ in range(5)]
        print(f"| {name} | {len(seq)} | {_Likeness(seq)._likeness_ratio():.3f} | "
              f"{max(windows):.3f} | {min(shuffled):.3f} |", flush=True)


if __name__ == "__main__":
    main()
