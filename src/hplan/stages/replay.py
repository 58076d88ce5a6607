"""`hplan replay`: run every episode's expert rollout through the executor and score it with ALFRED's metrics.

`expert` replays the rollout with the instances the expert used (a check of the executor's semantics and
the metrics: every episode should succeed); `expert-types` replays it as type-level sub-goals only, exactly
what a planner can say, so its SR is the ceiling of any planner in this executor; `stop` stops at once, the
trivial baseline (it succeeds only where the world starts solved).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from hplan.alfred.dataset import Episode, Trial
from hplan.alfred.metrics import EpisodeScore, summarize
from hplan.alfred.rollout import STOP, Subgoal
from hplan.artifacts import header, refuse_existing, run_folder, write_json, write_jsonl
from hplan.env import Environment, run_subgoals
from hplan.errors import UsageError
from hplan.stages.pipeline import environment

# Each plan's rollout of a trial.
PLANS: dict[str, Callable[[Trial], tuple[Subgoal, ...]]] = {
    "expert": lambda trial: trial.expert,
    "expert-types": lambda trial: tuple(s.typed() for s in trial.expert),
    "stop": lambda trial: (STOP,),
}


def replay_episode(episode: Episode, env: Environment, plan: str) -> dict[str, Any]:
    """One episode's record: its ids, the rollout, feedback per step, final conditions and budgets."""
    world = env.start(episode)
    subgoals = PLANS[plan](episode.trial)
    steps = [
        {"subgoal": str(g), "success": f.success, "message": f.message, "cause": f.cause, "steps": f.steps}
        for g, f in zip(subgoals, run_subgoals(world, list(subgoals)), strict=False)
    ]
    return {
        "kind": "episode",
        **episode.ids(),
        "plan": plan,
        "steps": steps,
        "goal": world.score().as_dict(),
        "low_steps": world.low_steps,
        "failed_actions": world.fails,
        "end_reason": world.end_reason,
        "expert_len": episode.trial.low_len,
    }


def score(record: dict[str, Any]) -> EpisodeScore:
    g = record["goal"]
    return EpisodeScore(record["task_type"], g["satisfied"], g["total"], record["expert_len"], record["low_steps"])


def failure_causes(records: list[dict[str, Any]]) -> dict[str, int]:
    """Failed sub-goals counted by cause, over all episodes."""
    causes = Counter(s["cause"] for r in records for s in r["steps"] if not s["success"])
    return dict(sorted(causes.items()))


def run_replay(
    cfg: DictConfig,
    episodes: list[Episode],
    plan: str,
    out_dir: Path,
    overwrite: bool = False,
    on_episode: Callable[[dict[str, Any]], None] = lambda record: None,
) -> dict[str, Any]:
    """Replay `episodes`, write episodes.jsonl and metrics.json into `out_dir`, return the metrics. An existing
    `out_dir` is refused before any episode runs (unless `overwrite`)."""
    if plan not in PLANS:
        raise UsageError(f"unknown plan {plan!r}: choose one of {', '.join(PLANS)}")
    refuse_existing(out_dir, overwrite)
    env = environment(cfg)
    records = []
    for episode in episodes:
        records.append(replay_episode(episode, env, plan))
        on_episode(records[-1])
    metrics = {
        "stage": "replay",
        "plan": plan,
        "split": episodes[0].trial.split,
        "executor": dict(cfg.executor),
        **summarize([score(r) for r in records]),
        "failure_causes": failure_causes(records),
        "failed_episodes": sum(1 for r in records if not r["goal"]["success"]),
    }
    with run_folder(out_dir, cfg, overwrite) as tmp:
        write_jsonl(tmp / "episodes.jsonl", [header("replay", cfg, plan=plan, split=metrics["split"]), *records])
        write_json(tmp / "metrics.json", metrics)
    return metrics
