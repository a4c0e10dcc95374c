"""``cachekit plan``: how big a cache will be and how long its build will take, before starting it.

Sizes per array come from the teacher's declarations (exact); the stored size applies each array's
codec to a sample of real rows (measured, so frames that compress 5x and hidden states that do not
are both estimated honestly; ``auto`` shows the codec the build would choose on that sample); the
build time comes from a short measured run of decode+prepare and of the teacher's forward on that
sample. Without a dataset (``--rows N``) only the exact logical sizes are reported: enough to see
that OFT's hidden states on LIBERO-Long are ~46 GB.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from .build import resolve_arrays
from .codecs import choose_codec, numcodecs_compressor
from .dtypes import numpy_dtype, to_numpy
from .errors import ConfigError
from .schemas import ArrayPlan, BuildPlan
from .source import PreparedRows, collate_rows, open_source
from .teachers import load_teacher

__all__ = ["format_plan", "plan"]


def plan(teacher: str, *, dataset: str | None = None, root: str | None = None, rows: int | None = None,
         key_overrides: dict[str, str] | None = None, shard_rows: int = 256, chunk_rows: int = 16, batch_size: int = 8,
         sample_rows: int = 32, num_workers: int = 2, teacher_options: dict[str, Any] | None = None) -> BuildPlan:
    """Sizes and time estimates for building ``teacher`` over ``dataset`` (or ``rows`` rows).

    ``teacher_options`` go to :func:`~cachekit.teachers.load_teacher` (``unnorm_key``, ``tokenizer``, ``ema``)."""
    if dataset is None and rows is None:
        raise ConfigError("plan needs --dataset, or --rows to plan for a dataset that is not here")
    model = load_teacher(teacher, **(teacher_options or {}))
    source = None
    if dataset is not None:
        source = open_source(dataset, model, root=root, key_overrides=key_overrides)
        model.bind(source.role_stats())
        rows = source.rows if rows is None else rows
    if rows is None:  # (refused above: without a dataset, --rows is required)
        raise ConfigError("plan needs --dataset, or --rows to plan for a dataset that is not here")
    arrays = resolve_arrays(model, shard_rows, chunk_rows)
    out: dict[str, Any] = {"teacher": teacher, "dataset": dataset, "rows": rows, "shard_rows": shard_rows,
                           "shards": -(-rows // shard_rows), "measured": source is not None}
    planned: list[ArrayPlan] = []
    sample: dict[str, np.ndarray] = {}
    if source is not None:
        n = min(sample_rows, source.rows)
        prepared = PreparedRows(source, model)
        t0 = time.perf_counter()
        batch = collate_rows([prepared[i] for i in range(n)])
        t_prepare = time.perf_counter() - t0
        tensors = {k: torch.from_numpy(v) for k, v in batch.items() if k.startswith("inputs/")}
        model.forward({k: v[:1] for k, v in tensors.items()})  # warm-up (lazy weights, kernels)
        t0 = time.perf_counter()
        outs = [model.forward({k: v[b : b + batch_size] for k, v in tensors.items()}) for b in range(0, n, batch_size)]
        t_forward = time.perf_counter() - t0
        for k in outs[0]:
            batch[k] = np.concatenate([to_numpy(o[k]) for o in outs])
        sample = batch
        prep_rate = n / t_prepare
        fwd_rate = n / t_forward
        pipeline = min(prep_rate * max(1, num_workers), fwd_rate)
        out.update(
            {
                "sample_rows": n,
                "prepare_rows_per_s": prep_rate,
                "forward_rows_per_s": fwd_rate,
                "estimated_rows_per_s": pipeline,
                "estimated_build_s": rows / pipeline,
                "bottleneck": "teacher forward" if fwd_rate <= prep_rate * max(1, num_workers) else "decode + prepare",
            }
        )
    total_logical, total_stored = 0, 0.0
    for spec in arrays:
        row_bytes = int(np.prod(spec.row_shape, dtype=np.int64)) * numpy_dtype(spec.dtype).itemsize
        logical = row_bytes * rows
        if spec.codec.name == "auto" and spec.name in sample:  # what the build would choose on these rows
            spec = spec.model_copy(update={"codec": choose_codec(sample[spec.name], spec.chunk_rows).chosen})
        ratio = 1.0 if spec.codec.name == "none" else None  # exact: the bytes codec stores logical bytes
        if spec.name in sample and ratio is None:
            raw = np.ascontiguousarray(sample[spec.name]).tobytes()
            ratio = len(raw) / max(1, len(numcodecs_compressor(spec.codec).encode(raw)))
        stored = logical / ratio if ratio else None
        total_logical += logical
        total_stored += stored if stored is not None else logical
        planned.append(
            ArrayPlan(
                name=spec.name,
                dtype=spec.dtype,
                row_shape=list(spec.row_shape),
                bytes_per_row=row_bytes,
                logical_bytes=logical,
                codec=spec.codec.name,
                ratio=ratio,
                estimated_stored_bytes=stored,
            )
        )
    return BuildPlan(**out, arrays=planned, logical_bytes=total_logical, estimated_stored_bytes=total_stored)


def _gb(n: float | None) -> str:
    return "-" if n is None else f"{n / 1e9:,.2f} GB"


def format_plan(p: BuildPlan) -> str:
    """Human-readable form of :func:`plan`."""
    lines = [
        f"plan: {p.teacher} over {p.dataset or '(no dataset)'}: {p.rows:,} rows in {p.shards:,} shards of "
        f"{p.shard_rows}",
        "",
        f"{'array':28} {'dtype':9} {'row shape':16} {'bytes/row':>10} {'logical':>12} {'codec':10} {'ratio':>6} "
        f"{'stored (est.)':>14}",
    ]
    for a in p.arrays:
        ratio = f"{a.ratio:.2f}" if a.ratio else "-"
        lines.append(
            f"{a.name:28} {a.dtype:9} {str(tuple(a.row_shape)):16} {a.bytes_per_row:>10,} "
            f"{_gb(a.logical_bytes):>12} "
            f"{a.codec:10} {ratio:>6} {_gb(a.estimated_stored_bytes):>14}"
        )
    lines.append(
        f"{'total':28} {'':9} {'':16} {'':>10} {_gb(p.logical_bytes):>12} {'':10} {'':>6} "
        f"{_gb(p.estimated_stored_bytes):>14}"
    )
    if p.measured:
        lines += [
            "",
            f"measured on {p.sample_rows} rows: decode+prepare {p.prepare_rows_per_s:.1f} rows/s per worker, "
            f"teacher forward {p.forward_rows_per_s:.1f} rows/s",
            f"estimated build: {(p.estimated_build_s or 0) / 60:.1f} min at {p.estimated_rows_per_s:.1f} rows/s "
            f"(bound by {p.bottleneck})",
        ]
    else:
        lines += ["", "stored sizes and build time need a sample: pass --dataset to measure them"]
    return "\n".join(lines)
