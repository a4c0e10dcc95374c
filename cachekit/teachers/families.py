"""Teacher families: ``config.json``'s ``cachekit_family`` -> the adapter class, and loading a
checkpoint directory through it.

The table is written out here (not filled as subclasses are imported), so which families a
checkpoint may name does not depend on what happened to be imported first. A new family adds its
class to :data:`FAMILIES`. :func:`load_checkpoint` reports every defect as one line and checks the
weights' names and shapes against the config from the safetensors header alone (the weights
themselves load on first use).
"""

from __future__ import annotations

from pathlib import Path

import torch
from pydantic import ValidationError

from ..errors import TeacherError
from .checkpoint import CONFIG_FILE, WEIGHTS_FILE, read_config
from .cogact import CogactTeacher
from .oft import OftTeacher
from .prismatic import PrismaticTeacher

__all__ = ["FAMILIES", "load_checkpoint"]

#: Family name (``config.json``'s ``cachekit_family``) -> teacher class.
FAMILIES: dict[str, type[PrismaticTeacher]] = {OftTeacher.family: OftTeacher, CogactTeacher.family: CogactTeacher}


def load_checkpoint(directory: str | Path, *, device: str | torch.device | None = None) -> PrismaticTeacher:
    """The teacher saved in ``directory``; every defect is a one-line :class:`TeacherError`. Weights load lazily."""
    d = Path(directory)
    raw = read_config(d)
    family = raw.get("cachekit_family")
    if family is None:
        raise TeacherError(
            f"teacher checkpoint {d}: {CONFIG_FILE} has no 'cachekit_family' (not a cachekit teacher checkpoint)"
        )
    if family not in FAMILIES:
        raise TeacherError(f"teacher checkpoint {d}: unknown family {family!r} (known: {', '.join(sorted(FAMILIES))})")
    cls = FAMILIES[family]
    missing = [f for f in (WEIGHTS_FILE, "tokenizer.json") if not (d / f).is_file()]
    if missing:
        raise TeacherError(f"teacher checkpoint {d}: missing {', '.join(missing)}")
    try:
        config = cls.config_cls.model_validate(raw)
    except ValidationError as e:
        why = "; ".join(f"{'.'.join(map(str, err['loc'])) or 'config'}: {err['msg']}" for err in e.errors())
        raise TeacherError(f"teacher checkpoint {d}: invalid {CONFIG_FILE}: {why}") from None
    from transformers import PreTrainedTokenizerFast

    try:
        tokenizer = PreTrainedTokenizerFast.from_pretrained(str(d))
    except (OSError, ValueError, TypeError) as e:
        raise TeacherError(f"teacher checkpoint {d}: cannot load the tokenizer ({e})") from None
    teacher = cls(config, name=str(d), tokenizer=tokenizer, checkpoint=d, device=device)
    _check_weights(teacher, d / WEIGHTS_FILE)
    return teacher


def _check_weights(teacher: PrismaticTeacher, path: Path) -> None:
    """Names and shapes in the safetensors header against the config's model (header only; weights load later)."""
    from safetensors import SafetensorError, safe_open

    expected = {k: tuple(v.shape) for k, v in teacher.build_model("meta").state_dict().items()}
    try:
        with safe_open(str(path), framework="pt") as f:
            found = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError) as e:
        raise TeacherError(
            f"teacher checkpoint {path.parent}: {WEIGHTS_FILE} is not a readable safetensors file ({e})"
        ) from None
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    wrong = sorted(k for k in set(expected) & set(found) if expected[k] != found[k])
    if missing or extra or wrong:
        parts = [
            f"{len(v)} {what} (e.g. {v[0]})"
            for what, v in (("missing", missing), ("unexpected", extra), ("mis-shaped", wrong))
            if v
        ]
        raise TeacherError(
            f"teacher checkpoint {path.parent}: weights do not fit its {CONFIG_FILE}: {', '.join(parts)}"
        )
