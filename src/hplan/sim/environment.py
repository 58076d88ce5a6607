"""The symbolic executor behind the environment interface (`hplan.env`), scored by ALFRED's goal conditions."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hplan.alfred.dataset import Episode
from hplan.alfred.goals import goal_conditions
from hplan.alfred.rollout import Subgoal
from hplan.config import ExecutorConfig
from hplan.env import GoalScore
from hplan.sim.executor import Executor, Feedback, start_episode


class SymbolicEpisode:
    """One episode's world in the symbolic executor."""

    def __init__(self, episode: Episode, executor: Executor):
        self.episode = episode
        self.executor = executor

    def step(self, subgoal: Subgoal) -> Feedback:
        return self.executor.step(subgoal)

    def seen(self) -> tuple[str, ...]:
        return tuple(self.executor.seen_types())

    @property
    def done(self) -> bool:
        return self.executor.done

    @property
    def end_reason(self) -> str | None:
        return self.executor.end_reason

    @property
    def low_steps(self) -> int:
        return self.executor.steps

    @property
    def fails(self) -> int:
        return self.executor.fails

    def score(self) -> GoalScore:
        trial = self.episode.trial
        return GoalScore(*goal_conditions(trial.task_type, trial.pddl, self.executor.world))


class SymbolicEnvironment:
    """ALFRED's scenes rebuilt from the trajectories and layouts under `root`, run by the executor."""

    def __init__(self, root: str | Path, executor: ExecutorConfig | Mapping[str, Any]):
        self.root = Path(root)
        self.executor = executor if isinstance(executor, ExecutorConfig) else ExecutorConfig(**executor)

    def start(self, episode: Episode) -> SymbolicEpisode:
        return SymbolicEpisode(episode, start_episode(episode.trial, self.root, self.executor, episode.id))
