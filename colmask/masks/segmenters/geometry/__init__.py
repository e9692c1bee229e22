"""The ``geometry`` segmenter.

multi-view prompts, anomaly cues, parallax model and region growing.
"""
