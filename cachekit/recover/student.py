"""The student a recovery run trains, and the checks that it fits the cache (before any work).

A student is a checkpoint directory of its teacher's family (``cachekit.teachers.load_teacher``): a
pruned student written by ``cachekit prune``, or a dense checkpoint used as its own student. It
fits a cache when the cache was built by the teacher it was pruned from (weights digest), its
family and input/target arrays match, and -- for ``sft+kd`` -- the cache holds ``teacher/hidden`` in
the shape the student's hidden states have.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import ConfigError, TeacherError
from .losses import OBJECTIVES

__all__ = ["check_fit", "load_student", "pruning_report", "teacher_digest_of"]

PRUNING_FILE = "pruning.json"


def teacher_digest_of(directory: str | Path) -> str:
    """The weights digest of the teacher a student comes from (:func:`cachekit.prune.teacher_digest_of`, the one
    rule)."""
    from ..prune import teacher_digest_of as rule

    return str(rule(directory))


def pruning_report(directory: str | Path) -> dict[str, Any] | None:
    """The student's ``pruning.json`` as a dict, or None for a dense model."""
    path = Path(directory) / PRUNING_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TeacherError(f"{path} is not readable JSON ({e})") from None


def load_student(directory: str, objective: str) -> Any:
    """The student adapter (weights load on first use); an objective its family cannot compute is a ConfigError."""
    from ..teachers import PrismaticTeacher, load_teacher

    if (Path(directory) / "adapter_config.json").is_file():
        raise ConfigError(f"student {directory} holds an unmerged LoRA adapter: recover from a merged one "
                          "(cachekit recover --merge) so the new adapters start from its full weights")
    student = load_teacher(directory)
    family = student.spec.family  # synthetic teachers: 'synthetic-oft', no trainable policy
    allowed = OBJECTIVES.get(family, ()) if isinstance(student, PrismaticTeacher) else ()
    if objective not in allowed:
        can = f"it can compute {', '.join(allowed)}" if allowed else "it has no trainable policy"
        raise ConfigError(f"student {directory} (family {family!r}) cannot compute objective {objective!r}: {can}")
    return student


def check_fit(
    student: Any, manifest: Any, *, objective: str, student_dir: str, location: str, same_teacher: bool = True
) -> None:
    """Raise one ConfigError naming every way ``student`` does not fit the cache for ``objective``
    (``same_teacher``: also that it comes from the cache's teacher, by weights digest)."""
    problems = []
    prov = manifest.provenance.teacher
    if prov.family != student.family:
        problems.append(f"the cache was built by a {prov.family!r} teacher, the student is {student.family!r}")
    digest = teacher_digest_of(student_dir) if same_teacher and prov.family == student.family else prov.weights_digest
    if digest != prov.weights_digest:
        problems.append(f"student {student_dir} comes from teacher weights {digest}, the cache {location} was built by "
                        f"{prov.name} ({prov.weights_digest})")
    have = {a.name: a for a in manifest.arrays}
    for spec in student.spec.arrays:
        if not spec.name.startswith(("inputs/", "targets/")):
            continue
        got = have.get(spec.name)
        if got is None:
            problems.append(f"the cache has no {spec.name}")
        elif (got.dtype, tuple(got.row_shape)) != (spec.dtype, tuple(spec.row_shape)):
            problems.append(f"{spec.name} is {got.dtype}{list(got.row_shape)} in the cache, the student needs "
                            f"{spec.dtype}{list(spec.row_shape)}")
    if objective == "sft+kd":
        want = student.spec.array("teacher/hidden")
        got = have.get("teacher/hidden")
        if got is None:
            problems.append(f"sft+kd needs teacher states, and the cache {location} has no teacher/hidden")
        elif tuple(got.row_shape) != tuple(want.row_shape):
            problems.append(
                f"teacher/hidden is {list(got.row_shape)} per row in the cache, the student's hidden states "
                f"are {list(want.row_shape)}"
            )
    if problems:
        raise ConfigError(problems)
