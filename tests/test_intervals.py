"""The trial-clustered bootstrap and the exact McNemar test against known values."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import episode_record

from hplan.alfred.metrics import EpisodeScore, summarize
from hplan.intervals import METRICS, Outcomes, compare_records, intervals, mcnemar, metric_intervals, paired
from hplan.results import frame


def record(trial: str, success: bool, s: int = 0, ts: int = 2, task_type: str = "pick_and_place_simple", **kw):
    """An episode record with what the metrics read."""
    return episode_record(
        episode_id=f"valid_seen/{task_type}-x/{trial}/{kw.pop('repeat', 0)}",
        trial_id=trial,
        task_type=task_type,
        goal=(ts if success else s, ts),
        expert_len=kw.pop("expert_len", 50),
        low_steps=kw.pop("low_steps", 80),
        **kw,
    )


def outcomes_of(records: list) -> Outcomes:
    return Outcomes.of(frame(records))


def runs_of(successes: list[bool], repeats: int = 1) -> list:
    """One trial per outcome, each with `repeats` identical episodes."""
    return [record(f"t{i}", ok, s=1, repeat=k) for i, ok in enumerate(successes) for k in range(repeats)]


@pytest.mark.parametrize(
    ("a_only", "b_only", "expected"),
    [
        (0, 0, 1.0),
        (0, 5, 2 / 32),  # 2 · P(X <= 0), X ~ Bin(5, 1/2)
        (1, 9, 2 * 11 / 1024),  # 2 · (1 + 10) / 2^10
        (3, 3, 1.0),  # capped at 1
        (7, 2, 2 * (1 + 9 + 36) / 512),
    ],
)
def test_mcnemar_exact_against_hand_computed_binomial_tails(a_only, b_only, expected):
    assert mcnemar(a_only, b_only) == pytest.approx(expected, rel=1e-12)
    assert mcnemar(b_only, a_only) == mcnemar(a_only, b_only)


def test_mcnemar_matches_scipy_binomtest():
    stats = pytest.importorskip("scipy.stats")
    for a_only, b_only in [(0, 1), (4, 11), (20, 35), (60, 41), (150, 180)]:
        expected = stats.binomtest(a_only, a_only + b_only, 0.5).pvalue
        assert mcnemar(a_only, b_only) == pytest.approx(expected, rel=1e-9)


def test_the_parts_of_every_metric_sum_to_alfreds_figures():
    rng = np.random.default_rng(1)
    records = [
        record(f"t{i // 3}", bool(rng.random() < 0.3), s=int(rng.integers(0, 3)), ts=3,
               expert_len=int(rng.integers(20, 90)), low_steps=int(rng.integers(0, 200)), repeat=i % 3)
        for i in range(60)
    ]  # fmt: skip
    num, den = outcomes_of(records).parts()
    scores = [EpisodeScore(r.task_type, r.goal.satisfied, r.goal.total, r.expert_len, r.low_steps) for r in records]
    overall = summarize(scores)["overall"]
    for i, metric in enumerate(METRICS):
        assert num[:, i].sum() / den[:, i].sum() == pytest.approx(overall[metric])


def test_the_interval_of_an_iid_rate_has_the_binomial_width():
    """400 one-episode trials at SR 0.25: the 95 % interval is about ± 1.96 · sqrt(p (1 - p) / n)."""
    ci = metric_intervals(outcomes_of(runs_of([i % 4 == 0 for i in range(400)])))["SR"]
    half = 1.96 * math.sqrt(0.25 * 0.75 / 400)
    assert ci[0] == pytest.approx(0.25 - half, abs=0.006) and ci[1] == pytest.approx(0.25 + half, abs=0.006)


def test_resampling_is_by_trial_so_repeated_annotations_add_no_information():
    """Three identical episodes per trial give the interval of one per trial (an episode-level bootstrap
    would be about sqrt(3) times narrower)."""
    outcomes = [i % 3 == 0 for i in range(90)]
    single = metric_intervals(outcomes_of(runs_of(outcomes)))
    tripled = metric_intervals(outcomes_of(runs_of(outcomes, repeats=3)))
    for metric in METRICS:
        assert tripled[metric] == pytest.approx(single[metric])
    assert single["SR"][1] - single["SR"][0] > 0.15


def test_intervals_are_seeded_cover_the_estimate_and_come_per_task_type():
    records = [record(f"t{i}", i % 3 == 0, s=i % 2, task_type=("a", "b")[i % 2]) for i in range(40)]
    first, again = intervals(frame(records)), intervals(frame(records))
    assert first == again
    assert first["resamples"] == 10_000 and "clustered by trial" in first["method"]
    lo, hi = first["overall"]["SR"]
    assert lo < sum(r.goal.success for r in records) / 40 < hi
    assert set(first["by_task_type"]) == {"a", "b"}
    assert first["by_task_type"]["a"]["SR"] != first["overall"]["SR"]


def test_degenerate_and_empty_runs():
    assert metric_intervals(outcomes_of(runs_of([True] * 6)))["SR"] == [1.0, 1.0]
    assert intervals(frame([]))["overall"] == dict.fromkeys(METRICS)
    assert intervals(frame([replace(record("t0", True), errored=True)]))["overall"]["SR"] is None


def test_paired_difference_counts_and_pvalue():
    a = runs_of([True] * 12 + [False] * 20 + [True] * 8 + [False] * 2)
    b = runs_of([True] * 12 + [False] * 20 + [False] * 8 + [True] * 2)
    result = paired(outcomes_of(a), outcomes_of(b))
    assert (result.a_only, result.b_only, result.both, result.neither) == (8, 2, 12, 20)
    assert result.sr_diff == pytest.approx(6 / 42)
    assert result.p_value == pytest.approx(mcnemar(8, 2))
    assert result.sr_ci[0] < result.sr_diff < result.sr_ci[1]
    assert not result.significant  # 8 vs 2 discordant pairs: p = 0.109


def test_pairing_narrows_the_interval_of_a_difference():
    """Two runs that agree on most episodes: the paired interval of their difference is far narrower than
    the two unpaired intervals side by side suggest."""
    base = [i % 3 == 0 for i in range(150)]
    other = list(base)
    for i in range(0, 150, 15):
        other[i + 1] = True  # B also solves 10 more episodes
    pa, pb = outcomes_of(runs_of(base)), outcomes_of(runs_of(other))
    result = paired(pb, pa)
    assert result.a_only == 10 and result.b_only == 0 and result.significant
    widths = [ci[1] - ci[0] for ci in (metric_intervals(o)["SR"] for o in (pa, pb))]
    assert result.sr_ci[1] - result.sr_ci[0] < math.hypot(*widths) / 2  # unpaired: the widths add in quadrature
    assert result.sr_ci[0] > 0


def test_a_run_against_itself_and_per_task_type():
    records = [record(f"t{i}", i % 2 == 0, s=1, task_type=("a", "b")[i % 2 if i < 10 else 0]) for i in range(20)]
    out = compare_records(frame(records), frame(records))
    assert list(out) == ["all", "a", "b"]
    assert out["all"].sr_diff == 0 and out["all"].sr_ci == [0.0, 0.0] and out["all"].p_value == 1.0
    assert out["a"].episodes == 15 and out["b"].episodes == 5
    with pytest.raises(ValueError):
        paired(outcomes_of(records), outcomes_of(records[::-1]))


def test_the_console_table_shows_each_rate_with_its_interval():
    from rich.console import Console

    from hplan.cli import metrics_table

    records = [record(f"t{i}", i % 4 == 0, s=1) for i in range(40)]
    summary = {"overall": {"episodes": 40, "SR": 0.25, "GC": 0.5, "PLWSR": 0.2, "PLWGC": 0.4}, "by_task_type": {}}
    metrics = {**summary, "ci": intervals(frame(records))}
    console = Console(width=150, record=True)
    console.print(metrics_table(metrics, "eval"))
    text = console.export_text()
    lo, hi = metrics["ci"]["overall"]["SR"]
    assert f"{100 * lo:.1f}–{100 * hi:.1f}" in text and "clustered by trial" in text
