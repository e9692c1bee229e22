"""Registers the LightGlue matcher with colmask (entry point ``colmask-lightglue``)."""

from colmask import hookimpl
from colmask_lightglue.matcher import LightGlueMatcher


@hookimpl
def register_matchers(register):
    register(LightGlueMatcher)
