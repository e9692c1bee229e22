"""Registers the YOLO box segmenter with colmask (entry point ``colmask-yolo``)."""

from colmask import hookimpl
from colmask_yolo.segmenter import YoloBoxSegmenter


@hookimpl
def register_segmenters(register):
    register(YoloBoxSegmenter)
