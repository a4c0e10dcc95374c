"""bfloat16 for zarr-python, and the numpy/torch dtype names the format uses.

Zarr v3 has no core bfloat16; ``"bfloat16"`` is a registered extension data type name that
TensorStore reads and writes natively. zarr-python 3.4 needs the type registered before it can open
such an array: importing cachekit registers it (once, idempotently) so plain ``zarr.open_array``
works on a cache. The numpy side is ``ml_dtypes.bfloat16`` (2 bytes, the exact bits torch uses).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Literal, Self, TypeGuard

import ml_dtypes
import numpy as np
from zarr.core.dtype import ZDType, data_type_registry
from zarr.core.dtype.common import (
    DTypeConfig_V2,
    DTypeJSON,
    HasEndianness,
    HasItemSize,
    check_dtype_spec_no_object_codec_v2,
)
from zarr.errors import DataTypeValidationError

if TYPE_CHECKING:  # torch is imported where tensors are made: readers and servers need not load it
    import torch

__all__ = ["BFloat16", "numpy_dtype", "register_bfloat16", "to_numpy", "to_torch"]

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

    def to_json(self, zarr_format: int) -> str | DTypeConfig_V2[str, None]:  # type: ignore[override]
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
    if "bfloat16" not in data_type_registry.contents:
        data_type_registry.register(BFloat16._zarr_v3_name, BFloat16)


def numpy_dtype(name: str) -> np.dtype:
    """The numpy dtype for a manifest dtype name (``"bfloat16"`` -> ``ml_dtypes.bfloat16``)."""
    return _BF16 if name == "bfloat16" else np.dtype(name)


def to_torch(array: np.ndarray) -> torch.Tensor:
    """A numpy array as a torch tensor without a copy; bfloat16 becomes ``torch.bfloat16`` bit for bit."""
    import torch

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
