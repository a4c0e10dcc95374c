"""``cachekit prune``: one teacher checkpoint + calibration rows from its cache -> one student directory.

:func:`prune` checks everything it can before any work (ratio, criterion, method, the cache's arrays,
that the cache was built by this teacher, the calibration size), then scores, selects, slices and
saves; :func:`format_report` renders the returned report (the student's ``pruning.json`` content, or
a ``--dry-run`` plan) for the terminal.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import Field

from ..errors import ConfigError, TeacherError
from ..options import Options
from .depth import block_cka, choose_blocks
from .importance import CRITERIA, DATA_CRITERIA, check_criterion, criterion_arrays, group_scores, select_kept
from .plan import (
    backbone_params,
    check_ratio,
    depth_reductions,
    format_width_table,
    plan_width,
    prunable_blocks,
    width_plan_report,
)
from .student import (
    Calibration,
    ParamCounts,
    PruningRecord,
    TeacherRef,
    drop_blocks,
    save_student,
    slice_width,
    student_config,
)

__all__ = ["METHODS", "PruneOptions", "format_report", "parse_ratios", "prune"]

METHODS = ("width", "depth")


class PruneOptions(Options):
    """What ``cachekit prune`` was asked (see its ``--help`` for each option's reason); construction
    checks the fields' types and bounds at once, :func:`prune` the rest before any work."""

    _flag_names = True

    teacher: str
    out: str | None = None
    cache: str | None = None
    ratios: list[float] = Field(default_factory=list)
    criterion: str = "action-taylor"
    method: str = "width"
    target_reduction: float | None = None
    calib: int | None = None  #: calibration rows; None: 512 or every row of a smaller cache
    seed: int = 0
    batch_size: int = Field(8, gt=0)
    draws: int = Field(4, gt=0)
    dry_run: bool = False
    force: bool = False
    device: str | None = None
    progress: bool = True
    #: options of the cache's store (fsspec's, or cachekit's for http(s)://)
    storage_options: dict[str, Any] = Field(default_factory=dict)


#: Calibration rows when --calib is not given (a common one-shot size), or every row of a smaller cache.
DEFAULT_CALIB = 512


def parse_ratios(text: str) -> list[float]:
    """Nominal ratios, comma-separated: fractions (``"0.5"``), percentages (``"50%"``) or whole
    percentages as the paper writes them (``"30,50,70"``: a bare number of 1 or more is read as a
    percentage) -> fractions, each checked to lie in (0, 1)."""
    out = []
    for part in text.split(","):
        p = part.strip()
        try:
            v = float(p[:-1]) if p.endswith("%") else float(p)
        except ValueError:
            raise ConfigError(
                f"--ratio expects fractions like 0.5 or percentages like 50 or 50% (comma-separated), got {text!r}"
            ) from None
        percent = p.endswith("%") or v >= 1
        out.append(check_ratio(v / 100 if percent else v, f"--ratio {p}" + (f" (read as {v:g}%)" if percent else "")))
    return out


def _teacher(opts: PruneOptions) -> Any:
    import torch

    from ..teachers import PrismaticTeacher, load_teacher

    t = load_teacher(opts.teacher)
    if not isinstance(t, PrismaticTeacher):
        raise TeacherError(
            f"--teacher {opts.teacher} is not a transformer teacher (a checkpoint directory or a tiny/toy/7b preset)"
        )
    if opts.device is not None:
        t.device = torch.device(opts.device)
    return t


def _calibration(teacher: Any, opts: PruneOptions, arrays: list[str]) -> tuple[Any, Calibration]:
    from ..dataset import CacheDataset
    from ..reader import CacheReader

    if opts.cache is None:
        raise ConfigError(
            f"{'--method depth' if opts.method == 'depth' else '--criterion ' + opts.criterion} measures on "
            "calibration rows: pass --cache (a cache built by --teacher)"
        )
    reader = CacheReader(opts.cache, storage_options=opts.storage_options)
    missing = [a for a in arrays if a not in reader.specs]
    if missing:
        raise ConfigError(f"cache {reader.location} has no {', '.join(missing)}: "
                          f"{'--method depth' if opts.method == 'depth' else '--criterion ' + opts.criterion} reads "
                          f"{', '.join(arrays)} (a cache built by a {teacher.family} teacher has them)")
    theirs = reader.manifest.provenance.teacher
    if theirs.weights_digest != teacher.weights_digest() and not opts.force:
        raise TeacherError(
            f"cache {reader.location} was built by another teacher ({theirs.name}, weights "
            f"{theirs.weights_digest[:16]}) "
            f"than --teacher {opts.teacher} (weights {teacher.weights_digest()[:16]}); pass --force to prune anyway"
        )
    rows = min(DEFAULT_CALIB, reader.rows) if opts.calib is None else opts.calib
    if rows <= 0 or rows > reader.rows:
        raise ConfigError(f"--calib {rows} must lie in 1..{reader.rows} (the rows of cache {reader.location})")
    data = CacheDataset(opts.cache, arrays=arrays, storage_options=opts.storage_options).subset(rows, opts.seed)
    cal = Calibration(
        cache=reader.location,
        cache_fingerprint=reader.fingerprint or "",
        rows=rows,
        seed=opts.seed,
        batch_size=opts.batch_size,
        draws=opts.draws if teacher.family == "cogact" and opts.method == "width" else 1,
    )
    return data, cal


def _ref(teacher: Any) -> TeacherRef:
    prov = teacher.provenance()
    return TeacherRef(
        name=prov.name, family=prov.family, weights_digest=prov.weights_digest, config_digest=prov.config_digest
    )


def _check(opts: PruneOptions) -> None:
    if opts.method not in METHODS:
        raise ConfigError(f"unknown --method {opts.method!r} (choose from {', '.join(METHODS)})")
    if opts.method == "width":
        if opts.criterion not in CRITERIA:
            raise ConfigError(f"unknown --criterion {opts.criterion!r} (choose from {', '.join(CRITERIA)})")
        if not opts.ratios:
            raise ConfigError(
                "width pruning needs --ratio (the fraction of heads and channels removed per block, e.g. 0.5)"
            )
        for r in opts.ratios:
            check_ratio(r)
        if len(opts.ratios) > 1 and not opts.dry_run:
            raise ConfigError(
                "several --ratio values make a --dry-run table; a prune writes one student (give one ratio)"
            )
    else:
        if opts.target_reduction is None and not opts.dry_run:
            raise ConfigError(
                "--method depth needs --target-reduction (the effective backbone reduction wanted, e.g. 0.3)"
            )
        if opts.target_reduction is not None:
            check_ratio(opts.target_reduction, "--target-reduction")
    if not opts.dry_run and not opts.out:
        raise ConfigError("--out is required (the student directory to write), unless --dry-run")
    if (
        not opts.dry_run
        and opts.out
        and Path(opts.out).exists()
        and (not Path(opts.out).is_dir() or any(Path(opts.out).iterdir()))
    ):
        raise ConfigError(f"--out {opts.out} already exists and is not empty: choose a new student directory")


def prune(opts: PruneOptions, log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """Run ``cachekit prune``; returns the report (the student's ``pruning.json`` as JSON, or the dry-run plan)."""
    _check(opts)
    teacher = _teacher(opts)
    llm = teacher.config.llm
    prunable_blocks(llm.num_hidden_layers)
    if opts.dry_run:
        return _dry_run(teacher, opts)
    if opts.method == "width":
        check_criterion(teacher, opts.criterion)
    arrays = criterion_arrays(teacher, opts.criterion) if opts.method == "width" else \
        [a.name for a in teacher.spec.arrays if a.name.startswith("inputs/")]
    data, cal = (None, None)
    if opts.method == "depth" or opts.criterion in DATA_CRITERIA:
        data, cal = _calibration(teacher, opts, arrays)
    ref = _ref(teacher)
    before = backbone_params(llm)
    lm = teacher.model.language_model
    if opts.method == "width":
        after_widths = plan_width(llm, opts.ratios[0])
        log(f"scoring {len(prunable_blocks(llm.num_hidden_layers))} blocks by {opts.criterion}"
            + (f" on {len(data)} calibration rows" if data is not None else ""))
        scores = group_scores(teacher, opts.criterion, prunable_blocks(llm.num_hidden_layers), data, seed=opts.seed,
                              batch_size=opts.batch_size, draws=opts.draws, progress=opts.progress)
        kept = select_kept(teacher, scores, after_widths)
        slice_width(lm, llm, kept)
        scfg = student_config(teacher.config, blocks=kept)
        rec = PruningRecord(
            method="width",
            criterion=opts.criterion,
            nominal_ratio=opts.ratios[0],
            target_reduction=None,
            teacher=ref,
            calibration=cal,
            blocks=kept,
            params=ParamCounts(backbone_before=before, backbone_after=backbone_params(scfg.llm)),
            effective_reduction=1.0 - backbone_params(scfg.llm) / before,
        )
    else:
        if data is None or opts.target_reduction is None:  # (depth pruning always calibrates, with a target)
            raise ConfigError("--method depth needs --target-reduction and calibration rows")
        log(f"measuring block CKA on {len(data)} calibration rows")
        sim = block_cka(teacher, data, batch_size=opts.batch_size, progress=opts.progress)
        removed, kept_blocks, red = choose_blocks(llm, sim, opts.target_reduction)
        drop_blocks(lm, kept_blocks)
        scfg = student_config(teacher.config, kept_blocks=kept_blocks)
        rec = PruningRecord(
            method="depth",
            criterion="cka",
            nominal_ratio=None,
            target_reduction=opts.target_reduction,
            teacher=ref,
            calibration=cal,
            kept_blocks=kept_blocks,
            block_cka=sim,
            params=ParamCounts(backbone_before=before, backbone_after=backbone_params(scfg.llm)),
            effective_reduction=red,
        )
    got = sum(p.numel() for p in lm.parameters())
    if got != rec.params.backbone_after:  # the accounting and the sliced model must agree
        raise TeacherError(
            f"internal: the pruned backbone has {got} parameters, the accounting says {rec.params.backbone_after}"
        )
    if opts.out is None:  # (refused above: --out is required unless --dry-run)
        raise ConfigError("--out is required (the student directory to write), unless --dry-run")
    save_student(teacher, teacher.model, scfg, rec, opts.out)
    log(f"wrote student {opts.out}")
    return {"student": str(opts.out), **rec.model_dump(mode="json")}


def _dry_run(teacher: Any, opts: PruneOptions) -> dict[str, Any]:
    llm = teacher.config.llm
    base = {
        "dry_run": True,
        "teacher": teacher.name,
        "family": teacher.family,
        "vocab_size": llm.vocab_size,
        "method": opts.method,
    }
    if opts.method == "width":
        return {**base, "criterion": opts.criterion, "plans": [width_plan_report(llm, r) for r in opts.ratios]}
    red = depth_reductions(llm, prunable_blocks(llm.num_hidden_layers))  # dense blocks: every order reduces alike
    out = {
        **base,
        "criterion": "cka",
        "reachable": [{"blocks_removed": k, "effective_reduction": r} for k, r in enumerate(red) if k],
        "params": {"backbone_before": backbone_params(llm)},
    }
    if (target := opts.target_reduction) is not None and llm.layers is None:
        k = min(range(len(red)), key=lambda j: (abs(red[j] - target), j))
        out.update(target_reduction=opts.target_reduction, blocks_removed=k, effective_reduction=red[k])
    return out


def format_report(rep: dict[str, Any]) -> str:
    """The terminal rendering of a :func:`prune` report."""
    if rep.get("dry_run"):
        head = f"plan for {rep['teacher']} ({rep['family']}, vocabulary {rep['vocab_size']}), {rep['method']} pruning"
        if rep["method"] == "width":
            return f"{head} (no weights read):\n{format_width_table(rep['plans'])}"
        lines = [head + f" (backbone {rep['params']['backbone_before'] / 1e9:.3f}B):"]
        lines += [
            f"  remove {r['blocks_removed']:>2} blocks -> {r['effective_reduction']:.1%}" for r in rep["reachable"]
        ]
        if "blocks_removed" in rep:
            lines.append(
                f"target {rep['target_reduction']:.1%}: remove {rep['blocks_removed']} blocks "
                f"({rep['effective_reduction']:.1%})"
            )
        return "\n".join(lines)
    p, t, cal = rep["params"], rep["teacher"], rep["calibration"]
    lines = [
        f"pruned {t['name']} ({t['family']}, weights {t['weights_digest'][:16]}) -> {rep['student']}: {rep['method']}, "
        f"{rep['criterion']}"
        + (
            f", nominal {rep['nominal_ratio']:.0%}"
            if rep["nominal_ratio"] is not None
            else f", target {rep['target_reduction']:.1%}"
        ),
        f"calibration: {cal['rows']} rows of {cal['cache']} (fingerprint {cal['cache_fingerprint'][:16]}, seed "
        f"{cal['seed']})"
        if cal
        else "calibration: none (the criterion reads no data)",
    ]
    if rep["method"] == "width":
        lines.append("block  heads  kv_heads  channels")
        lines += [
            f"{b['block']:>5}  {len(b['kept_heads']):>5}  {len(b['kept_kv_heads']):>8}  {len(b['kept_channels']):>8}"
            for b in rep["blocks"]
        ]
    else:
        lines.append(
            f"kept blocks {rep['kept_blocks']}; block CKA(in, out) " + " ".join(f"{c:.3f}" for c in rep["block_cka"])
        )
    lines.append(f"backbone {p['backbone_before']:,} -> {p['backbone_after']:,} parameters "
                 f"(embeddings and LM head included): effective reduction {rep['effective_reduction']:.1%}")
    return "\n".join(lines)
