"""bfloat16 for zarr-python, and the numpy/torch dtype names the format uses.

Zarr v3 has no core bfloat16; ``"bfloat16"`` is a registered extension data type name that
TensorStore reads and writes natively. zarr-python 3.4 needs the type registered before it can open
such an array: importing cachekit registers it (once, idempotently) so plain ``zarr.open_array``
works on a cache. The numpy side is ``ml_dtypes.bfloat16`` (2 bytes, the exact bits torch uses).
The type itself (:class:`~cachekit.compat.BFloat16`) is built on zarr's experimental data-type API,
so it lives in :mod:`cachekit.compat`; this module re-exports it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import ml_dtypes
import numpy as np

from .compat import BFloat16, register_bfloat16

if TYPE_CHECKING:  # torch is imported where tensors are made: readers and servers need not load it
    import torch

__all__ = ["BFloat16", "numpy_dtype", "register_bfloat16", "to_numpy", "to_torch"]

_BF16 = np.dtype(ml_dtypes.bfloat16)


def numpy_dtype(name: str) -> np.dtype:
    """The numpy dtype for a manifest dtype name (``"bfloat16"`` -> ``ml_dtypes.bfloat16``)."""
    return _BF16 if name == "bfloat16" else np.dtype(name)


def to_torch(array: np.ndarray) -> torch.Tensor:
    """A numpy array as a torch tensor the caller may write, bfloat16 as ``torch.bfloat16`` bit for bit:
    shared when the array is writable (a local cache's copy-on-write mapping, where writes never reach
    the file), copied when it is read-only (bytes a remote store returned: torch has no read-only
    tensors, and a write there would land in memory that is not the caller's)."""
    import torch

    if not array.flags.writeable:
        array = array.copy()
    if array.dtype == _BF16:
        return torch.from_numpy(np.ascontiguousarray(array).view(np.uint16)).view(torch.bfloat16)
    return torch.from_numpy(array)


register_bfloat16()


def to_numpy(tensor: torch.Tensor) -> np.ndarray:
    """A CPU tensor as numpy; ``torch.bfloat16`` becomes ``ml_dtypes.bfloat16`` bit for bit."""
    import torch

    t = tensor.detach().cpu().contiguous()
    if t.dtype == torch.bfloat16:
        return t.view(torch.uint16).numpy().view(_BF16)
    return t.numpy()
