"""Deployment measurements: latency and memory of one full policy query, student against teacher.

A query is what a robot pays per chunk: a batch of preprocessed inputs (the ``inputs/*`` arrays
``prepare`` makes, already on the host) -> collate and copy to the device -> the backbone -> the
family's action head (OFT: the L1 head; CogACT: the DiT's 10 DDIM steps with guidance, each step
a doubled batch) -> the action chunk back on the host: ``teacher.forward``, the very function a
build and a rollout call.

Latency is the paper's statistic: ``repeats`` batches of ``passes`` (default 100) queries after
``warmup`` queries, the minimum over the batches of the mean per query (the minimum is the least
disturbed by other work on the machine). Memory: on CUDA the peak of
``torch.cuda.max_memory_allocated`` over the timed passes (weights included); on the CPU the
process's memory growth from loading the weights to the end of the passes (weights plus
activations at their peak): the peak resident set (``VmHWM``, reset through
``/proc/self/clear_refs`` after freed heap is returned with ``malloc_trim``) minus the resident set
before the weights load. Parameters: the language backbone's, embeddings and LM head included -- what width pruning
shrinks and what effective reduction counts.
"""

from __future__ import annotations

import contextlib
import gc
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = ["LatencyReport", "ModelLatency", "bench_latency", "format_latency", "measure"]


@dataclass(frozen=True)
class ModelLatency:
    """One model's measurement."""

    model: str
    family: str
    device: str
    batch: int
    latency_ms: float
    median_ms: float
    max_ms: float
    peak_memory_mb: float
    backbone_params: int


@dataclass(frozen=True)
class LatencyReport:
    """The student's measurement, and the teacher's when given, with their ratios."""

    student: ModelLatency
    teacher: ModelLatency | None = None

    @property
    def speedup(self) -> float | None:
        """Teacher latency / student latency (> 1: the student is faster)."""
        return self.teacher.latency_ms / self.student.latency_ms if self.teacher else None

    @property
    def retained_params(self) -> float | None:
        """Student backbone parameters / teacher backbone parameters."""
        return self.student.backbone_params / self.teacher.backbone_params if self.teacher else None

    def to_json(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"student": asdict(self.student), "teacher": asdict(self.teacher) if self.teacher else None,
                "speedup": self.speedup, "retained_params": self.retained_params}


def _status_bytes(field: str) -> int:
    """``VmRSS`` (resident now) or ``VmHWM`` (resident peak) of this process, from /proc/self/status."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    return 0


def _release_and_reset_peak() -> int:
    """Return freed heap to the OS (glibc ``malloc_trim``), reset the peak-RSS mark; the resident bytes now."""
    import ctypes
    import ctypes.util

    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    with contextlib.suppress(OSError), open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # Linux >= 4.0: VmHWM := VmRSS
    return _status_bytes("VmRSS")


def _inputs(teacher: Any, batch: int) -> dict[str, Any]:
    """A batch of prepared rows from seeded random frames (neutral statistics: q01 = -1, q99 = 1)."""
    from ..teachers import ActionNormalizer
    from ..toy import TASKS
    from .policy import observation_row, query_batch

    A = teacher.config.action_dim
    teacher.normalizer = ActionNormalizer((-1.0,) * A, (1.0,) * A, (True,) * (A - 1) + (False,))
    if hasattr(teacher, "proprio_normalizer"):
        teacher.proprio_normalizer = ActionNormalizer((-1.0,) * 8, (1.0,) * 8, (True,) * 8)
    rng = np.random.default_rng(0)
    S = teacher.config.image_size
    rows = [
        observation_row(
            {
                "image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
                "wrist_image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
                "state": rng.uniform(-1, 1, 8).astype(np.float32),
            },
            TASKS[i % len(TASKS)],
            i % len(TASKS),
            teacher.config.action_horizon,
            0,
        )
        for i in range(batch)
    ]
    return query_batch(teacher, rows)


def measure(model: Any, *, batch: int = 1, device: str = "cpu", passes: int = 100, repeats: int = 5, warmup: int = 10,
            threads: int | None = None) -> ModelLatency:
    """Latency, peak memory and backbone parameters of one model (see the module docstring).

    ``model``: a checkpoint directory, or a teacher adapter whose model is already on ``device``
    (e.g. 7B-shaped random weights, see ``tools/gpu_latency.py``). ``threads``: torch's intra-op CPU threads for the
    measurement (None: torch's default).
    """
    import torch

    from ..teachers.families import load_checkpoint

    for name, value, least in (
        ("--batch", batch, 1),
        ("--passes", passes, 1),
        ("--repeats", repeats, 1),
        ("--warmup", warmup, 0),
    ):
        if int(value) != value or value < least:
            raise ConfigError(f"{name} must be an integer >= {least}, got {value!r}")
    if device not in ("cpu", "cuda"):
        raise ConfigError(f"--device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available to torch on this machine")
    cuda = device == "cuda"
    if threads is not None:
        if int(threads) != threads or threads < 1:
            raise ConfigError(f"--threads must be a positive integer, got {threads!r}")
        torch.set_num_threads(int(threads))
    from ..teachers import PrismaticTeacher

    # imports, shape checks
    teacher = model if isinstance(model, PrismaticTeacher) else load_checkpoint(model, device=device)
    inputs = _inputs(teacher, int(batch))
    rss0 = _release_and_reset_peak() if not cuda else 0
    net = teacher.model  # weights load here, outside the timing
    params = sum(p.numel() for p in net.language_model.parameters())
    for _ in range(int(warmup)):
        teacher.forward(inputs)
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    means = []
    for _ in range(int(repeats)):
        t0 = time.perf_counter()
        for _ in range(int(passes)):
            teacher.forward(inputs)  # returns host tensors: the device is synchronized each query
        means.append((time.perf_counter() - t0) / int(passes) * 1e3)
    peak = torch.cuda.max_memory_allocated() if cuda else max(_status_bytes("VmHWM") - rss0, 0)
    out = ModelLatency(
        model=str(getattr(model, "name", model)),
        family=teacher.family,
        device=device,
        batch=int(batch),
        latency_ms=min(means),
        median_ms=float(np.median(means)),
        max_ms=max(means),
        peak_memory_mb=peak / 2**20,
        backbone_params=int(params),
    )
    del teacher, net, inputs
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()
    return out


def bench_latency(model: str, *, teacher: str | None = None, batch: int = 1, device: str = "cpu", passes: int = 100,
                  repeats: int = 5, warmup: int = 10, threads: int | None = None) -> LatencyReport:
    """Measure ``model`` and, when given, ``teacher``, one after the other with the same settings (on the CPU each
    in its own process, so that their memory growths do not overlap)."""
    from ..teachers.families import load_checkpoint

    kw: dict[str, Any] = dict(
        batch=batch, device=device, passes=passes, repeats=repeats, warmup=warmup, threads=threads
    )
    if teacher is not None:  # configs only (no weights): refuse a mismatch before measuring anything
        fam_s, fam_t = load_checkpoint(model, device="cpu").family, load_checkpoint(teacher, device="cpu").family
        if fam_s != fam_t:
            raise ConfigError(f"--teacher {teacher} is a {fam_t} model, --model {model} a {fam_s} one")
    run = _isolated if device == "cpu" and teacher is not None else measure
    student = run(model, **kw)
    return LatencyReport(student=student, teacher=run(teacher, **kw) if teacher is not None else None)


def _isolated(model: str, **kw: Any) -> ModelLatency:
    """:func:`measure` in a fresh process: on the CPU freed heap stays mapped, so a second model measured
    in the same process would reuse the first one's pages and show almost no memory growth."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(measure, model, **kw).result()


def format_latency(r: LatencyReport) -> str:
    """The table ``cachekit bench-latency`` prints."""
    rows = [("model", r.student)] + ([("teacher", r.teacher)] if r.teacher else [])
    lines = [f"{'':8} {'latency ms':>10} {'median':>8} {'max':>8} {'peak MiB':>9} {'backbone params':>16}  path"]
    for label, m in rows:
        lines.append(
            f"{label:8} {m.latency_ms:10.3f} {m.median_ms:8.3f} {m.max_ms:8.3f} {m.peak_memory_mb:9.1f} "
            f"{m.backbone_params:16,d}  {m.model}"
        )
    s = r.student
    lines.append(f"{s.family}, batch {s.batch}, {s.device}: minimum over repeated batches of queries after warm-up")
    if r.teacher and r.retained_params is not None:
        lines.append(
            f"speedup (teacher / model latency): {r.speedup:.3f}x; backbone params retained: "
            f"{100 * r.retained_params:.1f}%"
        )
    return "\n".join(lines)
