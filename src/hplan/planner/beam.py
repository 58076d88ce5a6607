"""The Hindsight Planner (the paper's Algorithm 1) and its beam search.

At every planning step the Adapter predicts the PDDL arguments from the instruction and the objects seen so
far (K = 5 ground-truth examples); Actor_gt and Actor_hind (K = 2 ground-truth / hindsight examples each)
propose W sub-goals between them; the generator ψ predicts each next state; the Critic (K = 2 critic
examples) values each rollout; beam search (B, W, U) returns the first action of the best. The environment
runs it, and the loop plans again from what it reports. Its ablations are YAML files: `no_adapter`
(adapter: false), `no_hindsight` (hindsight: false: Actor_gt proposes all W, critic examples from D_gt).
"""

from __future__ import annotations

import abc
import asyncio
import copy
from dataclasses import dataclass, field, replace

from hplan.alfred.dataset import Episode
from hplan.alfred.pddl import PddlArgs
from hplan.alfred.rollout import STOP, Subgoal, belief
from hplan.config import AT_LEAST_ONE, check_field
from hplan.llm.client import Calls
from hplan.planner.base import Context, Planner, Rollout, legal
from hplan.planner.prompt import Prompt, Sample, Step, parse_actions, parse_feedback, parse_pddl, parse_value
from hplan.records import Candidate


def state_text(steps: tuple[Step, ...]) -> str:
    """The "history information" line: what is held and what is open."""
    held, open_ = belief((s.subgoal, s.ok) for s in steps)
    hand = f"You are holding a {held}." if held else "Your hand is empty."
    opened = f" Open: {', '.join(open_)}." if open_ else " Nothing is open."
    return hand + opened


class Generator(abc.ABC):
    """ψ: the predicted result of a proposed sub-goal, for the rollouts the Critic values."""

    @abc.abstractmethod
    async def predict(self, prompts: EpisodePrompts, query: Sample, action: Subgoal) -> str: ...


class SymbolicGenerator(Generator):
    """The planner's own belief: the action succeeds (`belief` then updates the hand and what is open)."""

    async def predict(self, prompts: EpisodePrompts, query: Sample, action: Subgoal) -> str:
        return "OK"


class LLMGenerator(Generator):
    """A prompt: the model predicts `>OK` or why the sub-goal would fail, from the ground-truth examples."""

    async def predict(self, prompts: EpisodePrompts, query: Sample, action: Subgoal) -> str:
        prompt = Prompt("generator", prompts.gt_examples, replace(query, proposal=action), knowledge=prompts.knowledge)
        return await prompts.calls.ask(prompt, parse_feedback, "OK")


@dataclass(frozen=True)
class Node:
    steps: tuple[Step, ...]
    first: Subgoal | None
    value: float

    @property
    def ended(self) -> bool:
        return bool(self.steps) and self.steps[-1].subgoal.action == "Stop"


@dataclass(frozen=True)
class HindsightPlanner(Planner):
    name: str = "hindsight"
    adapter: bool = True  # predict the PDDL arguments and give them to the actors and critic
    hindsight: bool = True  # Actor_hind and hindsight critic samples
    breadth: int = 2  # B
    width: int = 2  # W: proposals per beam node, split over the actors
    depth: int = 2  # U
    k_adapter: int = 5
    k_actor: int = 2
    k_critic: int = 2
    max_planning_steps: int = 30
    generator: Generator = field(default_factory=SymbolicGenerator)

    def __post_init__(self) -> None:
        for key in ("breadth", "width", "depth", "k_adapter", "k_actor", "k_critic", "max_planning_steps"):
            check_field(f"planner.{key}", getattr(self, key), int, AT_LEAST_ONE)

    @property
    def uses_hindsight(self) -> bool:
        return self.hindsight

    async def run(self, episode: Episode, rollout: Rollout, ctx: Context) -> Calls:
        """Plan, execute, plan again. A step's action runs as soon as the search has settled it, and the next
        step is planned while the rest of that search, which only the step's record shows, completes."""
        prompts = EpisodePrompts(self, ctx, episode)
        searches: list[asyncio.Task] = []
        keys_of: list[tuple[Calls, list[str]]] = []  # each step's calls and its record's request keys
        try:
            for _ in range(self.max_planning_steps):
                for search in searches:  # a search finishing in the background failed: the episode stops
                    if search.done() and search.exception() is not None:
                        raise search.exception()
                step = prompts.using(prompts.calls.part())
                prompts.calls.attach(step.calls)
                seen = rollout.env.seen()
                pddl = await step.adapt(seen)
                trace: list[list[Candidate]] = []
                requests: list[str] = []  # the step's request keys, once its search has made every call
                settled: asyncio.Future[Subgoal] = asyncio.get_running_loop().create_future()
                searches.append(asyncio.ensure_future(step.search(pddl, seen, rollout.history, settled, trace)))
                keys_of.append((step.calls, requests))
                await asyncio.wait((settled, searches[-1]), return_when=asyncio.FIRST_COMPLETED)
                if not settled.done():
                    searches[-1].result()  # it ended without settling: its error
                rollout.execute(settled.result(), adapter=pddl, search=trace, requests=requests)
                if rollout.env.done:
                    break
            await asyncio.gather(*searches)
            for calls, requests in keys_of:
                requests.extend(calls.take_requests())
        finally:
            for search in searches:
                search.cancel()
            await asyncio.gather(*searches, return_exceptions=True)
        return prompts.calls


class EpisodePrompts:
    """The Hindsight Planner's prompts in one episode (its examples retrieved once) and their replies."""

    def __init__(self, planner: HindsightPlanner, ctx: Context, episode: Episode):
        assert ctx.llm is not None and ctx.library is not None
        self.planner = planner
        self.calls = Calls(ctx.llm)
        self.mapper = ctx.mapper
        self.knowledge = planner.adapter
        library = ctx.library
        exclude = episode.trial.task if ctx.leave_out else None
        self.task = task = episode.task_desc
        self.adapter_examples = library.gt.nearest(task, planner.k_adapter, exclude)
        self.gt_examples = library.gt.nearest(task, planner.k_actor, exclude)
        self.hind_examples = library.hind_actor.nearest(task, planner.k_actor, exclude) if planner.hindsight else ()
        critics = library.hind_critic if planner.hindsight else library.gt_critic
        self.critic_examples = critics.nearest(task, planner.k_critic, exclude)

    def using(self, calls: Calls) -> EpisodePrompts:
        """These prompts, their calls counted and listed in `calls` (a part of the episode's)."""
        other = copy.copy(self)
        other.calls = calls
        return other

    async def adapt(self, seen: tuple[str, ...]) -> PddlArgs | None:
        if not self.planner.adapter:
            return None
        prompt = Prompt("adapter", self.adapter_examples, Sample(self.task, seen))
        return await self.calls.ask(prompt, parse_pddl, PddlArgs())

    def query(self, pddl: PddlArgs | None, seen: tuple[str, ...], steps: tuple[Step, ...]) -> Sample:
        return Sample(self.task, seen, pddl, steps, state=state_text(steps))

    async def _actor(self, examples: tuple[Sample, ...], n: int, query: Sample) -> list[Subgoal]:
        """Up to n distinct actions from one reply that lists them (one call, whatever n: a model at
        temperature 0 would give n identical samples)."""
        if n < 1 or not examples:
            return []
        prompt = Prompt("actor", examples, query, knowledge=self.knowledge, n=n)
        actions = await self.calls.ask(prompt, lambda t: parse_actions(t, stop_at_stop=False), [])
        return list(dict.fromkeys(legal(self.mapper, g, query.seen) for g in actions))[:n]

    async def propose(self, pddl: PddlArgs | None, seen: tuple[str, ...], steps: tuple[Step, ...]) -> list[Subgoal]:
        """W proposals, split over the actors (Actor_gt takes them all without hindsight), duplicates merged."""
        query = self.query(pddl, seen, steps)
        w = self.planner.width
        n_hind = w // 2 if self.planner.hindsight and self.hind_examples else 0
        gt, hind = await asyncio.gather(
            self._actor(self.gt_examples, w - n_hind, query),
            self._actor(self.hind_examples, n_hind, query),
        )
        return list(dict.fromkeys(gt + hind))

    async def value(self, pddl: PddlArgs | None, seen: tuple[str, ...], steps: tuple[Step, ...]) -> float:
        if not self.critic_examples:
            return 0.0
        prompt = Prompt("critic", self.critic_examples, self.query(pddl, seen, steps), knowledge=self.knowledge)
        a, b = await self.calls.ask(prompt, parse_value, (0, 1))
        return a / b

    async def search(
        self,
        pddl: PddlArgs | None,
        seen: tuple[str, ...],
        history: tuple[Step, ...],
        settled: asyncio.Future[Subgoal],
        trace: list[list[Candidate]],
    ) -> None:
        """Beam search over imagined rollouts: `settled` gets the first action of the best as soon as it is
        known (once every rollout held starts with one action, the values can only order them: often after
        the first depth), `trace` each depth's ranked rollouts. At each depth the proposals of every beam go
        out together, then the generator's and the critic's calls of all their children (the backend bounds
        the concurrency); when every child stays in the beam whatever its value, the next depth's proposals
        go out with those critic calls. Results and their order are those of a sequential search."""
        beam = [Node(history, None, 0.0)]
        generator = self.planner.generator
        growing = [node for node in beam if not node.ended]
        proposals = await asyncio.gather(*(self.propose(pddl, seen, node.steps) for node in growing))
        ahead: dict[tuple[Step, ...], tuple[Calls, asyncio.Future]] = {}
        try:
            for depth in range(self.planner.depth):
                pairs = [(node, action) for node, actions in zip(growing, proposals, strict=True) for action in actions]
                results = await asyncio.gather(
                    *(generator.predict(self, self.query(pddl, seen, node.steps), a) for node, a in pairs)
                )
                imagined = iter(results)
                children: dict[tuple[Step, ...], Node | Subgoal] = {}  # in the order a sequential search meets them
                for node in beam:
                    if node.ended:
                        children.setdefault(node.steps, node)
                    for action in () if node.ended else proposals[growing.index(node)]:
                        children.setdefault((*node.steps, Step(action, next(imagined))), node.first or action)
                new = [steps for steps, c in children.items() if not isinstance(c, Node)]
                valuing = asyncio.gather(*(self.value(pddl, seen, st) for st in new))
                firsts = {c.first if isinstance(c, Node) else c for c in children.values()}
                if len(firsts) == 1 and None not in firsts and not settled.done():
                    settled.set_result(firsts.pop())
                ahead = {}
                if depth + 1 < self.planner.depth and len(children) <= self.planner.breadth:
                    for steps in children:  # all stay in the beam: their proposals need no values
                        if not (steps and steps[-1].subgoal.action == "Stop"):
                            part = self.using(self.calls.part())
                            ahead[steps] = (part.calls, asyncio.ensure_future(part.propose(pddl, seen, steps)))
                values = dict(zip(new, await valuing, strict=True))
                nodes = [c if isinstance(c, Node) else Node(st, c, values[st]) for st, c in children.items()]
                if not nodes:
                    break
                ranked = sorted(nodes, key=lambda n: -n.value)  # stable: earlier proposals win ties
                trace.append([Candidate([str(s.subgoal) for s in n.steps[len(history) :]], n.value) for n in ranked])
                beam = ranked[: self.planner.breadth]
                if depth + 1 == self.planner.depth:
                    break
                growing = [node for node in beam if not node.ended]
                if ahead:
                    for node in growing:  # their calls listed in the order a sequential search makes them
                        self.calls.attach(ahead[node.steps][0])
                    proposals = [await ahead[node.steps][1] for node in growing]
                else:
                    proposals = await asyncio.gather(*(self.propose(pddl, seen, node.steps) for node in growing))
        finally:  # a search that fails or is cancelled takes its look-ahead calls with it
            for _, task in ahead.values():
                task.cancel()
            await asyncio.gather(*(task for _, task in ahead.values()), return_exceptions=True)
        if not settled.done():
            settled.set_result(beam[0].first if beam and beam[0].first else STOP)
