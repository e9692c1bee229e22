"""Segmenters: image sequence -> per-image occluder masks (see ``colmask.interfaces.Segmenter``)."""
