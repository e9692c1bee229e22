"""``colmask masks --soft`` for the ``geometry`` segmenter: its anomaly score as a probability.

The table was fitted on the tuning split only (``python benchmarks/bench_soft.py --fit``);
the held-out split judges it (docs/masks.md).
"""

from __future__ import annotations

import numpy as np

#: P(occluder | blurred anomaly score, inside the final mask or not), per score knot,
#: linear between knots: fitted on the tuning split (crane-easy, crane-hard,
#: crane-traffic seed 0 and DAVIS soapbox; ``python benchmarks/bench_soft.py --fit``)
SOFT_KNOTS = (0.0, 0.06, 0.12, 0.2, 0.35, 0.5, 0.7, 1.0)
SOFT_TABLE = {
    True: (0.658, 0.658, 0.658, 0.658, 0.658, 0.677, 0.779, 0.917),  # inside the mask
    False: (0.009, 0.045, 0.083, 0.123, 0.171, 0.223, 0.223, 0.35),  # outside
}


def soft_probability(score: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """The chance of an occluder per pixel from its anomaly score [0, 1] and whether the
    final mask holds it (SOFT_TABLE); [H x W] float32."""
    return np.where(inside, np.interp(score, SOFT_KNOTS, SOFT_TABLE[True]),
                    np.interp(score, SOFT_KNOTS, SOFT_TABLE[False])).astype(np.float32)
