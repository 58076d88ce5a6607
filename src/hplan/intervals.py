"""95 % intervals for ALFRED's metrics and paired tests between two runs.

Episodes of one trial share a scene and an expert plan (about 3 annotations per trial), so they are not
independent: the bootstrap resamples whole trials (a cluster bootstrap). Each of SR, GC, PLWSR and PLWGC is a
ratio of sums over episodes (hplan.alfred.metrics), so a resample is a vector of trial counts W and a
metric's value is (W · numerators) / (W · denominators), summed per trial: one matrix product for all
10,000 resamples. The interval is the percentile interval (2.5th and 97.5th percentiles); it is seeded, so
metrics.json stays byte-identical across reruns. It collapses to a point when every episode agrees (an SR of
0 on five episodes is [0, 0]): read it with the episode count beside it.

Paired comparisons (two runs over the same episodes) resample the trials once for both runs, so the
interval of a difference reflects the pairing; success is tested with the exact McNemar test (a two-sided
binomial test on the discordant pairs)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from math import comb
from typing import Any

import numpy as np

RESAMPLES = 10_000
SEED = 0
LEVEL = 0.95
METRICS = ("SR", "GC", "PLWSR", "PLWGC")
METHOD = (
    f"95 % percentile bootstrap clustered by trial ({RESAMPLES:,} resamples of whole trials, seed {SEED}; "
    "episodes of one trial share a scene and a plan)"
)
PAIRED_METHOD = (
    "paired on the episodes both runs ran: differences with a trial-clustered paired bootstrap "
    f"({RESAMPLES:,} resamples, seed {SEED}), success by the exact McNemar test (two-sided binomial on the "
    "discordant pairs)"
)


@dataclass(frozen=True)
class Outcomes:
    """The per-episode quantities every metric is a ratio of sums of, with each episode's trial and type."""

    trial: np.ndarray  # str
    task_type: np.ndarray  # str
    success: np.ndarray  # 0/1
    satisfied: np.ndarray  # s
    total: np.ndarray  # ts
    weight: np.ndarray  # L, the expert's length
    path_weight: np.ndarray  # min(1, L / t)

    @classmethod
    def of(cls, records: Sequence[Mapping[str, Any]]) -> Outcomes:
        """From episode records (errored ones are left out: they are no task outcome)."""
        rs = [r for r in records if not r.get("errored")]
        expert = np.array([r["expert_len"] for r in rs], dtype=float)
        steps = np.array([max(r["low_steps"], 1) for r in rs], dtype=float)
        return cls(
            trial=np.array([r["trial_id"] for r in rs], dtype=str),
            task_type=np.array([r["task_type"] for r in rs], dtype=str),
            success=np.array([bool(r["goal"]["success"]) for r in rs], dtype=float),
            satisfied=np.array([r["goal"]["satisfied"] for r in rs], dtype=float),
            total=np.array([r["goal"]["total"] for r in rs], dtype=float),
            weight=expert,
            path_weight=np.minimum(1.0, expert / steps) if rs else expert,
        )

    def __len__(self) -> int:
        return len(self.trial)

    def parts(self) -> tuple[np.ndarray, np.ndarray]:
        """(numerators, denominators), one column per metric of METRICS: SR = Σ success / n, GC = Σ s / Σ ts,
        PLWSR = Σ success·pw·L / Σ L, PLWGC = Σ (s/ts)·pw·L / Σ L, as ALFRED defines them."""
        gc = np.divide(self.satisfied, self.total, out=np.zeros_like(self.total), where=self.total > 0)
        num = np.stack(
            [
                self.success,
                self.satisfied,
                self.success * self.path_weight * self.weight,
                gc * self.path_weight * self.weight,
            ],
            axis=1,
        )
        den = np.stack([np.ones_like(self.success), self.total, self.weight, self.weight], axis=1)
        return num, den

    def where(self, keep: np.ndarray) -> Outcomes:
        return Outcomes(**{k: getattr(self, k)[keep] for k in self.__dataclass_fields__})


def trial_counts(clusters: np.ndarray, resamples: int = RESAMPLES, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """The cluster index of each episode and a (resamples × clusters) matrix of how often each resample
    draws each cluster (whole trials drawn with replacement, as many as there are)."""
    ids, index = np.unique(clusters, return_inverse=True)
    rng = np.random.default_rng(seed)
    return index, rng.multinomial(len(ids), np.full(len(ids), 1 / len(ids)), size=resamples).astype(float)


def _per_cluster(index: np.ndarray, values: np.ndarray, clusters: int) -> np.ndarray:
    """Column sums of `values` (episodes × k) within each cluster: clusters × k."""
    out = np.zeros((clusters, values.shape[1]))
    np.add.at(out, index, values)
    return out


def _ratios(counts: np.ndarray, index: np.ndarray, num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Each resample's ratio of sums per column (NaN where a resample's denominator is 0)."""
    n = counts.shape[1]
    top, bottom = counts @ _per_cluster(index, num, n), counts @ _per_cluster(index, den, n)
    return np.divide(top, bottom, out=np.full_like(top, np.nan), where=bottom > 0)


def _percentiles(stats: np.ndarray) -> list[list[float] | None]:
    """The percentile interval of each column; None for a column no resample defines."""
    out: list[list[float] | None] = []
    tail = 100 * (1 - LEVEL) / 2
    for column in stats.T:
        column = column[~np.isnan(column)]
        out.append(None if not len(column) else [float(v) for v in np.percentile(column, [tail, 100 - tail])])
    return out


def metric_intervals(outcomes: Outcomes) -> dict[str, list[float] | None]:
    """The 95 % interval of each metric over these episodes, clustered by trial (None for no episodes)."""
    if not len(outcomes):
        return dict.fromkeys(METRICS)
    index, counts = trial_counts(outcomes.trial)
    num, den = outcomes.parts()
    return dict(zip(METRICS, _percentiles(_ratios(counts, index, num, den)), strict=True))


def by_task_type(outcomes: Outcomes) -> dict[str, Outcomes]:
    return {t: outcomes.where(outcomes.task_type == t) for t in sorted(set(outcomes.task_type))}


def intervals(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """metrics.json's `ci` block: the method, then each metric's interval overall and per task type."""
    outcomes = Outcomes.of(records)
    return {
        "method": METHOD,
        "level": LEVEL,
        "resamples": RESAMPLES,
        "seed": SEED,
        "overall": metric_intervals(outcomes),
        "by_task_type": {t: metric_intervals(o) for t, o in by_task_type(outcomes).items()},
    }


def mcnemar(a_only: int, b_only: int) -> float:
    """The exact McNemar p-value: two-sided binomial test (p = 1/2) on the discordant pairs, `a_only`
    episodes that only A solved and `b_only` that only B solved (1.0 when there are none)."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(min(a_only, b_only) + 1))
    return min(1.0, 2 * tail / 2**n)


@dataclass(frozen=True)
class Paired:
    """Run A against run B on the same episodes: differences (A − B, as rates) with their paired
    intervals, the McNemar p-value on success and the counts of each outcome pair."""

    episodes: int
    sr_a: float | None
    sr_b: float | None
    sr_diff: float | None
    sr_ci: list[float] | None
    gc_diff: float | None
    gc_ci: list[float] | None
    p_value: float
    a_only: int  # episodes A solved and B did not
    b_only: int
    both: int
    neither: int

    @property
    def significant(self) -> bool:
        """SR differs at the 0.05 level (exact McNemar)."""
        return self.p_value < 1 - LEVEL

    @property
    def gc_significant(self) -> bool:
        """GC differs at the 0.05 level: its paired 95 % interval excludes 0."""
        return self.gc_ci is not None and (self.gc_ci[0] > 0 or self.gc_ci[1] < 0)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def paired(a: Outcomes, b: Outcomes) -> Paired:
    """A − B on episodes given in the same order in both (the same trials); one resampling serves both runs."""
    if len(a) != len(b) or not np.array_equal(a.trial, b.trial):
        raise ValueError("paired outcomes must list the same episodes in the same order")
    won, lost = a.success > b.success, a.success < b.success
    counts = {
        "a_only": int(won.sum()),
        "b_only": int(lost.sum()),
        "both": int(((a.success > 0) & (b.success > 0)).sum()),
        "neither": int(((a.success == 0) & (b.success == 0)).sum()),
    }
    p = mcnemar(counts["a_only"], counts["b_only"])
    if not len(a):
        return Paired(0, None, None, None, None, None, None, p, **counts)
    (num_a, den_a), (num_b, den_b) = a.parts(), b.parts()
    cols = [0, 1]  # SR, GC
    point = num_a[:, cols].sum(0) / den_a[:, cols].sum(0) - num_b[:, cols].sum(0) / den_b[:, cols].sum(0)
    index, draws = trial_counts(a.trial)
    diff = _ratios(draws, index, num_a[:, cols], den_a[:, cols]) - _ratios(draws, index, num_b[:, cols], den_b[:, cols])
    sr_ci, gc_ci = _percentiles(diff)
    sr_a, sr_b = float(a.success.mean()), float(b.success.mean())
    return Paired(len(a), sr_a, sr_b, float(point[0]), sr_ci, float(point[1]), gc_ci, p, **counts)


def compare_records(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> dict[str, Paired]:
    """Paired results overall ("all") and per task type, for records already aligned (same episodes, order)."""
    oa, ob = Outcomes.of(a), Outcomes.of(b)
    out = {"all": paired(oa, ob)}
    for t in sorted(set(oa.task_type)):
        keep = oa.task_type == t
        out[t] = paired(oa.where(keep), ob.where(keep))
    return out
