"""Run checkpoints (exact resume) and the final student directory.

A run directory::

    RUN/config.json                  the resolved RecoverConfig
    RUN/log.jsonl                    one JSON object per step (rank 0)
    RUN/checkpoints/step-00000040/   trainable.safetensors (adapter or full weights, by parameter name),
                                     state.pt (optimizer, scheduler, RNG states; torch.load weights_only),
                                     loader.json (CacheLoader.state_dict()), meta.json (step, epoch)
    RUN/final/                       the recovered student: a checkpoint directory of its family
    RUN/recovery.json                provenance (also inside final/)

Checkpoints are written into a temporary directory and renamed into place, so a run killed at any
moment leaves only whole checkpoints; the newest is kept, older ones are removed after it exists.

The final student (``final/``) is always loadable with ``cachekit.teachers.load_teacher``:

- full fine-tuning, or LoRA with ``merge``: ``model.safetensors`` holds the whole policy (LoRA
  merged: W + (alpha / r) B A per target, peft's ``merge_and_unload``);
- LoRA without ``merge``: ``model.safetensors`` holds the base weights (with the trained head) and
  peft's ``adapter_config.json`` + ``adapter_model.safetensors`` sit beside it; loading applies the
  adapter unmerged, so the loaded model computes exactly what training computed. Its weights digest
  covers both files.

Both carry the student's ``pruning.json`` and ``recovery.json`` (cache fingerprint, teacher, pruning
report, run config, steps).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from ..errors import ConfigError
from ..files import atomic_write

__all__ = [
    "latest_checkpoint",
    "load_checkpoint",
    "rng_state",
    "save_checkpoint",
    "save_final",
    "set_rng_state",
    "write_json",
]

CKPT_DIR = "checkpoints"


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (:func:`cachekit.files.atomic_write`)."""
    atomic_write(path, json.dumps(obj, indent=2, default=str))


def rng_state() -> dict[str, Any]:
    """torch (CPU and CUDA), numpy and Python RNG states, in types ``torch.load(weights_only=True)`` reads."""
    # the legacy tuple (legacy=True, the default); its stub also admits the dict form
    kind, keys, pos, has_gauss, gauss = cast(tuple[str, np.ndarray, int, int, float], np.random.get_state())
    out: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`'s states."""
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate(tuple(x if not isinstance(x, list) else tuple(x) for x in state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    run: Path,
    step: int,
    epoch: int,
    trainable: dict[str, torch.Tensor],
    optimizer: Any,
    scheduler: Any,
    loader_state: dict[str, Any],
) -> Path:
    """Write ``RUN/checkpoints/step-NNNNNNNN`` whole (temp dir + rename) and remove older checkpoints."""
    from safetensors.torch import save_file

    root = run / CKPT_DIR
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step-{step:08d}"
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
    save_file(trainable, str(tmp / "trainable.safetensors"))
    torch.save(
        {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "rng": rng_state()}, tmp / "state.pt"
    )
    write_json(tmp / "loader.json", loader_state)
    write_json(tmp / "meta.json", {"step": step, "epoch": epoch})
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in root.glob("step-*"):
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(run: Path) -> Path | None:
    """The newest whole checkpoint of a run, or None."""
    found = sorted((run / CKPT_DIR).glob("step-*")) if (run / CKPT_DIR).is_dir() else []
    return found[-1] if found else None


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint's parts: ``trainable`` (name -> tensor), ``state`` (optimizer, scheduler, rng), ``loader``,
    ``meta``."""
    from safetensors.torch import load_file

    try:
        return {"trainable": load_file(str(path / "trainable.safetensors")),
                "state": torch.load(path / "state.pt", weights_only=True),
                "loader": json.loads((path / "loader.json").read_text()),
                "meta": json.loads((path / "meta.json").read_text())}
    except (OSError, ValueError, RuntimeError) as e:
        raise ConfigError(f"run checkpoint {path} is unreadable ({e})") from None


def save_final(student: Any, peft_model: Any | None, out: Path, *, merge: bool, student_dir: str,
               provenance: dict[str, Any]) -> Path:
    """Write the final student to ``out`` (replacing it whole); see the module docstring for the layout.

    Consumes ``peft_model`` (its LoRA layers are merged or removed); returns ``out``.
    """
    from ..teachers import save_teacher

    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        if peft_model is not None:
            if merge:
                peft_model.merge_and_unload()
            else:
                ad = Path(tempfile.mkdtemp(dir=out.parent, prefix=".adapter-"))
                peft_model.save_pretrained(str(ad))
                peft_model.unload()
                for f in ("adapter_config.json", "adapter_model.safetensors"):
                    shutil.move(str(ad / f), str(tmp / f))
                shutil.rmtree(ad, ignore_errors=True)
        keep = {
            f: (tmp / f).read_bytes()
            for f in ("adapter_config.json", "adapter_model.safetensors")
            if (tmp / f).exists()
        }
        for f in keep:
            (tmp / f).unlink()
        save_teacher(student, tmp)
        for f, data in keep.items():
            (tmp / f).write_bytes(data)
        src = Path(student_dir) / "pruning.json"
        if src.is_file():
            shutil.copyfile(src, tmp / "pruning.json")
        write_json(tmp / "recovery.json", provenance)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
