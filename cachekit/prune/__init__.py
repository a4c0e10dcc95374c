"""Pruning the teacher's language backbone into students (``cachekit prune``).

- :mod:`cachekit.prune.student`: the student directory (a checkpoint of the teacher's family with
  narrower or fewer decoder blocks), ``pruning.json`` and :func:`teacher_digest_of`;
- :mod:`cachekit.prune.plan`: kept counts for a nominal ratio and the parameter accounting;
- :mod:`cachekit.prune.importance`: per-group importance scores (action-path Taylor, LM
  cross-entropy Taylor, magnitude, random) from calibration rows read from the cache;
- :mod:`cachekit.prune.depth`: block removal by linear CKA;
- :mod:`cachekit.prune.run`: the command's library function, :func:`prune`.
"""

from __future__ import annotations

from .student import (
    PRUNING_FILE,
    BlockKept,
    Calibration,
    ParamCounts,
    PruningRecord,
    TeacherRef,
    drop_blocks,
    read_pruning,
    save_student,
    slice_width,
    student_config,
    teacher_digest_of,
)

__all__ = [
    "PRUNING_FILE",
    "BlockKept",
    "Calibration",
    "ParamCounts",
    "PruningRecord",
    "TeacherRef",
    "drop_blocks",
    "read_pruning",
    "save_student",
    "slice_width",
    "student_config",
    "teacher_digest_of",
]
