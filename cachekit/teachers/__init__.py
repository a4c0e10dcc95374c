"""Teacher adapters, by name. ``load_teacher("synthetic-oft")`` or a checkpoint directory."""

from __future__ import annotations

from pathlib import Path

from ..errors import TeacherError
from .base import ActionNormalizer, SourceRow, Teacher, TeacherSpec
from .synthetic import SyntheticTeacher

__all__ = ["TEACHERS", "ActionNormalizer", "SourceRow", "Teacher", "TeacherSpec", "load_teacher"]

#: Built-in teacher names -> constructors.
TEACHERS = {
    "synthetic-oft": lambda: SyntheticTeacher("oft"),
    "synthetic-cogact": lambda: SyntheticTeacher("cogact"),
}


def load_teacher(name_or_dir: str) -> Teacher:
    """A teacher by built-in name (``synthetic-oft``, ``synthetic-oft@SEED``, ...), or from a checkpoint directory."""
    if name_or_dir in TEACHERS:
        return TEACHERS[name_or_dir]()
    family, sep, seed = name_or_dir.partition("@")  # synthetic-oft@7: the same teacher with another seed
    if sep and family in ("synthetic-oft", "synthetic-cogact") and seed.isdigit():
        return SyntheticTeacher(family.split("-", 1)[1], seed=int(seed))
    path = Path(name_or_dir)
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise TeacherError(f"teacher directory {path} is not a checkpoint: no config.json")
        raise TeacherError(f"teacher directory {path}: checkpoint teachers are not supported by this version "
                           f"(built-in teachers: {', '.join(TEACHERS)})")
    raise TeacherError(f"unknown teacher {name_or_dir!r}: not a built-in ({', '.join(TEACHERS)}) nor a checkpoint directory")
