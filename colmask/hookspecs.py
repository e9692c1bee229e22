"""Hook specifications. Every hook takes a ``register`` callback, as llm's do.

``register(cls)`` takes a component class (a subclass of the matching base in
``colmask.interfaces``) whose ``name`` class attribute is the name users type and whose
``Options`` dataclass declares what it takes (``colmask.interfaces.Component``).
The host (``colmask.plugins``) validates the class, reports name clashes and builds
every component through ``plugins.create`` (docs/writing-plugins.md).
"""

from collections.abc import Callable

from pluggy import HookimplMarker, HookspecMarker

hookspec = HookspecMarker("colmask")
hookimpl = HookimplMarker("colmask")

Register = Callable[[type], None]


@hookspec
def register_segmenters(register: Register) -> None:
    """Register :class:`~colmask.interfaces.Segmenter` classes: image sequence -> occluder masks."""


@hookspec
def register_matchers(register: Register) -> None:
    """Register :class:`~colmask.interfaces.Matcher` classes: image pair -> scored matches."""


@hookspec
def register_mvs_backends(register: Register) -> None:
    """Register :class:`~colmask.interfaces.MVSBackend` classes: workspace -> depth, normal maps."""


@hookspec
def register_depth_filters(register: Register) -> None:
    """Register :class:`~colmask.interfaces.DepthFilter` classes: depth maps -> masked copies."""
