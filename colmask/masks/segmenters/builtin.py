"""Registers the built-in segmenters through the same hook as third-party ones."""

from colmask.hookspecs import hookimpl
from colmask.masks.segmenters.basic import FolderSegmenter, NoneSegmenter
from colmask.masks.segmenters.geometry.objects import GeometryObjectsSegmenter
from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter
from colmask.masks.segmenters.yolo_box import YoloBoxSegmenter


@hookimpl
def register_segmenters(register):
    register(NoneSegmenter)
    register(FolderSegmenter)
    register(GeometrySegmenter)
    register(GeometryObjectsSegmenter)
    register(YoloBoxSegmenter)
