"""The published-checkpoint side of ``cachekit``: the teacher-loading flags, ``inspect-teacher``, ``import-teacher``.

:mod:`cachekit.cli` adds these to the one ``cachekit`` command (and the flags to ``build``,
``plan`` and ``verify --recompute``) and owns the exit codes and error handling.
"""

from __future__ import annotations

import argparse
from typing import Any

from .cli_models import emit

__all__ = ["add_checkpoint_commands", "teacher_flags", "teacher_options"]


def teacher_flags(p: argparse.ArgumentParser) -> None:
    """The flags that say how to load a checkpoint teacher (build, plan, verify --recompute, inspect/import)."""
    p.add_argument("--unnorm-key", help="dataset in the checkpoint's dataset_statistics.json to normalize with "
                   "(default: its only one; libero_10 also finds libero_10_no_noops)")
    p.add_argument(
        "--tokenizer", metavar="DIR", help="Llama-2 tokenizer directory for a CogACT checkpoint (none ships with it)"
    )
    p.add_argument(
        "--no-ema",
        action="store_true",
        help="CogACT: use the raw action-model weights, not their EMA (default: EMA when present, as evaluated)",
    )
    p.add_argument(
        "--rotate-180",
        action="store_true",
        help="rotate frames by 180 degrees before preprocessing (LIBERO renders upside down and "
        "OFT's eval flips them; LeRobot LIBERO ports store them already flipped, so the default is off)",
    )
    p.add_argument(
        "--jpeg-quality",
        type=int,
        metavar="Q",
        help="JPEG round trip at quality Q before resizing, as OFT's LIBERO eval "
        "does (95); default none: the ports' frames already went through JPEG once",
    )


def teacher_options(a: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of :func:`~cachekit.teachers.load_teacher` that :func:`teacher_flags` collected."""
    out: dict[str, Any] = {}
    if getattr(a, "unnorm_key", None):
        out["unnorm_key"] = a.unnorm_key
    if getattr(a, "tokenizer", None):
        out["tokenizer"] = a.tokenizer
    if getattr(a, "no_ema", False):
        out["ema"] = False
    if getattr(a, "rotate_180", False):
        out["rotate_180"] = True
    if getattr(a, "jpeg_quality", None) is not None:
        out["jpeg_quality"] = a.jpeg_quality
    return out


def cmd_inspect_teacher(a: argparse.Namespace) -> int:
    """Describe a teacher checkpoint: family, layout, config, parameters per part, statistics, key mapping."""
    from .teachers.inspect import format_inspection, inspect_teacher

    info = inspect_teacher(a.src, **teacher_options(a))
    emit(info, a.json, format_inspection(info))
    return 0


def cmd_import_teacher(a: argparse.Namespace) -> int:
    """Rewrite a checkpoint in cachekit's own layout."""
    from .teachers.inspect import import_teacher

    path, digest = import_teacher(a.src, a.out, **teacher_options(a))
    emit(
        {"src": a.src, "path": str(path), "weights_digest": digest},
        a.json,
        f"imported {a.src} into {path} (weights {digest})",
    )
    return 0


def add_checkpoint_commands(sub: Any) -> None:
    """Add ``inspect-teacher`` and ``import-teacher`` to ``sub`` (the ``cachekit`` parser's ``add_subparsers()``)."""
    it = sub.add_parser(
        "inspect-teacher",
        help="family, config, parameter counts, statistics keys and key mapping of a teacher checkpoint",
    )
    it.add_argument(
        "src", help="checkpoint directory (upstream OpenVLA-OFT / CogACT as published, or cachekit's layout)"
    )
    teacher_flags(it)
    it.add_argument("--json", action="store_true", help="print JSON")
    it.set_defaults(func=cmd_inspect_teacher)
    im = sub.add_parser(
        "import-teacher",
        help="rewrite a teacher checkpoint in cachekit's layout (one safetensors file: fast digest, lazy load)",
    )
    im.add_argument("src", help="checkpoint directory (upstream or cachekit layout)")
    im.add_argument(
        "out", help="directory to create (config.json, model.safetensors, tokenizer, dataset_statistics.json)"
    )
    teacher_flags(im)
    im.add_argument("--json", action="store_true", help="print the result as JSON")
    im.set_defaults(func=cmd_import_teacher)
