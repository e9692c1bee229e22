"""Registers the text-prompt segmenter with colmask (entry point ``colmask-text``)."""

from colmask import hookimpl
from colmask_text.segmenter import TextPromptSegmenter


@hookimpl
def register_segmenters(register):
    register(TextPromptSegmenter)
