"""ALFRED's official layout (json_2.1.0/<split>/<task>/<trial>/traj_data.json + splits/oct21.json) read
into Trial and Episode records, with an index per split so that loading is fast after the first time.

One episode is one (trial, repeat_idx) pair of the split file. The index keeps only what hplan uses of each
trajectory (the images, masks and navigation details are dropped) and is rebuilt whenever any source file's
size or mtime changes.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import stat
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any, NamedTuple

from hplan.alfred.rollout import Subgoal, expert_rollout
from hplan.alfred.vocab import INTERACTIONS, OBJECT_TYPES, TASK_TYPES, type_of_id
from hplan.config import DataConfig
from hplan.errors import DataError, HplanError, UsageError
from hplan.files import file_id, write_atomic

INDEX_VERSION = 7  # bump whenever what the index holds (or what a valid trajectory is) changes
PDDL_KEYS = ("object_target", "parent_target", "toggle_target", "mrecep_target", "object_sliced")
MAX_FILE_MB = DataConfig.max_file_mb
REDOWNLOAD = "re-download this trajectory or fix the file"
SPLIT_FIX = "point data.split_file at ALFRED's oct21.json"


class Pose(NamedTuple):
    """An object instance from `scene.object_poses`: its ALFRED objectId, type and position. A named tuple,
    not a dataclass: a split holds ~35 of them a trial, and the index stores and rebuilds them as rows."""

    id: str
    type: str
    x: float
    y: float
    z: float


@dataclass(frozen=True)
class SceneSpec:
    """What a trial records of its scene, plus the hints the expert plan gives about it."""

    floor_plan: str
    agent_x: float
    agent_z: float
    poses: tuple[Pose, ...]
    object_toggles: tuple[tuple[str, bool], ...]
    dirty_and_empty: bool
    # instance id -> receptacle type the expert first picked it from (coordinateReceptacleObjectId)
    pickup_sources: tuple[tuple[str, str], ...]
    # every objectId the trajectory's interactions name (fixed objects such as lamps and faucets have no
    # pose; this is where their ids come from)
    mentioned_ids: tuple[str, ...]
    # (object id, receptacle id or type) where the expert plan shows a start the poses do not; see
    # `_quirk_placements`
    starts_in: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True, eq=False)
class Trial:
    split: str
    task: str  # "<task dir>/<trial dir>", as in the split file
    task_type: str
    pddl: dict[str, str | bool]
    annotations: tuple[tuple[str, tuple[str, ...]], ...]  # (task_desc, high_descs) per annotation
    expert: tuple[Subgoal, ...]  # interactions with their instance ids, then Stop
    low_len: int  # L: len(plan.low_actions), navigation included
    scene_json: str = field(repr=False)  # the SceneSpec as the index keeps it: see `scene`

    @cached_property
    def scene(self) -> SceneSpec:
        """The trial's scene, decoded on first use: the scenes (their object poses) are most of a split's
        index, and a command reads few of them (the pool: 140 of 6,224 train trials)."""
        return _scene_from_index(json.loads(self.scene_json))

    @property
    def trial_id(self) -> str:
        return self.task.split("/")[-1]


@dataclass(frozen=True, eq=False)
class Episode:
    trial: Trial
    repeat_idx: int

    @property
    def id(self) -> str:
        return f"{self.trial.split}/{self.trial.task}/{self.repeat_idx}"

    @property
    def task_desc(self) -> str:
        return self.trial.annotations[self.repeat_idx][0]

    @property
    def high_descs(self) -> tuple[str, ...]:
        return self.trial.annotations[self.repeat_idx][1]

    def ids(self) -> dict[str, object]:
        """The identifying fields every artifact record carries."""
        t = self.trial
        return {
            "episode_id": self.id,
            "split": t.split,
            "task": t.task,
            "trial_id": t.trial_id,
            "repeat_idx": self.repeat_idx,
            "scene": t.scene.floor_plan,
            "task_type": t.task_type,
        }


# --- reading a data file -------------------------------------------------------------------------

_NOT_REGULAR = {stat.S_IFDIR: "a directory", stat.S_IFIFO: "a FIFO", stat.S_IFCHR: "a device", stat.S_IFBLK: "a device"}


def _regular(path: Path, st: os.stat_result, max_file_mb: float, what: str, fix: str) -> os.stat_result:
    """`st` if it is a regular file within the size cap: a FIFO would block forever, a device or a huge file
    would fill memory."""
    if not stat.S_ISREG(st.st_mode):
        kind = _NOT_REGULAR.get(stat.S_IFMT(st.st_mode), "a special file")
        raise DataError(path, f"{what} is {kind}, not a regular file", fix)
    if st.st_size > max_file_mb * 2**20:
        raise DataError(
            path,
            f"{what} is {st.st_size / 2**20:.1f} MB, over the data.max_file_mb={max_file_mb:g} cap",
            f"{fix}, or raise data.max_file_mb if the file is genuine",
        )
    return st


def _unreadable(path: Path, exc: OSError, what: str, fix: str) -> DataError:
    if isinstance(exc, FileNotFoundError):
        return DataError(path, f"{what} is missing", fix)
    if isinstance(exc, PermissionError):
        return DataError(path, f"{what} cannot be read (permission denied)", "make it readable (chmod a+r)")
    return DataError(path, f"{what} cannot be read ({exc.strerror or exc})", fix)


def stat_data_file(path: Path, max_file_mb: float, what: str, fix: str) -> os.stat_result:
    """os.stat of a data file (symlinks followed), refused unless it is a regular file within the cap."""
    try:
        return _regular(path, os.stat(path), max_file_mb, what, fix)
    except OSError as exc:
        raise _unreadable(path, exc, what, fix) from None


def read_data_file(path: Path, max_file_mb: float, what: str, fix: str) -> bytes:
    """The bytes of a data file, opened only once it is known to be a regular file within the cap (and
    non-blocking, and checked again once open, in case it was swapped in between); a DataError otherwise."""
    stat_data_file(path, max_file_mb, what, fix)
    try:
        with open(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb") as f:
            _regular(path, os.fstat(f.fileno()), max_file_mb, what, fix)
            data = f.read(int(max_file_mb * 2**20) + 1)
    except OSError as exc:
        raise _unreadable(path, exc, what, fix) from None
    if len(data) > max_file_mb * 2**20:  # it grew after the check
        raise DataError(path, f"{what} is over the data.max_file_mb={max_file_mb:g} cap", fix)
    return data


def read_json(path: Path, max_file_mb: float, what: str, fix: str) -> Any:
    """A data file's JSON; NaN and Infinity are kept here, to be refused by the checks with their key."""
    text = read_data_file(path, max_file_mb, what, fix)
    try:
        return json.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise DataError(path, f"{what} is not UTF-8 text", fix) from None
    except ValueError as exc:
        raise DataError(path, f"{what} is not valid JSON, truncated? ({exc})", fix) from None


# --- the split file -------------------------------------------------------------------------------


def read_split_file(root: Path, split_file: str, max_file_mb: float = MAX_FILE_MB) -> dict[str, list]:
    """The split file: split name -> [{"task": ..., "repeat_idx": ...}, ...]."""
    path = root / split_file
    if not root.is_dir():
        raise UsageError(
            f"ALFRED data root {root} does not exist: download ALFRED's json_2.1.0 and set "
            "HPLAN_ALFRED_ROOT (or data.root=...) to the folder holding json_2.1.0/, splits/ and layouts/"
        )
    splits = read_json(path, max_file_mb, "the split file", SPLIT_FIX)
    if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
        raise DataError(path, "the split file must map each split's name to a list of entries", SPLIT_FIX)
    return splits


# The entries this process last read, by split file and split: a run asks for them again and again (every load,
# every run folder's name), and ALFRED's split file is 2.7 MB of JSON; they are reused while the file is unchanged.
_entries: dict[tuple[Path, str], tuple[tuple, list[tuple[str, int]]]] = {}


def split_entries(root: Path, split_file: str, split: str, max_file_mb: float = MAX_FILE_MB) -> list[tuple[str, int]]:
    """(task, repeat_idx) pairs of `split`, in the split file's order."""
    path = root / split_file
    key, now = (path.absolute(), split), (file_id(path), max_file_mb)
    seen = _entries.get(key)
    if seen is not None and seen[0] == now and now[0] is not None:
        return list(seen[1])
    splits = read_split_file(root, split_file, max_file_mb)
    if split not in splits:
        known = ", ".join(sorted(splits))
        raise UsageError(f"unknown split {split!r}: {root / split_file} holds {known}")
    if not splits[split]:
        raise DataError(root / split_file, f"split {split!r} is empty", "choose another split")
    entries = []
    for i, e in enumerate(splits[split]):
        if not (isinstance(e, dict) and isinstance(e.get("task"), str) and _is_index(e.get("repeat_idx"))):
            raise DataError(
                root / split_file,
                f'{split}[{i}] must be {{"task": "<task dir>/<trial dir>", "repeat_idx": <n >= 0>}}, got {_show(e)}',
                SPLIT_FIX,
            )
        entries.append((e["task"], e["repeat_idx"]))
    _entries[key] = (now, entries)
    return list(entries)


def _is_index(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def trial_path(root: Path, split: str, task: str) -> Path:
    return root.joinpath("json_2.1.0", split, task, "traj_data.json")  # one join: a split's stamp makes thousands


# --- one trajectory file --------------------------------------------------------------------------


def _show(value: object) -> str:
    """A value as JSON writes it (NaN as NaN), shortened for a message."""
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


_WANT = {str: "a string", bool: "true or false", list: "a list", dict: "an object", float: "a finite number"}


class _Checker:
    """Walks a trajectory and collects every problem, each named by its key path
    (`plan.low_actions[3].api_action.objectId`), so that `hplan data check` can list them all."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def value(self, value: Any, where: str, kind: type) -> Any:
        """`value` if it is of `kind` (a float: any finite JSON number), else None and a problem."""
        if kind is float:
            ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        else:
            ok = isinstance(value, kind)
        if not ok:
            self.problems.append(f"{where} must be {_WANT[kind]}, got {_show(value)}")
            return None
        return value

    def field(self, node: dict, where: str, key: str, kind: type, optional: bool = False) -> Any:
        path = _join(where, key)
        if key not in node:
            if not optional:
                self.problems.append(f"missing key {path}")
            return None
        return self.value(node[key], path, kind)

    def items(self, node: dict, where: str, key: str, kind: type, optional: bool = False) -> list[tuple[str, Any]]:
        """(key path, item) of each item of the list node[key] that is of `kind`; a problem for each other."""
        seq = self.field(node, where, key, list, optional)
        path = _join(where, key)
        out = [(f"{path}[{i}]", self.value(item, f"{path}[{i}]", kind)) for i, item in enumerate(seq or [])]
        return [(p, item) for p, item in out if item is not None]

    def object_type(self, object_type: str, where: str) -> None:
        if object_type not in OBJECT_TYPES:
            self.problems.append(f"unknown object type {object_type!r} in {where}")

    def object_id(self, oid: str, where: str) -> None:
        """An ALFRED objectId, `Type|x|y|z` (or a child's, `…|SinkBasin`), with finite coordinates."""
        fields = oid.split("|")
        if len(fields) < 4 or not all(_finite(f) for f in fields[1:4]):
            self.problems.append(f"{where} must be an objectId Type|x|y|z with finite x, y, z, got {oid!r}")
        else:
            self.object_type(type_of_id(oid), where)

    def object_id_field(self, node: dict, where: str, key: str) -> None:
        if (oid := self.field(node, where, key, str)) is not None:
            self.object_id(oid, _join(where, key))


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _finite(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def trial_problems(data: Any) -> list[str]:
    """Every problem of a parsed traj_data.json that hplan would trip on, each with its key path."""
    if not isinstance(data, dict):
        return [f"the file must hold a JSON object, got {_show(data)}"]
    c = _Checker()
    task_type = c.field(data, "", "task_type", str)
    if task_type is not None and task_type not in TASK_TYPES:
        c.problems.append(f"unknown task_type {task_type!r}")
    pddl = c.field(data, "", "pddl_params", dict)
    if pddl is not None:
        for key in PDDL_KEYS[:-1]:
            if c.field(pddl, "pddl_params", key, str):
                c.object_type(pddl[key], f"pddl_params.{key}")
        c.field(pddl, "pddl_params", "object_sliced", bool)
    plan = c.field(data, "", "plan", dict)
    if plan is not None:
        _check_plan(c, plan)
    scene = c.field(data, "", "scene", dict)
    if scene is not None:
        _check_scene(c, scene)
    turk = c.field(data, "", "turk_annotations", dict)
    if turk is not None:
        anns = c.items(turk, "turk_annotations", "anns", dict)
        if "anns" in turk and not turk["anns"]:
            c.problems.append("turk_annotations.anns is empty")
        for where, ann in anns:
            c.field(ann, where, "task_desc", str)
            c.items(ann, where, "high_descs", str)
    return c.problems


def _check_plan(c: _Checker, plan: dict) -> None:
    if "low_actions" in plan and plan["low_actions"] == []:
        c.problems.append("plan.low_actions is empty: the expert's plan has no step")
    for where, step in c.items(plan, "plan", "low_actions", dict):
        api = c.field(step, where, "api_action", dict)
        action = None if api is None else c.field(api, f"{where}.api_action", "action", str)
        if action in INTERACTIONS:
            key = "receptacleObjectId" if action == "PutObject" else "objectId"
            c.object_id_field(api, f"{where}.api_action", key)
    for where, high in c.items(plan, "plan", "high_pddl", dict):
        action = c.field(high, where, "planner_action", dict)
        if action is None or c.field(action, f"{where}.planner_action", "action", str) != "PickupObject":
            continue
        c.object_id_field(action, f"{where}.planner_action", "objectId")
        source = action.get("coordinateReceptacleObjectId")
        if source and not (isinstance(source, list) and isinstance(source[0], str)):
            c.problems.append(
                f"{where}.planner_action.coordinateReceptacleObjectId must be a list [<type>, ...], got {_show(source)}"
            )


def _check_scene(c: _Checker, scene: dict) -> None:
    floor_plan = c.field(scene, "scene", "floor_plan", str)
    if floor_plan is not None and not re.fullmatch(r"FloorPlan\d+", floor_plan):
        c.problems.append(f"scene.floor_plan must be FloorPlan<n>, got {floor_plan!r}")
    for where, pose in c.items(scene, "scene", "object_poses", dict):
        name = c.field(pose, where, "objectName", str)
        if name is not None:
            c.object_type(name.split("_")[0], f"{where}.objectName")
        position = c.field(pose, where, "position", dict)
        for axis in "xyz" if position is not None else "":
            c.field(position, f"{where}.position", axis, float)
    init = c.field(scene, "scene", "init_action", dict)
    for axis in "xz" if init is not None else "":
        c.field(init, "scene.init_action", axis, float)
    for where, toggle in c.items(scene, "scene", "object_toggles", dict, optional=True):
        c.field(toggle, where, "objectType", str)
        c.field(toggle, where, "isOn", bool)
    c.field(scene, "scene", "dirty_and_empty", bool, optional=True)


def parse_trial(path: Path, split: str, task: str, max_file_mb: float = MAX_FILE_MB) -> Trial:
    """Read and validate one traj_data.json; its first problem raises DataError naming the file and key."""
    data = read_json(path, max_file_mb, "the trajectory file", REDOWNLOAD)
    problems = trial_problems(data)
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise DataError(path, problems[0] + more)
    return _trial_from_json(data, split, task)


def _trial_from_json(data: dict, split: str, task: str) -> Trial:
    """The Trial of a trajectory that `trial_problems` passed."""
    pddl, plan, scene = data["pddl_params"], data["plan"], data["scene"]
    annotations = tuple((a["task_desc"], tuple(a["high_descs"])) for a in data["turk_annotations"]["anns"])
    expert = expert_rollout(plan["low_actions"])
    mentioned = sorted({s.instance for s in expert if s.instance})
    poses = []
    for p in scene["object_poses"]:
        obj_type = p["objectName"].split("_")[0]
        pos = p["position"]
        poses.append(Pose(_object_id(obj_type, pos), obj_type, pos["x"], pos["y"], pos["z"]))
    sources: dict[str, str] = {}  # the first pickup of an instance tells where it starts
    for high in plan["high_pddl"]:
        action = high["planner_action"]
        if action["action"] == "PickupObject" and action.get("coordinateReceptacleObjectId"):
            sources.setdefault(action["objectId"], action["coordinateReceptacleObjectId"][0])
    init = scene["init_action"]
    spec = SceneSpec(
        floor_plan=scene["floor_plan"],
        agent_x=float(init["x"]),
        agent_z=float(init["z"]),
        poses=tuple(poses),
        object_toggles=tuple((t["objectType"], t["isOn"]) for t in scene.get("object_toggles", [])),
        dirty_and_empty=scene.get("dirty_and_empty", False),
        pickup_sources=tuple(sources.items()),
        mentioned_ids=tuple(mentioned),
        starts_in=_quirk_placements(data["task_type"], pddl, expert, poses),
    )
    return Trial(
        split=split,
        task=task,
        task_type=data["task_type"],
        pddl={k: pddl[k] for k in PDDL_KEYS},
        annotations=annotations,
        expert=tuple(expert),
        low_len=len(plan["low_actions"]),
        # its fields hold no dataclass (tuples and named tuples are JSON arrays)
        scene_json=json.dumps(_shallow(spec), separators=(",", ":"), allow_nan=False),
    )


def _quirk_placements(
    task_type: str, pddl: dict, expert: list[Subgoal], poses: list[Pose]
) -> tuple[tuple[str, str], ...]:
    """Where the poses contradict the expert plan, the plan wins (alfred-semantics §7):

    - pre-stacked: in 16 movable-receptacle trials the expert only carries the receptacle M to the parent,
      because in THOR the object already lies in M; the object instance nearest that M starts inside it.
    - slice in place: in 18 sliced trials the expert slices the object and never puts anything into the
      parent, because the whole object already lies there; it starts in the nearest parent instance.

    Returns (object id, receptacle id or receptacle type) pairs."""
    picked = [s.instance for s in expert if s.action == "PickupObject" and s.instance]
    if task_type == "pick_and_place_with_movable_recep" and not any(pddl["object_target"] in o for o in picked):
        movable = next((oid for oid in picked if type_of_id(oid) == pddl["mrecep_target"]), None)
        objects = [p for p in poses if p.type == pddl["object_target"]]
        if movable is None or not objects:
            return ()
        mx, my, mz = (float(v) for v in movable.split("|")[1:4])
        nearest = min(objects, key=lambda p: ((p.x - mx) ** 2 + (p.y - my) ** 2 + (p.z - mz) ** 2, p.id))
        return ((nearest.id, movable),)
    put_types = {type_of_id(s.instance) for s in expert if s.action == "PutObject" and s.instance}
    sliced = [s.instance for s in expert if s.action == "SliceObject" and s.instance]
    if pddl["object_sliced"] and sliced and pddl["parent_target"] and pddl["parent_target"] not in put_types:
        return ((sliced[0], pddl["parent_target"]),)
    return ()


def _object_id(obj_type: str, pos: dict) -> str:
    """THOR's objectId for a pose: `Type|+x.xx|+y.yy|+z.zz`."""
    return f"{obj_type}|{pos['x']:+06.2f}|{pos['y']:+06.2f}|{pos['z']:+06.2f}"


# --- the index ------------------------------------------------------------------------------------


def _stamp(root: Path, split_file: str, split: str, tasks: list[str], max_file_mb: float) -> list[list]:
    """Sizes and mtimes of every source file of the split: the index is valid while these hold. Each must be
    a regular file within the cap (checked here, before the index could stand in for it)."""
    out = []
    sources = [(root / split_file, "the split file", SPLIT_FIX)]
    sources += [(trial_path(root, split, t), "the trajectory file", REDOWNLOAD) for t in tasks]
    for path, what, fix in sources:
        st = stat_data_file(path, max_file_mb, what, fix)
        out.append([str(path), st.st_size, st.st_mtime_ns])
    return out


def _index_path(cache_dir: Path, root: Path, split: str) -> Path:
    tag = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:12]
    return cache_dir / f"index-{split}-{tag}.json"


def _scene_from_index(s: dict) -> SceneSpec:
    return SceneSpec(
        floor_plan=s["floor_plan"],
        agent_x=s["agent_x"],
        agent_z=s["agent_z"],
        poses=tuple(Pose(*p) for p in s["poses"]),
        object_toggles=tuple(tuple(t) for t in s["object_toggles"]),
        dirty_and_empty=s["dirty_and_empty"],
        pickup_sources=tuple(tuple(p) for p in s["pickup_sources"]),
        mentioned_ids=tuple(s["mentioned_ids"]),
        starts_in=tuple(tuple(p) for p in s["starts_in"]),
    )


def _shallow(obj: Any) -> dict[str, Any]:
    """A dataclass's fields by name, as they are: what asdict gives for one holding no dataclass, without its
    deep copy of every value."""
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


def _trial_to_index(t: Trial) -> dict[str, Any]:
    """What the index keeps of a trial (`_trial_from_index` reads it back): its sub-goals are its only
    dataclasses."""
    return {**_shallow(t), "expert": [_shallow(g) for g in t.expert]}


def _trial_from_index(d: dict) -> Trial:
    return Trial(
        split=d["split"],
        task=d["task"],
        task_type=d["task_type"],
        pddl=d["pddl"],
        annotations=tuple((a[0], tuple(a[1])) for a in d["annotations"]),
        expert=tuple(Subgoal(**g) for g in d["expert"]),
        low_len=d["low_len"],
        scene_json=d["scene_json"],
    )


def load_trials(
    root: Path, split_file: str, split: str, cache_dir: Path, max_file_mb: float = MAX_FILE_MB
) -> dict[str, Trial]:
    """Every trial of `split` by task path, from the index when it is still valid."""
    return _trials(root, split_file, split, split_entries(root, split_file, split, max_file_mb), cache_dir, max_file_mb)


# The trials this process last read or built, by index file: a command that loads a split again (an estimate's
# pool, collect and relabel stages each load train) takes them as they are while the sources' stamp and the index
# file are unchanged. A trial is frozen, and its scene is then decoded once.
_loaded: dict[Path, tuple[tuple, dict[str, Trial]]] = {}


def _trials(
    root: Path, split_file: str, split: str, entries: list[tuple[str, int]], cache_dir: Path, max_file_mb: float
) -> dict[str, Trial]:
    """The trials of the split's `entries` (read from the split file once, by the caller)."""
    tasks = sorted({task for task, _ in entries})
    stamp = _stamp(root, split_file, split, tasks, max_file_mb)
    index = _index_path(cache_dir, root, split)
    key = index.absolute()  # the same file whatever the working directory when it is looked up again
    seen = _loaded.get(key)
    if seen is not None and seen[0] == (stamp, file_id(index)):
        return dict(seen[1])
    trials = _read_or_build(index, stamp, root, split, tasks, max_file_mb)
    _loaded[key] = ((stamp, file_id(index)), trials)
    return dict(trials)


def _read_or_build(
    index: Path, stamp: list[list], root: Path, split: str, tasks: list[str], max_file_mb: float
) -> dict[str, Trial]:
    """The trials from the index when it vouches for `stamp`, else parsed from their files (and indexed)."""
    try:
        # the index holds less than its sources: that bounds what a damaged or swapped one may make us read
        cap = sum(size for _, size, _ in stamp) / 2**20
        head, _, body = read_data_file(index, cap, "the index", "").partition(b"\n")
        meta = json.loads(head)
        if meta == {"version": INDEX_VERSION, "stamp": stamp, "sha256": hashlib.sha256(body).hexdigest()}:
            return {d["task"]: _trial_from_index(d) for d in json.loads(body)}
    except (HplanError, ValueError, AttributeError, KeyError, TypeError):
        pass  # absent, stale or corrupt: rebuild it below
    trials = {t: parse_trial(trial_path(root, split, t), split, t, max_file_mb) for t in tasks}
    _write_index(index, stamp, [_trial_to_index(t) for t in trials.values()])
    return trials


def _write_index(path: Path, stamp: list[list], trials: list[dict]) -> None:
    """The index: a line naming its version, the sources' stamp and the digest of the next line, which holds
    the trials. The digest vouches for every byte, so that an edited or damaged index is rebuilt, never read
    in part (a trial's scene is decoded only when first used). Written atomically: a stopped build leaves
    neither half an index nor a temporary file behind."""
    body = json.dumps(trials, separators=(",", ":"), allow_nan=False).encode()
    head = json.dumps({"version": INDEX_VERSION, "stamp": stamp, "sha256": hashlib.sha256(body).hexdigest()})
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, head.encode() + b"\n" + body)
    except OSError as error:
        raise UsageError(
            f"{path}: the data index cannot be written ({error.strerror}): move aside what is in its way, or "
            "set data.cache_dir to a writable folder"
        ) from None


def load_episodes(
    root: Path, split_file: str, split: str, cache_dir: Path, max_file_mb: float = MAX_FILE_MB
) -> list[Episode]:
    """The episodes of `split` in the split file's order."""
    entries = split_entries(root, split_file, split, max_file_mb)
    trials = _trials(root, split_file, split, entries, cache_dir, max_file_mb)
    episodes = []
    for task, repeat_idx in entries:
        trial = trials[task]
        if repeat_idx >= len(trial.annotations):
            raise _repeat_error(root, split, task, repeat_idx, trial)
        episodes.append(Episode(trial, repeat_idx))
    return episodes


def config_episodes(data: Any, split: str) -> list[Episode]:
    """The episodes of `split` as a config's data.* settings say (root, split file, index cache, size cap)."""
    return load_episodes(Path(data.root), data.split_file, split, Path(data.cache_dir), data.max_file_mb)


def _repeat_error(root: Path, split: str, task: str, repeat_idx: int, trial: Trial) -> DataError:
    return DataError(
        trial_path(root, split, task),
        f"the split file names repeat_idx {repeat_idx} but the file has {len(trial.annotations)} annotations",
    )


# --- hplan data check -----------------------------------------------------------------------------

LAYOUT_FIX = "re-download ALFRED's layouts/"


def check_split(root: Path, split_file: str, split: str, max_file_mb: float = MAX_FILE_MB) -> Iterator[DataError]:
    """Every problem of every file of `split`, each with its file and key, one after another (never stopping
    at the first): the split's entries, each trajectory, and the layouts of its scenes."""
    try:
        entries = split_entries(root, split_file, split, max_file_mb)
    except DataError as err:  # an empty split or a malformed entry: nothing more to check here
        yield err
        return
    repeats: dict[str, list[int]] = {}
    for task, repeat_idx in entries:
        repeats.setdefault(task, []).append(repeat_idx)
    floor_plans = set()
    for task in sorted(repeats):
        path = trial_path(root, split, task)
        try:
            data = read_json(path, max_file_mb, "the trajectory file", REDOWNLOAD)
        except DataError as err:
            yield err
            continue
        problems = trial_problems(data)
        yield from (DataError(path, p, REDOWNLOAD) for p in problems)
        if problems:
            continue
        trial = _trial_from_json(data, split, task)
        bad = [r for r in repeats[task] if r >= len(trial.annotations)]
        if bad:
            yield _repeat_error(root, split, task, bad[0], trial)
        floor_plans.add(trial.scene.floor_plan)
    for floor_plan in sorted(floor_plans):
        yield from layout_problems(root, floor_plan, max_file_mb)


def layout_problems(root: Path, floor_plan: str, max_file_mb: float = MAX_FILE_MB) -> list[DataError]:
    """Every problem of a scene's two layout files, each with its file and key."""
    return _layout_files(root, floor_plan, max_file_mb)[0]


def read_layout(
    root: Path, floor_plan: str, max_file_mb: float = MAX_FILE_MB
) -> tuple[tuple[str, ...], tuple[tuple[str, float, float], ...]]:
    """A scene's layout: the types present and each receptacle with the (x, z) to interact from; the first
    problem raises its DataError."""
    problems, (types, poses) = _layout_files(root, floor_plan, max_file_mb)
    if problems:
        raise problems[0]
    return tuple(types), tuple((rid, float(p[0]), float(p[1])) for rid, p in sorted(poses.items()))


def _layout_files(root: Path, floor_plan: str, max_file_mb: float) -> tuple[list[DataError], tuple[Any, Any]]:
    """The problems of `-objects.json` (the types present) and `-openable.json` (receptacle objectId -> x, z,
    rotation, horizon to interact from), and their contents."""
    problems, contents = [], []
    for name in ("objects", "openable"):
        path = root / "layouts" / f"{floor_plan}-{name}.json"
        try:
            data = read_json(path, max_file_mb, "the scene layout", LAYOUT_FIX)
        except DataError as err:
            problems.append(err)
            contents.append(None)
            continue
        c = _Checker()
        if name == "objects" and c.value(data, "the file", list) is not None:
            for i, object_type in enumerate(data):
                c.value(object_type, f"[{i}]", str)
        if name == "openable" and c.value(data, "the file", dict) is not None:
            for rid, pose in data.items():
                c.object_id(rid, rid)
                if c.value(pose, rid, list) is not None and len(pose) < 2:
                    c.problems.append(f"{rid} must list at least x and z, got {_show(pose)}")
                for i, v in enumerate(pose[:2] if isinstance(pose, list) else []):
                    c.value(v, f"{rid}[{i}]", float)
        problems += [DataError(path, p, LAYOUT_FIX) for p in c.problems]
        contents.append(data)
    return problems, (contents[0], contents[1])
