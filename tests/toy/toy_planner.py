"""A toy planner, kept as a test fixture (not shipped): it picks up the first object it sees that it can
pick up, then stops. It shows that a new planner is one class and one YAML (conf/planner/toy.yaml)."""

from __future__ import annotations

from dataclasses import dataclass

from hplan.alfred.dataset import Episode
from hplan.alfred.rollout import STOP, Subgoal
from hplan.alfred.vocab import PICKUPABLE
from hplan.planner.base import Context, Planner, Rollout


@dataclass(frozen=True)
class PickFirstPlanner(Planner):
    name: str = "toy"
    uses_examples = False

    async def run(self, episode: Episode, rollout: Rollout, ctx: Context) -> None:
        first = next((t for t in rollout.env.seen() if t in PICKUPABLE), None)
        if first is not None:
            rollout.execute(Subgoal("PickupObject", first))
        if not rollout.env.done:
            rollout.execute(STOP)
