"""Sub-goals and the expert's interaction-only rollout in the paper's format (`PickupObject : Apple`)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

from hplan.alfred.vocab import ACTIONS, INTERACTIONS, type_of_id

NIL = "NIL"


@dataclass(frozen=True)
class Subgoal:
    """One high-level step: an action type and an object type; `instance` (an ALFRED objectId) is set
    only by replay of the expert, which names the exact object the expert used."""

    action: str
    target: str = NIL
    instance: str | None = None

    def __str__(self) -> str:
        return f"{self.action} : {self.target}"

    @classmethod
    @lru_cache(maxsize=4096)
    def parse(cls, text: str) -> Subgoal:
        """`"PickupObject : Apple"` -> Subgoal; raises ValueError on anything else (memoised: a run's
        transcripts name the same few sub-goals again and again)."""
        action, sep, target = (part.strip() for part in text.partition(":"))
        if not sep or action not in ACTIONS or not target:
            raise ValueError(f"not a sub-goal: {text!r} (expected '<Action> : <ObjectType>')")
        return cls(action, target)

    def typed(self) -> Subgoal:
        """The same step without the instance: what a planner can say."""
        return Subgoal(self.action, self.target)


STOP = Subgoal("Stop", NIL)


def belief(steps: Iterable[tuple[Subgoal, bool]]) -> tuple[str | None, tuple[str, ...]]:
    """What is held and which receptacles are open after these (sub-goal, succeeded) steps, from the
    feedback alone: what a planner (or a reader of its transcript) can know without seeing the world."""
    held: str | None = None
    open_: list[str] = []
    for g, ok in steps:
        if not ok:
            continue
        if g.action == "PickupObject":
            held = g.target
        elif g.action == "PutObject":
            held = None
        elif g.action == "OpenObject" and g.target not in open_:
            open_.append(g.target)
        elif g.action == "CloseObject" and g.target in open_:
            open_.remove(g.target)
    return held, tuple(open_)


def expert_rollout(low_actions: list[dict]) -> list[Subgoal]:
    """ALFRED's expert low-level plan -> interactions with their instances, then Stop.

    Navigation is dropped; a PutObject targets its receptacle (`receptacleObjectId`), anything else its
    `objectId`; ids are normalised to types (`Sink|…|SinkBasin` -> SinkBasin)."""
    out: list[Subgoal] = []
    for step in low_actions:
        api = step["api_action"]
        if api["action"] not in INTERACTIONS:
            continue
        object_id = api["receptacleObjectId"] if api["action"] == "PutObject" else api["objectId"]
        out.append(Subgoal(api["action"], type_of_id(object_id), object_id))
    out.append(STOP)
    return out
