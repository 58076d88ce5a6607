"""The symbolic world: object instances, what contains what, and the three state sets ALFRED records.

Built from a trial's `scene` and the scene layouts (see `build_world`). Containment is a tree: every object
has at most one direct parent; "in R" (THOR's receptacleObjectIds, parentReceptacles) is read transitively,
so an apple in a bowl on a counter is on the counter too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

from hplan.alfred.dataset import Trial, read_layout
from hplan.alfred.vocab import (
    MOVABLE_RECEPTACLES,
    OPENABLE,
    PICKUPABLE,
    RECEPTACLES,
    STARTS_OPEN,
    TOGGLEABLE,
    accepts,
    type_of_id,
)

# Where an object can lie in or on a fixed receptacle of each type, from the receptacle's position (its
# objectId): (greatest horizontal distance, lowest and highest height above it), metres. Measured on the
# expert's first pickups of all splits, each pose against the nearest instance of its recorded source type:
# each bound holds 95 % of them, widened by a tenth horizontally and 5 cm up and down (types with under 20
# pickups use DEFAULT_REACH). Placed by this rule alone, 83 % of the picked objects land in their recorded
# source type or, having none, in nothing (68 % with the former rule: an openable within 0.2 m, else the
# nearest compatible surface at any distance or height). A pose within no reach lies on nothing ALFRED
# counts as a receptacle (the floor, a sink's rim, a stand).
REACH: dict[str, tuple[float, float, float]] = {
    "ArmChair": (0.47, 0.24, 0.73),
    "BathtubBasin": (1.11, -0.49, 0.83),
    "Bed": (1.05, 0.38, 0.85),
    "Cabinet": (0.59, -0.55, -0.12),
    "CoffeeMachine": (0.28, -0.01, 0.13),
    "CoffeeTable": (0.58, 0.23, 0.66),
    "CounterTop": (2.24, -0.09, 0.25),
    "Desk": (1.00, -0.05, 1.03),
    "DiningTable": (0.82, -0.07, 1.08),
    "Drawer": (0.40, -0.13, 0.04),
    "Dresser": (0.80, 0.22, 1.28),
    "Fridge": (0.35, 0.30, 1.57),
    "GarbageCan": (0.15, -0.02, 0.29),
    "Microwave": (0.23, 0.05, 0.22),
    "Shelf": (0.79, -0.16, 0.20),
    "SideTable": (0.49, -0.08, 0.93),
    "SinkBasin": (0.49, -0.25, 0.11),
    "Sofa": (0.98, 0.28, 0.80),
    "StoveBurner": (0.50, -0.05, 0.08),
    "Toilet": (0.54, 0.90, 1.11),
}
DEFAULT_REACH = (0.5, -0.25, 1.25)
# A pose this close horizontally to a movable receptacle's pose and above it is inside it (pre-stacked).
IN_MOVABLE_XZ_M = 0.12


@dataclass
class Obj:
    id: str
    type: str
    x: float
    y: float
    z: float
    stand_x: float  # where the agent stands to interact with it
    stand_z: float
    parent: str | None = None
    is_open: bool = False
    is_on: bool = False
    located: bool = True  # False: the layout lists the type, but no file gives its position

    @property
    def pickupable(self) -> bool:
        return self.type in PICKUPABLE

    @property
    def receptacle(self) -> bool:
        return self.type in RECEPTACLES

    @property
    def openable(self) -> bool:
        return self.type in OPENABLE

    @property
    def toggleable(self) -> bool:
        return self.type in TOGGLEABLE


@dataclass
class World:
    objects: dict[str, Obj]
    agent_x: float
    agent_z: float
    held: str | None = None
    cleaned: set[str] = field(default_factory=set)
    heated: set[str] = field(default_factory=set)
    cooled: set[str] = field(default_factory=set)
    visible_distance: float = 1.5  # THOR's VISIBILITY_DISTANCE, for the lamp condition

    def copy(self) -> World:
        """An independent copy (objects are flat records, so a shallow copy of each suffices)."""
        return replace(
            self,
            objects={oid: Obj(**vars(o)) for oid, o in self.objects.items()},
            cleaned=set(self.cleaned),
            heated=set(self.heated),
            cooled=set(self.cooled),
        )

    def children(self, rid: str) -> list[str]:
        return [o.id for o in self.objects.values() if o.parent == rid]

    def contents(self, rid: str) -> list[str]:
        """Everything inside `rid`, nested contents included (THOR's receptacleObjectIds)."""
        out: list[str] = []
        stack = self.children(rid)
        while stack:
            oid = stack.pop()
            out.append(oid)
            stack.extend(self.children(oid))
        return out

    def ancestors(self, oid: str) -> list[str]:
        """The receptacles `oid` is in, innermost first (THOR's parentReceptacles)."""
        out = []
        parent = self.objects[oid].parent
        while parent is not None:
            out.append(parent)
            parent = self.objects[parent].parent
        return out

    def hidden(self, oid: str) -> str | None:
        """The closed receptacle that hides `oid`, if any: nothing inside one is visible or reachable."""
        for rid in self.ancestors(oid):
            if self.objects[rid].openable and not self.objects[rid].is_open:
                return rid
        return None

    def lamp_visible(self, oid: str) -> bool:
        """A lamp counts for look_at tasks when it is on and within THOR's visibility distance."""
        o = self.objects[oid]
        return o.is_on and math.hypot(o.x - self.agent_x, o.z - self.agent_z) <= self.visible_distance

    def distance(self, obj: Obj) -> float:
        """Metres (on the floor plane) from the agent to `obj`."""
        return math.hypot(obj.x - self.agent_x, obj.z - self.agent_z)


# --- building a world from a trial ---------------------------------------------------------------


@lru_cache(maxsize=256)
def _layout(root: str, floor_plan: str) -> tuple[tuple[str, ...], tuple[tuple[str, float, float], ...]]:
    """(types present, receptacle instances with their interaction pose) of a scene; read once per scene."""
    return read_layout(Path(root), floor_plan)


def _coords(object_id: str) -> tuple[float, float, float]:
    x, y, z = object_id.split("|")[1:4]
    return float(x), float(y), float(z)


def build_world(trial: Trial, root: Path) -> World:
    """The initial symbolic state of a trial's scene.

    Instances: the receptacles of the layout's openable.json (with the pose to interact from), the movable
    objects of `object_poses`, the fixed objects the trajectory names (lamps, faucets, ...), and one
    unlocated instance for every other type the layout lists. Containment: the expert's recorded pickup
    source (and, when the expert opened one instance of that type just before, that instance) for the
    objects it picks, and none for those it picks with no source; the receptacle the expert had opened for
    an object it slices without picking it up; for the rest, the compatible receptacle whose reach holds
    the pose (`REACH`), with pre-stacked objects inside their movable receptacle. The expert's plan has the
    last word: what it shows of the start (`starts_in`, `_absent`) overrides the poses."""
    scene = trial.scene
    expert_ids = tuple((s.action, s.instance) for s in trial.expert if s.instance)
    types, receptacles = _layout(str(root), scene.floor_plan)
    objects: dict[str, Obj] = {}
    for rid, sx, sz in receptacles:
        x, y, z = _coords(rid)
        objects[rid] = Obj(rid, type_of_id(rid), x, y, z, sx, sz)
    for oid in scene.mentioned_ids:
        if oid not in objects and type_of_id(oid) not in PICKUPABLE:
            x, y, z = _coords(oid)
            objects[oid] = Obj(oid, type_of_id(oid), x, y, z, x, z)
    _add_faucets(objects)
    for p in scene.poses:
        objects.setdefault(p.id, Obj(p.id, p.type, p.x, p.y, p.z, p.x, p.z))
    _align_mentioned_ids(objects, scene.mentioned_ids)
    cx = sum(o.x for o in objects.values()) / max(len(objects), 1)
    cz = sum(o.z for o in objects.values()) / max(len(objects), 1)
    present = {o.type for o in objects.values()}
    for t in types:
        if t not in present and t not in PICKUPABLE:
            oid = f"{t}|{scene.floor_plan}"
            objects[oid] = Obj(oid, t, cx, 0.0, cz, cx, cz, located=False)
    for o in objects.values():
        o.is_open = o.type in STARTS_OPEN
    for obj_type, is_on in scene.object_toggles:
        for o in objects.values():
            if o.type == obj_type:
                o.is_on = is_on
    world = World(objects, scene.agent_x, scene.agent_z)
    _place(world, dict(scene.pickup_sources), expert_ids)
    for oid, where in scene.starts_in:
        inside = [objects[where]] if where in objects else [r for r in objects.values() if r.type == where]
        parent = _nearest(objects[oid], inside) if oid in objects else None
        if parent is not None:
            objects[oid].parent = parent.id
    absent = _absent(trial)
    for o in objects.values():
        if o.type == absent[0] and any(objects[r].type == absent[1] for r in world.ancestors(o.id)):
            o.parent = None
    return world


def _absent(trial: Trial) -> tuple[str, str]:
    """(object type, receptacle type) of which no instance starts in one, as the expert's plan shows: ALFRED's
    planner puts the object (in a movable task the movable receptacle) into the parent because none lies in
    one yet; had one, a shorter plan would do. Of the 2957 objects of the task's type the expert picks in
    unsliced pick-and-place tasks (one object or two) and the 988 movable receptacles it picks in movable
    tasks none comes from the parent type, against 954 of the 2900 objects it picks in the clean, heat, cool
    and movable tasks, where an object in the parent is not yet the goal."""
    if trial.task_type == "pick_and_place_with_movable_recep":
        return str(trial.pddl["mrecep_target"]), str(trial.pddl["parent_target"])
    if trial.task_type in ("pick_and_place_simple", "pick_two_obj_and_place") and not trial.pddl["object_sliced"]:
        return str(trial.pddl["object_target"]), str(trial.pddl["parent_target"])
    return "", ""


def _add_faucets(objects: dict[str, Obj]) -> None:
    """Every sink basin has its faucet: a faucet the trajectory names runs into the basin nearest it (as ALFRED
    cleans); a basin that no named faucet runs into gets one of its own."""
    basins = [o for o in objects.values() if o.type == "SinkBasin"]
    served = {nearest_basin(f, basins).id for f in objects.values() if f.type == "Faucet" and basins}
    for basin in basins:
        if basin.id not in served:
            fid = "Faucet|" + "|".join(basin.id.split("|")[1:4])
            objects[fid] = Obj(fid, "Faucet", basin.x, basin.y, basin.z, basin.stand_x, basin.stand_z)


def nearest_basin(faucet: Obj, basins: list[Obj]) -> Obj:
    """The SinkBasin a faucet runs into: the nearest one (ALFRED's clean effect)."""
    return min(basins, key=lambda b: (math.dist((b.x, b.z), (faucet.x, faucet.z)), b.id))


def _align_mentioned_ids(objects: dict[str, Obj], mentioned: tuple[str, ...]) -> None:
    """Rename a pose-built id to the id the expert uses when the two differ only by rounding (0.01 m)."""
    for oid in mentioned:
        if oid in objects or type_of_id(oid) not in PICKUPABLE or oid.count("|") != 3:
            continue
        x, y, z = _coords(oid)
        same = [o for o in objects.values() if o.type == type_of_id(oid) and o.id not in mentioned]
        near = min(same, key=lambda o: math.dist((o.x, o.y, o.z), (x, y, z)), default=None)
        if near is not None and math.dist((near.x, near.y, near.z), (x, y, z)) < 0.03:
            del objects[near.id]
            near.id = oid
            objects[oid] = near


def _nearest(obj: Obj, candidates: list[Obj]) -> Obj | None:
    return min(candidates, key=lambda r: (math.dist((obj.x, obj.y, obj.z), (r.x, r.y, r.z)), r.id), default=None)


def _opened_before(expert_ids: tuple[tuple[str, str], ...]) -> dict[str, list[str]]:
    """For each instance the expert picks up or slices, the instances it had opened (and not closed) when it
    first did."""
    open_now: list[str] = []
    out: dict[str, list[str]] = {}
    for action, oid in expert_ids:
        if action == "OpenObject":
            open_now.append(oid)
        elif action == "CloseObject" and oid in open_now:
            open_now.remove(oid)
        elif action in ("PickupObject", "SliceObject"):
            out.setdefault(oid, list(open_now))
    return out


def _place(world: World, sources: dict[str, str], expert_ids: tuple[tuple[str, str], ...]) -> None:
    objs = world.objects
    fixed = [o for o in objs.values() if o.receptacle and not o.pickupable and o.located]
    movables = [o for o in objs.values() if o.type in MOVABLE_RECEPTACLES]
    opened = _opened_before(expert_ids)
    picked = {oid for action, oid in expert_ids if action == "PickupObject"}
    for o in objs.values():
        if not o.pickupable:
            continue
        src = sources.get(o.id)
        was_open = [objs[r] for r in opened.get(o.id, []) if r in objs and src in (None, objs[r].type)]
        if src is None and o.id in picked:
            parent = None  # the expert's pickup names no receptacle: it stands on none (the floor, a sink's rim)
        elif src is not None:
            same = was_open or [r for r in objs.values() if r.type == src and r.receptacle and r is not o]
            parent = _nearest(o, same)
            if parent is not None and parent.openable and not was_open:
                parent.is_open = True  # the expert took it out without opening: it stood open
        else:  # sliced where it lies, in what the expert opened for it, or a distractor
            parent = _nearest(o, was_open) or _inside_movable(o, movables) or _default_parent(o, fixed)
        o.parent = parent.id if parent is not None else None
    # A movable receptacle never ends up inside what it holds.
    for o in objs.values():
        if o.parent is not None and o.id in world.ancestors(o.parent):
            o.parent = None


def _inside_movable(o: Obj, movables: list[Obj]) -> Obj | None:
    inside = [
        m
        for m in movables
        if m is not o
        and accepts(m.type, o.type)
        and math.hypot(m.x - o.x, m.z - o.z) < IN_MOVABLE_XZ_M
        and 0.0 <= o.y - m.y < 0.3
    ]
    return _nearest(o, inside)


def _default_parent(o: Obj, fixed: list[Obj]) -> Obj | None:
    """The compatible receptacle whose reach holds the pose, the nearest (horizontally) if several do."""
    within = [r for r in fixed if _within_reach(o, r) and accepts(r.type, o.type)]
    return min(within, key=lambda r: (math.hypot(r.x - o.x, r.z - o.z), r.id), default=None)


def _within_reach(o: Obj, r: Obj) -> bool:
    far, low, high = REACH.get(r.type, DEFAULT_REACH)
    return math.hypot(r.x - o.x, r.z - o.z) <= far and low <= o.y - r.y <= high
