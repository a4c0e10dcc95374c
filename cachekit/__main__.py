"""``python -m cachekit``: the same as the ``cachekit`` command (and what torchrun runs)."""

from .cli import main

raise SystemExit(main())
