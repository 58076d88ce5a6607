"""The executor's goal-blind instance choice on small constructed rooms: the rules that raise the type-level
ceiling (one receptacle for both objects of a pick-two, looking inside the other cabinets, picking up again
means another one) and the faucet of each basin in a real scene."""

from __future__ import annotations

import math
from pathlib import Path

from hplan.alfred.rollout import Subgoal
from hplan.config import ExecutorConfig
from hplan.sim.executor import Executor, start_episode
from hplan.sim.world import Obj, World, nearest_basin


def obj(oid: str, x: float, z: float, parent: str | None = None, is_open: bool = False) -> Obj:
    return Obj(oid, oid.split("|")[0], x, 0.5, z, x, z, parent=parent, is_open=is_open)


def executor(*objects: Obj, agent: tuple[float, float] = (0.0, 0.0)) -> Executor:
    world = World({o.id: o for o in objects}, *agent)
    return Executor(world, ExecutorConfig(view_radius=3.0))


def steps(ex: Executor, *subgoals: str) -> list:
    return [ex.step(Subgoal.parse(s)) for s in subgoals]


def test_the_second_object_of_a_pick_two_goes_into_the_receptacle_used_for_the_first():
    # Pen 1 by drawer 1, pen 2 by drawer 2: from pen 2, drawer 2 is the nearest closed drawer.
    ex = executor(obj("Drawer|1", 0.0, 0.0), obj("Drawer|2", 2.0, 0.0), obj("Pen|1", 0.2, 0.0), obj("Pen|2", 2.2, 0.0))
    plan = ["PickupObject : Pen", "OpenObject : Drawer", "PutObject : Drawer", "CloseObject : Drawer"]
    feedback = steps(ex, *plan, *plan)
    assert all(f.success for f in feedback)
    assert [f.instance for f in feedback if f.instance.startswith("Drawer")] == ["Drawer|1"] * 6
    assert {p for p in ("Pen|1", "Pen|2") if ex.world.objects[p].parent == "Drawer|1"} == {"Pen|1", "Pen|2"}


def test_a_pickup_after_opening_the_wrong_cabinet_looks_inside_the_others():
    ex = executor(obj("Cabinet|1", 0.5, 0.0), obj("Cabinet|2", 1.5, 0.0), obj("Mug|1", 1.5, 0.0, parent="Cabinet|2"))
    opened, picked, closed = steps(ex, "OpenObject : Cabinet", "PickupObject : Mug", "CloseObject : Cabinet")
    assert opened.instance == "Cabinet|1"  # nearest: the controller cannot see inside
    assert picked.success and ex.world.held == "Mug|1"
    assert picked.steps > 1  # the walk to cabinet 2 and opening it count
    assert closed.instance == "Cabinet|2"  # the one it took the mug from
    assert ex.world.objects["Cabinet|1"].is_open and not ex.world.objects["Cabinet|2"].is_open


def test_a_pickup_with_nothing_just_opened_does_not_open_anything():
    ex = executor(obj("Cabinet|1", 0.5, 0.0), obj("Mug|1", 0.5, 0.0, parent="Cabinet|1"))
    (picked,) = steps(ex, "PickupObject : Mug")
    assert picked.cause == "not_found" and not ex.world.objects["Cabinet|1"].is_open


def test_picking_up_again_after_putting_down_looks_for_another_instance():
    # Pen 2 lies beyond the view radius: only exploring finds it.
    ex = executor(obj("SideTable|1", 0.5, 0.0), obj("Pen|1", 0.2, 0.0), obj("Pen|2", 6.0, 0.0), obj("Desk|1", 6.0, 0.5))
    assert "Pen|2" not in ex.known
    first, _, again = steps(ex, "PickupObject : Pen", "PutObject : SideTable", "PickupObject : Pen")
    assert first.instance == "Pen|1" and again.success and again.instance == "Pen|2"


def test_each_sink_basin_has_the_faucet_nearest_it(valid_unseen, cfg):
    """FloorPlan424 has two basins 0.84 m apart and the trajectories name one faucet: the other basin gets
    its own, and toggling the faucet of the basin used cleans what is in it."""
    episode = next(
        e
        for e in valid_unseen
        if e.trial.scene.floor_plan == "FloorPlan424" and e.trial.task_type == "pick_clean_then_place_in_recep"
    )
    ex = start_episode(episode.trial, Path(cfg.data.root), cfg.executor, episode.id)
    objs = ex.world.objects.values()
    basins = [o for o in objs if o.type == "SinkBasin"]
    faucets = [o for o in objs if o.type == "Faucet"]
    named = next(ex.world.objects[i] for i in episode.trial.scene.mentioned_ids if i.startswith("Faucet"))
    assert len(basins) == 2
    assert {nearest_basin(f, basins).id for f in faucets} == {b.id for b in basins}
    far = max(basins, key=lambda b: math.dist((b.x, b.z), (named.x, named.z)))
    soap = next(o for o in objs if o.type == "SoapBar" and ex.world.hidden(o.id) is None)
    feedback = [
        ex.step(Subgoal("PickupObject", "SoapBar", soap.id)),
        ex.step(Subgoal("PutObject", "SinkBasin", far.id)),
        ex.step(Subgoal("ToggleObjectOn", "Faucet")),
    ]
    assert all(f.success for f in feedback) and soap.id in ex.world.cleaned
