"""cachekit test suite."""
