"""95 % intervals for ALFRED's metrics and paired tests between two runs.

Episodes of one trial share a scene and an expert plan (about 3 annotations per trial), so they are not
independent: the bootstrap resamples whole trials (a cluster bootstrap). Each of SR, GC, PLWSR and PLWGC is a
ratio of sums over episodes (hplan.alfred.metrics), so a resample is a vector of trial counts W and a
metric's value is (W · numerators) / (W · denominators), summed per trial: one matrix product for all
10,000 resamples. A task type's figure in a resample is that of its episodes among the trials drawn (domain
estimation), so one draw serves the whole run and every task type. The interval is the percentile interval
(2.5th and 97.5th percentiles); it is seeded, so metrics.json stays byte-identical across reruns. It collapses
to a point when every episode agrees or over a single trial (an SR of 0 on five episodes is [0, 0]), and over
a few trials it is too narrow: read it with the episode and trial counts beside it.

Paired comparisons (two runs over the same episodes) resample the trials once for both runs, so the
interval of a difference reflects the pairing; success is tested with the exact McNemar test (a two-sided
binomial test on the discordant pairs)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import comb
from typing import Any

import numpy as np
import pandas as pd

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
    def of(cls, episodes: pd.DataFrame) -> Outcomes:
        """From a frame of episodes (hplan.results' columns); errored ones are left out: no task outcome."""
        rs = episodes[~episodes["errored"]]
        expert = rs["expert_len"].to_numpy(dtype=float)
        steps = np.maximum(rs["low_steps"].to_numpy(dtype=float), 1)
        return cls(
            trial=rs["trial_id"].to_numpy(dtype=str),
            task_type=rs["task_type"].to_numpy(dtype=str),
            success=rs["success"].to_numpy(dtype=float),
            satisfied=rs["gc_satisfied"].to_numpy(dtype=float),
            total=rs["gc_total"].to_numpy(dtype=float),
            weight=expert,
            path_weight=np.minimum(1.0, expert / steps) if len(rs) else expert,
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


def trial_counts(clusters: np.ndarray, resamples: int = RESAMPLES, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """The cluster index of each episode and a (resamples × clusters) matrix of how often each resample
    draws each cluster (as many whole trials as there are, drawn with replacement: one flat bincount)."""
    ids, index = np.unique(clusters, return_inverse=True)
    n = len(ids)
    draws = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    draws += np.arange(resamples)[:, None] * n  # resample r's draws count in row r
    return index, np.bincount(draws.ravel(), minlength=resamples * n).reshape(resamples, n).astype(float)


def _ratios(trial: np.ndarray, groups: Sequence[np.ndarray], *parts: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Each resample's ratio of sums for every (numerators, denominators) of `parts` (episodes × k each),
    within each group of episodes (a 0/1 mask over them): resamples × parts × groups × k, NaN where a
    resample's denominator is 0. The trials are drawn once for all, so every group and part shares them;
    a group's figure is that of its episodes in each resample (domain estimation)."""
    index, counts = trial_counts(trial)
    clusters, k = counts.shape[1], parts[0][0].shape[1]
    sums = np.zeros((clusters, len(parts), len(groups), 2, k))
    for i, (num, den) in enumerate(parts):
        for j, mask in enumerate(groups):
            np.add.at(sums[:, i, j, 0], index, num * mask[:, None])
            np.add.at(sums[:, i, j, 1], index, den * mask[:, None])
    drawn = (counts @ sums.reshape(clusters, -1)).reshape(-1, len(parts), len(groups), 2, k)
    top, bottom = drawn[..., 0, :], drawn[..., 1, :]
    return np.divide(top, bottom, out=np.full_like(top, np.nan), where=bottom > 0)


def _percentiles(stats: np.ndarray) -> list[list[float] | None]:
    """The percentile interval of each column of resamples × columns; None for a column no resample defines."""
    out: list[list[float] | None] = []
    tail = 100 * (1 - LEVEL) / 2
    for column in stats.T:
        column = column[~np.isnan(column)]
        out.append(None if not len(column) else [float(v) for v in np.percentile(column, [tail, 100 - tail])])
    return out


def _groups(outcomes: Outcomes) -> dict[str, np.ndarray]:
    """All episodes ("all"), then each task type's, as 0/1 masks."""
    types = sorted(set(outcomes.task_type))
    return {"all": np.ones(len(outcomes)), **{t: (outcomes.task_type == t).astype(float) for t in types}}


def _by_group(outcomes: Outcomes) -> dict[str, dict[str, list[float] | None]]:
    """Each metric's interval overall ("all") and per task type, from one resampling of the trials."""
    if not len(outcomes):
        return {"all": dict.fromkeys(METRICS)}
    groups = _groups(outcomes)
    stats = _ratios(outcomes.trial, list(groups.values()), outcomes.parts())[:, 0]
    return {g: dict(zip(METRICS, _percentiles(stats[:, j]), strict=True)) for j, g in enumerate(groups)}


def metric_intervals(outcomes: Outcomes) -> dict[str, list[float] | None]:
    """The 95 % interval of each metric over these episodes, clustered by trial (None for no episodes)."""
    return _by_group(outcomes)["all"]


def intervals(episodes: pd.DataFrame) -> dict[str, Any]:
    """metrics.json's `ci` block: the method, then each metric's interval overall and per task type."""
    found = _by_group(Outcomes.of(episodes))
    return {
        "method": METHOD,
        "level": LEVEL,
        "resamples": RESAMPLES,
        "seed": SEED,
        "overall": found.pop("all"),
        "by_task_type": found,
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

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def paired(a: Outcomes, b: Outcomes) -> Paired:
    """A − B on episodes given in the same order in both (the same trials); one resampling serves both runs."""
    return compare_outcomes(a, b, by_type=False)["all"]


def compare_outcomes(a: Outcomes, b: Outcomes, by_type: bool = True) -> dict[str, Paired]:
    """A − B overall ("all") and, `by_type`, per task type, on episodes listed in the same order in both."""
    if len(a) != len(b) or not np.array_equal(a.trial, b.trial):
        raise ValueError("paired outcomes must list the same episodes in the same order")
    groups = _groups(a) if by_type else {"all": np.ones(len(a))}
    cols = [0, 1]  # SR, GC
    (num_a, den_a), (num_b, den_b) = a.parts(), b.parts()
    diffs = None
    if len(a):
        stats = _ratios(
            a.trial, list(groups.values()), (num_a[:, cols], den_a[:, cols]), (num_b[:, cols], den_b[:, cols])
        )
        diffs = stats[:, 0] - stats[:, 1]  # resamples × groups × (SR, GC)
    out = {}
    for j, (name, mask) in enumerate(groups.items()):
        keep = mask > 0
        sa, sb = a.success[keep], b.success[keep]
        counts = {
            "a_only": int((sa > sb).sum()),
            "b_only": int((sa < sb).sum()),
            "both": int(((sa > 0) & (sb > 0)).sum()),
            "neither": int(((sa == 0) & (sb == 0)).sum()),
        }
        p = mcnemar(counts["a_only"], counts["b_only"])
        if not keep.any() or diffs is None:
            out[name] = Paired(0, None, None, None, None, None, None, p, **counts)
            continue
        rate_a = num_a[keep][:, cols].sum(0) / den_a[keep][:, cols].sum(0)
        rate_b = num_b[keep][:, cols].sum(0) / den_b[keep][:, cols].sum(0)
        sr_ci, gc_ci = _percentiles(diffs[:, j])
        point = rate_a - rate_b
        out[name] = Paired(int(keep.sum()), float(rate_a[0]), float(rate_b[0]), float(point[0]), sr_ci,
                           float(point[1]), gc_ci, p, **counts)  # fmt: skip
    return out


def compare_records(a: pd.DataFrame, b: pd.DataFrame) -> dict[str, Paired]:
    """Paired results overall ("all") and per task type, for episode frames already aligned (same episodes,
    same order)."""
    return compare_outcomes(Outcomes.of(a), Outcomes.of(b))
