"""cachekit's HTTP server: every complete cache under a root, read-only, as a Zarr v3 store over HTTP.

``cachekit serve ROOT`` runs it; :func:`create_app` builds the FastAPI app for a
:class:`ServerConfig`, :func:`serve` runs it under uvicorn. See docs/server.md.
"""

from .app import create_app, serve, uvicorn_options
from .config import ServerConfig

__all__ = ["ServerConfig", "create_app", "serve", "uvicorn_options"]
