"""Benchmark of the evidence (issue 12; target in brackets), printed, not asserted:

- every interval of one valid split [<= 2 s]: the 95 % trial-clustered bootstrap (10,000 resamples) of SR,
  GC, PLWSR and PLWGC overall and per task type (metrics.json's `ci` block), and a paired comparison of two
  runs (differences with intervals and McNemar, overall and per task type), on valid_seen's real episodes
  and trials (820 episodes, 251 trials) with seeded random outcomes.

Run: `make bench` (or `python benchmarks/bench_intervals.py`).
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from hplan.alfred.dataset import config_episodes
from hplan.config import compose
from hplan.env import GoalScore
from hplan.intervals import compare_records, intervals
from hplan.records import EpisodeRecord
from hplan.results import frame


def records(split: str, seed: int) -> pd.DataFrame:
    """The episode frame (`hplan.results.frame`) of every episode of `split`, with the split's own trials and
    task types and random outcomes."""
    rng = np.random.default_rng(seed)
    out = []
    for e in config_episodes(compose().data, split):
        total = int(rng.integers(1, 5))
        satisfied = int(rng.integers(0, total + 1))
        out.append(
            EpisodeRecord(
                **e.ids(),
                planner="bench",
                goal=GoalScore(satisfied, total),
                end_reason="stop",
                expert_len=e.trial.low_len,
                low_steps=int(rng.integers(1, 600)),
            )
        )
    return frame(out)


def timed(fn, *args) -> tuple[float, float, object]:
    """The first call's seconds, the best of three, and the result."""
    times, result = [], None
    for _ in range(3):
        t = time.perf_counter()
        result = fn(*args)
        times.append(time.perf_counter() - t)
    return times[0], min(times), result


def main() -> None:
    split = "valid_seen"
    a, b = records(split, 0), records(split, 1)
    trials = a["trial_id"].nunique()
    first, best, ci = timed(intervals, a)
    first_paired, best_paired, paired = timed(compare_records, a, b)
    print(
        f"all intervals of {split} ({len(a)} episodes, {trials} trials, {len(ci['by_task_type'])} task types, "
        f"10,000 resamples): metrics.json's ci block {first:.2f} s (best of 3: {best:.2f} s), a paired comparison "
        f"{first_paired:.2f} s (best {best_paired:.2f} s); together {first + first_paired:.2f} s   [target: <= 2 s]"
    )
    sr = ci["overall"]["SR"]
    print(f"  SR interval [{100 * sr[0]:.1f}, {100 * sr[1]:.1f}] %, paired McNemar p {paired['all'].p_value:.3g}")


if __name__ == "__main__":
    main()
