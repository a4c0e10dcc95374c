"""The private APIs of other packages that cachekit relies on, behind one door.

Every use of another package's private API (an underscore name, an internal module path, a behaviour
its documentation does not promise) goes through this module; the rest of cachekit calls the
functions below. Each entry names the version it was verified against, what it relies on and what
breaks if that changes. Where the behaviour can be checked cheaply, it is checked at first use, and
a change raises :class:`~cachekit.errors.CompatibilityError` naming the package and its version:
never a silent, slower fallback. ``tests/test_compat.py`` holds one guard test per entry, run against
the installed packages; docs/architecture.md ("Private APIs") lists the entries.

Verified against torch 2.11, prometheus_client 0.26, zarr-python 3.4, transformers 5.5, lerobot 0.6.1,
pydantic-settings 2.16 and CPython 3.12.

======================================  ===================================================================
entry                                   relies on
======================================  ===================================================================
:func:`storage_use_count`               ``torch._C._storage_Use_Count``: tensors and views holding a storage
:func:`new_shared_storage`              ``torch.UntypedStorage._new_shared``: one shared-memory block, one fd
:func:`shutdown_workers`                ``_MultiProcessingDataLoaderIter._shutdown_workers``
:func:`drop_persistent_iterator`        ``DataLoader._iterator``: where persistent workers' iterator lives
:func:`only_the_list_holds`             ``sys.getrefcount`` of a list item (CPython's reference counts)
:func:`prometheus_multiprocess`         ``prometheus_client.values.ValueClass._multiprocess``
:func:`live_gauge_pids`                 prometheus_client's file names ``gauge_live<mode>_<pid>.db``
BFloat16, zarr_sync, zarr_drain         zarr's experimental data-type API (``zarr.core.dtype``), ``zarr.core.sync``
:func:`llama_hidden_states`             transformers returns a 4-D attention mask unchanged (``create_causal_mask``)
:func:`rebuild_rotary`                  ``transformers.models.llama.modeling_llama.LlamaRotaryEmbedding``
:func:`dataset_video_backend`           ``LeRobotDataset._video_backend``
:func:`env_source`                      ``pydantic_settings.EnvSettingsSource._load_env_vars``
======================================  ===================================================================

torch, transformers and prometheus_client are imported inside the functions that need them (readers
and servers need not load torch); zarr is imported here, as everywhere in cachekit.
"""

from __future__ import annotations

import asyncio
import functools
import glob
import os
import sys
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Self, TypeGuard

import ml_dtypes
import numpy as np

from .errors import CompatibilityError

try:  # zarr's data-type API is experimental in 3.x: its helpers live in an internal module
    from zarr.core.dtype import ZDType, data_type_registry
    from zarr.core.dtype.common import (
        DTypeConfig_V2,
        DTypeJSON,
        HasEndianness,
        HasItemSize,
        check_dtype_spec_no_object_codec_v2,
    )
    from zarr.errors import DataTypeValidationError
except ImportError as e:  # (at import: no cache can be opened without the bfloat16 type)
    raise CompatibilityError(f"zarr {version('zarr')}: its data-type API moved ({e}); cachekit's bfloat16 type "
                             "was verified against zarr 3.4 (cachekit/compat.py)") from None

if TYPE_CHECKING:
    from collections.abc import Coroutine

    import torch
    from torch import nn

__all__ = ["BFloat16", "dataset_video_backend", "drop_persistent_iterator", "live_gauge_pids", "llama_hidden_states",
           "new_shared_storage", "only_the_list_holds", "env_source", "prometheus_multiprocess", "rebuild_rotary",
           "register_bfloat16", "shutdown_workers", "storage_use_count", "zarr_drain", "zarr_sync"]


def _changed(package: str, verified: str, what: str) -> CompatibilityError:
    """The one-line error for a private behaviour that changed."""
    try:
        installed = version(package)
    except PackageNotFoundError:  # (an interpreter, not a distribution)
        installed = sys.version.split()[0]
    return CompatibilityError(f"{package} {installed}: {what} (cachekit relies on it, verified with {package} "
                              f"{verified}; see cachekit/compat.py)")


# -- torch: shared-memory batch slots ----------------------------------------------------------------
# CacheLoader lends reusable shared-memory slots to the trainer (cachekit/loader.py). It must know when
# no tensor, view or numpy array refers to a slot any more; torch counts that in the storage's
# intrusive pointer and exposes the count only privately. If the count stopped moving with views, a
# slot could be rewritten while the trainer still reads it: the first-use check raises instead.


@functools.cache
def _use_count() -> Any:
    import torch

    count = getattr(torch._C, "_storage_Use_Count", None)
    if count is None:
        raise _changed("torch", "2.11", "torch._C._storage_Use_Count is gone")
    probe = torch.empty(4, dtype=torch.uint8)
    storage = probe.untyped_storage()
    before = count(storage._cdata)
    view = probe[1:]
    if count(storage._cdata) != before + 1:
        raise _changed("torch", "2.11", "torch._C._storage_Use_Count no longer counts a view of the storage")
    del view
    if count(storage._cdata) != before:
        raise _changed("torch", "2.11", "torch._C._storage_Use_Count does not drop when a view goes")
    return count


def storage_use_count(storage: torch.UntypedStorage) -> int:
    """How many tensors (views included) and storage objects hold ``storage`` now."""
    return int(_use_count()(storage._cdata))


def new_shared_storage(nbytes: int) -> torch.UntypedStorage:
    """An uninitialised storage of ``nbytes`` in shared memory (one block, one file descriptor), as torch's
    DataLoader workers allocate batches, without the copy. ``torch.UntypedStorage._new_shared``."""
    import torch

    make = getattr(torch.UntypedStorage, "_new_shared", None)
    if make is None:
        raise _changed("torch", "2.11", "torch.UntypedStorage._new_shared is gone")
    storage = make(nbytes)
    if not storage.is_shared() or storage.nbytes() != nbytes:
        raise _changed("torch", "2.11", "torch.UntypedStorage._new_shared no longer returns shared memory of the size "
                       "asked")
    return storage


# -- torch: DataLoader workers -----------------------------------------------------------------------
# Left to garbage collection, a multi-process DataLoader iterator's teardown takes seconds per worker
# (docs/performance.md, "Remote client"); cachekit stops them at once after an error or after a build.


def shutdown_workers(iterator: Any) -> None:
    """Stop the worker processes of a DataLoader iterator now; nothing to stop for an in-process one."""
    from torch.utils.data import dataloader

    multi = getattr(dataloader, "_MultiProcessingDataLoaderIter", None)
    single = getattr(dataloader, "_SingleProcessDataLoaderIter", None)
    if multi is None or single is None or not hasattr(multi, "_shutdown_workers"):
        raise _changed("torch", "2.11", "torch.utils.data.dataloader's iterators no longer have _shutdown_workers")
    if isinstance(iterator, multi):
        iterator._shutdown_workers()
    elif not isinstance(iterator, single):
        raise TypeError(f"not a DataLoader iterator: {type(iterator).__name__}")


def drop_persistent_iterator(loader: Any) -> None:
    """Make a DataLoader with persistent workers start new ones at its next iteration (after
    :func:`shutdown_workers`): torch keeps that iterator in ``DataLoader._iterator``."""
    if "_iterator" not in getattr(loader, "__dict__", ()):
        raise _changed("torch", "2.11", "DataLoader no longer keeps its persistent iterator in _iterator")
    loader._iterator = None


# -- CPython: reference counts -----------------------------------------------------------------------
# The remote store reuses receive buffers once no numpy view holds them (cachekit/remote.py): a view
# holds a reference to its base, so a buffer only the list refers to is free. sys.getrefcount's value
# is an implementation detail (CPython 3.14 may skip the argument's own reference); the threshold is
# therefore measured once with the same call, and a count that does not move with a view is refused.


def _item_refs(items: list[Any], i: int) -> int:
    return sys.getrefcount(items[i])


@functools.cache
def _list_only_refs() -> int:
    if sys.implementation.name != "cpython":
        raise _changed("python", "CPython 3.12", f"{sys.implementation.name} has no CPython reference counts")
    probe = [np.empty(1, np.uint8)]
    alone = _item_refs(probe, 0)
    view = probe[0][:]
    if _item_refs(probe, 0) != alone + 1:
        raise _changed("python", "CPython 3.12", "sys.getrefcount does not count a numpy view's reference to its base")
    del view
    return alone


def only_the_list_holds(items: list[Any], i: int) -> bool:
    """True when nothing but the list ``items`` refers to ``items[i]`` (no view of it is alive)."""
    return _item_refs(items, i) <= _list_only_refs()


# -- prometheus_client: multiprocess mode ------------------------------------------------------------
# Where values live is prometheus_client's choice at its first import; it exposes the choice only as
# a private class attribute. Dead workers' live gauges are found by prometheus_client's file names.


def prometheus_multiprocess() -> bool:
    """True when this process's prometheus_client counts in files (``PROMETHEUS_MULTIPROC_DIR`` was set
    before its first import), False when values live in the process."""
    from prometheus_client import values

    mode = getattr(values.ValueClass, "_multiprocess", None)
    if not isinstance(mode, bool):
        raise _changed("prometheus_client", "0.26", "values.ValueClass._multiprocess is gone")
    return mode


def live_gauge_pids(directory: str) -> set[int]:
    """Processes with a live-mode gauge file (``gauge_live<mode>_<pid>.db``) in a multiprocess directory."""
    pids = set()
    for path in glob.glob(os.path.join(glob.escape(directory), "gauge_live*_*.db")):
        pid = os.path.basename(path).removesuffix(".db").rsplit("_", 1)[-1]
        if pid.isdigit():
            pids.add(int(pid))
    return pids


# -- zarr: the bfloat16 data type --------------------------------------------------------------------
# Zarr v3 has no core bfloat16; "bfloat16" is a registered extension name that TensorStore reads and
# writes natively. zarr-python 3.4 opens such an array only once the type is registered, through its
# experimental data-type API (the ZDType hooks below, the helpers in zarr.core.dtype.common).

_BF16 = np.dtype(ml_dtypes.bfloat16)


@dataclass(frozen=True, kw_only=True)
class BFloat16(ZDType[type(_BF16), ml_dtypes.bfloat16], HasEndianness, HasItemSize):  # type: ignore[misc]
    """Zarr data type ``"bfloat16"``: 1 sign, 8 exponent, 7 mantissa bits.

    It is a multi-byte type, so the ``bytes`` codec records ``"endian": "little"`` (TensorStore
    requires that); in memory it is always the host's little-endian ml_dtypes bfloat16.
    """

    _zarr_v3_name: ClassVar[Literal["bfloat16"]] = "bfloat16"
    dtype_cls = type(_BF16)

    @classmethod
    def from_native_dtype(cls, dtype: np.dtype) -> Self:
        """Wrap numpy's ``ml_dtypes.bfloat16`` dtype."""
        if cls._check_native_dtype(dtype):
            return cls()
        raise DataTypeValidationError(f"Invalid data type: {dtype}. Expected bfloat16")

    def to_native_dtype(self) -> np.dtype:
        """The numpy dtype (``ml_dtypes.bfloat16``)."""
        if self.endianness != "little":
            raise DataTypeValidationError("big-endian bfloat16 is not supported (ml_dtypes is host-order only)")
        return _BF16

    @property
    def item_size(self) -> int:
        """2 bytes."""
        return 2

    @classmethod
    def _check_json_v2(cls, data: DTypeJSON) -> TypeGuard[DTypeConfig_V2[str, None]]:
        return check_dtype_spec_no_object_codec_v2(data) and data["name"] == "bfloat16"

    @classmethod
    def _check_json_v3(cls, data: DTypeJSON) -> TypeGuard[str]:
        return data == cls._zarr_v3_name

    @classmethod
    def _from_json_v2(cls, data: DTypeJSON) -> Self:
        if cls._check_json_v2(data):
            return cls()
        raise DataTypeValidationError(f"Invalid JSON for bfloat16: {data!r}")

    @classmethod
    def _from_json_v3(cls, data: DTypeJSON) -> Self:
        if cls._check_json_v3(data):
            return cls()
        raise DataTypeValidationError(f"Invalid JSON for bfloat16: {data!r}")

    def to_json(self, zarr_format: int) -> str | DTypeConfig_V2[str, None]:
        """``"bfloat16"`` in v3 metadata."""
        if zarr_format == 2:
            return {"name": "bfloat16", "object_codec_id": None}
        return self._zarr_v3_name

    def _check_scalar(self, data: object) -> bool:
        return isinstance(data, (int, float, np.floating, ml_dtypes.bfloat16))

    def cast_scalar(self, data: object) -> ml_dtypes.bfloat16:
        """Cast a Python number to a bfloat16 scalar."""
        if self._check_scalar(data):
            return ml_dtypes.bfloat16(data)
        raise TypeError(f"cannot convert {data!r} to bfloat16")

    def default_scalar(self) -> ml_dtypes.bfloat16:
        """Zero, the fill value of every cachekit array."""
        return ml_dtypes.bfloat16(0)

    def to_json_scalar(self, data: object, *, zarr_format: int) -> float:
        """Fill values are written as JSON numbers (exact: bf16 widens losslessly to float)."""
        return float(self.cast_scalar(data))

    def from_json_scalar(self, data: object, *, zarr_format: int) -> ml_dtypes.bfloat16:
        """Read a JSON number as a bfloat16 scalar."""
        return self.cast_scalar(data)


def register_bfloat16() -> None:
    """Register :class:`BFloat16` with zarr-python's data type registry (idempotent)."""
    contents = getattr(data_type_registry, "contents", None)
    if not isinstance(contents, dict):
        raise _changed("zarr", "3.4", "the data type registry no longer has its contents dict")
    if "bfloat16" not in contents:
        data_type_registry.register(BFloat16._zarr_v3_name, BFloat16)


def zarr_sync(coroutine: Coroutine[Any, Any, Any]) -> Any:
    """Run a zarr store coroutine to completion on zarr's own event loop thread (``zarr.core.sync.sync``,
    what zarr's synchronous API runs on)."""
    try:
        from zarr.core.sync import sync
    except ImportError:
        coroutine.close()
        raise _changed("zarr", "3.4", "zarr.core.sync.sync is gone") from None
    return sync(coroutine)


def zarr_drain() -> None:
    """Wait for every task still running on zarr's event loop. A zarr call whose ``asyncio.gather``
    raised (one metadata write failed: disk full) returns at once and leaves its sibling writes
    running; they may be creating temporary files. Their outcomes are dropped: the caller has its error."""

    async def _rest() -> None:
        me = asyncio.current_task()
        await asyncio.gather(*(t for t in asyncio.all_tasks() if t is not me), return_exceptions=True)

    zarr_sync(_rest())


# -- transformers: Llama internals -------------------------------------------------------------------
# The Prismatic teachers give the Llama backbone an explicit 4-D additive mask: one code path for OFT's
# bidirectional and CogACT's causal attention, pad keys masked. transformers 5.5's create_causal_mask
# returns a 4-D mask as it is; if it combined it with its own causal mask, OFT would silently attend
# causally and every cached hidden state would change. The first use checks it is returned unchanged.


_MASK_CHECKED: set[int] = set()  # ids of the configs checked


def _check_4d_passthrough(config: Any) -> None:
    import torch
    from transformers.masking_utils import create_causal_mask

    embeds = torch.zeros(1, 2, 1)
    mask = torch.zeros(1, 1, 2, 2)  # bidirectional: not what a causal mask would be
    try:
        out = create_causal_mask(config=config, inputs_embeds=embeds, attention_mask=mask, past_key_values=None)
    except TypeError as e:
        raise _changed("transformers", "5.5", f"create_causal_mask takes other arguments ({e})") from None
    if out is not mask:
        raise _changed("transformers", "5.5", "create_causal_mask no longer returns a 4-D attention mask unchanged")
    _MASK_CHECKED.add(id(config))


def llama_hidden_states(model: nn.Module, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``model`` (a transformers ``LlamaModel``) on input embeddings ``(B, L, D)`` with a ``(B, 1, L, L)``
    additive mask taken as it is: the last layer's hidden states (after the final norm)."""
    if id(model.config) not in _MASK_CHECKED:
        _check_4d_passthrough(model.config)
    return model(inputs_embeds=embeds, attention_mask=mask, use_cache=False).last_hidden_state


def rebuild_rotary(model: nn.Module, device: torch.device) -> None:
    """Recompute the Llama rotary embeddings' buffers after a meta-device load: they are not persistent,
    so no checkpoint holds them. Every buffer of ``model`` must then be real."""
    import torch

    try:
        from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding
    except ImportError:
        raise _changed("transformers", "5.5",
                       "transformers.models.llama.modeling_llama.LlamaRotaryEmbedding moved") from None
    found = 0
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, LlamaRotaryEmbedding):
                with device:  # not device=: transformers 5.17 deprecates the argument (gone in 5.18)
                    rotary = LlamaRotaryEmbedding(child.config)
                cfg = child.config
                rope: dict[str, Any] = dict(cfg.rope_parameters or {})
                if rope.get("rope_type") == "default" and device.type != "meta":
                    dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // cfg.num_attention_heads
                    exponent = torch.arange(0, dim, 2, device=device).float() / dim
                    if not torch.equal(rotary.inv_freq, 1.0 / rope["rope_theta"] ** exponent):
                        raise _changed("transformers", "5.5",
                                       "LlamaRotaryEmbedding.inv_freq is no longer theta^(-2i/d)")
                setattr(parent, name, rotary)
                found += 1
    left = [n for n, b in model.named_buffers() if b.is_meta]
    if left and device.type != "meta":
        raise _changed("transformers", "5.5", f"buffers not rebuilt after a meta-device load: {left[:3]}"
                       + ("" if found else " (no LlamaRotaryEmbedding found)"))


# -- lerobot ------------------------------------------------------------------------------------------


def dataset_video_backend(dataset: Any) -> str:
    """The video decoder a ``LeRobotDataset`` was opened with (``pyav``, ``torchcodec``, ...)."""
    backend = getattr(dataset, "_video_backend", None)
    if not isinstance(backend, str):
        raise _changed("lerobot", "0.6.1", "LeRobotDataset no longer keeps its video backend in _video_backend")
    return backend


# -- pydantic-settings: the environment source over a given mapping ------------------------------------
# EnvOptions.from_env(environ) (cachekit/options.py) reads a given mapping, not only os.environ, with
# pydantic-settings' own parsing (prefix, case, JSON for mappings). Its EnvSettingsSource takes the
# variables from the private hook ``_load_env_vars`` (its dotenv source overrides it the same way). If
# the hook were no longer called, the mapping would be ignored and os.environ read instead: the check
# below raises.


def env_source(settings_cls: Any, environ: Any) -> Any:
    """pydantic-settings' ``EnvSettingsSource`` for ``settings_cls``, reading the mapping ``environ``;
    calling it gives ``{field: raw value}`` for the ``<env_prefix><FIELD>`` variables found."""
    from pydantic_settings import EnvSettingsSource

    class _Mapping(EnvSettingsSource):
        def _load_env_vars(self) -> Any:
            return {(k if self.case_sensitive else k.lower()): v for k, v in environ.items()
                    if not (self.env_ignore_empty and v == "")}

    source = _Mapping(settings_cls)
    want = {(k if source.case_sensitive else k.lower()) for k, v in environ.items()
            if not (source.env_ignore_empty and v == "")}
    if set(getattr(source, "env_vars", {}) or {}) != want:
        raise _changed("pydantic-settings", "2.16", "EnvSettingsSource no longer reads its variables through "
                       "_load_env_vars, so a given environment mapping would be ignored")
    return source
