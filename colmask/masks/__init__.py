"""Stage 1, occluder masks.

Segmenters (``segmenters/``), the common post-processing (``postprocess``), the mask
stage that runs them (``generate``), the matchers the ``geometry`` segmenter uses and
the pose-aware refinement after a first SfM (``refine``).
"""
