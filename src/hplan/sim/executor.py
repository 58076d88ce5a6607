"""The symbolic executor: hplan's stand-in for HLSM's low-level controller.

`step(subgoal) -> Feedback` runs one (action, object type) sub-goal. The controller's policy, which never
looks at the task's goal:

- Instance choice. Among the instances of the type it knows of (seen, and not inside a closed receptacle)
  it takes the nearest to where the agent stands, preferring, in this order:
  1. one the action changes: for OpenObject a closed instance, for CloseObject and PutObject an open one,
     for ToggleObjectOn/Off one that is off/on; for PickupObject one it has not put down itself unless an
     appliance acted on it since (it was put there to be cleaned, heated or cooled);
  2. for PickupObject, one inside the receptacle it last worked at; for a Faucet, the one of the basin it
     last worked at; for every other action, the instance of that type it last acted on. So the two objects
     of a pick-two go into one receptacle, the fridge it opened is the one it closes, and the water runs
     into the basin it just filled.
  Ties break by id.
- Looking inside. A sub-goal on a movable object right after an OpenObject whose receptacle does not hold
  one (the object is in another cabinet or drawer than the one opened) first opens the other closed
  instances of that receptacle's type, nearest first (exploring for more once it knows no more), closing
  again each that lacks it, until one shows it; every open and close costs a step like any interaction
  (the failure model leaves these alone).
- Exploring. When it knows no instance of the type (for PickupObject: none but those it put down itself, as
  picking up again means another one), it walks to the viewpoints of the room (the receptacles'
  interaction poses, then the fixed objects), nearest first, looking around at each, until one is seen; if
  none is, it acts on one it put down, else the sub-goal fails with "<Type> not found".
- View model. From where it stands the agent sees every object within `view_radius` metres that is not
  inside a closed receptacle; opening a receptacle shows its contents. `seen_types()` is what the planner
  is told ("the objects you have seen").
- Costs. Navigation costs one step per `grid` cell of Manhattan distance plus two (turn and look); looking
  around at a viewpoint costs four; every interaction costs one, failed or not. Stop costs nothing.
- Budgets, as ALFRED's evaluation: the episode ends at Stop, when `max_steps` steps are spent, or at the
  `max_fails`-th failed sub-goal (a not-found counts as failed: the controller's interaction has no target).
  Reaching the goal does not end it.
- Preconditions THOR enforces: one object in hand; a held object to put; an open receptacle to put into or
  take from (boxes and laptops start open); ALFRED's receptacle compatibility table; a Knife or ButterKnife
  in hand to slice; nothing inside a closed receptacle can be reached; no opening what is open, no switching
  on what is on (and the reverse).
- Effects as ALFRED records them: Faucet on cleans what is in the nearest SinkBasin; Microwave on heats its
  contents; closing a Fridge cools its contents; slicing replaces the object by `<Type>Sliced_<n>` pieces in
  its place.
- Failure model (off by default): with `interact_failure_prob` an interaction whose preconditions hold fails
  anyway; with `nav_failure_prob` the walk to the target does. Seeded per episode.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

from omegaconf import DictConfig

from hplan.alfred.dataset import Trial
from hplan.alfred.rollout import Subgoal
from hplan.alfred.vocab import KNIVES, PICKUPABLE, SLICE_PIECES, SLICEABLE, accepts, sliced_type
from hplan.config import ExecutorConfig
from hplan.sim.world import Obj, World, build_world, nearest_basin

LOOK_AROUND_STEPS = 4
TURN_AND_LOOK_STEPS = 2


@dataclass(frozen=True)
class Feedback:
    """What the controller reports after a sub-goal, in a form a planner prompt can quote."""

    success: bool
    message: str  # "OK", or why it failed: "Fridge is closed", "hand is full", "Apple not found", ...
    cause: str  # "ok" or a short failure code, for counting failures by cause
    steps: int  # low-level steps the sub-goal took
    instance: str | None = None  # the object instance acted on


class Executor:
    """Executes sub-goals in one episode's world; keeps its budgets and what the agent has seen."""

    def __init__(self, world: World, cfg: ExecutorConfig, seed_key: str = ""):
        self.world = world
        self.cfg = cfg
        world.visible_distance = cfg.visible_distance
        self.rng = random.Random(f"{cfg.seed}:{seed_key}")
        self.steps = 0
        self.fails = 0
        self.done = False
        self.end_reason: str | None = None
        self.known: set[str] = set()
        self.put_down: set[str] = set()  # instances the agent placed and no appliance has acted on since
        self.here: str | None = None  # the receptacle the agent last worked at (opened, closed, put into)
        self.last_used: dict[str, str] = {}  # object type -> the instance of it the agent last acted on
        self.just_opened: str | None = None  # the receptacle the last sub-goal opened
        self.visited: set[tuple[float, float]] = set()
        self.viewpoints = self._viewpoints()
        self._reveal()

    # --- what the planner may know ---------------------------------------------------------------

    def seen_types(self) -> list[str]:
        return sorted({self.world.objects[oid].type for oid in self.known if oid in self.world.objects})

    # --- stepping --------------------------------------------------------------------------------

    def step(self, subgoal: Subgoal) -> Feedback:
        if self.done:
            return Feedback(False, "the episode has ended", "ended", 0)
        if subgoal.action == "Stop":
            self._end("stop")
            return Feedback(True, "OK", "ok", 0)
        if self.steps >= self.cfg.max_steps:
            self._end("max_steps")
            return Feedback(False, "the step budget is spent", "max_steps", 0)
        start = self.steps
        target, why = self._target(subgoal)
        if target is None:
            return self._fail(why[0], why[1], start)
        nav = self._nav_cost(target)
        if self.steps + nav + 1 > self.cfg.max_steps:
            self.steps = self.cfg.max_steps
            self._end("max_steps")
            return Feedback(False, "the step budget is spent", "max_steps", self.steps - start, target.id)
        self.steps += nav
        if nav and self.rng.random() < self.cfg.nav_failure_prob:
            return self._fail("failure_model", f"could not reach {target.type}", start, target.id)
        self._move_to(target)
        self.steps += 1
        cause, message = self._precondition(subgoal.action, target)
        if cause == "ok" and self.rng.random() < self.cfg.interact_failure_prob:
            cause, message = "failure_model", f"{subgoal.action} on {target.type} failed"
        if cause != "ok":
            return self._fail(cause, message, start, target.id)
        self._apply(subgoal.action, target)
        self.just_opened = target.id if subgoal.action == "OpenObject" else None
        return Feedback(True, "OK", "ok", self.steps - start, target.id)

    def _fail(self, cause: str, message: str, start: int, instance: str | None = None) -> Feedback:
        self.fails += 1
        self.just_opened = None
        if self.fails >= self.cfg.max_fails:
            self._end("max_fails")
        return Feedback(False, message, cause, self.steps - start, instance)

    def _end(self, reason: str) -> None:
        self.done = True
        self.end_reason = reason

    # --- choosing the instance -------------------------------------------------------------------

    def _target(self, sg: Subgoal) -> tuple[Obj | None, tuple[str, str]]:
        objs = self.world.objects
        if sg.instance is not None:
            obj = objs.get(sg.instance)
            if obj is None:
                return None, ("unknown_instance", f"{sg.target} not found")
            self.known.add(obj.id)
            return obj, ("ok", "")
        self._look_inside(sg)
        candidates = self._candidates(sg.target)
        while not self._wanted(sg.action, candidates) and self._explore_once():
            candidates = self._candidates(sg.target)
        if not candidates:
            return None, ("not_found", f"{sg.target} not found")
        preferred = [o for o in self._wanted(sg.action, candidates) if self._ready(sg.action, o)]
        if sg.action == "PickupObject":
            here = [o for o in preferred if self.here in self.world.ancestors(o.id)]
        else:
            here = [o for o in preferred if self._acts_on_here(o)]
            here = here or [o for o in preferred if o.id == self.last_used.get(o.type)]
        preferred = here or preferred
        pool = preferred or candidates
        return min(pool, key=lambda o: (self.world.distance(o), o.id)), ("ok", "")

    def _candidates(self, obj_type: str) -> list[Obj]:
        w = self.world
        return [
            w.objects[oid]
            for oid in self.known
            if oid in w.objects and w.objects[oid].type == obj_type and oid != w.held and w.hidden(oid) is None
        ]

    def _wanted(self, action: str, candidates: list[Obj]) -> list[Obj]:
        """The candidates worth acting on: to pick up, one it has not put down itself (it wants another)."""
        if action == "PickupObject":
            return [o for o in candidates if o.id not in self.put_down]
        return candidates

    def _look_inside(self, sg: Subgoal) -> None:
        """Acting on a movable object right after opening a receptacle that lacks it: open the other closed
        instances of that receptacle's type, nearest first, until one shows it; each that lacks it is closed
        again."""
        opened = self.world.objects.get(self.just_opened) if sg.target in PICKUPABLE and self.just_opened else None
        if opened is None or self._inside(sg, opened):
            return
        looked = {opened.id}
        while True:
            closed = [r for r in self._candidates(opened.type) if not r.is_open and r.id not in looked]
            if not closed:
                if self._explore_once():
                    continue
                return
            r = min(closed, key=lambda r: (self.world.distance(r), r.id))
            looked.add(r.id)
            walk = self._nav_cost(r)
            if self.steps + walk + 2 > self.cfg.max_steps:
                return
            self.steps += walk + 1
            self._move_to(r)
            self._apply("OpenObject", r)
            if self._inside(sg, r):
                return
            self.steps += 1
            self._apply("CloseObject", r)

    def _inside(self, sg: Subgoal, receptacle: Obj) -> bool:
        """Whether `receptacle` holds an instance of the sub-goal's type worth acting on."""
        inside = [o for o in self._candidates(sg.target) if receptacle.id in self.world.ancestors(o.id)]
        return bool(self._wanted(sg.action, inside))

    @staticmethod
    def _ready(action: str, o: Obj) -> bool:
        """Whether `action` on `o` would change its state: the instance the controller prefers."""
        if action == "OpenObject":
            return o.openable and not o.is_open
        if action == "CloseObject":
            return o.openable and o.is_open
        if action == "ToggleObjectOn":
            return o.toggleable and not o.is_on
        if action == "ToggleObjectOff":
            return o.toggleable and o.is_on
        if action == "PutObject":
            return not o.openable or o.is_open
        return True

    def _viewpoints(self) -> tuple[tuple[float, float], ...]:
        """Where to look around from: the receptacles' interaction poses, then the fixed objects (which never
        move, so they are listed once)."""
        objs = self.world.objects.values()
        points = [(o.stand_x, o.stand_z) for o in objs if o.receptacle and not o.pickupable]
        points += [(o.stand_x, o.stand_z) for o in objs if not o.pickupable]
        return tuple(dict.fromkeys((round(x, 2), round(z, 2)) for x, z in points))

    def _explore_once(self) -> bool:
        """Walk to the nearest unvisited viewpoint and look around; False when none is left."""
        points = [p for p in self.viewpoints if p not in self.visited]
        if not points:
            return False
        w = self.world
        x, z = min(points, key=lambda p: (math.hypot(p[0] - w.agent_x, p[1] - w.agent_z), p))
        cost = self._steps_between(w.agent_x, w.agent_z, x, z) + LOOK_AROUND_STEPS
        self.steps = min(self.steps + cost, self.cfg.max_steps)
        w.agent_x, w.agent_z = x, z
        self.visited.add((x, z))
        self._reveal()
        return self.steps < self.cfg.max_steps

    # --- moving and seeing -----------------------------------------------------------------------

    def _steps_between(self, x0: float, z0: float, x1: float, z1: float) -> int:
        cells = math.ceil(round((abs(x1 - x0) + abs(z1 - z0)) / self.cfg.grid, 6))
        return cells + TURN_AND_LOOK_STEPS if cells else 0

    def _nav_cost(self, target: Obj) -> int:
        w = self.world
        if target.id == w.held:
            return 0
        return self._steps_between(w.agent_x, w.agent_z, target.stand_x, target.stand_z)

    def _move_to(self, target: Obj) -> None:
        if target.id != self.world.held:
            self.world.agent_x, self.world.agent_z = target.stand_x, target.stand_z
            self._reveal()

    def _reveal(self) -> None:
        w = self.world
        r = self.cfg.view_radius
        for o in w.objects.values():
            if o.id not in self.known and math.hypot(o.x - w.agent_x, o.z - w.agent_z) <= r:
                if w.hidden(o.id) is None:
                    self.known.add(o.id)
        if w.held:
            self.known.add(w.held)

    # --- THOR's rules ----------------------------------------------------------------------------

    def _precondition(self, action: str, o: Obj) -> tuple[str, str]:
        """("ok", "") when THOR would let `action` act on `o`, else (cause, message)."""
        w = self.world
        hider = w.hidden(o.id)
        if hider is not None:
            return "not_visible", f"{o.type} is not visible: the {w.objects[hider].type} is closed"
        held = w.objects[w.held] if w.held else None
        if action == "PickupObject":
            if held is not None:
                return "hand_full", "hand is full"
            if not o.pickupable:
                return "not_pickupable", f"{o.type} cannot be picked up"
        elif action == "PutObject":
            if held is None:
                return "hand_empty", "hand is empty"
            if not o.receptacle or o.id == held.id:
                return "not_receptacle", f"{o.type} is not a receptacle"
            if o.openable and not o.is_open:
                return "closed", f"{o.type} is closed"
            if not accepts(o.type, held.type):
                return "incompatible", f"{held.type} cannot be put in {o.type}"
        elif action in ("OpenObject", "CloseObject"):
            if not o.openable:
                return "not_openable", f"{o.type} cannot be opened or closed"
            if (action == "OpenObject") == o.is_open:
                return "already", f"{o.type} is already {'open' if o.is_open else 'closed'}"
        elif action in ("ToggleObjectOn", "ToggleObjectOff"):
            if not o.toggleable:
                return "not_toggleable", f"{o.type} cannot be toggled"
            if (action == "ToggleObjectOn") == o.is_on:
                return "already", f"{o.type} is already {'on' if o.is_on else 'off'}"
        elif action == "SliceObject":
            if held is None or held.type not in KNIVES:
                return "no_knife", "no Knife in hand"
            if o.type not in SLICEABLE:
                return "not_sliceable", f"{o.type} cannot be sliced"
        return "ok", ""

    def _acts_on_here(self, o: Obj) -> bool:
        """Whether `o` is the faucet of the basin the agent last worked at."""
        basin = self._basin(o) if o.type == "Faucet" else None
        return basin is not None and basin.id == self.here

    def _apply(self, action: str, o: Obj) -> None:
        w = self.world
        self.last_used[o.type] = o.id
        if o.receptacle and action != "PickupObject":
            self.here = o.id
        if action == "PickupObject":
            o.parent = None
            w.held = o.id
        elif action == "PutObject":
            held = w.objects[w.held]
            held.parent = o.id
            for oid in [held.id, *w.contents(held.id)]:
                w.objects[oid].x, w.objects[oid].y, w.objects[oid].z = o.x, o.y, o.z
                w.objects[oid].stand_x, w.objects[oid].stand_z = o.stand_x, o.stand_z
            w.held = None
            self.put_down.add(held.id)
        elif action == "OpenObject":
            o.is_open = True
            self.known.update(oid for oid in w.contents(o.id) if w.hidden(oid) is None)
        elif action == "CloseObject":
            o.is_open = False
            if o.type == "Fridge":
                w.cooled.update(w.contents(o.id))
            self.put_down.difference_update(w.contents(o.id))
        elif action in ("ToggleObjectOn", "ToggleObjectOff"):
            o.is_on = action == "ToggleObjectOn"
            acted_on = self._basin(o) if o.type == "Faucet" else o
            contents = w.contents(acted_on.id) if acted_on is not None else []
            self.here = acted_on.id if acted_on is not None and acted_on.receptacle else self.here
            if o.is_on and o.type == "Faucet":
                w.cleaned.update(contents)
            elif o.is_on and o.type == "Microwave":
                w.heated.update(contents)
            self.put_down.difference_update(contents)
        elif action == "SliceObject":
            self._slice(o)

    def _basin(self, faucet: Obj) -> Obj | None:
        basins = [b for b in self.world.objects.values() if b.type == "SinkBasin"]
        return nearest_basin(faucet, basins) if basins else None

    def _slice(self, o: Obj) -> None:
        w = self.world
        del w.objects[o.id]
        was_known = o.id in self.known
        self.known.discard(o.id)
        for i in range(SLICE_PIECES[o.type]):
            piece = replace(o, id=f"{o.id}|{sliced_type(o.type)}_{i}", type=sliced_type(o.type))
            w.objects[piece.id] = piece
            if was_known:
                self.known.add(piece.id)


def start_episode(trial: Trial, root: Path, cfg: ExecutorConfig | DictConfig, seed_key: str) -> Executor:
    """An executor on a fresh copy of `trial`'s initial world (built once per trial, then copied)."""
    settings = cfg if isinstance(cfg, ExecutorConfig) else ExecutorConfig(**cfg)
    return Executor(_initial_world(trial, str(root)).copy(), settings, seed_key)


@lru_cache(maxsize=64)
def _initial_world(trial: Trial, root: str) -> World:
    return build_world(trial, Path(root))
