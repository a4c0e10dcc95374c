"""Paired statistics of two rollouts: McNemar's exact test, and a t-test over initial-state clusters.

Two outcome files pair when they hold the same episodes in the same order: the same initial state,
variant, environment seed and task, episode by episode (``cachekit rollout`` with one ``--seed``
gives that for any two models). Then, with ``b`` = episodes only A solved and ``c`` = episodes only
B solved (the discordant pairs):

- **McNemar's exact test**: under H0 each discordant pair is equally likely either way, so
  ``b ~ Binomial(b + c, 1/2)``; the two-sided p-value is ``scipy.stats.binomtest(b, b + c)``
  (1 when there are no discordant pairs).
- **clustered** (``--clustered``): when several variants share an initial state, episodes within a
  cluster are not independent; the per-cluster mean differences ``d_i = mean(B) - mean(A)`` are
  tested against 0 with a one-sample t-test (``scipy.stats.ttest_1samp``, ``n_clusters - 1`` degrees
  of freedom). All-zero differences give t = 0, p = 1; identical non-zero ones give scipy's
  degenerate t = +-inf, p = 0.

Stars as in the paper's tables: ``*`` p < 0.05, ``**`` p < 0.01, ``***`` p < 0.001.
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .rollout import Outcome, read_outcomes

__all__ = ["PairedStats", "compare", "compare_files", "format_stats", "stars"]


def stars(p: float | None) -> str:
    """``***`` p < 0.001, ``**`` p < 0.01, ``*`` p < 0.05, else ``""`` (also for an undefined p)."""
    if p is None or math.isnan(p):
        return ""
    return "***" if p < 0.001 else "**" if p < 0.01 else "*" if p < 0.05 else ""


@dataclass(frozen=True)
class PairedStats:
    """The comparison of B against A on paired episodes (differences are B - A)."""

    a: str
    b: str
    episodes: int
    success_a: int
    success_b: int
    #: Discordant pairs: A succeeded and B failed / A failed and B succeeded.
    only_a: int
    only_b: int
    p_mcnemar: float
    clusters: int | None = None
    mean_cluster_diff: float | None = None
    t: float | None = None
    p_clustered: float | None = None

    @property
    def rate_a(self) -> float:
        """A's success rate."""
        return self.success_a / self.episodes

    @property
    def rate_b(self) -> float:
        """B's success rate."""
        return self.success_b / self.episodes

    @property
    def diff_points(self) -> float:
        """B's success rate minus A's, in percentage points."""
        return 100.0 * (self.rate_b - self.rate_a)

    @property
    def p(self) -> float:
        """The p-value of the test asked for: clustered when computed, else McNemar's."""
        return self.p_clustered if self.p_clustered is not None else self.p_mcnemar

    def to_json(self) -> dict[str, Any]:
        """JSON-able form, with the rates, the difference, the chosen p and its stars."""
        return {
            **asdict(self),
            "rate_a": self.rate_a,
            "rate_b": self.rate_b,
            "diff_points": self.diff_points,
            "p": self.p,
            "stars": stars(self.p),
            "test": "clustered t-test" if self.p_clustered is not None else "McNemar exact",
        }


def _check_paired(a: list[Outcome], b: list[Outcome], name_a: str, name_b: str) -> None:
    if len(a) != len(b):
        raise ConfigError(
            f"{name_a} and {name_b} do not pair: {len(a)} vs {len(b)} episodes (roll both out with the same "
            "--episodes, --variants and --seed)"
        )
    for x, y in zip(a, b, strict=True):
        if x.key() != y.key():
            raise ConfigError(
                f"{name_a} and {name_b} do not pair: episode {x.episode} is initial state {x.initial_state} "
                f"variant {x.variant} (seed {x.seed}, {x.task!r}) in A but initial state {y.initial_state} "
                f"variant {y.variant} (seed {y.seed}, {y.task!r}) in B"
            )


def compare(
    a: list[Outcome], b: list[Outcome], *, clustered: bool = False, name_a: str = "A", name_b: str = "B"
) -> PairedStats:
    """Paired comparison of two lists of outcomes (see the module docstring); refuses lists that do not pair."""
    from scipy import stats as st

    a = sorted(a, key=lambda o: o.episode)
    b = sorted(b, key=lambda o: o.episode)
    _check_paired(a, b, name_a, name_b)
    only_a = sum(x.success and not y.success for x, y in zip(a, b, strict=True))
    only_b = sum(y.success and not x.success for x, y in zip(a, b, strict=True))
    n = only_a + only_b
    p_mc = float(st.binomtest(only_a, n, 0.5, alternative="two-sided").pvalue) if n else 1.0
    out: dict[str, Any] = dict(
        a=name_a,
        b=name_b,
        episodes=len(a),
        success_a=sum(x.success for x in a),
        success_b=sum(y.success for y in b),
        only_a=only_a,
        only_b=only_b,
        p_mcnemar=p_mc,
    )
    if clustered:
        groups: dict[int, list[float]] = defaultdict(list)
        for x, y in zip(a, b, strict=True):
            groups[x.initial_state].append(float(y.success) - float(x.success))
        if len(groups) < 2:
            raise ConfigError(f"--clustered needs at least 2 initial states, {name_a} has {len(groups)}")
        diffs = [sum(v) / len(v) for _, v in sorted(groups.items())]
        if all(d == 0 for d in diffs):
            t, p = 0.0, 1.0
        else:
            with warnings.catch_warnings():  # identical non-zero differences: scipy warns and returns inf, 0
                warnings.simplefilter("ignore", RuntimeWarning)
                res = st.ttest_1samp(diffs, 0.0)
            t, p = float(res.statistic), float(res.pvalue)
        out.update(clusters=len(diffs), mean_cluster_diff=sum(diffs) / len(diffs), t=t, p_clustered=p)
    return PairedStats(**out)


def compare_files(a: str | Path, b: str | Path, *, clustered: bool = False) -> PairedStats:
    """:func:`compare` on two outcome files (``.json`` or ``.csv``)."""
    return compare(read_outcomes(a), read_outcomes(b), clustered=clustered, name_a=str(a), name_b=str(b))


def format_stats(s: PairedStats) -> str:
    """The human-readable summary ``cachekit stats`` prints."""
    lines = [f"A {s.a}: {s.success_a}/{s.episodes} = {100 * s.rate_a:.1f}%",
             f"B {s.b}: {s.success_b}/{s.episodes} = {100 * s.rate_b:.1f}%",
             f"B - A: {s.diff_points:+.1f} points; discordant pairs: {s.only_a} only A, {s.only_b} only B",
             f"McNemar exact (two-sided): p = {s.p_mcnemar:.4g} {stars(s.p_mcnemar)}".rstrip()]
    if s.p_clustered is not None and s.clusters is not None:
        lines.append(f"clustered t-test over {s.clusters} initial states: mean difference {s.mean_cluster_diff:+.3f}, "
                     f"t = {s.t:.4g}, df = {s.clusters - 1}, p = {s.p_clustered:.4g} {stars(s.p_clustered)}".rstrip())
    return "\n".join(lines)
