"""The main job on the embedded default: what README's first command runs -- the paper in miniature.

``./dev demo`` (``cachekit demo``) trains a toy OFT-family teacher on the toy LeRobot dataset,
caches it (verified, and recomputed bitwise), prunes it at several ratios by action-Taylor and by
magnitude, recovers every student by SFT and by SFT+KD from the cache alone, evaluates them offline
on held-out episodes and in closed loop on paired episodes, and writes the paper's grid
(``results.md``/``results.json``) and its figure (``success.png``). The pipeline is
:mod:`cachekit.paper`; flags scale it up. Idempotent: finished stages are reused (``--fresh``
starts over).
"""

from __future__ import annotations

from pathlib import Path

from .paper import PaperOptions, run_paper

__all__ = ["run_demo"]


def run_demo(out: str | Path, *, fresh: bool = False, **options: object) -> int:
    """Run the demo under ``out`` (``options``: :class:`~cachekit.paper.PaperOptions` fields); 0 when every
    cache check passed (verify and bitwise recompute of the teacher's cache)."""
    results = run_paper(PaperOptions(out=str(out), fresh=fresh, **options))
    ok = all(v for k, v in results["checks"].items() if k != "fingerprint")
    print(f"\ndemo {'OK' if ok else 'FAILED'}: everything under {out}")
    return 0 if ok else 1
