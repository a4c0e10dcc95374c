"""Teacher adapters, by name. ``load_teacher("synthetic-oft")``, ``load_teacher("tiny-oft")`` or a checkpoint directory."""

from __future__ import annotations

from pathlib import Path

from ..errors import TeacherError
from .base import ActionNormalizer, SourceRow, Teacher, TeacherSpec
from .cogact import CogactTeacher
from .oft import OftTeacher
from .prismatic import PrismaticTeacher, load_checkpoint, save_teacher
from .synthetic import SyntheticTeacher

__all__ = ["TEACHERS", "ActionNormalizer", "CogactTeacher", "OftTeacher", "PrismaticTeacher", "SourceRow", "Teacher",
           "TeacherSpec", "load_teacher", "save_teacher"]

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


def load_teacher(name_or_dir: str) -> Teacher:
    """A teacher by built-in name (``synthetic-oft``, ``synthetic-oft@SEED``, ``tiny-oft``, ...), or from an
    HF-style checkpoint directory (see :func:`save_teacher`)."""
    if name_or_dir in TEACHERS:
        return TEACHERS[name_or_dir]()
    family, sep, seed = name_or_dir.partition("@")  # synthetic-oft@7: the same teacher with another seed
    if sep and family in ("synthetic-oft", "synthetic-cogact") and seed.isdigit():
        return SyntheticTeacher(family.split("-", 1)[1], seed=int(seed))
    path = Path(name_or_dir)
    if path.is_dir():
        return load_checkpoint(path)
    raise TeacherError(f"unknown teacher {name_or_dir!r}: not a built-in ({', '.join(TEACHERS)}) nor a checkpoint directory")
