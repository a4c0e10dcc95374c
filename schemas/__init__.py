"""Pydantic models of cachekit's on-disk format and of its HTTP API. Installed as cachekit.schemas."""

from .api import *  # noqa: F403
from .api import __all__ as _api_all
from .manifest import *  # noqa: F403
from .manifest import __all__ as _manifest_all

__all__ = [*_manifest_all, *_api_all]
