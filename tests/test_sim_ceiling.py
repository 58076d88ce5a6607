"""Whole-split replays: the expert's own instances succeed everywhere with no failed sub-goal, and its
type-level sub-goals (what a planner can say; the executor picks the instance) reach at least 98 % of the
split's episodes."""

from __future__ import annotations

from pathlib import Path

import pytest

from hplan.alfred.dataset import load_episodes
from hplan.alfred.metrics import summarize
from hplan.stages.pipeline import environment
from hplan.stages.replay import failure_causes, replay_episode, score


@pytest.mark.slow
@pytest.mark.parametrize("split", ["valid_seen", "valid_unseen", "train"])
def test_expert_replay_is_perfect_and_the_type_level_ceiling_is_at_least_98_percent(split, cfg):
    root = Path(cfg.data.root)
    episodes = load_episodes(root, cfg.data.split_file, split, Path(cfg.data.cache_dir))
    env = environment(cfg)
    # A trial's repeats differ in their language alone, which no replay reads: each trial is replayed once (both
    # plans with its first episode, so that its world is built once) and counts for each of its episodes, as a
    # replay of every episode would (19,897 train episodes, 6,224 trials). test_cli replays every valid episode.
    replays: dict[str, tuple[dict, dict]] = {}
    for e in episodes:
        if e.trial.task not in replays:
            replays[e.trial.task] = (replay_episode(e, env, "expert"), replay_episode(e, env, "expert-types"))
    expert, typed = ([replays[e.trial.task][i] for e in episodes] for i in (0, 1))
    assert all(r["goal"]["success"] for r in expert) and failure_causes(expert) == {}
    assert summarize([score(r) for r in typed])["overall"]["SR"] >= 0.98
