"""The manifest on storage: where it lives, how it is sealed with its digest, read and checked.

The manifest (:class:`~cachekit.schemas.Manifest`) is the ``cachekit`` attribute of the cache's
root group, i.e. a key of the root ``zarr.json``. :func:`write_manifest` seals it with
``manifest_digest`` (xxh3-128 of its canonical JSON without that field) and writes the document
atomically; :func:`read_manifest` reads it back and :func:`parse_manifest` checks presence, format
version (too new and too old are different errors), schema and self-digest. The writer and the
reader both go through here, so neither depends on the other.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import ValidationError

from .errors import (
    BackwardCompatibilityError,
    CacheNotFoundError,
    ChecksumError,
    ForwardCompatibilityError,
    ManifestError,
)
from .fingerprint import digest_json
from .schemas import FORMAT_VERSION, MIN_FORMAT_VERSION, Manifest
from .store import ObjectStore

__all__ = ["MANIFEST_KEY", "manifest_digest", "parse_manifest", "read_manifest", "read_root_attributes",
           "write_manifest"]

#: The root group attribute that holds the manifest.
MANIFEST_KEY = "cachekit"


def _document(manifest: Manifest, *, exclude: frozenset[str] = frozenset()) -> dict[str, Any]:
    """The manifest as stored: fields a later format version added are left out while they hold
    nothing (``codec_choices``), so a v1 manifest reads back, and digests, exactly as written."""
    drop = set(exclude) | ({"codec_choices"} if not manifest.codec_choices else set())
    return manifest.model_dump(mode="json", exclude=drop)


def manifest_digest(manifest: Manifest) -> str:
    """xxh3-128 of the manifest's canonical JSON, ``manifest_digest`` itself left out."""
    return digest_json(_document(manifest, exclude=frozenset({"manifest_digest"})))


def write_manifest(objects: ObjectStore, manifest: Manifest) -> Manifest:
    """Seal ``manifest`` with its digest and write it as the root group's zarr.json (atomic).
    Returns the sealed manifest."""
    sealed = manifest.model_copy(update={"manifest_digest": manifest_digest(manifest)})
    doc = {"zarr_format": 3, "node_type": "group", "attributes": {MANIFEST_KEY: _document(sealed)}}
    objects.set("zarr.json", json.dumps(doc, indent=1).encode())
    return sealed


def read_root_attributes(objects: ObjectStore, location: str) -> dict[str, Any]:
    """The root group's attributes; CacheNotFoundError when there is no Zarr v3 group."""
    try:
        meta = objects.get("zarr.json")
    except CacheNotFoundError:  # a server saying which cache it does not have says it best
        raise
    except (FileNotFoundError, NotADirectoryError):
        meta = None
    if meta is None:
        raise CacheNotFoundError(f"no cache at {location}: no zarr.json (not a Zarr v3 group)")
    try:
        doc = json.loads(meta)
    except ValueError as e:  # a stored object that does not parse is damage, like a digest mismatch
        raise ChecksumError(f"{location}/zarr.json is not valid JSON ({e})") from None
    if doc.get("node_type") != "group" or doc.get("zarr_format") != 3:
        raise CacheNotFoundError(f"no cache at {location}: zarr.json is not a Zarr v3 group")
    return doc.get("attributes") or {}


def parse_manifest(attrs: dict[str, Any], location: str) -> Manifest:
    """Validate the root attributes' manifest: presence, format version, schema, self-digest."""
    raw = attrs.get(MANIFEST_KEY)
    if raw is None:
        raise CacheNotFoundError(f"{location} is a Zarr group but not a cachekit cache (no '{MANIFEST_KEY}' manifest)")
    version = raw.get("format_version") if isinstance(raw, dict) else None
    if not isinstance(version, int):
        raise ManifestError(f"{location}: manifest has no integer format_version")
    if version > FORMAT_VERSION:
        raise ForwardCompatibilityError(
            f"{location} is cache format v{version}, newer than this cachekit reads "
            f"(v{MIN_FORMAT_VERSION}..v{FORMAT_VERSION}): upgrade cachekit"
        )
    if version < MIN_FORMAT_VERSION:
        raise BackwardCompatibilityError(
            f"{location} is cache format v{version}, older than this cachekit reads "
            f"(v{MIN_FORMAT_VERSION}..v{FORMAT_VERSION}): rebuild the cache"
        )
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "manifest"
        raise ManifestError(
            f"{location}: invalid manifest at {where}: {first['msg']} ({e.error_count()} problem(s))"
        ) from None
    actual = manifest_digest(manifest)
    if manifest.manifest_digest != actual:
        raise ChecksumError(
            f"{location}: manifest does not match its digest", expected=manifest.manifest_digest, actual=actual
        )
    return manifest


def read_manifest(objects: ObjectStore, location: str) -> Manifest:
    """The manifest of the cache in ``objects`` (at ``location``, for messages), checked as
    :func:`parse_manifest` checks it."""
    return parse_manifest(read_root_attributes(objects, location), location)
