"""The planner interface and what every planner shares.

A planner is a class built by Hydra's `instantiate` from `_target_` in `conf/planner/<name>.yaml` (an
ablation is a YAML file over another); it gets one episode, drives its `Rollout` through the environment's
episode (`hplan.env`: a planner touches nothing else of the world) and returns the calls it made.
`run_episode` wraps that into the episode's record, whatever the planner.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar

from hplan.alfred.dataset import Episode
from hplan.alfred.rollout import STOP, Subgoal
from hplan.alfred.vocab import ACTIONS, OBJECT_TYPES
from hplan.env import Environment, EpisodeEnv
from hplan.llm.client import LLM, Calls, Meter
from hplan.planner.examples import Library
from hplan.planner.prompt import Step
from hplan.records import EpisodeRecord, ParseFailure, PlanningStep, Usage
from hplan.retrieval import LegalSpaceMapper


@dataclass
class Context:
    """What a planner may draw on in a run: the LLM, the legal-space mapper, the example library, and whether
    the episode's own trial must be left out of its examples (collection)."""

    llm: LLM | None = None
    mapper: LegalSpaceMapper | None = None
    library: Library | None = None
    leave_out: bool = False


@dataclass
class Rollout:
    """An episode as it runs: the environment, the sub-goals executed with their feedback, and one record per
    planning step (what the planner decided and why, the request keys of the LLM calls it made to decide,
    then what happened)."""

    env: EpisodeEnv
    history: tuple[Step, ...] = ()
    records: list[PlanningStep] = field(default_factory=list)

    def execute(self, action: Subgoal, **why: Any) -> Step:
        """Execute `action`; its planning step records `why` (PlanningStep's planner fields) and the outcome."""
        feedback = self.env.step(action)
        self.records.append(
            PlanningStep(
                choice=str(action),
                success=feedback.success,
                feedback=feedback.message,
                cause=feedback.cause,
                steps=feedback.steps,
                **why,
            )
        )
        self.history = (*self.history, Step(action, feedback.message))
        return self.history[-1]


class Planner(abc.ABC):
    """One episode in, its planning out. `uses_examples`: it draws on the few-shot pool; `uses_hindsight`: on
    the hindsight pool too (then its results depend on the collection and relabeling)."""

    name: str
    uses_examples: ClassVar[bool] = True

    @property
    def uses_hindsight(self) -> bool:
        return False

    @abc.abstractmethod
    async def run(self, episode: Episode, rollout: Rollout, ctx: Context) -> Calls | None:
        """Plan and execute `episode` through `rollout`; the LLM calls made (None: no LLM)."""


async def run_episode(planner: Planner, episode: Episode, env: Environment, ctx: Context) -> EpisodeRecord:
    """Plan and execute one episode; its record for episodes.jsonl."""
    rollout = Rollout(env.start(episode))
    calls = await planner.run(episode, rollout, ctx)
    return EpisodeRecord(
        **episode.ids(),
        planner=planner.name,
        planning=rollout.records,
        executed=[str(st.subgoal) for st in rollout.history],
        goal=rollout.env.score(),
        low_steps=rollout.env.low_steps,
        failed_actions=rollout.env.fails,
        end_reason=rollout.env.end_reason or "planning_cap",
        expert_len=episode.trial.low_len,
        llm=Usage(**(calls.meter if calls else Meter()).as_dict()),
        parse_failures=[ParseFailure(**f) for f in calls.parse_failures] if calls else [],
    )


def legal(mapper: LegalSpaceMapper | None, g: Subgoal, seen: tuple[str, ...]) -> Subgoal:
    """A parsed sub-goal mapped into the legal space, as the paper's frozen BERT does: an unknown action name
    to the nearest action type, an unknown object to the nearest type (among those seen)."""
    if mapper is None:
        return g
    action = g.action if g.action in ACTIONS else mapper.map_action(g.action).value
    if action == "Stop":
        return STOP
    target = g.target if g.target in OBJECT_TYPES else mapper.map_object(g.target, seen).value
    return Subgoal(action, target)
