"""Recovery of a pruned student from a teacher cache alone: SFT and SFT+KD, LoRA or full fine-tuning.

``recover(RecoverConfig(...))`` (CLI ``cachekit recover``) trains; ``evaluate(cache, model)`` (CLI
``cachekit eval``) measures a model on a held-out cache. The recipe (:mod:`.recipe`) is thin; the
losses (:mod:`.losses`), LoRA wiring (:mod:`.lora`), checkpoint I/O (:mod:`.checkpoints`), the
student checks (:mod:`.student`) and the configuration (:mod:`.config`) are library components.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "OBJECTIVES",
    "RecoverConfig",
    "Recovery",
    "RecoveryLoss",
    "evaluate",
    "lambda_at",
    "recover",
    "teacher_digest_of",
]


def __getattr__(name: str) -> Any:  # torch, peft and transformers load only when used
    if name in ("recover", "Recovery"):
        from . import recipe

        return getattr(recipe, name)
    if name == "evaluate":
        from .evaluate import evaluate

        return evaluate
    if name in ("RecoveryLoss", "lambda_at", "OBJECTIVES"):
        from . import losses

        return getattr(losses, name)
    if name == "RecoverConfig":
        from .config import RecoverConfig

        return RecoverConfig
    if name == "teacher_digest_of":
        from .student import teacher_digest_of

        return teacher_digest_of
    raise AttributeError(name)
