"""The environment interface: what a planner and the stages may know of a benchmark's world.

`Environment.start(episode)` gives the episode's world (`EpisodeEnv`): step a sub-goal, what has been seen,
whether and why it ended, and the goal conditions met. The symbolic executor implements it
(`hplan.sim.environment.SymbolicEnvironment`); a second benchmark would implement it too, and no planner
would change.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from hplan.alfred.dataset import Episode
from hplan.alfred.rollout import Subgoal


class Feedback(Protocol):
    """What the environment says of one sub-goal: whether it succeeded, its message ("OK" or why it failed),
    the failure's cause and the low-level steps it took."""

    success: bool
    message: str
    cause: str
    steps: int


@dataclass(frozen=True)
class GoalScore:
    """The task's goal conditions met at the end of an episode."""

    satisfied: int
    total: int

    @property
    def success(self) -> bool:
        return self.satisfied == self.total

    def as_dict(self) -> dict[str, Any]:
        return {"satisfied": self.satisfied, "total": self.total, "success": self.success}


class EpisodeEnv(Protocol):
    """One episode's world, as a planner may see it."""

    done: bool
    end_reason: str | None  # why the environment ended the episode (Stop, a budget), None while it runs
    low_steps: int
    fails: int

    def step(self, subgoal: Subgoal) -> Feedback: ...

    def seen(self) -> tuple[str, ...]: ...

    def score(self) -> GoalScore: ...


class Environment(Protocol):
    """Starts episodes: the symbolic executor, or a second benchmark's world."""

    def start(self, episode: Episode) -> EpisodeEnv: ...


def run_subgoals(env: EpisodeEnv, subgoals: list[Subgoal]) -> list[Feedback]:
    """Execute `subgoals` in order until the episode ends: the one loop for fixed plans (the pool's expert
    rollouts, replays, relabeled rollouts' checks)."""
    out = []
    for g in subgoals:
        if env.done:
            break
        out.append(env.step(g))
    return out
