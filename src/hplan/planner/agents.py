"""The planners. `run_episode` drives one episode in the executor and returns its record.

- hindsight (the paper's Algorithm 1): at every planning step the Adapter predicts the PDDL arguments from
  the instruction and the objects seen so far (K = 5 ground-truth examples); Actor_gt and Actor_hind (K = 2
  ground-truth / hindsight examples each) propose W sub-goals between them; the generator (a symbolic model
  of the planner's own belief: the action succeeds, the hand and the open receptacles change) predicts the
  next state; the Critic (K = 2 critic examples) values each rollout; beam search (B, W, U) returns the first
  action of the best. The executor runs it, and the loop plans again from what it reports.
- llm_planner: LLM-Planner style, a whole plan from K ground-truth examples, re-planned after a failure
  (`replan: false` is the open-loop baseline).
- oracle: the expert's rollout as type-level sub-goals.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from hplan.alfred.dataset import Episode
from hplan.alfred.goals import goal_conditions
from hplan.alfred.pddl import PddlArgs
from hplan.alfred.rollout import STOP, Subgoal, belief
from hplan.alfred.vocab import ACTIONS, OBJECT_TYPES
from hplan.llm.client import LLM, Calls, Meter
from hplan.llm.prompt import (
    Prompt,
    Sample,
    Step,
    parse_actions,
    parse_feedback,
    parse_pddl,
    parse_value,
)
from hplan.planner.examples import Library
from hplan.retrieval import LegalSpaceMapper
from hplan.sim.executor import Executor, start_episode


def state_text(steps: tuple[Step, ...]) -> str:
    """The "history information" line: what is held and what is open."""
    held, open_ = belief((s.subgoal, s.ok) for s in steps)
    hand = f"You are holding a {held}." if held else "Your hand is empty."
    opened = f" Open: {', '.join(open_)}." if open_ else " Nothing is open."
    return hand + opened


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


@dataclass(frozen=True)
class Node:
    steps: tuple[Step, ...]
    first: Subgoal | None
    value: float

    @property
    def ended(self) -> bool:
        return bool(self.steps) and self.steps[-1].subgoal.action == "Stop"


class Planner:
    """Builds the prompts of one episode and reads the replies (`Calls` keeps the unparsable ones)."""

    def __init__(
        self,
        cfg: Any,
        llm: LLM,
        mapper: LegalSpaceMapper | None,
        library: Library,
        episode: Episode,
        leave_out: bool = False,
    ):
        self.cfg = cfg
        self.calls = Calls(llm)
        self.mapper = mapper
        self.library = library
        self.episode = episode
        exclude = episode.trial.task if leave_out else None
        task = episode.task_desc
        self.task = task
        self.adapter_examples = library.gt.nearest(task, cfg.k_adapter, exclude)
        self.gt_examples = library.gt.nearest(task, cfg.k_actor, exclude)
        self.hind_examples = library.hind_actor.nearest(task, cfg.k_actor, exclude) if cfg.hindsight else ()
        critics = library.hind_critic if cfg.hindsight else library.gt_critic
        self.critic_examples = critics.nearest(task, cfg.k_critic, exclude)

    async def adapt(self, seen: tuple[str, ...]) -> PddlArgs | None:
        if not self.cfg.adapter:
            return None
        prompt = Prompt("adapter", self.adapter_examples, Sample(self.task, seen))
        return await self.calls.ask(prompt, parse_pddl, PddlArgs())

    def _query(self, pddl: PddlArgs | None, seen: tuple[str, ...], steps: tuple[Step, ...]) -> Sample:
        return Sample(self.task, seen, pddl, steps, state=state_text(steps))

    async def _actor(self, examples: tuple[Sample, ...], tag: str, n: int, query: Sample) -> list[Subgoal]:
        """Up to n distinct actions from one reply that lists them (one call, whatever n: a model at
        temperature 0 would give n identical samples)."""
        if n < 1 or not examples:
            return []
        prompt = Prompt("actor", examples, query, knowledge=self.cfg.adapter, n=n, tags=(tag,))
        actions = await self.calls.ask(prompt, lambda t: parse_actions(t, stop_at_stop=False), [])
        return list(dict.fromkeys(legal(self.mapper, g, query.seen) for g in actions))[:n]

    async def propose(self, pddl: PddlArgs | None, seen: tuple[str, ...], steps: tuple[Step, ...]) -> list[Subgoal]:
        """W proposals, split over the actors (Actor_gt takes them all without hindsight), duplicates merged."""
        query = self._query(pddl, seen, steps)
        w = self.cfg.width
        n_hind = w // 2 if self.cfg.hindsight and self.hind_examples else 0
        gt, hind = await asyncio.gather(
            self._actor(self.gt_examples, "gt", w - n_hind, query),
            self._actor(self.hind_examples, "hindsight", n_hind, query),
        )
        return list(dict.fromkeys(gt + hind))

    async def value(self, pddl: PddlArgs | None, seen: tuple[str, ...], steps: tuple[Step, ...]) -> float:
        if not self.critic_examples:
            return 0.0
        prompt = Prompt("critic", self.critic_examples, self._query(pddl, seen, steps), knowledge=self.cfg.adapter)
        a, b = await self.calls.ask(prompt, parse_value, (0, 1))
        return a / b

    async def imagine(
        self, pddl: PddlArgs | None, seen: tuple[str, ...], steps: tuple[Step, ...], action: Subgoal
    ) -> str:
        """The generator ψ: the predicted result of `action`. Symbolic by default (the planner's own belief:
        it succeeds, and `belief` updates the hand and what is open); with `generator: llm`, a prompt."""
        if self.cfg.generator == "symbolic":
            return "OK"
        query = replace(self._query(pddl, seen, steps), proposal=action)
        prompt = Prompt("generator", self.gt_examples, query, knowledge=self.cfg.adapter)
        return await self.calls.ask(prompt, parse_feedback, "OK")

    async def search(
        self, pddl: PddlArgs | None, seen: tuple[str, ...], history: tuple[Step, ...]
    ) -> tuple[Subgoal, list]:
        """Beam search over imagined rollouts; the first action of the best. At each depth the proposals of
        every beam go out together, then the generator's and the critic's calls of all their children
        (the backend bounds the concurrency); results and their order are those of a sequential search."""
        beam = [Node(history, None, 0.0)]
        trace = []
        for _ in range(self.cfg.depth):
            growing = [node for node in beam if not node.ended]
            proposals = await asyncio.gather(*(self.propose(pddl, seen, node.steps) for node in growing))
            pairs = [(node, action) for node, actions in zip(growing, proposals, strict=True) for action in actions]
            results = await asyncio.gather(*(self.imagine(pddl, seen, node.steps, a) for node, a in pairs))
            imagined = iter(results)
            children: dict[tuple[Step, ...], Node | Subgoal] = {}  # in the order a sequential search meets them
            for node in beam:
                if node.ended:
                    children.setdefault(node.steps, node)
                for action in () if node.ended else proposals[growing.index(node)]:
                    children.setdefault((*node.steps, Step(action, next(imagined))), node.first or action)
            new = [steps for steps, c in children.items() if not isinstance(c, Node)]
            values = dict(zip(new, await asyncio.gather(*(self.value(pddl, seen, st) for st in new)), strict=True))
            nodes = [c if isinstance(c, Node) else Node(st, c, values[st]) for st, c in children.items()]
            if not nodes:
                break
            ranked = sorted(nodes, key=lambda n: -n.value)  # stable: earlier proposals win ties
            trace.append(
                [{"rollout": [str(s.subgoal) for s in n.steps[len(history) :]], "value": n.value} for n in ranked]
            )
            beam = ranked[: self.cfg.breadth]
        best = beam[0].first if beam and beam[0].first else STOP
        return best, trace

    async def plan(self, seen: tuple[str, ...], history: tuple[Step, ...]) -> list[Subgoal]:
        """LLM-Planner: the rest of the plan from the ground-truth examples."""
        examples = self.library.gt.nearest(self.task, self.cfg.k_actor)
        query = Sample(self.task, seen, None, history, instructions=self.episode.high_descs)
        prompt = Prompt("plan", examples, query, knowledge=False, instructions=self.cfg.step_instructions)
        plan = await self.calls.ask(prompt, parse_actions, [STOP])
        return [legal(self.mapper, g, seen) for g in plan]


async def run_episode(
    episode: Episode, cfg: Any, root: Path, models: Any, library: Library | None, leave_out: bool = False
) -> dict[str, Any]:
    """Plan and execute one episode; its record for episodes.jsonl."""
    ex = start_episode(episode.trial, root, cfg.executor, episode.id)
    p = cfg.planner
    planner = None
    records: list[dict[str, Any]] = []
    history: tuple[Step, ...] = ()
    if p.kind == "oracle":
        for g in episode.trial.expert:
            if ex.done:
                break
            history = _execute(ex, g.typed(), history, records, {})
    else:
        assert library is not None
        planner = Planner(p, models.llm, models.mapper, library, episode, leave_out)
        if p.kind == "hindsight":
            for _ in range(p.max_planning_steps):
                seen = tuple(ex.seen_types())
                pddl = await planner.adapt(seen)
                action, trace = await planner.search(pddl, seen, history)
                info = {"adapter": pddl.as_dict() if pddl else None, "search": trace}
                history = _execute(ex, action, history, records, info)
                if ex.done:
                    break
        else:
            queue: list[Subgoal] = []
            for _ in range(p.max_planning_steps):
                if not queue:
                    if records and not p.replan:
                        queue = [STOP]
                    else:
                        queue = await planner.plan(tuple(ex.seen_types()), history)
                action = queue.pop(0)
                history = _execute(ex, action, history, records, {"plan": [str(g) for g in [action, *queue]]})
                if ex.done:
                    break
                if not history[-1].ok and p.replan:
                    queue = []
    s, ts = goal_conditions(episode.trial.task_type, episode.trial.pddl, ex.world)
    return {
        "kind": "episode",
        **episode.ids(),
        "planner": p.name,
        "planning": records,
        "executed": [str(st.subgoal) for st in history],
        "goal": {"satisfied": s, "total": ts, "success": s == ts},
        "low_steps": ex.steps,
        "failed_actions": ex.fails,
        "end_reason": ex.end_reason or "planning_cap",
        "expert_len": episode.trial.low_len,
        "llm": planner.calls.meter.as_dict() if planner else Meter().as_dict(),
        "parse_failures": planner.calls.parse_failures if planner else [],
    }


def _execute(ex: Executor, action: Subgoal, history: tuple[Step, ...], records: list, info: dict) -> tuple[Step, ...]:
    feedback = ex.step(action)
    records.append(
        {
            **info,
            "choice": str(action),
            "success": feedback.success,
            "feedback": feedback.message,
            "cause": feedback.cause,
            "steps": feedback.steps,
        }
    )
    return (*history, Step(action, feedback.message))
