"""The oracle: the expert's rollout as type-level sub-goals, the executor choosing the instances. The
ceiling of any planner with this executor (it equals `hplan replay --plan expert-types`)."""

from __future__ import annotations

from dataclasses import dataclass

from hplan.alfred.dataset import Episode
from hplan.planner.base import Context, Planner, Rollout


@dataclass(frozen=True)
class OraclePlanner(Planner):
    name: str = "oracle"
    uses_examples = False

    async def run(self, episode: Episode, rollout: Rollout, ctx: Context) -> None:
        for g in episode.trial.expert:
            if rollout.env.done:
                break
            rollout.execute(g.typed())
