"""cachekit: teacher caches for offline recovery of width-pruned VLA policies.

``cachekit build`` runs a dense teacher once over a LeRobot dataset into a chunked Zarr v3 cache;
:class:`CacheReader` reads it back verified; ``cachekit verify`` / ``diff`` check integrity and
reproducibility. See README.md and docs/.
"""

__version__ = "0.1.0"

from . import dtypes as _dtypes  # noqa: E402,F401  (registers bfloat16 with zarr-python)
from .errors import CachekitError  # noqa: E402
from .reader import CacheReader  # noqa: E402
from .writer import CacheWriter  # noqa: E402

__all__ = ["CacheReader", "CacheWriter", "CachekitError", "__version__"]
