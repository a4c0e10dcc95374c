"""cachekit: teacher caches for offline recovery of width-pruned VLA policies.

``cachekit build`` runs a dense teacher once over a LeRobot dataset into a chunked Zarr v3 cache;
:class:`CacheReader` reads it back verified; ``cachekit verify`` / ``diff`` check integrity and
reproducibility; :class:`CacheDataset` and :class:`CacheLoader` feed a trainer. See README.md and
docs/.
"""

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

from . import dtypes as _dtypes  # noqa: F401  (registers bfloat16 with zarr-python)
from .errors import CachekitError
from .reader import CacheReader
from .writer import CacheWriter

if TYPE_CHECKING:
    from .dataset import CacheDataset
    from .loader import CacheLoader

__all__ = ["CacheDataset", "CacheLoader", "CacheReader", "CacheWriter", "CachekitError", "__version__"]


def __getattr__(name: str) -> Any:
    """``CacheDataset`` and ``CacheLoader`` on first use: they import torch, which ``import cachekit``
    (the CLI, the server) does not pay for."""
    if name == "CacheDataset":
        from .dataset import CacheDataset

        return CacheDataset
    if name == "CacheLoader":
        from .loader import CacheLoader

        return CacheLoader
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
