"""An independent resampler for uint8 RGB frames, in numpy, written from Pillow's documented algorithm
(``libImaging/Resample.c``): separable convolution, horizontal pass then vertical, each rounded to
uint8; the kernel is stretched by the scale when downsampling (antialiasing); output pixel ``i``
samples ``box0 + (i + 0.5) * scale`` (the box in single precision, as Pillow's C code takes it);
weights are normalised, then rounded to 22-bit fixed point.

The teachers call ``PIL.Image.resize``; tests compare its frames with this code, so a changed
filter, box, crop or orientation cannot pass by agreeing with itself.
"""

from __future__ import annotations

import math

import numpy as np

PRECISION_BITS = 32 - 8 - 2


def _bilinear(x: float) -> float:
    x = abs(x)
    return 1.0 - x if x < 1.0 else 0.0


def _bicubic(x: float, a: float = -0.5) -> float:
    x = abs(x)
    if x < 1.0:
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1
    if x < 2.0:
        return (((x - 5) * x + 8) * x - 4) * a
    return 0.0


def _sinc(x: float) -> float:
    return 1.0 if x == 0.0 else math.sin(math.pi * x) / (math.pi * x)


def _lanczos(x: float) -> float:
    return _sinc(x) * _sinc(x / 3) if -3.0 <= x < 3.0 else 0.0


FILTERS = {"bilinear": (_bilinear, 1.0), "bicubic": (_bicubic, 2.0), "lanczos": (_lanczos, 3.0)}


def _weights(in_size: int, out_size: int, box0: float, box1: float, name: str) -> tuple[list[int], np.ndarray]:
    """Per output pixel: first input index and fixed-point weights (rows of a zero-padded matrix)."""
    kernel, support = FILTERS[name]
    scale = float(np.float32(box1) - np.float32(box0)) / out_size  # the box is single precision, the rest double
    filterscale = max(scale, 1.0)
    support *= filterscale
    inverse = 1.0 / filterscale
    starts, rows = [], []
    for i in range(out_size):
        center = box0 + (i + 0.5) * scale
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), in_size)
        w = np.array([kernel((j - center + 0.5) * inverse) for j in range(lo, hi)], np.float64)
        total = 0.0
        for v in w:  # summed in order, as the C loop does
            total += v
        w /= total
        fixed = np.where(w < 0, np.trunc(-0.5 + w * (1 << PRECISION_BITS)), np.trunc(0.5 + w * (1 << PRECISION_BITS)))
        starts.append(lo)
        rows.append(fixed.astype(np.int64))
    return starts, rows


def _pass(img: np.ndarray, starts: list[int], rows: list[np.ndarray]) -> np.ndarray:
    """Resample axis 1 of a (H, W, C) uint8 array with per-output (first index, fixed-point weights)."""
    src = img.astype(np.int64)
    out = np.empty((img.shape[0], len(starts), img.shape[2]), np.int64)
    for i, (lo, w) in enumerate(zip(starts, rows, strict=True)):
        acc = np.einsum("hwc,w->hc", src[:, lo:lo + w.size], w) + (1 << (PRECISION_BITS - 1))
        out[:, i] = acc >> PRECISION_BITS
    return np.clip(out, 0, 255).astype(np.uint8)


def resize(
    img: np.ndarray, size: tuple[int, int], name: str, box: tuple[float, float, float, float] | None = None
) -> np.ndarray:
    """``Image.fromarray(img).resize(size, FILTER, box=box)`` for uint8 (H, W, 3), in numpy."""
    w, h = size
    # Pillow's C code holds the box in single precision
    x0, y0, x1, y1 = (float(np.float32(v)) for v in (box if box is not None else (0, 0, img.shape[1], img.shape[0])))
    vstarts, vrows = _weights(img.shape[0], h, y0, y1, name)  # on the input's coordinates, as Pillow
    out = img
    if (w, x0, x1) != (img.shape[1], 0, img.shape[1]):
        # the horizontal pass covers only the rows the vertical pass reads; its bounds shift with them
        ylo, yhi = vstarts[0], vstarts[-1] + vrows[-1].size
        out = _pass(out[ylo:yhi], *_weights(img.shape[1], w, x0, x1, name))
        vstarts = [s - ylo for s in vstarts]
    if (h, y0, y1) != (img.shape[0], 0, img.shape[0]):
        out = _pass(out.transpose(1, 0, 2), vstarts, vrows).transpose(1, 0, 2)
    return np.ascontiguousarray(out)
