"""Each failure category on a constructed episode record, and the Adapter's accuracy per PDDL key."""

from __future__ import annotations

import pytest
from conftest import episode_record

from hplan.alfred.pddl import PddlArgs
from hplan.failures import CATEGORIES, adapter_accuracy, category, counts
from hplan.records import ParseFailure, PlanningStep

SIMPLE = {"object_target": "Vase", "parent_target": "CoffeeTable", "toggle_target": "", "mrecep_target": "",
          "object_sliced": False}  # fmt: skip
HEAT_SLICED = {**SIMPLE, "object_target": "Potato", "parent_target": "CounterTop", "object_sliced": True}
STACK = {**SIMPLE, "object_target": "Ladle", "parent_target": "SinkBasin", "mrecep_target": "Pan"}
LOOK = {**SIMPLE, "object_target": "RemoteControl", "parent_target": "", "toggle_target": "FloorLamp"}
TWO = {**SIMPLE, "object_target": "Spoon", "parent_target": "CounterTop"}


def step(choice: str, ok: bool = True, cause: str | None = None, adapter: PddlArgs | None = None) -> PlanningStep:
    why = {"adapter": adapter, "search": []} if adapter else {}
    return PlanningStep(choice=choice, success=ok, feedback="", cause=cause or ("ok" if ok else "blocked"), steps=0,
                        **why)  # fmt: skip


def episode(*steps: PlanningStep, end: str = "stop", success: bool = False, parse_failures=(), **extra):
    return episode_record(
        **{"episode_id": "valid_seen/x/trial_T1/0", **extra},
        planning=list(steps),
        goal=(int(success), 1),
        end_reason=end,
        parse_failures=[ParseFailure(**f) for f in parse_failures],
    )


PICK_VASE = step("PickupObject : Vase")
STOP = step("Stop : NIL")

CASES = {
    "success": ("pick_and_place_simple", SIMPLE, episode(PICK_VASE, step("PutObject : CoffeeTable"), success=True)),
    "errored": ("pick_and_place_simple", SIMPLE, episode_record(errored=True, error="rate limit", goal=None)),
    "unparsable_replies": (
        "pick_and_place_simple",
        SIMPLE,
        episode(STOP, parse_failures=[{"role": "plan", "raw": "I think", "error": "no action"}]),
    ),
    "object_not_found": (
        "pick_and_place_simple",
        SIMPLE,
        episode(*[step("PickupObject : Vase", False, "not_found")] * 10, end="max_fails"),
    ),
    "wrong_object": (
        "pick_and_place_simple",
        SIMPLE,
        episode(step("PickupObject : Bowl"), step("PutObject : CoffeeTable"), STOP),
    ),
    "wrong_receptacle": (
        "pick_and_place_simple",
        SIMPLE,
        episode(PICK_VASE, *[step("PutObject : Cup", False, "cannot_hold")] * 9, end="max_fails"),
    ),
    "missing_state_change": (
        "pick_heat_then_place_in_recep",
        HEAT_SLICED,
        # the whole potato heated and put in place, never sliced
        episode(
            step("PickupObject : Potato"),
            step("OpenObject : Microwave"),
            step("PutObject : Microwave"),
            step("CloseObject : Microwave"),
            step("ToggleObjectOn : Microwave"),
            step("OpenObject : Microwave"),
            step("PickupObject : Potato"),
            step("PutObject : CounterTop"),
            STOP,
        ),  # fmt: skip
    ),
    "second_object_missing": (
        "pick_two_obj_and_place",
        TWO,
        episode(step("PickupObject : Spoon"), step("PutObject : CounterTop"), STOP),
    ),
    "failure_budget": (
        "pick_and_place_simple",
        SIMPLE,
        episode(PICK_VASE, *[step("OpenObject : Drawer", False, "not_openable")] * 9, end="max_fails"),
    ),
    "step_budget": ("pick_and_place_simple", SIMPLE, episode(PICK_VASE, end="max_steps")),
    "planning_cap": ("pick_and_place_simple", SIMPLE, episode(*[step("OpenObject : Drawer")] * 30, end="planning_cap")),
    "stopped_early": ("pick_and_place_simple", SIMPLE, episode(PICK_VASE, STOP)),
}


def test_every_category_has_a_case():
    assert set(CASES) == set(CATEGORIES)


@pytest.mark.parametrize("expected", list(CASES))
def test_category_of_a_constructed_record(expected):
    task_type, pddl, record = CASES[expected]
    assert category(record, task_type, pddl) == expected


@pytest.mark.parametrize(
    ("task_type", "pddl", "steps", "expected"),
    [
        # heat done right up to the place, then stopped short of it: not a wrong receptacle (the microwave is
        # where the state change happens)
        ("pick_heat_then_place_in_recep", {**HEAT_SLICED, "object_sliced": False},
         [step("PickupObject : Potato"), step("PutObject : Microwave"), step("ToggleObjectOn : Microwave"), STOP],
         "stopped_early"),
        # cleaned: faucet on with the object in the basin, then put in place; the goal still fails (e.g. the
        # wrong drawer): nothing in the trace explains it, so how the episode ended names it
        ("pick_clean_then_place_in_recep", {**SIMPLE, "object_target": "ButterKnife", "parent_target": "Drawer"},
         [step("PickupObject : ButterKnife"), step("PutObject : SinkBasin"), step("ToggleObjectOn : Faucet"),
          step("PickupObject : ButterKnife"), step("PutObject : Drawer"), STOP], "stopped_early"),
        # never cleaned: the faucet was switched on with the object elsewhere
        ("pick_clean_then_place_in_recep", {**SIMPLE, "object_target": "ButterKnife", "parent_target": "Drawer"},
         [step("ToggleObjectOn : Faucet"), step("PickupObject : ButterKnife"), step("PutObject : Drawer"), STOP],
         "missing_state_change"),
        # a knife picked up for slicing is not a wrong object; for a task with nothing to slice it is
        ("pick_heat_then_place_in_recep", HEAT_SLICED, [step("PickupObject : Knife"), STOP], "stopped_early"),
        ("pick_and_place_simple", SIMPLE, [step("PickupObject : ButterKnife", False, "blocked")] * 10, "wrong_object"),
        # stack: the ladle went into the pan, the pan onto a counter instead of the sink basin
        ("pick_and_place_with_movable_recep", STACK,
         [step("PickupObject : Ladle"), step("PutObject : Pan"), step("PickupObject : Pan"),
          step("PutObject : CounterTop"), STOP], "wrong_receptacle"),
        # look_at: held the object, never switched the lamp on
        ("look_at_obj_in_light", LOOK, [step("PickupObject : RemoteControl"), STOP], "missing_state_change"),
        # a not-found later resolved is not object_not_found
        ("pick_and_place_simple", SIMPLE,
         [step("PickupObject : Vase", False, "not_found"), PICK_VASE, STOP], "stopped_early"),
        # an unparsable critic reply has a harmless fallback: the trace decides
        ("pick_and_place_simple", SIMPLE, [PICK_VASE, STOP], "stopped_early"),
    ],
)  # fmt: skip
def test_rules_that_need_the_task_to_tell(task_type, pddl, steps, expected):
    record = episode(*steps, parse_failures=[{"role": "critic", "raw": "?", "error": "no value"}])
    assert category(record, task_type, pddl) == expected


def test_counts_list_every_category_in_order():
    out = counts(["success", "wrong_object", "success"])
    assert list(out) == list(CATEGORIES) and out["success"] == 2 and out["wrong_object"] == 1 and out["errored"] == 0


def test_adapter_accuracy_per_key_at_the_first_and_last_planning_step():
    truth = PddlArgs(object_target="Vase", parent_target="CoffeeTable")
    wrong = PddlArgs(object_target="Bowl", parent_target="CoffeeTable")
    right = truth
    records = [
        episode(step("PickupObject : Bowl", adapter=wrong), step("Stop : NIL", adapter=right), episode_id="a"),
        episode(step("PickupObject : Vase", adapter=right), step("Stop : NIL", adapter=right), episode_id="b"),
        episode(step("PickupObject : Vase"), episode_id="c"),  # no Adapter: left out
    ]
    out = adapter_accuracy(records, {"a": truth, "b": truth, "c": truth})
    assert out["episodes"] == 2
    assert out["first"]["object_target"] == 0.5 and out["last"]["object_target"] == 1.0
    assert out["first"]["parent_target"] == 1.0 and out["first"]["all"] == 0.5 and out["last"]["all"] == 1.0
    assert adapter_accuracy(records[2:], {"c": truth}) is None
