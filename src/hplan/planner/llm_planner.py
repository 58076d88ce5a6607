"""LLM-Planner (Song et al.), the paper's few-shot baseline: a whole plan from K ground-truth examples,
re-planned after a failed sub-goal; `replan: false` is the open-loop baseline, `step_instructions: true`
the "low inst." rows (the annotation's step-by-step instructions in every transcript)."""

from __future__ import annotations

from dataclasses import dataclass

from hplan.alfred.dataset import Episode
from hplan.alfred.rollout import STOP, Subgoal
from hplan.config import AT_LEAST_ONE, check_field
from hplan.llm.client import Calls
from hplan.planner.base import Context, Planner, Rollout, legal
from hplan.planner.prompt import Prompt, Sample, parse_actions


@dataclass(frozen=True)
class LLMPlanner(Planner):
    name: str = "llm_planner"
    replan: bool = True  # re-plan after a failed sub-goal (false: open loop)
    step_instructions: bool = False  # give it the annotation's step-by-step instructions
    k_actor: int = 9
    max_planning_steps: int = 30

    def __post_init__(self) -> None:
        check_field("planner.k_actor", self.k_actor, int, AT_LEAST_ONE)
        check_field("planner.max_planning_steps", self.max_planning_steps, int, AT_LEAST_ONE)

    async def run(self, episode: Episode, rollout: Rollout, ctx: Context) -> Calls:
        assert ctx.llm is not None and ctx.library is not None
        calls = Calls(ctx.llm)
        examples = ctx.library.gt.nearest(episode.task_desc, self.k_actor)
        queue: list[Subgoal] = []
        for _ in range(self.max_planning_steps):
            if not queue:
                if rollout.records and not self.replan:
                    queue = [STOP]
                else:
                    seen = rollout.env.seen()
                    query = Sample(episode.task_desc, seen, None, rollout.history, instructions=episode.high_descs)
                    prompt = Prompt("plan", examples, query, knowledge=False, instructions=self.step_instructions)
                    queue = [legal(ctx.mapper, g, seen) for g in await calls.ask(prompt, parse_actions, [STOP])]
            action = queue.pop(0)
            step = rollout.execute(action, plan=[str(g) for g in [action, *queue]], requests=calls.take_requests())
            if rollout.env.done:
                break
            if not step.ok and self.replan:
                queue = []
        return calls
