"""Teacher checkpoints: HF-style directories, and the digest of their weights.

A checkpoint directory holds ``config.json`` (the family's config model as JSON, with
``cachekit_family`` naming the adapter), ``model.safetensors`` (the whole policy's state dict) and the
tokenizer files (``tokenizer.json``, ``tokenizer_config.json``). :func:`save_teacher` writes
``config.json`` last, so a directory with a config is complete. Loading one needs to know the
families (:func:`cachekit.teachers.families.load_checkpoint`); this module knows files only, so the
family modules can use it. The weights digest is
xxh3-128 over the safetensors bytes, streamed; a preset's digest is that of the bytes
:func:`save_teacher` would write, so a preset and its saved checkpoint share it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import xxhash
from torch import nn

from ..errors import TeacherError
from ..files import atomic_write

if TYPE_CHECKING:
    from .prismatic import PrismaticTeacher

__all__ = [
    "ADAPTER_CONFIG",
    "ADAPTER_WEIGHTS",
    "CONFIG_FILE",
    "WEIGHTS_FILE",
    "apply_adapter",
    "checkpoint_digest",
    "file_digest",
    "read_config",
    "save_teacher",
    "state_dict_bytes",
]

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
#: An unmerged LoRA adapter beside the base weights (peft's files; written by ``cachekit recover`` without --merge).
ADAPTER_CONFIG = "adapter_config.json"
ADAPTER_WEIGHTS = "adapter_model.safetensors"
_CHUNK = 8 << 20  # bytes per read when hashing weights


def state_dict_bytes(model: nn.Module) -> bytes:
    """The safetensors serialization of ``model``'s state dict: what :func:`save_teacher` writes."""
    from safetensors.torch import save

    return save(
        {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}, metadata={"format": "pt"}
    )


def file_digest(path: Path) -> str:
    """xxh3-128 (hex) of a file, streamed in 8 MiB reads."""
    h = xxhash.xxh3_128()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def checkpoint_digest(directory: Path) -> str:
    """The weights digest of a checkpoint directory: :func:`file_digest` of ``model.safetensors``, or, with an
    unmerged LoRA adapter beside it, xxh3-128 over the three files' digests (weights, adapter config, adapter)."""
    base = file_digest(directory / WEIGHTS_FILE)
    if not (directory / ADAPTER_CONFIG).is_file():
        return base
    parts = [base, file_digest(directory / ADAPTER_CONFIG), file_digest(directory / ADAPTER_WEIGHTS)]
    return xxhash.xxh3_128_hexdigest(" ".join(parts).encode())


def apply_adapter(model: nn.Module, directory: Path) -> nn.Module:
    """Apply the unmerged LoRA adapter saved in ``directory`` (if any) to ``model`` in place, frozen (peft)."""
    if not (directory / ADAPTER_CONFIG).is_file():
        return model
    import warnings

    if not (directory / ADAPTER_WEIGHTS).is_file():
        raise TeacherError(f"teacher checkpoint {directory}: {ADAPTER_CONFIG} without {ADAPTER_WEIGHTS}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # peft's notice about transformers 5.5
        from peft import PeftModel

        try:
            PeftModel.from_pretrained(model, str(directory), is_trainable=False)
        except (ValueError, RuntimeError, KeyError, OSError) as e:
            raise TeacherError(
                f"teacher checkpoint {directory}: the LoRA adapter does not fit ({str(e).splitlines()[0]})"
            ) from None
    return model


def save_teacher(teacher: PrismaticTeacher, directory: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``teacher`` as an HF-style checkpoint directory; ``config.json`` is written last (it marks
    completeness)."""
    d = Path(directory)
    if d.exists() and any(d.iterdir()) and not overwrite:
        raise TeacherError(f"cannot save teacher to {d}: the directory is not empty (pass overwrite=True)")
    d.mkdir(parents=True, exist_ok=True)
    data = state_dict_bytes(teacher.model)
    atomic_write(d / WEIGHTS_FILE, data)
    teacher.tokenizer.save_pretrained(str(d))
    atomic_write(d / CONFIG_FILE, json.dumps(teacher.config.model_dump(mode="json"), indent=2).encode())
    return d


def read_config(d: Path) -> dict[str, Any]:
    """``config.json`` of a checkpoint directory as a dict (one-line errors)."""
    if not (d / CONFIG_FILE).is_file():
        raise TeacherError(f"teacher directory {d} is not a checkpoint: no {CONFIG_FILE}")
    try:
        raw = json.loads((d / CONFIG_FILE).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TeacherError(f"teacher checkpoint {d}: {CONFIG_FILE} is not readable JSON ({e})") from None
    if not isinstance(raw, dict):
        raise TeacherError(f"teacher checkpoint {d}: {CONFIG_FILE} is not a JSON object")
    return raw
