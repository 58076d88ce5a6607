"""Golden files: the rendered prompt of every role for one fixed episode, checked in as text
(tests/golden/prompts/<role>.txt), so that any change to what a model is shown is a visible diff.

The prompts are built from the trajectories alone (no retrieval, no executor), so only a change of the
rendering changes them. After an intended change: `HPLAN_UPDATE_GOLDEN=1 pytest tests/test_prompts_golden.py`
and review the diff.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import pytest

from hplan.alfred.dataset import Episode, load_episodes
from hplan.alfred.pddl import PddlArgs
from hplan.alfred.rollout import Subgoal
from hplan.planner.beam import state_text
from hplan.planner.examples import gt_critic_samples
from hplan.planner.prompt import HINDSIGHT_ROLES, PLANNER_ROLES, Prompt, Sample, Step

GOLDEN = Path(__file__).parent / "golden" / "prompts"
TASK_TYPE = "pick_cool_then_place_in_recep"


def transcript(e: Episode, upto: int | None = None) -> Sample:
    """An episode as a transcript from its data alone: the expert's sub-goals (all succeeded), the objects
    they name as seen."""
    expert = [g.typed() for g in e.trial.expert][:upto]
    seen = tuple(sorted({g.target for g in e.trial.expert if g.action != "Stop"}))
    steps = tuple(Step(g) for g in expert)
    return Sample(e.task_desc, seen, PddlArgs.of_trial(e.trial), steps, instructions=e.high_descs)


@pytest.fixture(scope="module")
def golden_prompts(cfg) -> dict[str, Prompt]:
    root, cache = Path(cfg.data.root), Path(cfg.data.cache_dir)
    train = [e for e in load_episodes(root, cfg.data.split_file, "train", cache) if e.trial.task_type == TASK_TYPE]
    episode = next(
        e for e in load_episodes(root, cfg.data.split_file, "valid_seen", cache) if e.trial.task_type == TASK_TYPE
    )
    examples = tuple(transcript(e) for e in train[:5])
    query = transcript(episode, upto=2)
    query = replace(query, state=state_text(query.steps))
    attempt = (*query.steps, Step(Subgoal("PutObject", "Fridge"), "the Fridge is closed"))
    relabel = Sample(
        PddlArgs.of_trial(episode.trial).task_text(),
        steps=attempt,
        truth=tuple(g.typed() for g in episode.trial.expert),
    )
    critics = tuple(c for e in examples[:1] for c in gt_critic_samples(e))
    return {
        "adapter": Prompt("adapter", examples, replace(query, pddl=None, steps=())),
        "actor": Prompt("actor", examples[:2], query, n=2),
        "critic": Prompt("critic", critics, query),
        "plan": Prompt("plan", examples[:2], query, knowledge=False, instructions=True),
        "generator": Prompt("generator", examples[:2], replace(query, proposal=Subgoal("OpenObject", "Fridge"))),
        "think": Prompt("think", (), relabel),
        "completion": Prompt("completion", (), replace(relabel, think="I need to open the Fridge first.")),
        "critic_relabel": Prompt("critic_relabel", (), relabel),
    }


@pytest.mark.parametrize("role", PLANNER_ROLES + HINDSIGHT_ROLES)
def test_rendered_prompt_matches_its_golden_file(golden_prompts, role):
    (_, system), (_, user) = golden_prompts[role].messages()
    text = f"=== system ===\n{system}\n=== user ===\n{user}\n"
    path = GOLDEN / f"{role}.txt"
    if os.environ.get("HPLAN_UPDATE_GOLDEN") == "1":
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    assert path.read_text() == text, f"the {role} prompt changed: review it, then HPLAN_UPDATE_GOLDEN=1"
