"""User-facing errors: the CLI prints their message on one line and exits non-zero."""


class ColmaskError(Exception):
    """Bad input or an unusable environment; the message names the offending file or value."""


class UnknownComponentError(ColmaskError, KeyError):
    """A segmenter, matcher, backend or filter name that no loaded plugin registers."""

    def __str__(self) -> str:  # KeyError would wrap the message in quotes
        return str(self.args[0])
