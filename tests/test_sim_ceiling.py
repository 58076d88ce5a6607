"""Whole-split replays: the expert's own instances succeed everywhere with no failed sub-goal, and its
type-level sub-goals (what a planner can say; the executor picks the instance) reach at least 98 %."""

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
    expert, typed = [], []
    for e in episodes:  # both plans episode by episode, so that each trial's world is built once
        expert.append(replay_episode(e, env, "expert"))
        typed.append(replay_episode(e, env, "expert-types"))
    assert all(r["goal"]["success"] for r in expert) and failure_causes(expert) == {}
    assert summarize([score(r) for r in typed])["overall"]["SR"] >= 0.98
