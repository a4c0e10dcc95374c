"""Teacher adapters, by name. ``load_teacher("synthetic-oft")``, ``load_teacher("tiny-oft")`` or a checkpoint
directory."""

from __future__ import annotations

from pathlib import Path

from ..errors import TeacherError
from .base import ActionNormalizer, SourceRow, Teacher, TeacherSpec
from .checkpoint import save_teacher
from .cogact import CogactTeacher
from .families import FAMILIES, load_checkpoint
from .oft import OftTeacher
from .prismatic import PrismaticTeacher
from .synthetic import SyntheticTeacher

__all__ = [
    "FAMILIES",
    "TEACHERS",
    "ActionNormalizer",
    "CogactTeacher",
    "OftTeacher",
    "PrismaticTeacher",
    "SourceRow",
    "Teacher",
    "TeacherSpec",
    "load_checkpoint",
    "load_teacher",
    "save_teacher",
]

#: Built-in teacher names -> constructors. ``tiny-*``: seeded random transformer teachers that run on a
#: CPU in seconds; ``toy-*``: the same with a 6-block backbone (the demo's teachers, once trained on the toy
#: task); ``*-7b``: real-size configs for planning (``build_model(device="meta")``), not runnable.
TEACHERS = {
    "synthetic-oft": lambda: SyntheticTeacher("oft"),
    "synthetic-cogact": lambda: SyntheticTeacher("cogact"),
    "tiny-oft": lambda: OftTeacher.preset("tiny-oft"),
    "tiny-cogact": lambda: CogactTeacher.preset("tiny-cogact"),
    "toy-oft": lambda: OftTeacher.preset("toy-oft"),
    "toy-cogact": lambda: CogactTeacher.preset("toy-cogact"),
    "oft-7b": lambda: OftTeacher.preset("oft-7b"),
    "cogact-7b": lambda: CogactTeacher.preset("cogact-7b"),
}


def load_teacher(name_or_dir: str, *, unnorm_key: str | None = None, tokenizer: str | None = None, ema: bool = True,
                 device: str | None = None, rotate_180: bool = False, jpeg_quality: int | None = None) -> Teacher:
    """A teacher by built-in name (``synthetic-oft``, ``synthetic-oft@SEED``, ``tiny-oft``, ...), or from a
    checkpoint directory: cachekit's own layout (see :func:`save_teacher`), or an upstream OpenVLA-OFT or
    CogACT directory as published (see :mod:`cachekit.teachers.upstream`).

    ``unnorm_key`` picks the dataset in a checkpoint's ``dataset_statistics.json`` (default: its only
    one); ``tokenizer`` is the Llama-2 tokenizer directory a CogACT checkpoint needs (none ships with
    it); ``ema=False`` uses CogACT's raw action-model weights instead of their EMA. ``rotate_180`` and
    ``jpeg_quality`` set the transformer teachers' frame preprocessing (part of their config, so of the
    cache's provenance): a 180-degree rotation, and a JPEG round trip as OFT's LIBERO evaluation does.
    """
    teacher = _load(name_or_dir, unnorm_key=unnorm_key, tokenizer=tokenizer, ema=ema, device=device)
    if rotate_180 or jpeg_quality is not None:
        if not isinstance(teacher, PrismaticTeacher):
            raise TeacherError(
                f"teacher {name_or_dir}: --rotate-180 / --jpeg-quality apply to transformer teachers only"
            )
        try:
            teacher.config = type(teacher.config).model_validate(
                {**teacher.config.model_dump(), "rotate_180": rotate_180, "jpeg_quality": jpeg_quality}
            )
        except ValueError as e:
            raise TeacherError(
                f"teacher {name_or_dir}: {str(e).splitlines()[0]}: --jpeg-quality must be 1..100"
            ) from None
    return teacher


def _load(name_or_dir: str, *, unnorm_key: str | None, tokenizer: str | None, ema: bool, device: str | None) -> Teacher:
    if name_or_dir in TEACHERS:
        return TEACHERS[name_or_dir]()
    family, sep, seed = name_or_dir.partition("@")  # synthetic-oft@7: the same teacher with another seed
    if sep and family in ("synthetic-oft", "synthetic-cogact") and seed.isdigit():
        return SyntheticTeacher(family.split("-", 1)[1], seed=int(seed))
    path = Path(name_or_dir)
    if path.is_dir():
        from .upstream import detect_layout

        layout = detect_layout(path) if (path / "config.json").is_file() else "cachekit"
        if layout == "openvla-oft":
            from .upstream_oft import load_openvla_oft

            return load_openvla_oft(path, unnorm_key=unnorm_key, device=device)
        if layout == "cogact":
            from .upstream_cogact import load_cogact

            return load_cogact(path, unnorm_key=unnorm_key, tokenizer=tokenizer, ema=ema, device=device)
        teacher = load_checkpoint(path, device=device)
        from .statistics import read_statistics, select_statistics

        found = read_statistics(path)
        if found is not None:
            teacher.statistics = select_statistics(found[0], unnorm_key, where=str(path), origin=found[1])
        elif unnorm_key is not None:
            raise TeacherError(
                f"teacher checkpoint {path}: --unnorm-key {unnorm_key!r} given but it has no dataset_statistics.json"
            )
        return teacher
    raise TeacherError(
        f"unknown teacher {name_or_dir!r}: not a built-in ({', '.join(TEACHERS)}) nor a checkpoint directory"
    )
