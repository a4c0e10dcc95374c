"""Pydantic models of cachekit's on-disk format, its HTTP API and its reports. Installed as cachekit.schemas."""

from .api import *  # noqa: F403
from .api import __all__ as _api_all
from .manifest import *  # noqa: F403
from .manifest import __all__ as _manifest_all
from .results import *  # noqa: F403
from .results import __all__ as _results_all

__all__ = [*_manifest_all, *_api_all, *_results_all]  # noqa: PLE0604  (all are lists of names)
