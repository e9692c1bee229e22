"""Registers the SAM2 segmenters with colmask (entry point ``colmask-sam2``)."""

from colmask import hookimpl
from colmask_sam2.geometry import GeometrySam2Segmenter
from colmask_sam2.manual import ManualSam2Segmenter


@hookimpl
def register_segmenters(register):
    register(GeometrySam2Segmenter)
    register(ManualSam2Segmenter)
