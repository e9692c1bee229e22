"""The module the ``colmask`` entry point names: one hook per kind of component."""

from colmask import hookimpl


@hookimpl
def register_segmenters(register):
    from colmask_example.brightness import BrightnessSegmenter

    register(BrightnessSegmenter)


@hookimpl
def register_depth_filters(register):
    from colmask_example.max_depth import MaxDepthFilter

    register(MaxDepthFilter)
