"""Why an episode failed: one category per episode record, computed after the episode from its record and
its goal (the task type and ALFRED's pddl_params). Evaluation may read the ground truth; the planner never
does. Also the Adapter's accuracy per PDDL key against the ground truth.

The category is read from the record's sub-goals in order (its `planning` steps): what the planner tried to
pick up and where it tried to put what it held (its choices, failed or not), and, from the ones that
succeeded, what the agent held, where it put what, what it sliced, and what it switched on or closed with the
object inside; and what the executor reported not found. A type matches a target as ALFRED's goal
conditions match it: the target's name is contained in it (hplan.alfred.goals). This is a reading of the
record, not of the simulator's final state, so it can err where the executor chose another instance than the
one the trace assumes. The rules, first match wins (CATEGORIES says each in a line):

1. errored: the episode's LLM calls failed past the retry budget (no task outcome).
2. success: every goal condition holds.
3. unparsable_replies: a reply that proposes actions (actor or plan) could not be parsed; its fallback is no
   action, which ends the episode with Stop.
4. object_not_found: the executor reported a target type of the task (its object, receptacle, movable
   receptacle, lamp, or the sink basin / microwave / fridge of its state change) not found, and no
   sub-goal on that type ever succeeded.
5. wrong_object: the task's object (for a sliced task, the whole object or a slice) was never picked up, and
   the planner tried to pick up another (the movable receptacle, and for a sliced task a knife, aside), failed
   or not.
6. wrong_receptacle: the planner tried to put the object somewhere other than the task's receptacle (a stack
   task: its movable receptacle) or the sink basin / microwave / fridge of its state change, failed or not,
   and it never got there (or the movable receptacle never reached the task's receptacle).
7. missing_state_change: the object reached its receptacle (look_at: was picked up; stack: the movable one
   reached the task's) but a change the task needs never happened: sliced, cleaned (faucet on with it in the
   sink basin), heated (microwave on with it inside), cooled (fridge closed with it inside), or the lamp
   switched on.
8. second_object_missing: a pick-two task with only one object in its receptacle.
9. failure_budget: the episode ended at the executor's max_fails-th failed action.
10. step_budget: the episode ended with ALFRED's low-level step budget spent.
11. planning_cap: the episode ended at the planner's max_planning_steps.
12. stopped_early: the planner said Stop before the goal held, none of the above explaining it (a needed
    step was never attempted).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from hplan.alfred.goals import targets
from hplan.alfred.pddl import PddlArgs
from hplan.alfred.vocab import KNIVES
from hplan.records import EpisodeRecord

CATEGORIES: dict[str, str] = {
    "success": "every goal condition holds",
    "wrong_object": "the task's object was never picked up, the planner went for another",
    "wrong_receptacle": "the object was meant for another receptacle and never reached the task's",
    "missing_state_change": "the object reached its place without being sliced / cleaned / heated / cooled, or "
    "the lamp was never switched on",
    "object_not_found": "a target type of the task was reported not found and never acted on",
    "second_object_missing": "pick two: only one object in the receptacle",
    "stopped_early": "the planner said Stop with a needed step never attempted",
    "failure_budget": "ended at the max_fails-th failed action",
    "step_budget": "ended with the low-level step budget spent",
    "planning_cap": "ended at the planner's max_planning_steps",
    "unparsable_replies": "an actor or plan reply could not be parsed (its fallback ends the episode)",
    "errored": "LLM calls failed past the retry budget: no task outcome",
}
ENDINGS = {"max_fails": "failure_budget", "max_steps": "step_budget", "planning_cap": "planning_cap"}
PROPOSING_ROLES = ("actor", "plan")
STATE_CHANGE = {  # task type -> (the action that changes the object, the receptacle it must be in)
    "pick_clean_then_place_in_recep": ("ToggleObjectOn", "SinkBasin"),
    "pick_heat_then_place_in_recep": ("ToggleObjectOn", "Microwave"),
    "pick_cool_then_place_in_recep": ("CloseObject", "Fridge"),
}
APPLIANCE = {"SinkBasin": "Faucet", "Microwave": "Microwave", "Fridge": "Fridge"}


def _is(obj_type: str | None, name: str) -> bool:
    """ALFRED's match: the target name is contained in the type (a Pencil is a Pen)."""
    return bool(name) and obj_type is not None and name in obj_type


@dataclass
class Trace:
    """What the sub-goals did, read in order: what the planner went for (attempts, failed or not) and what
    the successful ones changed."""

    tried_pick: list[str] = field(default_factory=list)
    tried_put: list[tuple[str, str]] = field(default_factory=list)  # (what was held, where it was to go)
    picked: list[str] = field(default_factory=list)
    placed: list[tuple[str, str]] = field(default_factory=list)  # (what was held, where it went)
    sliced: bool = False
    changed: bool = False  # the task's clean / heat / cool happened to its object
    lamp_on: bool = False
    acted_on: set[str] = field(default_factory=set)
    not_found: set[str] = field(default_factory=set)


def trace(record: EpisodeRecord, task_type: str, pddl: Mapping[str, Any]) -> Trace:
    """Replay the record's sub-goals on a symbolic hand: what was picked, placed, sliced, changed, switched on."""
    obj = str(pddl["object_target"])
    change = STATE_CHANGE.get(task_type)
    out = Trace()
    held: str | None = None
    where: str | None = None  # the receptacle type the task's object was last put into
    for step in record.planning:
        action, _, target = step.choice.partition(" : ")
        if action == "PickupObject":
            out.tried_pick.append(target)
        elif action == "PutObject" and held is not None:
            out.tried_put.append((held, target))
        if not step.success:
            if step.cause == "not_found":
                out.not_found.add(target)
            continue
        out.acted_on.add(target)
        if action == "PickupObject":
            held = target
            out.picked.append(target)
            if _is(target, obj):
                where = None
        elif action == "PutObject" and held is not None:
            out.placed.append((held, target))
            if _is(held, obj):
                where = target
            held = None
        elif action == "SliceObject" and _is(target, obj):
            out.sliced = True
        if change and where is not None and action == change[0] and _is(where, change[1]):
            out.changed |= target == APPLIANCE[change[1]]
        if action == "ToggleObjectOn" and _is(target, str(pddl["toggle_target"])):
            out.lamp_on = True
    return out


def category(record: EpisodeRecord, task_type: str, pddl: Mapping[str, Any]) -> str:
    """The failure category of one episode record (module docstring: the rules, first match wins)."""
    if record.errored or record.goal is None:
        return "errored"
    if record.goal.success:
        return "success"
    if any(f.role in PROPOSING_ROLES for f in record.parse_failures):
        return "unparsable_replies"
    names = targets(dict(pddl))
    obj, parent, mrecep = str(pddl["object_target"]), names["parent"], names["mrecep"]
    t = trace(record, task_type, pddl)
    change = STATE_CHANGE.get(task_type, ("", ""))[1]
    wanted = [n for n in (obj, parent, mrecep, names["toggle"], change) if n]
    if any(any(_is(seen, n) for n in wanted) and seen not in t.acted_on for seen in t.not_found):
        return "object_not_found"
    if not any(_is(p, obj) for p in t.picked):
        tools = KNIVES if pddl.get("object_sliced") else frozenset()
        others = [p for p in t.tried_pick if p not in tools and not _is(p, mrecep)]
        return "wrong_object" if others else _ending(record)
    # where things must go: the object onto the receptacle, or (stack) into the movable one and that onto it
    legs = [(obj, mrecep), (mrecep, parent)] if mrecep else [(obj, parent)] if parent else []
    done = [any(_is(held, a) and _is(to, b) for held, to in t.placed) for a, b in legs]
    for (a, b), ok in zip(legs, done, strict=True):
        astray = [to for held, to in t.tried_put if _is(held, a) and not _is(to, b) and not _is(to, change)]
        if not ok and astray:
            return "wrong_receptacle"
    if all(done) and (
        (pddl.get("object_sliced") and not t.sliced)
        or (task_type in STATE_CHANGE and not t.changed)
        or (task_type == "look_at_obj_in_light" and not t.lamp_on)
    ):
        return "missing_state_change"
    placed = sum(_is(held, obj) and _is(to, parent) for held, to in t.placed)
    if task_type == "pick_two_obj_and_place" and placed == 1:
        return "second_object_missing"
    return _ending(record)


def _ending(record: EpisodeRecord) -> str:
    """A failure the trace does not explain, named by how the episode ended."""
    return ENDINGS.get(record.end_reason, "stopped_early")


def counts(categories: Sequence[str]) -> dict[str, int]:
    """How many episodes fell in each category, every category listed (in CATEGORIES' order)."""
    seen = Counter(categories)
    return {c: seen.get(c, 0) for c in CATEGORIES}


def adapter_accuracy(records: Sequence[EpisodeRecord], truth: Mapping[str, PddlArgs]) -> dict[str, Any] | None:
    """The share of episodes whose Adapter got each PDDL key right at the first and at the last planning
    step (and every key at once: "all"); None for a planner without an Adapter."""
    pairs = []
    for r in records:
        predictions = [s.adapter.as_dict() for s in r.planning if s.adapter]
        if predictions:
            pairs.append((predictions[0], predictions[-1], truth[r.episode_id].as_dict()))
    if not pairs:
        return None
    out: dict[str, Any] = {"episodes": len(pairs)}
    for when, i in (("first", 0), ("last", 1)):
        rates = {k: sum(p[i].get(k) == gt[k] for *p, gt in pairs) / len(pairs) for k in PddlArgs.keys()}
        rates["all"] = sum(all(p[i].get(k) == gt[k] for k in PddlArgs.keys()) for *p, gt in pairs) / len(pairs)
        out[when] = rates
    return out
