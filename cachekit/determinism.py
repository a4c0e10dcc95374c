"""The settings that make a teacher pass reproducible, in effect for one ``with`` block only.

    with deterministic() as settings:      # settings: what a build records in its provenance
        outputs = teacher.forward(batch)

Inside the block: torch's global seed is 0, one intra-op CPU thread (a CPU matmul's reduction order
follows the thread count, so a build under torchrun, where ``OMP_NUM_THREADS=1``, differed in the
last bit from one with 2 threads), deterministic algorithms (errors, not warnings, for ops without
one), cuDNN benchmarking off and cuDNN deterministic, TF32 off for matmuls and cuDNN, and
``CUBLAS_WORKSPACE_CONFIG=:4096:8`` unless it is set already. On exit, normal or not, each of these
is put back as it was, so a trainer that calls :func:`~cachekit.recompute.recompute` or builds a
cache as a library keeps its own threads, flags and random stream.

Put back: the thread count; deterministic algorithms and their ``warn_only``; the cuDNN flags; the
TF32 settings as the caller set them (the legacy ``allow_tf32`` flags and
``float32_matmul_precision``, and the ``fp32_precision`` settings of torch's newer API); the
environment variable (removed again if it was not set); the CPU random state, and the CUDA random
states when CUDA was initialised before the block (CUDA generators first used inside the block stay
seeded with 0). The state is the process's: blocks nest, but two threads must not use it at once.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch

__all__ = ["SETTINGS", "deterministic"]

CUBLAS_KEY = "CUBLAS_WORKSPACE_CONFIG"
#: What :func:`deterministic` sets, as a build's provenance records it (``build.deterministic``).
SETTINGS: dict[str, Any] = {"torch_seed": 0, "deterministic_algorithms": True, "cudnn_benchmark": False, "tf32": False,
                            "cpu_threads": 1, "eval_mode": True, "batches_aligned_to_shards": True}


def _precision_settings() -> list[tuple[Any, str]]:
    """The ``fp32_precision`` attributes of torch's newer precision API that this torch has."""
    b = torch.backends
    mkldnn = getattr(b, "mkldnn", None)
    owners = [b, b.cuda.matmul, b.cudnn, getattr(b.cudnn, "conv", None), getattr(b.cudnn, "rnn", None),
              mkldnn, *(getattr(mkldnn, n, None) for n in ("matmul", "conv", "rnn"))]
    return [(o, "fp32_precision") for o in owners if o is not None and hasattr(o, "fp32_precision")]


def _read(get: Any) -> Any:
    """A legacy precision getter's value, or None where torch refuses it (the caller used the newer API)."""
    try:
        return get()
    except RuntimeError:
        return None


@contextmanager
def deterministic() -> Iterator[dict[str, Any]]:
    """Reproducible teacher passes inside the block, the caller's state back after it (see the
    module docstring). Yields a copy of :data:`SETTINGS`."""
    cudnn, matmul = torch.backends.cudnn, torch.backends.cuda.matmul
    threads = torch.get_num_threads()
    algorithms = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    flags = (cudnn.benchmark, cudnn.deterministic)
    legacy = (_read(lambda: matmul.allow_tf32), _read(lambda: cudnn.allow_tf32),
              _read(torch.get_float32_matmul_precision))
    precision = [(o, a, getattr(o, a)) for o, a in _precision_settings()]
    cublas = os.environ.get(CUBLAS_KEY)
    rng = torch.get_rng_state()
    cuda_rng = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
    try:
        torch.manual_seed(0)
        torch.set_num_threads(1)
        torch.use_deterministic_algorithms(True, warn_only=False)
        cudnn.benchmark = False
        cudnn.deterministic = True
        matmul.allow_tf32 = False
        cudnn.allow_tf32 = False
        os.environ.setdefault(CUBLAS_KEY, ":4096:8")
        yield dict(SETTINGS)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(algorithms[0], warn_only=algorithms[1])
        cudnn.benchmark, cudnn.deterministic = flags
        if None not in legacy:  # set through the legacy API (or never): put it back the same way
            matmul.allow_tf32, cudnn.allow_tf32 = legacy[0], legacy[1]
            torch.set_float32_matmul_precision(legacy[2])
        for owner, attr, value in precision:  # and whatever the newer API holds, exactly
            if getattr(owner, attr) != value:
                setattr(owner, attr, value)
        if cublas is None:
            os.environ.pop(CUBLAS_KEY, None)
        else:
            os.environ[CUBLAS_KEY] = cublas
        torch.set_rng_state(rng)
        if cuda_rng is not None:
            torch.cuda.set_rng_state_all(cuda_rng)
