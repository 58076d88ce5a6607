"""The records hplan's stages write and read: one typed definition each, converted to and from the JSON
that the artifacts hold (`to_dict` / `from_dict`), so that no layer reads another's records by key.

- `Header`: the first line of every JSONL artifact (what made it; hplan.artifacts).
- `EpisodeRecord`: one episode of an eval (episodes.jsonl) or a collection (rollouts.jsonl), with its
  `PlanningStep`s; an episode whose LLM calls failed past their retries is its errored form (ids and error).
- `PoolSample`: a ground-truth sample of the few-shot pool (`hplan pool`).
- `ActorSample` and `CriticSample`: the hindsight samples of one pool task (`hplan relabel`).
- `Metrics` (an eval's metrics.json) and `Manifest` (its manifest.json: what varies between runs).

Versions. Every artifact line and JSON file carries `schema_version`, one integer for all of hplan's
artifacts: SCHEMA_VERSION, raised when a record's fields change meaning or shape. A reader refuses an artifact
of a newer version (`check_version`: upgrade hplan to read it). An artifact without one was written before
hplan recorded versions; its fields are version 1's, so it reads as version 1.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

from hplan import __version__
from hplan.alfred.pddl import PddlArgs
from hplan.env import GoalScore
from hplan.errors import UsageError

T = TypeVar("T")
SCHEMA_VERSION = 1
UNVERSIONED = 1  # the version of an artifact written before hplan recorded one: the same fields as version 1


def check_version(payload: Mapping[str, Any], source: Path | str) -> None:
    """Refuse a record (from the file `source`) that a newer hplan wrote: its fields may mean other things."""
    version = payload.get("schema_version", UNVERSIONED)
    if not isinstance(version, int) or version > SCHEMA_VERSION:
        raise UsageError(
            f"{source} was written with schema_version {version}, newer than this hplan {__version__} reads "
            f"(up to {SCHEMA_VERSION}): upgrade hplan to read it"
        )


def parse(make: Callable[[Mapping[str, Any]], T], rows: Iterable[Mapping[str, Any]], source: Path | str) -> list[T]:
    """`rows` (read from `source`) as typed records; one that lacks a field, or has one this hplan does not
    know, is refused naming the file."""
    try:
        return [make(r) for r in rows]
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(
            f"{source} holds a record this hplan cannot read ({type(exc).__name__}: {exc}): rerun the stage that "
            "wrote it, or read it with the hplan that wrote it"
        ) from None


def _goal(d: Mapping[str, Any]) -> GoalScore:
    return GoalScore(d["satisfied"], d["total"])


@dataclass(frozen=True)
class Usage:
    """An episode's (or a relabeling's) LLM use: calls per role, tokens, and the cost of its calls."""

    calls: dict[str, int] = field(default_factory=dict)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0

    @property
    def total_calls(self) -> int:
        return sum(self.calls.values())


@dataclass(frozen=True)
class ParseFailure:
    """A reply no parser of its role accepted: the role, its raw text and why."""

    role: str
    raw: str
    error: str


@dataclass(frozen=True)
class Candidate:
    """One rollout the beam search imagined at a depth (the sub-goals after the executed ones) and its value."""

    rollout: list[str]
    value: float

    def as_dict(self) -> dict[str, Any]:
        return {"rollout": self.rollout, "value": self.value}  # not dataclasses.asdict: its deep copy is slow


@dataclass(frozen=True, kw_only=True)
class PlanningStep:
    """One planning step: what the planner decided and why, then what the environment did with its choice.

    `adapter` and `search` are the beam search's (written together; `adapter` null without an Adapter), `plan`
    the LLM-Planner's (its chosen sub-goal, then the rest of its plan), `requests` the response-cache keys of the
    step's LLM calls; a field a planner does not use is left out of the JSON."""

    choice: str
    success: bool
    feedback: str
    cause: str
    steps: int  # low-level steps the sub-goal took
    adapter: PddlArgs | None = None
    search: list[list[Candidate]] | None = None  # per depth, ranked best first
    plan: list[str] | None = None
    requests: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {k: getattr(self, k) for k in ("choice", "success", "feedback", "cause", "steps")}
        if self.search is not None:
            out["adapter"] = self.adapter.as_dict() if self.adapter else None
            out["search"] = [[c.as_dict() for c in depth] for depth in self.search]
        if self.plan is not None:
            out["plan"] = list(self.plan)
        if self.requests:
            out["requests"] = list(self.requests)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PlanningStep:
        search = d.get("search")
        return cls(
            **{k: d[k] for k in ("choice", "success", "feedback", "cause", "steps")},
            adapter=PddlArgs(**d["adapter"]) if d.get("adapter") else None,
            search=None if search is None else [[Candidate(**c) for c in depth] for depth in search],
            plan=d.get("plan"),
            requests=list(d.get("requests", [])),
        )


@dataclass(frozen=True, kw_only=True)
class Ids:
    """The identifying fields every record of an episode carries (hplan.alfred.dataset.Episode.ids)."""

    episode_id: str
    split: str
    task: str
    trial_id: str
    repeat_idx: int
    scene: str
    task_type: str

    def ids(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(Ids)}


def _ids(d: Mapping[str, Any]) -> dict[str, Any]:
    return {f.name: d[f.name] for f in fields(Ids)}


@dataclass(frozen=True, kw_only=True)
class EpisodeRecord(Ids):
    """One episode as episodes.jsonl (or rollouts.jsonl) holds it. Errored (`errored`, with its `error`): the
    LLM calls failed past their retries, so it has no outcome and only its ids are kept."""

    planner: str = ""
    planning: list[PlanningStep] = field(default_factory=list)
    executed: list[str] = field(default_factory=list)
    goal: GoalScore | None = None  # None when errored
    low_steps: int = 0
    failed_actions: int = 0
    end_reason: str = ""
    expert_len: int = 0  # L: the expert's low-level actions, ALFRED's path-length weight
    llm: Usage = field(default_factory=Usage)
    parse_failures: list[ParseFailure] = field(default_factory=list)
    errored: bool = False
    error: str = ""
    schema_version: int = SCHEMA_VERSION

    @property
    def subgoals(self) -> int:
        """The executed sub-goals, Stop left out (metrics.json's sub-goal length)."""
        return sum(1 for g in self.executed if not g.startswith("Stop"))

    def to_dict(self) -> dict[str, Any]:
        head = {"kind": "episode", **self.ids()}
        if self.errored:
            return {**head, "errored": True, "error": self.error, "schema_version": self.schema_version}
        assert self.goal is not None, "an episode with an outcome has a goal score"
        return {
            **head,
            "planner": self.planner,
            "planning": [s.to_dict() for s in self.planning],
            "executed": list(self.executed),
            "goal": self.goal.as_dict(),
            "low_steps": self.low_steps,
            "failed_actions": self.failed_actions,
            "end_reason": self.end_reason,
            "expert_len": self.expert_len,
            "llm": asdict(self.llm),
            "parse_failures": [asdict(f) for f in self.parse_failures],
            "schema_version": self.schema_version,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeRecord:
        version = d.get("schema_version", UNVERSIONED)
        if d.get("errored"):
            return cls(**_ids(d), errored=True, error=d.get("error", ""), schema_version=version)
        return cls(
            **_ids(d),
            planner=d["planner"],
            planning=[PlanningStep.from_dict(s) for s in d["planning"]],
            executed=list(d["executed"]),
            goal=_goal(d["goal"]),
            low_steps=d["low_steps"],
            failed_actions=d["failed_actions"],
            end_reason=d["end_reason"],
            expert_len=d["expert_len"],
            llm=Usage(**d["llm"]),
            parse_failures=[ParseFailure(**f) for f in d["parse_failures"]],
            schema_version=version,
        )


@dataclass(frozen=True)
class SampleStep:
    """One sub-goal of an in-context example's rollout and the feedback shown after it."""

    subgoal: str
    feedback: str


@dataclass(frozen=True, kw_only=True)
class PoolSample(Ids):
    """A ground-truth sample of the few-shot pool: the instruction, the task renamed from its PDDL arguments,
    the arguments, the objects seen while the expert did it, and the expert's rollout with its feedback."""

    task_desc: str
    high_descs: list[str]
    task_renamed: str
    pddl: PddlArgs
    seen: list[str]
    steps: list[SampleStep]
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "sample", "source": "gt", **asdict(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PoolSample:
        return cls(
            **_ids(d),
            task_desc=d["task_desc"],
            high_descs=list(d["high_descs"]),
            task_renamed=d["task_renamed"],
            pddl=PddlArgs(**d["pddl"]),
            seen=list(d["seen"]),
            steps=[SampleStep(**s) for s in d["steps"]],
            schema_version=d.get("schema_version", UNVERSIONED),
        )


@dataclass(frozen=True, kw_only=True)
class _Hindsight(Ids):
    """What both hindsight samples of a pool task carry: the collected rollout's steps and its task renamed."""

    id: str  # the artifact's key: the episode id with #hindsight or #critic
    task_desc: str
    task_renamed: str
    pddl: PddlArgs
    seen: list[str]
    rollout_success: bool  # whether the collected rollout had finished the task
    steps: list[SampleStep]
    schema_version: int = SCHEMA_VERSION

    @staticmethod
    def _common(d: Mapping[str, Any]) -> dict[str, Any]:
        return {
            **_ids(d),
            "id": d["id"],
            "task_desc": d["task_desc"],
            "task_renamed": d["task_renamed"],
            "pddl": PddlArgs(**d["pddl"]),
            "seen": list(d["seen"]),
            "rollout_success": d["rollout_success"],
            "steps": [SampleStep(**s) for s in d["steps"]],
            "schema_version": d.get("schema_version", UNVERSIONED),
        }


@dataclass(frozen=True, kw_only=True)
class ActorSample(_Hindsight):
    """The hindsight actor sample: the collected rollout with the relabeled completion appended (its steps),
    the Think that led to it, and whether replaying the whole in the environment finishes the task."""

    think: str
    completion: list[str]
    check: GoalScore
    llm: Usage
    parse_failures: list[ParseFailure]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "hindsight", "source": "hindsight", **asdict(self), "check": self.check.as_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActorSample:
        return cls(
            **cls._common(d),
            think=d["think"],
            completion=list(d["completion"]),
            check=_goal(d["check"]),
            llm=Usage(**d["llm"]),
            parse_failures=[ParseFailure(**f) for f in d["parse_failures"]],
        )


@dataclass(frozen=True, kw_only=True)
class CriticSample(_Hindsight):
    """The hindsight critic sample: the collected rollout and the critic the relabeling wrote for it."""

    critic: str

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "critic", "source": "hindsight", **asdict(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CriticSample:
        return cls(**cls._common(d), critic=d["critic"])


HindsightSample = ActorSample | CriticSample


def hindsight_sample(d: Mapping[str, Any]) -> HindsightSample:
    """A hindsight pool record as its type (by its `kind`)."""
    return {"hindsight": ActorSample, "critic": CriticSample}[d["kind"]].from_dict(d)


@dataclass(frozen=True, kw_only=True)
class Header:
    """The first record of every JSONL artifact: what made it (the config and its hash, the commit, the version),
    and, once counted, how many distinct records by `key` the finished artifact holds. `split`, `planner` and
    `plan` are those of the stages that have one (eval, replay); a field left None is left out of the JSON."""

    stage: str
    config_hash: str = "unknown"  # "unknown": not recorded by whatever wrote it
    config: dict[str, Any] | None = None  # the hashed config itself, so that a refusal names the keys that differ
    git_commit: str = "unknown"
    hplan_version: str = "unknown"
    split: str | None = None
    planner: str | None = None
    plan: str | None = None
    expected: int | None = None
    key: str | None = None
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "header", **{k: v for k, v in asdict(self).items() if v is not None}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Header:
        return cls(**{k: v for k, v in d.items() if k != "kind"})


@dataclass(frozen=True, kw_only=True)
class Metrics:
    """An eval's metrics.json: what ran (stage, split, planner, LLM, executor), ALFRED's metrics overall and per
    task type, the evidence blocks (hplan.evidence), the LLM use, and the header's config hash and commit.
    Byte-identical across reruns of one config: what varies goes to the Manifest."""

    stage: str
    split: str
    planner: str
    episodes: int  # the episodes with an outcome (errored ones left out)
    llm: dict[str, Any]  # backend, model, description
    executor: dict[str, Any]
    overall: dict[str, Any]
    by_task_type: dict[str, dict[str, Any]]
    ci: dict[str, Any]
    split_episodes: int
    failures: dict[str, int]
    failure_of: dict[str, str]
    adapter_accuracy: dict[str, Any] | None
    subgoal_length: dict[str, float]
    llm_calls: dict[str, Any]
    tokens: dict[str, int]
    cost_usd: float
    parse_failures: int
    end_reasons: dict[str, int]
    errored: int
    errored_episodes: list[str]
    git_commit: str
    config_hash: str
    llm_faults: dict[str, int] = field(default_factory=dict)  # what the LLM layer absorbed: retries, failed calls
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Metrics:
        return cls(**d)


@dataclass(frozen=True, kw_only=True)
class Manifest:
    """An eval's manifest.json: what varies between runs of one config, kept out of metrics.json: when, how
    long, at which commit and whether the tree had uncommitted changes (`git_dirty`, None outside git), what
    the response cache saved and what this run paid; a merged run says how many shards it joined instead."""

    created: str
    wall_s: float
    git_commit: str
    git_dirty: bool | None
    cache: dict[str, int] | None = None
    paid_usd: float | None = None
    answered_calls: int | None = None
    merged_shards: int | None = None
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        keep = {"git_dirty"}  # None there says: not a git checkout
        return {k: v for k, v in asdict(self).items() if v is not None or k in keep}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Manifest:
        return cls(**{"git_commit": "unknown", "git_dirty": None, **d})
