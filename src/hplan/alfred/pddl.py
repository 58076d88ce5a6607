"""The seven latent PDDL arguments the Adapter predicts, their natural-language renderings, and the task
renamed from them (the paper's φ(P), used to relabel hindsight rollouts)."""

from __future__ import annotations

import re
from dataclasses import dataclass, fields
from functools import lru_cache

from hplan.alfred.dataset import Trial

STATE_OF_TASK = {
    "pick_clean_then_place_in_recep": "clean",
    "pick_heat_then_place_in_recep": "heat",
    "pick_cool_then_place_in_recep": "cool",
}
STATES = ("None", "clean", "heat", "cool")
NONE = "None"


@dataclass(frozen=True)
class PddlArgs:
    object_target: str = NONE
    parent_target: str = NONE
    mrecep_target: str = NONE
    toggle_target: str = NONE
    object_state: str = NONE
    object_sliced: bool = False
    two_object: bool = False

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def of_trial(cls, trial: Trial) -> PddlArgs:
        """The ground truth for a trial, from its pddl_params and task type."""
        p = trial.pddl
        return cls(
            object_target=p["object_target"] or NONE,
            parent_target=p["parent_target"] or NONE,
            mrecep_target=p["mrecep_target"] or NONE,
            toggle_target=p["toggle_target"] or NONE,
            object_state=STATE_OF_TASK.get(trial.task_type, NONE),
            object_sliced=bool(p["object_sliced"]),
            two_object=trial.task_type == "pick_two_obj_and_place",
        )

    def as_dict(self) -> dict[str, str | bool]:
        return {f.name: getattr(self, f.name) for f in fields(self)}  # not asdict: its deep copy is slow

    def render(self) -> str:
        """The `Predict:` block of the appendix: one `key: value` line per argument, in its order."""
        return "\n".join(f"{k}: {getattr(self, k)}" for k in PREDICT_ORDER)

    def knowledge(self) -> str:
        """The prediction in words, for the actors and the critic ("Your knowledge about this task is: ...")."""
        parts = []
        if self.object_target != NONE:
            obj = f"two {self.object_target}" if self.two_object else f"a {self.object_target}"
            parts.append(f"the target object is {obj}")
        if self.object_sliced:
            parts.append("it must be sliced first")
        if self.object_state != NONE:
            parts.append(f"it must be {_PAST[self.object_state]}")
        if self.mrecep_target != NONE:
            parts.append(f"it goes into a {self.mrecep_target}")
        if self.parent_target != NONE:
            parts.append(f"the destination is the {self.parent_target}")
        if self.toggle_target != NONE:
            parts.append(f"it must be examined under a {self.toggle_target} switched on")
        return "; ".join(parts) + "." if parts else NOTHING_KNOWN

    @classmethod
    @lru_cache(maxsize=4096)
    def from_knowledge(cls, text: str) -> PddlArgs:
        """The inverse of `knowledge`: a reader of a rendered prompt gets the arguments back from the words
        (memoised: every prompt of an episode says the same)."""
        values: dict[str, str | bool] = {}
        for part in text.strip().removesuffix(".").split("; "):
            for pattern, key in _KNOWLEDGE:
                m = re.fullmatch(pattern, part)
                if m:
                    values[key] = m.group(1) if m.groups() else True
                    if key == "object_target":
                        values["two_object"] = part.startswith("the target object is two")
        if "object_state" in values:
            values["object_state"] = _STATE_OF_PAST[str(values["object_state"])]
        return cls(**values)  # type: ignore[arg-type]

    def task_text(self) -> str:
        """φ(P): the task renamed from its arguments, e.g. "Pick up one cooled Potato and put it on the
        SideTable." The hindsight relabeling describes what a rollout achieved in these words."""
        count = "two" if self.two_object else "one"
        words = [_PAST.get(self.object_state, ""), "sliced" if self.object_sliced else ""]
        adjective = " ".join(w for w in words if w)
        obj = f"{count} {adjective + ' ' if adjective else ''}{self.object_target}"
        if self.toggle_target != NONE:
            return f"Pick up {obj} and examine it under the {self.toggle_target}."
        if self.mrecep_target != NONE:
            return f"Put {obj} in a {self.mrecep_target} and put it on the {self.parent_target}."
        return f"Pick up {obj} and put it on the {self.parent_target}."

    @classmethod
    def parse(cls, text: str) -> PddlArgs:
        """The `key: value` lines of a reply; raises ValueError if a key is missing or a value is unknown."""
        found: dict[str, str] = {}
        for line in text.splitlines():
            m = re.match(r"\s*([a-z_]+)\s*:\s*(\S+)", line)
            if m and m.group(1) in cls.keys():
                found.setdefault(m.group(1), m.group(2).strip().rstrip(".,"))
        missing = [k for k in cls.keys() if k not in found]
        if missing:
            raise ValueError(f"the prediction lacks {', '.join(missing)}")
        values: dict[str, str | bool] = dict(found)
        for key in ("object_sliced", "two_object"):
            if found[key] not in ("True", "False"):
                raise ValueError(f"{key} must be True or False, not {found[key]!r}")
            values[key] = found[key] == "True"
        if found["object_state"] not in STATES:
            raise ValueError(f"object_state must be one of {', '.join(STATES)}, not {found['object_state']!r}")
        return cls(**values)  # type: ignore[arg-type]


_PAST = {"clean": "cleaned", "heat": "heated", "cool": "cooled"}
_STATE_OF_PAST = {v: k for k, v in _PAST.items()}
NOTHING_KNOWN = "nothing is known."
# the appendix's order of the `Predict:` lines
PREDICT_ORDER = (
    "mrecep_target",
    "object_sliced",
    "object_target",
    "parent_target",
    "toggle_target",
    "object_state",
    "two_object",
)
# each phrase of `knowledge` and the argument it states
_KNOWLEDGE = (
    (r"the target object is (?:a|two) (\w+)", "object_target"),
    (r"it must be sliced first", "object_sliced"),
    (r"it must be (cleaned|heated|cooled)", "object_state"),
    (r"it goes into a (\w+)", "mrecep_target"),
    (r"the destination is the (\w+)", "parent_target"),
    (r"it must be examined under a (\w+) switched on", "toggle_target"),
)
