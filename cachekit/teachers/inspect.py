"""``cachekit inspect-teacher`` and ``cachekit import-teacher``: what a checkpoint holds, and its rewrite.

:func:`inspect_teacher` loads a checkpoint's description only (config, tensor names and shapes; the
weights stay on disk) and reports its family and layout, the resolved config, parameter counts per
part (from the model built on the meta device), the statistics keys found and which one was chosen,
and the key mapping: how many tensors each file contributed and every ignored key with its reason.

:func:`import_teacher` rewrites any checkpoint teacher in cachekit's own layout (``config.json``,
one ``model.safetensors``, tokenizer files, and the source's ``dataset_statistics.json``), written
into a temporary sibling directory and renamed into place, so a crash leaves nothing half-written. A
cache built from the import has the same fingerprint as one built from the source: same weights, same
config, same statistics.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from ..errors import TeacherError

__all__ = ["format_inspection", "import_teacher", "inspect_teacher"]

_PARTS = ("vision_backbone", "projector", "language_model", "proprio_projector", "action_head", "action_model")


def _load(src: str, options: dict[str, Any]) -> Any:
    from . import PrismaticTeacher, load_teacher

    if not Path(src).is_dir():
        raise TeacherError(f"{src} is not a checkpoint directory")
    teacher = load_teacher(src, **options)
    if not isinstance(teacher, PrismaticTeacher):
        raise TeacherError(f"{src} is not a transformer teacher checkpoint")
    return teacher


def inspect_teacher(src: str, **options: Any) -> dict[str, Any]:
    """A JSON-able description of the checkpoint at ``src`` (``options`` as for :func:`load_teacher`)."""
    from .statistics import read_statistics

    teacher = _load(src, options)
    model = teacher.build_model("meta")
    params = {p: sum(t.numel() for t in getattr(model, p).parameters()) for p in _PARTS if hasattr(model, p)}
    params["total"] = sum(t.numel() for t in model.parameters())
    mapping = getattr(teacher, "mapping", None)
    if mapping is not None:
        keys = mapping.summary()
        files = list(teacher.weight_files)
    else:
        keys = {
            "mapped": len(model.state_dict()),
            "mapped_per_file": {"model.safetensors": len(model.state_dict())},
            "ignored": {},
        }
        files = ["model.safetensors"]
    found = read_statistics(Path(src), _inline_stats(Path(src)))
    stats: dict[str, Any] = {"origin": found[1], "keys": sorted(found[0])} if found else {"origin": None, "keys": []}
    stats["chosen"] = teacher.statistics.key if teacher.statistics is not None else None
    return {"source": src, "family": teacher.family, "layout": getattr(teacher, "layout", "cachekit"),
            "config": teacher.config.model_dump(mode="json"), "parameters": params, "statistics": stats,
            "weight_files": {f: (Path(src) / f).stat().st_size for f in files}, "keys": keys}


def _inline_stats(d: Path) -> dict[str, Any] | None:
    try:
        raw = json.loads((d / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return raw.get("norm_stats") if isinstance(raw, dict) else None


def format_inspection(info: dict[str, Any]) -> str:
    """The human-readable form of :func:`inspect_teacher`'s result."""
    c, p, s, k = info["config"], info["parameters"], info["statistics"], info["keys"]
    lines = [
        f"{info['source']}: {info['family']} teacher, {info['layout']} layout, {c['dtype']}",
        f"  llm: {c['llm']['num_hidden_layers']} blocks x {c['llm']['hidden_size']}, vocab {c['llm']['vocab_size']}; "
        f"towers: "
        + ", ".join(f"{t['name']} {t['embed_dim']}x{t['depth']}" for t in c["vision"])
        + f"; images {c['image_size']} px",
        "  parameters: " + ", ".join(f"{n} {v:,}" for n, v in p.items()),
        f"  statistics: {s['origin'] or 'none (the dataset statistics will be used)'}"
        + (f", keys {', '.join(s['keys'])}; chosen {s['chosen']}" if s["keys"] else ""),
        f"  mapped {k['mapped']} tensors: " + ", ".join(f"{f} {n}" for f, n in k["mapped_per_file"].items()),
        f"  ignored {len(k['ignored'])}:" + ("" if k["ignored"] else " none"),
    ]
    lines += [f"    {name}: {why}" for name, why in k["ignored"].items()]
    return "\n".join(lines)


def import_teacher(src: str, out: str, **options: Any) -> tuple[Path, str]:
    """Rewrite the checkpoint at ``src`` into ``out`` (must not exist) in cachekit's layout; returns (path, weights
    digest)."""
    from .checkpoint import file_digest, save_teacher
    from .statistics import STATISTICS_FILE, read_statistics

    dest = Path(out)
    if dest.exists():
        raise TeacherError(f"cannot import into {dest}: it exists")
    teacher = _load(src, options)
    found = read_statistics(Path(src), _inline_stats(Path(src)))
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp"))
    try:
        save_teacher(teacher, tmp, overwrite=True)
        if found is not None:
            (tmp / STATISTICS_FILE).write_text(json.dumps(found[0], indent=2))
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest, file_digest(dest / "model.safetensors")
