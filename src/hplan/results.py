"""A run's results as data: pandas frames read from its folder through the typed records (hplan.records).

`load(run_dir)`: one row per episode, the latest record of each (a rerun of an errored episode supersedes
it), in the order the run first recorded them. Columns (stable: reports and tables build on them):

- ids: `episode_id`, `task`, `trial_id`, `repeat_idx` (the annotation), `scene`, `split`, `task_type`, `planner`
- outcome: `errored` (bool: the LLM calls failed past their retries, no outcome), `error` (its message, ""
  otherwise), `success` (bool), `gc_satisfied`, `gc_total` (goal conditions), `gc` (their fraction),
  `end_reason` (stop, max_fails, max_steps, planning_cap), `failure` (the failure category hplan.failures
  assigned, from metrics.json's `failure_of`; None where the run's metrics.json has none)
- effort: `planning_steps`, `subgoals` (executed sub-goals, Stop left out, as metrics.json's sub-goal length
  counts them), `expert_len` (the expert's low-level actions, ALFRED's path-length weight L), `low_steps`,
  `failed_actions`
- LLM use: `llm_calls` (all roles), `prompt_tokens`, `completion_tokens`, `cost_usd`, `parse_failures` (count)

An errored episode has its ids, `errored`, `error` and `failure` ("errored") only: NA (None) elsewhere.

`load_steps(run_dir)`: one row per planning step of the episodes `load` keeps (errored ones have none):
`episode_id`, `step` (0, 1, ...), `adapter` (the Adapter's prediction as a dict of PDDL arguments, None
without one), `search` (the beam search's rollouts: per depth a list of {"rollout": [sub-goals], "value": v},
ranked best first; None for a planner without one), `plan` (the LLM-Planner's plan from this step on, None
for others), `choice` (the executed sub-goal), `success`, `feedback` (the executor's message), `cause` (why it
failed, "" when it did not), `low_steps` (the steps it took), `requests` (the response-cache keys of the
step's LLM calls; empty where none were recorded).

Both refuse a folder that is no eval run and an artifact of a newer schema_version (upgrade hplan)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from hplan.artifacts import read_json, read_jsonl
from hplan.errors import UsageError
from hplan.records import EpisodeRecord, Header, parse

COLUMNS = (
    "episode_id", "task", "trial_id", "repeat_idx", "scene", "split", "task_type", "planner",
    "errored", "error", "success", "gc_satisfied", "gc_total", "gc", "end_reason", "failure",
    "planning_steps", "subgoals", "expert_len", "low_steps", "failed_actions",
    "llm_calls", "prompt_tokens", "completion_tokens", "cost_usd", "parse_failures",
)  # fmt: skip
STEP_COLUMNS = (
    "episode_id", "step", "adapter", "search", "plan", "choice", "success", "feedback", "cause", "low_steps",
    "requests",
)  # fmt: skip
_INTS = ("gc_satisfied", "gc_total", "planning_steps", "subgoals", "low_steps", "failed_actions", "llm_calls",
         "prompt_tokens", "completion_tokens", "parse_failures")  # fmt: skip


def _row(r: EpisodeRecord, failure: str | None) -> dict[str, Any]:
    row: dict[str, Any] = {**r.ids(), "planner": r.planner or None, "errored": r.errored, "error": r.error}
    row["failure"] = failure
    if r.errored or r.goal is None:
        return row
    return {
        **row,
        "expert_len": r.expert_len,
        "success": r.goal.success,
        "gc_satisfied": r.goal.satisfied,
        "gc_total": r.goal.total,
        "gc": r.goal.satisfied / r.goal.total if r.goal.total else None,
        "end_reason": r.end_reason,
        "planning_steps": len(r.planning),
        "subgoals": r.subgoals,
        "low_steps": r.low_steps,
        "failed_actions": r.failed_actions,
        "llm_calls": r.llm.total_calls,
        "prompt_tokens": r.llm.prompt_tokens,
        "completion_tokens": r.llm.completion_tokens,
        "cost_usd": r.llm.cost_usd,
        "parse_failures": len(r.parse_failures),
    }


def frame(records: Iterable[EpisodeRecord], failure_of: Mapping[str, str] | None = None) -> pd.DataFrame:
    """The episode frame (`load`'s columns) of records in memory; `failure_of`: episode id -> category."""
    rows = [_row(r, (failure_of or {}).get(r.episode_id)) for r in records]
    df = pd.DataFrame(rows, columns=list(COLUMNS))
    df = df.astype({c: "Int64" for c in _INTS} | {"success": "boolean", "errored": bool, "expert_len": "Int64"})
    return df.astype({"gc": "Float64", "cost_usd": "Float64"})


def episode_records(run_dir: Path | str) -> tuple[Header, list[EpisodeRecord]]:
    """The header of an eval run folder's episodes.jsonl and the latest record of each episode."""
    path = Path(run_dir) / "episodes.jsonl"
    if not path.is_file():
        raise UsageError(
            f"{run_dir} is not a run folder (it has no episodes.jsonl): name a folder `hplan eval` wrote, "
            "e.g. runs/eval/offline/seed0/hindsight-valid_seen"
        )
    head, *rows = read_jsonl(path, "hplan eval")
    if head.get("stage") != "eval":
        raise UsageError(f"{path} holds the {head.get('stage')} stage, not an eval: name an eval run folder")
    return parse(Header.from_dict, [head], path)[0], list(latest(parse(EpisodeRecord.from_dict, rows, path)).values())


def latest(records: Iterable[EpisodeRecord]) -> dict[str, EpisodeRecord]:
    """The last record of each episode (a rerun of an errored episode supersedes it), in first-seen order."""
    return {r.episode_id: r for r in records}


def failure_of(run_dir: Path | str) -> dict[str, str] | None:
    """Each episode's failure category, from the run's metrics.json (None where it has none)."""
    metrics_path = Path(run_dir) / "metrics.json"
    return read_json(metrics_path, "hplan eval").get("failure_of") if metrics_path.is_file() else None


def load(run_dir: Path | str) -> pd.DataFrame:
    """One row per episode of an eval run folder (module docstring: the columns)."""
    _, records = episode_records(run_dir)
    return frame(records, failure_of(run_dir))


def steps(records: Iterable[EpisodeRecord]) -> pd.DataFrame:
    """The planning-step frame (`load_steps`'s columns) of records in memory."""
    rows = [
        {
            "episode_id": r.episode_id,
            "step": i,
            "adapter": s.adapter.as_dict() if s.adapter else None,
            "search": None if s.search is None else [[c.as_dict() for c in depth] for depth in s.search],
            "plan": s.plan,
            "choice": s.choice,
            "success": s.success,
            "feedback": s.feedback,
            "cause": s.cause,
            "low_steps": s.steps,
            "requests": list(s.requests),
        }
        for r in records
        for i, s in enumerate(r.planning)
    ]
    return pd.DataFrame(rows, columns=list(STEP_COLUMNS)).astype({"step": int, "low_steps": int, "success": bool})


def load_steps(run_dir: Path | str) -> pd.DataFrame:
    """One row per planning step of an eval run folder's episodes (module docstring: the columns)."""
    return steps(episode_records(run_dir)[1])
