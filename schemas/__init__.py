"""Pydantic models of cachekit's on-disk format (and, later, its HTTP API). Installed as cachekit.schemas."""

from .manifest import *  # noqa: F403
from .manifest import __all__ as _manifest_all

__all__ = list(_manifest_all)
