"""The few-shot pool: ground-truth samples from ALFRED's train split (the paper's 20 per task type, 140).

A sample is what an in-context example needs: the instruction, the task renamed from its PDDL arguments,
the arguments, the objects seen while the expert did it, and the expert's interaction rollout with the
executor's feedback. Samples are `hplan.records.PoolSample`s, written as JSON so that stages talk through files.
"""

from __future__ import annotations

import random

from hplan.alfred.dataset import Episode
from hplan.alfred.pddl import PddlArgs
from hplan.alfred.rollout import Subgoal
from hplan.alfred.vocab import TASK_TYPES
from hplan.config import check_at_most
from hplan.env import Environment, run_subgoals
from hplan.planner.prompt import Sample, Step
from hplan.records import CriticSample, HindsightSample, PoolSample, SampleStep


def choose(episodes: list[Episode], per_type: int, seed: int) -> list[Episode]:
    """`per_type` trials of each task type, one annotation each, drawn with `seed` (distinct trials)."""
    rng = random.Random(seed)
    by_type: dict[str, dict[str, list[Episode]]] = {}
    for e in episodes:
        by_type.setdefault(e.trial.task_type, {}).setdefault(e.trial.task, []).append(e)
    fewest = min(TASK_TYPES, key=lambda t: len(by_type.get(t, {})))
    most = len(by_type.get(fewest, {}))
    check_at_most("pool.per_type", per_type, most, f"{fewest} has {most} train trials, the fewest of a task type")
    chosen = []
    for task_type in TASK_TYPES:
        trials = by_type[task_type]
        for task in rng.sample(sorted(trials), per_type):
            chosen.append(rng.choice(trials[task]))
    return chosen


def sample_record(episode: Episode, env: Environment) -> PoolSample:
    """The ground-truth sample of an episode: the expert's rollout run through the environment."""
    world = env.start(episode)
    feedback = run_subgoals(world, list(episode.trial.expert))
    steps = [SampleStep(str(g), f.message) for g, f in zip(episode.trial.expert, feedback, strict=False)]
    pddl = PddlArgs.of_trial(episode.trial)
    return PoolSample(
        **episode.ids(),
        task_desc=episode.task_desc,
        high_descs=list(episode.high_descs),
        task_renamed=pddl.task_text(),
        pddl=pddl,
        seen=list(world.seen()),
        steps=steps,
    )


def as_sample(record: PoolSample | HindsightSample, renamed: bool = False) -> Sample:
    """A pool record as an in-context example (hindsight samples use the renamed task)."""
    return Sample(
        task=record.task_renamed if renamed else record.task_desc,
        seen=tuple(record.seen),
        pddl=record.pddl,
        steps=tuple(Step(Subgoal.parse(s.subgoal), s.feedback) for s in record.steps),
        critic=record.critic if isinstance(record, CriticSample) else "",
        instructions=tuple(record.high_descs) if isinstance(record, PoolSample) else (),
    )
