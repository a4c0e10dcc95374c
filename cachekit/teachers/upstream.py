"""Published checkpoints as teachers: layout detection, safe weight reading, and the key mapping they share.

Two upstream layouts load as they are published, next to cachekit's own (``config.json`` with
``cachekit_family`` + ``model.safetensors``):

- ``openvla-oft`` (:mod:`cachekit.teachers.upstream_oft`): an HF-style directory whose ``config.json``
  is OpenVLA's config class (``model_type: "openvla"``), with sharded or single safetensors and the
  separately saved ``action_head--*checkpoint.pt`` / ``proprio_projector--*checkpoint.pt``;
- ``cogact`` (:mod:`cachekit.teachers.upstream_cogact`): ``config.json`` with a ``vla`` section and one
  ``checkpoints/*.pt`` holding Prismatic's nested state dicts.

Every upstream key is either mapped onto the adapter's module names or listed as ignored with a reason
(:class:`KeyMapping`, shown by ``cachekit inspect-teacher``); a missing, unexpected or mis-shaped key is
a one-line :class:`~cachekit.errors.TeacherError` naming it and both shapes. ``.pt`` files are read with
``torch.load(weights_only=True)`` only (memory-mapped); safetensors are memory-mapped and read one
tensor at a time into a model built on the meta device, so a load needs about one copy of the weights.
The weights digest of an upstream teacher is xxh3-128 over the digests of its weight files (sorted by
name), so two builds from the same download are the same teacher.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..compat import rebuild_rotary
from ..errors import TeacherError
from ..fingerprint import combine_hex, digest_json
from ..schemas import TeacherProvenance
from .checkpoint import file_digest, read_config

__all__ = ["KeyMapping", "Source", "UpstreamWeights", "detect_layout", "load_pt", "read_config", "safetensors_keys"]


def detect_layout(d: Path) -> str:
    """``cachekit``, ``openvla-oft`` or ``cogact``, from ``config.json`` (the cachekit loader reports the rest)."""
    raw = read_config(d)
    if "cachekit_family" in raw:
        return "cachekit"
    if raw.get("model_type") == "openvla" or ("vision_backbone_id" in raw and "llm_backbone_id" in raw):
        return "openvla-oft"
    if isinstance(raw.get("vla"), dict):
        return "cogact"
    return "cachekit"  # its loader names what is missing


def load_pt(path: Path) -> dict[str, Any]:
    """A ``.pt`` file of tensors, via ``torch.load(weights_only=True)`` (memory-mapped when the format allows)."""
    try:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as e:  # legacy (non-zip) files cannot be memory-mapped
            if "mmap" not in str(e):
                raise
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- every failure of an untrusted file is one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "weights_only" in str(e) or "Unsupported global" in str(e) or type(e).__name__ == "UnpicklingError":
            raise TeacherError(f"refusing {path}: it holds more than tensors and cachekit never unpickles objects "
                               f"(torch.load weights_only=True failed: {first[:160]})") from None
        raise TeacherError(f"cannot read {path}: {type(e).__name__}: {first[:160]}") from None
    if not isinstance(obj, dict):
        raise TeacherError(f"{path} holds a {type(obj).__name__}, expected a dict of tensors")
    return obj


def safetensors_keys(path: Path) -> dict[str, tuple[int, ...]]:
    """Tensor names and shapes of a safetensors file, from its header alone."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError) as e:
        raise TeacherError(
            f"teacher checkpoint {path.parent}: {path.name} is not a readable safetensors file ({e})"
        ) from None


@dataclass(frozen=True)
class Source:
    """Where one upstream tensor lives: file (relative to the checkpoint), key in it, shape."""

    file: str
    key: str
    shape: tuple[int, ...]


@dataclass
class KeyMapping:
    """Upstream tensors -> the adapter's state-dict names, and what was ignored (by name, with the reason)."""

    mapped: dict[str, Source] = field(default_factory=dict)
    ignored: dict[str, str] = field(default_factory=dict)

    def add(self, target: str, src: Source) -> None:
        """Map ``src`` onto ``target`` (two sources for one target is an error)."""
        if target in self.mapped:
            other = self.mapped[target]
            raise TeacherError(f"upstream keys {other.file}:{other.key} and {src.file}:{src.key} both map to {target}")
        self.mapped[target] = src

    def check(self, expected: Mapping[str, tuple[int, ...]], where: str) -> None:
        """Every expected key mapped with its shape, nothing else: else one line naming the first problem."""
        missing = sorted(set(expected) - set(self.mapped))
        extra = sorted(set(self.mapped) - set(expected))
        wrong = sorted(k for k in set(expected) & set(self.mapped) if tuple(expected[k]) != tuple(self.mapped[k].shape))
        problems = []
        if wrong:
            k = wrong[0]
            s = self.mapped[k]
            problems.append(
                f"{s.file}:{s.key} has shape {tuple(s.shape)}, the model expects {tuple(expected[k])} for {k}"
                + (f" ({len(wrong) - 1} more mis-shaped)" if len(wrong) > 1 else "")
            )
        if missing:
            problems.append(f"missing {missing[0]} (shape {tuple(expected[missing[0]])})"
                            + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""))
        if extra:
            s = self.mapped[extra[0]]
            problems.append(f"unexpected {s.file}:{s.key} (shape {tuple(s.shape)}, would be {extra[0]})"
                            + (f" and {len(extra) - 1} more" if len(extra) > 1 else ""))
        if problems:
            raise TeacherError(f"teacher checkpoint {where}: weights do not fit the model: {'; '.join(problems)}")

    def summary(self) -> dict[str, Any]:
        """JSON-able: mapped count per file, and every ignored key with its reason."""
        per_file: dict[str, int] = {}
        for s in self.mapped.values():
            per_file[s.file] = per_file.get(s.file, 0) + 1
        return {"mapped": len(self.mapped), "mapped_per_file": per_file, "ignored": dict(sorted(self.ignored.items()))}


class UpstreamWeights(ABC):
    """Mixin for a :class:`~cachekit.teachers.prismatic.PrismaticTeacher` whose weights are upstream files.

    Subclasses set ``layout``, ``mapping``, ``weight_files`` (relative names) and ``_reader`` (file -> a
    function reading one key as a tensor); the model is built on the meta device and each tensor assigned
    in the dtype the adapter casts it to, read one at a time.
    """

    layout: str
    mapping: KeyMapping
    weight_files: list[str]
    checkpoint: Path | None
    device: torch.device

    @abstractmethod
    def _readers(self) -> dict[str, Callable[[str], torch.Tensor]]:
        """Weight file (relative name) -> a function reading one of its keys as a tensor."""

    def _load_model(self) -> nn.Module:
        from safetensors import safe_open

        with torch.device("meta"):
            model = self._cast(self._new_model())  # type: ignore[attr-defined]
        dtypes = {k: v.dtype for k, v in model.state_dict().items()}
        readers = dict(self._readers())
        opened = []
        try:
            for f in sorted({s.file for s in self.mapping.mapped.values()}):
                if f.endswith(".safetensors"):
                    handle = safe_open(str(self.checkpoint / f), framework="pt")  # type: ignore[operator]
                    opened.append(handle)
                    readers[f] = handle.get_tensor
            state = {}
            for target, src in self.mapping.mapped.items():
                state[target] = readers[src.file](src.key).to(device=self.device, dtype=dtypes[target])
            model.load_state_dict(state, strict=True, assign=True)
        finally:
            opened.clear()
        rebuild_rotary(model, self.device)
        return model.eval()

    def file_digests(self) -> dict[str, str]:
        """xxh3-128 of every weight file, by name relative to the checkpoint."""
        if getattr(self, "_file_digests", None) is None:
            self._file_digests = {
                f: file_digest(self.checkpoint / f) for f in sorted(self.weight_files)  # type: ignore[operator]
            }
        return self._file_digests

    def weights_digest(self) -> str:
        """xxh3-128 over the weight files' digests, in name order."""
        return combine_hex(self.file_digests().values())

    def provenance(self) -> TeacherProvenance:
        """The resolved config plus ``upstream``: the layout and each weight file's digest."""
        cfg = self.config.model_dump(mode="json")  # type: ignore[attr-defined]
        cfg["upstream"] = {"layout": self.layout, "files": self.file_digests()}
        return TeacherProvenance(
            name=self.name, family=self.family, weights_digest=self.weights_digest(),  # type: ignore[attr-defined]
            config=cfg, config_digest=digest_json(cfg),
        )
