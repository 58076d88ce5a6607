"""The world an episode starts in: never solved by the task's own types, the expert's evidence of the start
honoured, and the partial goal conditions at the start only those the data allow.

ALFRED's planner planned every trajectory from an unsolved start, so a start that meets every goal condition
is a reconstruction error, with one exception ALFRED's own scoring makes: its conditions match names as
substrings of objectIds, so a Pencil counts for a Pen and a ToiletPaperHanger for a Toilet. `OwnTypes`
reads a world with those matches left out."""

from __future__ import annotations

from pathlib import Path

import pytest

from hplan.alfred.dataset import Episode, load_trials, parse_trial, trial_path
from hplan.alfred.goals import goal_conditions, targets
from hplan.alfred.vocab import type_of_id
from hplan.sim.executor import start_episode
from hplan.sim.world import Obj, World, build_world
from hplan.stages.replay import run_replay

STATE_TASKS = ("pick_clean_then_place_in_recep", "pick_heat_then_place_in_recep", "pick_cool_then_place_in_recep")


class OwnTypes:
    """`world` without the objects a goal name matches only as part of their id (a Pencil for "Pen")."""

    def __init__(self, world: World, pddl: dict):
        names = [n for n in targets(pddl).values() if n]
        self.world = world
        self.objects: dict[str, Obj] = {
            i: o for i, o in world.objects.items() if o.type in names or not any(n in i for n in names)
        }
        self.held, self.cleaned, self.heated, self.cooled = world.held, world.cleaned, world.heated, world.cooled

    def ancestors(self, oid: str) -> list[str]:
        return [r for r in self.world.ancestors(oid) if r in self.objects]

    def lamp_visible(self, oid: str) -> bool:
        return self.world.lamp_visible(oid)


def start(episode: Episode, cfg) -> World:
    return start_episode(episode.trial, Path(cfg.data.root), cfg.executor, episode.id).world


def solved_at_start(cfg, split: str, own_types: bool) -> list[str]:
    """The trials of `split` (every episode of a trial starts in the same world) that start solved."""
    root = Path(cfg.data.root)
    out = []
    for trial in load_trials(root, cfg.data.split_file, split, Path(cfg.data.cache_dir)).values():
        world = build_world(trial, root)
        s, ts = goal_conditions(trial.task_type, trial.pddl, OwnTypes(world, trial.pddl) if own_types else world)
        if s == ts:
            out.append(trial.task)
    return out


@pytest.mark.parametrize("split", ["valid_seen", "valid_unseen"])
def test_no_valid_episode_starts_solved(split, cfg):
    assert solved_at_start(cfg, split, own_types=False) == []


@pytest.mark.slow
def test_no_train_episode_starts_solved_by_its_own_types(cfg):
    assert solved_at_start(cfg, "train", own_types=True) == []


@pytest.mark.parametrize("split", ["valid_seen", "valid_unseen"])
def test_the_stop_plan_scores_nothing(split, valid_seen, valid_unseen, cfg, tmp_path):
    episodes = {"valid_seen": valid_seen, "valid_unseen": valid_unseen}[split]
    metrics = run_replay(cfg, episodes, "stop", tmp_path / "replay")
    assert metrics["overall"]["episodes"] == len(episodes) and metrics["overall"]["SR"] == 0.0
    assert metrics["failure_causes"] == {}  # Stop itself never fails


def test_what_the_plan_puts_in_place_starts_elsewhere(valid_seen, valid_unseen, cfg):
    """In pick-and-place tasks no object (in movable tasks no movable receptacle) of the task's type starts
    in the parent type: the planner would have had a shorter plan."""
    for e in valid_seen + valid_unseen:
        t = e.trial
        if t.task_type == "pick_and_place_with_movable_recep":
            moved = t.pddl["mrecep_target"]
        elif t.task_type in ("pick_and_place_simple", "pick_two_obj_and_place") and not t.pddl["object_sliced"]:
            moved = t.pddl["object_target"]
        else:
            continue
        world = start(e, cfg)
        for o in world.objects.values():
            if o.type == moved:
                assert t.pddl["parent_target"] not in {world.objects[r].type for r in world.ancestors(o.id)}, e.id


def test_clean_heat_cool_tasks_start_with_at_most_the_object_in_place(valid_seen, valid_unseen, cfg):
    """Nothing is cleaned, heated or cooled at the start, so of the three conditions only "an object in the
    parent" can hold, and it does whenever the expert took its object from the parent type."""
    checked = 0
    for e in valid_seen + valid_unseen:
        t = e.trial
        if t.task_type not in STATE_TASKS or t.pddl["object_sliced"]:
            continue
        s, ts = goal_conditions(t.task_type, t.pddl, start(e, cfg))
        from_parent = any(
            type_of_id(o) == t.pddl["object_target"] and src == t.pddl["parent_target"]
            for o, src in t.scene.pickup_sources
        )
        assert ts == 3 and from_parent <= s <= 1, e.id
        checked += from_parent
    assert checked > 0


def trial_world(alfred_root: Path, split: str, task: str) -> tuple[World, object]:
    trial = parse_trial(trial_path(alfred_root, split, task), split, task)
    return build_world(trial, alfred_root), trial


def test_an_object_the_expert_picks_from_no_receptacle_starts_in_none(alfred_root):
    """The bat leans against a wall 3.6 m from the bed: it was put "on" the bed, solving the task at once."""
    task = "pick_and_place_simple-BaseballBat-None-Bed-308/trial_T20190906_185459_653538"
    world, trial = trial_world(alfred_root, "valid_unseen", task)
    bat = next(s.instance for s in trial.expert if s.action == "PickupObject")
    assert dict(trial.scene.pickup_sources).get(bat) is None
    assert world.objects[bat].parent is None


def test_a_pose_out_of_every_reach_lies_in_no_receptacle(alfred_root):
    """A tomato on the floor (y = 0.13) 0.6 m from a counter top 0.97 m high is not on the counter."""
    task = "pick_cool_then_place_in_recep-Tomato-None-CounterTop-12/trial_T20190909_063754_216554"
    world, _ = trial_world(alfred_root, "valid_seen", task)
    assert world.objects["Tomato|+01.42|+00.13|+02.91"].parent is None


def test_an_object_sliced_where_it_lies_starts_in_what_the_expert_opened_for_it(alfred_root):
    """The expert opens the fridge and slices the potato: it lay inside, though its pose is 0.39 m from the
    fridge's position, beyond the reach measured on the objects the expert takes out of fridges."""
    task = "pick_heat_then_place_in_recep-PotatoSliced-None-Fridge-15/trial_T20190908_123948_977173"
    world, trial = trial_world(alfred_root, "train", task)
    i = next(i for i, s in enumerate(trial.expert) if s.action == "SliceObject")
    assert trial.expert[i - 1].action == "OpenObject"
    potato = world.objects[trial.expert[i].instance]
    assert potato.parent == trial.expert[i - 1].instance
