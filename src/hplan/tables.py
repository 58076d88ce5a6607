"""The paper's tables from evaluation run folders: `runs/eval/<planner>-<split>/metrics.json` in, pandas frames
out, written as Markdown, CSV and LaTeX, each with a header that says how it was made.

Every table function returns `(DataFrame, Provenance)`; `write_table` writes `<name>.md`, `.csv` and `.tex`.
The tables `hplan tables` makes are registered in `TABLES` (`register`, at the end of this module): the CLI
lists them, `hplan estimate --table` prices the planners they need, and a new table is a function and one
`register` line.
Rates are shown in percent with one decimal, sub-goal lengths with two; a missing figure is "—" in Markdown
and LaTeX and an empty cell in CSV. A figure's companions are columns of their own in the CSV and join its
cell in Markdown and LaTeX: `<c> lo` and `<c> hi` (its 95 % interval, hplan.intervals) as "[lo, hi]",
`<c> sd` (the spread across pool seeds) as "± sd", `<c> share` (percent of the episodes) as "(share %)", and
`<c> p` (a paired test against the base method) as a mark, * for p < 0.05 and ns otherwise.

The paper's published figures (PAPER_TABLE1 to PAPER_TABLE5, recorded below
with their source) stand beside ours in columns marked paper, and every header says the paper's setting.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from hplan import intervals as iv
from hplan import results
from hplan.alfred.pddl import PddlArgs
from hplan.alfred.stats import PAPER_TABLE4
from hplan.alfred.vocab import TASK_TYPES
from hplan.artifacts import read_json
from hplan.compare import both_completed
from hplan.errors import UsageError
from hplan.failures import CATEGORIES
from hplan.files import write_atomic

SPLITS: tuple[str, ...] = ("valid_seen", "valid_unseen")
PLANNERS: tuple[str, ...] = ("hindsight", "llm_planner", "open_loop", "oracle")
ABLATIONS: dict[str, str] = {
    "hindsight": "Hindsight Planner",
    "no_adapter": "w/o Adapter",
    "no_hindsight": "w/o hindsight",
}
PAPER = (
    'Yang et al., "Hindsight Planner: A Closed-Loop Few-Shot Planner for Embodied Instruction Following", '
    "arXiv:2412.19562"
)
PAPER_SETTING = (
    "GPT-4 Turbo at temperature 0, HLSM's pretrained navigation, perception and low-level controller, "
    "K = 5 examples for the Adapter and 2 for the Actors and Critic, beam search depth and width 2; "
    "a single run, no intervals"
)
MISSING = "—"
LOW_INST = "LLM-Planner (low inst.)"


def _sr_gc(**splits: tuple[float, float | None]) -> dict[str, float]:
    """`split=(SR, GC)` as {"<split> SR": SR, "<split> GC": GC}; a figure the paper does not give is left out."""
    return {
        f"{s} {m}": v for s, pair in splits.items() for m, v in zip(("SR", "GC"), pair, strict=True) if v is not None
    }


# The paper's published figures, in percent, from PAPER ("Hindsight Planner: A Closed-Loop Few-Shot Planner for
# Embodied Instruction Following", arXiv 2412.19562), Tables 1-5, as the project's paper-figures.md gives them
# (checked against the paper's LaTeX source). All are ALFRED with HLSM's controller and GPT-4 Turbo (PAPER_SETTING).
# Table 1: the test splits, other methods (full = fully supervised, few = few-shot); model -> figures.
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "HiTUT": _sr_gc(test_seen=(13.63, 21.11), test_unseen=(11.12, 17.89)),
    "HLSM": _sr_gc(test_seen=(25.11, 35.79), test_unseen=(20.27, 27.24)),
    "FILM": _sr_gc(test_seen=(28.83, 39.55), test_unseen=(27.80, 38.52)),
    "MCR-Agent": _sr_gc(test_seen=(30.13, None), test_unseen=(17.04, None)),
    "FILM (low inst.)": _sr_gc(test_seen=(0.00, 4.23), test_unseen=(0.20, 6.71)),
    "LLM-Planner": _sr_gc(test_seen=(15.33, 24.57), test_unseen=(13.41, 22.80)),
    LOW_INST: _sr_gc(test_seen=(18.80, 26.77), test_unseen=(16.42, 23.37)),  # step-by-step instructions given too
    "Socratic-Planner": _sr_gc(test_seen=(13.24, 21.51), test_unseen=(10.66, 19.53)),
    "Hindsight Planner": _sr_gc(test_seen=(25.51, 34.74), test_unseen=(18.77, 28.29)),
}
# Table 2: the same low-level controller (HLSM), valid and test splits; model -> figures. HLSM is fully supervised.
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "HLSM": _sr_gc(
        valid_seen=(29.63, 38.74), valid_unseen=(18.28, 31.24), test_seen=(25.11, 35.79), test_unseen=(20.27, 27.24)
    ),
    "LLM-Planner": _sr_gc(
        valid_seen=(13.53, 28.28), valid_unseen=(12.92, 25.35), test_seen=(15.33, 24.57), test_unseen=(13.41, 22.80)
    ),
    "Socratic-Planner": _sr_gc(
        valid_seen=(14.88, 25.47), valid_unseen=(13.40, 24.91), test_seen=(13.24, 21.51), test_unseen=(10.66, 19.53)
    ),
    "Hindsight Planner": _sr_gc(
        valid_seen=(25.61, 34.95), valid_unseen=(19.00, 29.90), test_seen=(25.51, 34.74), test_unseen=(18.77, 28.29)
    ),
}
# Table 3: the ablation on the valid splits; planner -> figures.
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "hindsight": _sr_gc(valid_seen=(25.61, 34.95), valid_unseen=(19.00, 29.90)),
    "no_adapter": _sr_gc(valid_seen=(23.17, 33.28), valid_unseen=(14.99, 27.36)),
    "no_hindsight": _sr_gc(valid_seen=(23.53, 32.76), valid_unseen=(16.32, 28.06)),
}
# Table 4 (the expert's average sub-goal length per task type) is hplan.alfred.stats.PAPER_TABLE4.
# Table 5: SR per task type on valid_seen; planner -> task type -> SR. The paper's columns, in its order.
_PAPER_TABLE5_COLUMNS = (
    "look_at_obj_in_light",  # Examine
    "pick_and_place_simple",  # Pick
    "pick_clean_then_place_in_recep",  # Clean
    "pick_and_place_with_movable_recep",  # Stack
    "pick_two_obj_and_place",  # Pick Two
    "pick_heat_then_place_in_recep",  # Heat
    "pick_cool_then_place_in_recep",  # Cool
)
PAPER_TABLE5: dict[str, dict[str, float]] = {
    planner: dict(zip(_PAPER_TABLE5_COLUMNS, figures, strict=True))
    for planner, figures in (
        ("hindsight", (40.42, 50.00, 15.18, 9.56, 30.65, 7.48, 21.43)),
        ("no_hindsight", (39.36, 49.29, 16.96, 7.82, 29.84, 7.47, 10.31)),
        ("no_adapter", (35.10, 47.10, 8.93, 6.09, 32.25, 9.34, 18.26)),
    )
}
PAPER_TABLE5_SPLIT = "valid_seen"


@dataclass(frozen=True)
class Run:
    """One evaluation run: its folder name, its metrics.json path and contents, and its planner's config (from
    config.yaml beside; empty where there is none, i.e. the planner's defaults)."""

    name: str
    path: Path
    metrics: dict[str, Any]
    planner: dict[str, Any] = field(default_factory=dict)

    @property
    def step_instructions(self) -> bool:
        """Whether the planner saw the annotation's step-by-step instructions (the paper's "low inst.")."""
        return bool(self.planner.get("step_instructions"))

    @cached_property
    def records(self) -> pd.DataFrame | None:
        """The run's episodes (hplan.results.load of episodes.jsonl beside metrics.json), for paired tests;
        None without."""
        if not self.path.with_name("episodes.jsonl").is_file():
            return None
        _, records = results.episode_records(self.path.parent)
        return results.frame(records, self.metrics.get("failure_of"))  # metrics.json, read once by load_run

    def figures(self, task_type: str | None = None) -> dict[str, Any]:
        """metrics.json's figures overall, or of one task type ({} where it has none)."""
        if task_type is None:
            return self.metrics.get("overall") or {}
        return (self.metrics.get("by_task_type") or {}).get(task_type) or {}

    def interval(self, metric: str, task_type: str | None = None) -> list[float] | None:
        """metrics.json's 95 % interval of a metric (None for a run made before hplan gave intervals)."""
        ci = self.metrics.get("ci") or {}
        block = ci.get("overall") if task_type is None else (ci.get("by_task_type") or {}).get(task_type)
        return (block or {}).get(metric)


@dataclass
class Provenance:
    """How a table was made: its title, the runs behind it and notes; `lines()` is the header text."""

    title: str
    runs: list[Run]
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        splits = sorted({str(r.metrics.get("split")) for r in self.runs})
        folders = sorted({str(r.path.parent.parent) for r in self.runs})
        out = [self.title, f"runs from {', '.join(folders)}; splits: {', '.join(splits)}", *_settings_lines(self.runs)]
        for r in self.runs:
            m = r.metrics
            out.append(
                f"run {r.name}: planner {m.get('planner')}, split {m.get('split')}, {coverage(m)}, "
                f"created {m.get('created', 'unknown')}, git {m.get('git_commit', 'unknown')}, "
                f"config {m.get('config_hash', 'unknown')}"
                + (", with step-by-step instructions" if r.step_instructions else "")
            )
        partial = list(dict.fromkeys(r.name for r in self.runs if _is_subset(r.metrics)))
        if partial:
            out.append(
                f"note: SUBSET RUNS: {', '.join(partial)} ran fewer episodes than their split holds (--limit), taken "
                "as asked: their figures are of those episodes only, not of the whole split"
            )
        out += _made_before([r for r in self.runs if "ci" not in r.metrics], "intervals")
        commits = {r.metrics.get("git_commit", "unknown") for r in self.runs}
        if len(commits) > 1:
            out.append(f"note: the runs were made at different git commits ({', '.join(sorted(commits))})")
        return out + self.notes

    def __str__(self) -> str:
        return "\n".join(self.lines())


def llm_label(metrics: Mapping[str, Any]) -> str:
    """The LLM a run used; the offline backend is named by its description, never as a model."""
    llm = metrics.get("llm") or {}
    if llm.get("backend") == "offline":
        return str(llm.get("description") or "offline backend (no LLM)")
    return f"{llm.get('backend', 'unknown')} backend, model {llm.get('model', 'unknown')}"


def executor_label(metrics: Mapping[str, Any]) -> str:
    """The executor settings of a run, `key=value` in the order metrics.json gives them."""
    executor = metrics.get("executor") or {}
    return ", ".join(f"{k}={v}" for k, v in executor.items()) or "unknown"


def _made_before(runs: Sequence[Run], what: str) -> list[str]:
    """A note naming the runs made before hplan recorded `what`, and how to add it without losing work."""
    if not runs:
        return []
    return [
        f"note: {', '.join(r.name for r in runs)} have no {what}: made before hplan recorded them; run their "
        "`hplan eval` again, which reuses every episode and rewrites metrics.json"
    ]


def _episodes(metrics: Mapping[str, Any]) -> Any:
    return metrics.get("episodes", (metrics.get("overall") or {}).get("episodes", "?"))


def _is_subset(metrics: Mapping[str, Any]) -> bool:
    """Whether the run holds fewer episodes than its split (its errored ones count as run)."""
    total = metrics.get("split_episodes")
    return total is not None and _episodes(metrics) + metrics.get("errored", 0) < total


def coverage(metrics: Mapping[str, Any]) -> str:
    """ "60 of 820 episodes" for a run over part of its split, else "820 episodes"; errored ones said."""
    errored = f" ({metrics['errored']} errored, left out)" if metrics.get("errored") else ""
    if _is_subset(metrics):
        return f"{_episodes(metrics)} of {metrics['split_episodes']} episodes{errored}"
    return f"{_episodes(metrics)} episodes{errored}"


def _settings_lines(runs: Sequence[Run]) -> list[str]:
    """One line per setting when all runs agree; otherwise say it differs and list each run's."""
    lines = []
    for what, label in (("LLM", llm_label), ("executor", executor_label)):
        by_run = {r.name: label(r.metrics) for r in runs}
        if len(set(by_run.values())) <= 1:
            lines.append(f"{what}: {next(iter(by_run.values()), 'unknown')}")
        else:
            lines.append(f"{what} DIFFERS between runs:")
            lines += [f"{what} of {name}: {value}" for name, value in by_run.items()]
    return lines


def run_name(planner: str, split: str) -> str:
    return f"{planner}-{split}"


def _subset_runs(eval_dir: Path, planner: str, split: str) -> list[Path]:
    """The folders of `planner`'s runs over the first N episodes of `split` (`<planner>-<split>-first<N>`, as
    `hplan eval --limit N` names them) that hold metrics.json, the largest first."""
    name = re.compile(rf"{re.escape(run_name(planner, split))}-first([0-9]+)")
    runs = [
        (int(m[1]), p)
        for p in Path(eval_dir).glob(f"{run_name(planner, split)}-first*")
        if (m := name.fullmatch(p.name)) and (p / "metrics.json").is_file()
    ]
    return [p for _, p in sorted(runs, reverse=True)]


def find_run(eval_dir: Path, planner: str, split: str) -> Path | None:
    """The run folder a table takes for `planner` on `split`: its whole-split run, else its largest subset run
    (`refuse_subsets` keeps that out of a table unless asked); None for neither."""
    whole = Path(eval_dir) / run_name(planner, split)
    return whole if (whole / "metrics.json").is_file() else next(iter(_subset_runs(eval_dir, planner, split)), None)


def refuse_subsets(prov: Provenance) -> None:
    """Refuse a table that would take runs over part of their split (`hplan tables --allow-subset` asks)."""
    partial = [r for r in prov.runs if _is_subset(r.metrics)]
    if partial:
        names = ", ".join(f"{r.path.parent} ({coverage(r.metrics)})" for r in partial)
        raise UsageError(
            f"the table would take runs over part of their split: {names}; run the whole split "
            "(`hplan eval --split <split> planner=<planner>`, with --overwrite if it refuses the earlier run's "
            "config), or pass --allow-subset to table them as they are (the header then says so)"
        )


def load_run(eval_dir: Path, planner: str, split: str) -> Run:
    """Read the metrics.json of `find_run`'s folder; a missing or wrong one is a UsageError saying what to run."""
    name = run_name(planner, split)
    found = find_run(eval_dir, planner, split)
    path = (found or Path(eval_dir) / name) / "metrics.json"
    command = f"hplan eval --split {split} planner={planner}"
    make = f"run `{command}`"
    metrics = read_json(path, command)  # a newer schema_version is refused
    manifest = path.with_name("manifest.json")  # when and how long: kept apart so metrics.json is reproducible
    if manifest.is_file():
        metrics = {**read_json(manifest, command), **metrics}
    if metrics.get("split") != split or metrics.get("planner") != planner:
        raise UsageError(
            f"{path} holds planner {metrics.get('planner')} on {metrics.get('split')}, "
            f"not {planner} on {split}: {make} (with --overwrite) to replace it"
        )
    return Run(path.parent.name, path, metrics, _planner_config(path.with_name("config.yaml"), make))


def _planner_config(path: Path, make: str) -> dict[str, Any]:
    """The `planner` section of a run's resolved config.yaml ({} where the run folder has none)."""
    if not path.is_file():
        return {}
    try:
        config = yaml.safe_load(path.read_text())
    except yaml.YAMLError:
        config = None
    if not isinstance(config, dict) or not isinstance(config.get("planner", {}), dict):
        raise UsageError(f"{path} is not a run's config (YAML with a planner section): {make} again")
    return config.get("planner", {})


def _planners_present(eval_dir: Path, splits: Sequence[str]) -> list[str]:
    """Planners with a `<planner>-<split>` (or `-first<N>`) folder holding metrics.json, for any of `splits`."""
    found = set()
    for path in Path(eval_dir).glob("*/metrics.json"):
        name = path.parent.name
        for split in splits:
            if match := re.fullmatch(rf"([^.].*)-{re.escape(split)}(-first[0-9]+)?", name):
                found.add(match[1])
    return sorted(found)


def _num(x: Any, digits: int) -> float:
    return math.nan if x is None else round(float(x), digits)


def _pct(x: Any) -> float:
    """A rate in [0, 1] as percent with one decimal (NaN where missing)."""
    return math.nan if x is None else round(100 * float(x), 1)


def _rate(run: Run | None, label: str, metric: str, task_type: str | None = None) -> dict[str, float]:
    """A run's rate (%) as `label` with its 95 % interval as `label lo` / `label hi` (NaN where missing)."""
    ci = (run.interval(metric, task_type) if run else None) or [None, None]
    value = run.figures(task_type).get(metric) if run else None
    return {label: _pct(value), f"{label} lo": _pct(ci[0]), f"{label} hi": _pct(ci[1])}


def _ours(runs: Mapping[str, Run], splits: Sequence[str]) -> dict[str, float]:
    """Our SR and GC (%) per split with their intervals (NaN for a split without a run)."""
    row: dict[str, float] = {}
    for split in splits:
        for metric in ("SR", "GC"):
            row.update(_rate(runs.get(split), f"{split} {metric}", metric))
    return row


def _pooled(runs: Sequence[Run]) -> pd.DataFrame:
    """The episode records of runs of one variant over several pool seeds as one run: each episode id is
    prefixed with its seed's place, so two variants pair seed by seed; the trial stays the cluster."""
    pooled = []
    for i, run in enumerate(runs):
        if run.records is None:
            raise UsageError(
                f"{run.path.parent} has no episodes.jsonl, which pooling seeds needs: run its `hplan eval` again"
            )
        pooled.append(run.records.assign(episode_id=f"{i}:" + run.records["episode_id"]))
    return pd.concat(pooled, ignore_index=True)


def _paired(runs: Sequence[Run], bases: Sequence[Run]) -> dict[str, iv.Paired] | None:
    """A variant's runs against the base method's (one per pool seed, in one order) on the episodes both
    completed, overall ("all") and per task type; None where a run lacks its episode records."""
    if any(r.records is None for r in (*runs, *bases)):
        return None
    a, b = both_completed(_pooled(runs), _pooled(bases))
    return iv.compare_records(a, b) if len(a) else None


def _delta(paired: iv.Paired | None, label: str, fallback: float | None = None) -> dict[str, float]:
    """A paired difference in points as `label`, its interval and its McNemar p (`label p`); without records
    only the unpaired `fallback`."""
    if paired is None:
        return {label: _pct(fallback), f"{label} lo": math.nan, f"{label} hi": math.nan, f"{label} p": math.nan}
    lo, hi = paired.sr_ci or [None, None]
    return {label: _pct(paired.sr_diff), f"{label} lo": _pct(lo), f"{label} hi": _pct(hi), f"{label} p": paired.p_value}


def _interval_lines(runs: Sequence[Run], paired: bool) -> list[str]:
    """What the brackets and the marks mean, for a table's header."""
    lines = [f"[lo, hi]: {iv.METHOD}; an interval of a handful of episodes or trials is wide or collapses to a point"]
    if paired:
        lines.append(
            f"Δ: the difference to the Hindsight Planner, {iv.PAIRED_METHOD}; *: significant at 0.05 (McNemar "
            "p < 0.05), ns: not significant; — where a run has no episodes.jsonl to pair"
        )
        sizes = {r.name: len(r.records) for r in runs if r.records is not None}
        if len(set(sizes.values())) > 1:
            lines.append("paired on the episodes both runs completed: the runs cover different episodes")
    return lines


def _paper_rates(paper: Mapping[str, float], splits: Sequence[str]) -> dict[str, float]:
    """The paper's SR and GC per split, in columns marked paper (NaN where it reports none)."""
    return {
        f"paper {split} {metric}": paper.get(f"{split} {metric}", math.nan)
        for split in splits
        for metric in ("SR", "GC")
    }


def _paper_lines(runs: Sequence[Run], tables: str) -> list[str]:
    """The citation and the paper's setting, and why our figures are not the paper's experiment."""
    lines = [
        f"paper: {PAPER}, {tables}; its figures are in the columns marked paper (— where it reports none)",
        f"paper's setting: {PAPER_SETTING}",
        "ours: hplan's symbolic executor stands in for HLSM's controller, so even a GPT-4 Turbo run is not the "
        "paper's experiment",
    ]
    if any((r.metrics.get("llm") or {}).get("backend") == "offline" for r in runs):
        lines.append(
            "ours: the offline in-context backend is a deterministic learner, not an LLM: its figures measure "
            "no LLM and are not comparable with the paper's GPT-4 Turbo figures"
        )
    return lines


def _paper_model(runs: Sequence[Run]) -> str | None:
    """The paper's row (Tables 1 and 2) that a planner's runs compare with, None for none. LLM-Planner given the
    step-by-step instructions is the paper's "low inst." row; one row needs one setting on every split."""
    if not runs:
        return None
    if len({r.step_instructions for r in runs}) > 1:
        on = next(r.path.parent for r in runs if r.step_instructions)
        off = next(r.path.parent for r in runs if not r.step_instructions)
        raise UsageError(
            f"{on} was run with planner.step_instructions=true but {off} without, so they cannot share a row: "
            "run both splits with one setting (a low-inst run can have its own planner.name)"
        )
    planner = runs[0].metrics.get("planner")
    if runs[0].planner.get("kind", planner) == "llm_planner":
        return LOW_INST if runs[0].step_instructions else "LLM-Planner"
    return "Hindsight Planner" if planner == "hindsight" else None


def table2(
    eval_dir: Path | str = "runs/eval", planners: Sequence[str] = PLANNERS, splits: Sequence[str] = SPLITS
) -> tuple[pd.DataFrame, Provenance]:
    """SR and GC (%) per planner on the valid splits, each beside the paper's row it compares with (Table 2).
    `planners` must all have runs on every split; any other planner with a `<planner>-<split>` run folder is
    added below them, with — where it lacks a split. The paper's other rows follow as paper-only rows."""
    eval_dir = Path(eval_dir)
    rows, used = {}, []
    extras = [p for p in _planners_present(eval_dir, splits) if p not in planners]
    by_planner: dict[str, dict[str, Run]] = {}
    for planner in [*planners, *extras]:
        by_planner[planner] = {
            split: load_run(eval_dir, planner, split)
            for split in splits
            if planner in planners or find_run(eval_dir, planner, split)
        }
    base = by_planner.get("hindsight", {})
    for planner, runs in by_planner.items():
        used += runs.values()
        model = _paper_model(list(runs.values()))
        rows[planner] = {**_ours(runs, splits)}
        for split in splits:
            run, against = runs.get(split), base.get(split)
            both = planner != "hindsight" and run is not None and against is not None
            pair = _paired([run], [against]) if both else None
            rows[planner].update(
                _delta(pair and pair["all"], f"Δ {split} SR", _difference(run, against) if both else None)
            )
        rows[planner].update({"paper model": model, **_paper_rates(PAPER_TABLE2.get(model, {}), splits)})
    shown = {row["paper model"] for row in rows.values()}
    for model in [m for m in PAPER_TABLE2 if m not in shown]:
        rows[f"paper: {model}"] = {
            **_ours({}, splits),
            **{k: v for split in splits for k, v in _delta(None, f"Δ {split} SR").items()},
            "paper model": model,
            **_paper_rates(PAPER_TABLE2[model], splits),
        }
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index.name = "planner"
    title = f"Table 2: SR and GC (%) on ALFRED {' and '.join(splits)} per planner, made by hplan.tables.table2"
    notes = [
        *_paper_lines(used, "Table 2 (the same low-level controller, HLSM)"),
        *_interval_lines(used, paired=True),
        "paper model: the paper's row beside ours; rows named paper: are the paper's only (HLSM is fully "
        "supervised, the others few-shot), with — in our columns",
    ]
    if LOW_INST in shown:
        test = PAPER_TABLE1[LOW_INST]
        figures = ", ".join(
            f"{split} SR {test[f'{split} SR']:.2f} GC {test[f'{split} GC']:.2f}"
            for split in ("test_seen", "test_unseen")
        )
        notes.append(
            f"{LOW_INST} (llm_planner with planner.step_instructions=true): the paper reports it on the test "
            f"splits only (Table 1: {figures}), so its paper columns here show —"
        )
    return df, Provenance(title, used, notes)


def table3(
    eval_dir: Path | str | Sequence[Path | str] = "runs/eval", splits: Sequence[str] = SPLITS
) -> tuple[pd.DataFrame, Provenance]:
    """The ablation: SR and GC (%) of the Hindsight Planner, without the adapter and without hindsight, the
    paper's beside (Table 3), then each variant's SR minus the base method's, ours (paired) and the paper's.

    Given several eval folders (one per pool seed), every figure pools the seeds' episodes and each rate has
    beside it the mean and standard deviation of the per-seed figures."""
    dirs = [Path(eval_dir)] if isinstance(eval_dir, str | Path) else [Path(d) for d in eval_dir]
    runs = {p: {split: [_seed_run(d, p, split, len(dirs)) for d in dirs] for split in splits} for p in ABLATIONS}
    used = [r for by_split in runs.values() for seeds in by_split.values() for r in seeds]
    base, paper_base = runs["hindsight"], PAPER_TABLE3["hindsight"]
    rows = {}
    for planner, label in ABLATIONS.items():
        paper = PAPER_TABLE3[planner]
        rows[label] = {}
        for split in splits:
            seeds = runs[planner][split]
            rows[label].update(_seed_rates(seeds, split) if len(dirs) > 1 else _ours({split: seeds[0]}, [split]))
        rows[label].update(_paper_rates(paper, splits))
        for split in splits:
            pair = _paired(runs[planner][split], base[split]) if planner != "hindsight" else None
            unpaired = _difference(runs[planner][split][0], base[split][0]) if len(dirs) == 1 else None
            rows[label].update(_delta(pair and pair["all"], f"Δ {split} SR", unpaired))
        for split in splits:
            key = f"{split} SR"
            rows[label][f"paper Δ {key}"] = round(paper[key] - paper_base[key], 2) if key in paper else math.nan
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index.name = "variant"
    title = f"Table 3: ablation, SR and GC (%) on ALFRED {' and '.join(splits)}, made by hplan.tables.table3"
    notes = [
        *_paper_lines(used, "Table 3 (the ablation)"),
        *_interval_lines(used, paired=True),
        "Δ: the variant's SR minus the Hindsight Planner's on the same split, in points (ours from unrounded rates)",
        "the paper reports one run and no intervals: on about 820 episodes a 95 % interval on an SR near 20 % is "
        "about ± 2.7 points, wider than most of these differences",
    ]
    if len(dirs) > 1:
        notes += _seed_lines(runs, dirs)
    return df, Provenance(title, used, notes)


def _seed_run(eval_dir: Path, planner: str, split: str, seeds: int) -> Run:
    """A run of table3, named with its eval folder when there is one per pool seed."""
    run = load_run(eval_dir, planner, split)
    return replace(run, name=f"{run.name} in {eval_dir.name}") if seeds > 1 else run


def _seed_rates(seeds: Sequence[Run], split: str) -> dict[str, float]:
    """SR and GC (%) of one variant over several pool seeds: pooled over their episodes with the pooled
    interval, then `<rate> seeds` (the mean of the per-seed figures) and `<rate> seeds sd` (their spread)."""
    outcomes = iv.Outcomes.of(_pooled(seeds))
    num, den = outcomes.parts()
    ci = iv.metric_intervals(outcomes)
    row: dict[str, float] = {}
    for metric in ("SR", "GC"):
        i, label = iv.METRICS.index(metric), f"{split} {metric}"
        per_seed = [100 * float(r.figures().get(metric) or math.nan) for r in seeds]
        lo, hi = ci[metric] or [None, None]
        row[label] = _pct(num[:, i].sum() / den[:, i].sum())
        row.update({f"{label} lo": _pct(lo), f"{label} hi": _pct(hi)})
        row.update({f"{label} seeds": round(float(np.mean(per_seed)), 1), f"{label} seeds sd": _sd(per_seed)})
    return row


def _sd(values: Sequence[float]) -> float:
    """The sample standard deviation (n − 1), one decimal."""
    return round(float(np.std(values, ddof=1)), 1)


def _seed_lines(runs: Mapping[str, Mapping[str, Sequence[Run]]], dirs: Sequence[Path]) -> list[str]:
    """How a table over several pool seeds was pooled, and each variant's per-seed SR."""
    lines = [
        f"{len(dirs)} pool seeds ({', '.join(map(str, dirs))}): each rate pools every seed's episodes, its interval "
        "clustered by trial across seeds (a trial is one cluster in every seed); seeds: the mean ± standard "
        "deviation (n − 1) of the per-seed figures, the spread that the draw of the few-shot pool adds; "
        "Δ paired seed by seed"
    ]
    for planner, by_split in runs.items():
        for split, seeds in by_split.items():
            values = ", ".join(_cell(_pct(r.figures().get("SR")), 1) for r in seeds)
            lines.append(f"SR (%) per seed, {planner} on {split}: {values}")
    return lines


def _difference(run: Run, base: Run) -> float | None:
    """A run's SR minus the base run's, as rates (None where either lacks it)."""
    sr, base_sr = ((r.metrics.get("overall") or {}).get("SR") for r in (run, base))
    return None if sr is None or base_sr is None else float(sr) - float(base_sr)


def _task_types(runs: Sequence[Run], key: str, extra: Sequence[str] = ()) -> list[str]:
    """ALFRED's seven task types in their usual order, then any other a run (or `extra`) names."""
    seen = {t for r in runs for t in (r.metrics.get(key) or {})} | set(extra)
    return [*TASK_TYPES, *sorted(seen - set(TASK_TYPES))]


def table4(
    expert: Mapping[str, Mapping[str, float]],
    eval_dir: Path | str = "runs/eval",
    planners: Sequence[str] = ("hindsight",),
    splits: Sequence[str] | None = None,
) -> tuple[pd.DataFrame, Provenance]:
    """Average sub-goal length per task type: the expert's (`expert`: split -> task type -> length, from the
    caller, e.g. `hplan data stats`), each planner's as planned (metrics.json `subgoal_length`), and the paper's."""
    eval_dir = Path(eval_dir)
    splits = list(splits if splits is not None else expert)
    runs = [load_run(eval_dir, planner, split) for planner in planners for split in splits]
    columns: dict[str, dict[str, float]] = {}
    for split, lengths in expert.items():
        columns[f"expert {split}"] = dict(lengths)
    for r in runs:
        columns[f"{r.metrics['planner']} {r.metrics['split']}"] = dict(r.metrics.get("subgoal_length") or {})
    columns["paper"] = dict(PAPER_TABLE4)
    index = _task_types(runs, "subgoal_length", extra=[t for lengths in expert.values() for t in lengths])
    df = pd.DataFrame({c: [_num(v.get(t), 2) for t in index] for c, v in columns.items()}, index=index)
    df.index.name = "task type"
    title = "Table 4: average sub-goal length per task type (expert and as planned), made by hplan.tables.table4"
    notes = [
        f"expert: lengths given by the caller for {', '.join(expert) or 'no split'}",
        *_paper_lines(runs, "Table 4 (the expert's average sub-goal lengths, hplan.alfred.stats.PAPER_TABLE4)"),
    ]
    return df, Provenance(title, runs, notes)


def table5(eval_dir: Path | str = "runs/eval", split: str = "valid_seen") -> tuple[pd.DataFrame, Provenance]:
    """SR (%) per task type of the Hindsight Planner and its two ablations on `split`, each with its interval
    and each ablation's paired test against the Hindsight Planner on the same task type, the paper's beside (its
    Table 5, on valid_seen only; its "all" row is Table 3's valid_seen SR)."""
    eval_dir = Path(eval_dir)
    runs = {planner: load_run(eval_dir, planner, split) for planner in ABLATIONS}
    index = [*_task_types(list(runs.values()), "by_task_type"), "all"]
    rows: dict[str, dict[str, float]] = {t: {} for t in index}
    for planner, label in ABLATIONS.items():
        pairs = _paired([runs[planner]], [runs["hindsight"]]) if planner != "hindsight" else None
        for t in index:
            rows[t].update(_rate(runs[planner], label, "SR", None if t == "all" else t))
            if planner != "hindsight":
                pair = (pairs or {}).get(t)
                rows[t][f"{label} p"] = pair.p_value if pair else math.nan
    for planner, label in ABLATIONS.items():
        paper = {**PAPER_TABLE5[planner], "all": PAPER_TABLE3[planner][f"{PAPER_TABLE5_SPLIT} SR"]}
        for t in index:
            rows[t][f"paper {label}"] = paper.get(t, math.nan) if split == PAPER_TABLE5_SPLIT else math.nan
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index.name = "task type"
    title = f"Table 5: SR (%) per task type on ALFRED {split}, made by hplan.tables.table5"
    notes = [
        *_paper_lines(list(runs.values()), f"Table 5 (SR per task type on {PAPER_TABLE5_SPLIT})"),
        *_interval_lines(list(runs.values()), paired=False),
        f"* / ns after an ablation's SR: its paired difference to the Hindsight Planner on the same task type is / "
        f"is not significant at 0.05 ({iv.PAIRED_METHOD}); per task type the tests are not corrected for "
        "multiplicity",
    ]
    if split == PAPER_TABLE5_SPLIT:
        notes.append(
            "paper columns: its task types Examine, Pick, Clean, Stack, Pick Two, Heat, Cool are "
            + ", ".join(_PAPER_TABLE5_COLUMNS)
            + f"; its all row is its Table 3 {PAPER_TABLE5_SPLIT} SR"
        )
    else:
        notes.append(f"the paper reports SR per task type on {PAPER_TABLE5_SPLIT} only, so its columns show —")
    return df, Provenance(title, list(runs.values()), notes)


def _runs_present(eval_dir: Path, splits: Sequence[str]) -> list[Run]:
    """Every `<planner>-<split>` run under `eval_dir` for `splits`; none is a UsageError saying what to run."""
    runs = [
        load_run(eval_dir, planner, split)
        for planner in _planners_present(eval_dir, splits)
        for split in splits
        if find_run(eval_dir, planner, split)
    ]
    if not runs:
        raise UsageError(f"no eval runs under {eval_dir} for {', '.join(splits)}: run `hplan eval` first")
    return runs


def failures(eval_dir: Path | str = "runs/eval", splits: Sequence[str] = SPLITS) -> tuple[pd.DataFrame, Provenance]:
    """Why episodes fail: per category (hplan.failures), each run's count of episodes and their share (%),
    for every planner with a run under `eval_dir`."""
    runs = _runs_present(Path(eval_dir), splits)
    shown = [r for r in runs if "failures" in r.metrics]
    columns: dict[str, list[float]] = {}
    for r in shown:
        counts = r.metrics["failures"]
        total = sum(counts.values())
        label = f"{r.metrics['planner']} {r.metrics['split']}"
        columns[label] = [*(counts.get(c, 0) for c in CATEGORIES), total]
        columns[f"{label} share"] = [_pct(counts.get(c, 0) / total if total else None) for c in CATEGORIES] + [100.0]
    df = pd.DataFrame(columns, index=[*CATEGORIES, "all"])
    df.index.name = "category"
    notes = [
        "each episode's category: the first rule that holds, read from its record and its goal (hplan.failures); "
        "count (share of the run's episodes, %)",
        *(f"{name}: {rule}" for name, rule in CATEGORIES.items()),
        *_made_before([r for r in runs if "failures" not in r.metrics], "failure categories (left out here)"),
    ]
    title = "Failures: episodes per failure category, per planner and split, made by hplan.tables.failures"
    return df, Provenance(title, shown, notes)


def adapter(eval_dir: Path | str = "runs/eval", splits: Sequence[str] = SPLITS) -> tuple[pd.DataFrame, Provenance]:
    """The Adapter's accuracy (%) per PDDL key at the first and at the last planning step of each episode,
    for every run with an Adapter under `eval_dir` ("all": every key right at once)."""
    runs = [r for r in _runs_present(Path(eval_dir), splits) if r.metrics.get("adapter_accuracy")]
    if not runs:
        raise UsageError(f"no run under {eval_dir} has Adapter accuracies: run `hplan eval` with planner=hindsight")
    keys = [*PddlArgs.keys(), "all"]
    columns = {
        f"{r.metrics['planner']} {r.metrics['split']} {when}": [
            _pct(r.metrics["adapter_accuracy"][when][k]) for k in keys
        ]
        for r in runs
        for when in ("first", "last")
    }
    df = pd.DataFrame(columns, index=keys)
    df.index.name = "PDDL key"
    notes = [
        "first / last: the Adapter's prediction at an episode's first and last planning step against the trial's "
        "pddl_params; share of the run's episodes that had an Adapter prediction",
        *(f"run {r.name}: {r.metrics['adapter_accuracy']['episodes']} episodes with predictions" for r in runs),
    ]
    title = "Adapter accuracy (%) per PDDL key, first and last planning step, made by hplan.tables.adapter"
    return df, Provenance(title, runs, notes)


def _decimals(column: pd.Series) -> int:
    """As many decimals as the column's rounded values carry: at least one, at most three."""
    places = [len(f"{round(v, 3):.3f}".rstrip("0").split(".")[1]) for v in column if isinstance(v, float) and v == v]
    return min(max([1, *places]), 3)


def _cell(value: Any, decimals: int) -> str:
    """A cell as text: — for a missing figure, a float with the column's decimals."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return MISSING
    return f"{value:.{decimals}f}" if isinstance(value, float) else str(value)


COMPANIONS = (" lo", " hi", " sd", " share", " p")
SIGNIFICANCE = 0.05


def _shown(df: pd.DataFrame) -> list[str]:
    """The columns Markdown and LaTeX show: every one that is not another's companion."""
    names = set(map(str, df.columns))
    return [c for c in map(str, df.columns) if not any(c.endswith(x) and c[: -len(x)] in names for x in COMPANIONS)]


def _joined(row: Mapping[str, Any], column: str, decimals: int) -> str:
    """A cell with its companions: "24.1 [21.0, 27.3] *", "24.1 ± 1.2", "12 (5.9 %)"."""
    text = _cell(row[column], decimals)
    if text == MISSING:
        return text
    present = {x: row.get(column + x) for x in COMPANIONS if isinstance(row.get(column + x), float | int)}
    present = {x: v for x, v in present.items() if not math.isnan(v)}
    if " lo" in present and " hi" in present:
        text += f" [{present[' lo']:.{decimals}f}, {present[' hi']:.{decimals}f}]"
    if " sd" in present:
        text += f" ± {present[' sd']:.{decimals}f}"
    if " share" in present:
        text += f" ({present[' share']:.1f} %)"
    if " p" in present:
        text += " *" if present[" p"] < SIGNIFICANCE else " ns"
    return text


def _rows(df: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    shown = _shown(df)
    head = [str(df.index.name or ""), *shown]
    places = {c: _decimals(df[c]) for c in shown}
    body = [
        [str(idx), *(_joined(row, c, places[c]) for c in shown)]
        for idx, row in zip(df.index, df.to_dict(orient="records"), strict=True)
    ]
    return head, body


def to_markdown(df: pd.DataFrame, header: Sequence[str]) -> str:
    """The header as a blockquote (its first line, then the rest as a list), then a pipe table (figures
    right-aligned, text left)."""
    head, body = _rows(df)
    esc = [[c.replace("|", "\\|") for c in row] for row in [head, *body]]
    lines = [f"> {line}" if i == 0 else f"> - {line}" for i, line in enumerate(header)]
    align = [":---", *("---:" if pd.api.types.is_numeric_dtype(df[c]) else ":---" for c in _shown(df))]
    lines += ["", "| " + " | ".join(esc[0]) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in esc[1:]]
    return "\n".join(lines) + "\n"


def to_csv(df: pd.DataFrame, header: Sequence[str]) -> str:
    """The header as `# ` lines, then the CSV (a missing figure is an empty cell)."""
    return "".join(f"# {line}\n" for line in header) + df.to_csv()


_LATEX = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    MISSING: "---",
    "Δ": r"$\Delta$",
    "±": r"$\pm$",
    "−": "-",
}


def _tex(text: str) -> str:
    return "".join(_LATEX.get(ch, ch) for ch in text)


def to_latex(df: pd.DataFrame, header: Sequence[str]) -> str:
    """The header as `%` lines, then a plain tabular (no packages needed)."""
    head, body = _rows(df)
    lines = [f"% {line}" for line in header]
    lines += [r"\begin{tabular}{l" + "r" * len(_shown(df)) + "}", r"\hline"]
    lines += [" & ".join(_tex(c) for c in head) + r" \\", r"\hline"]
    lines += [" & ".join(_tex(c) for c in row) + r" \\" for row in body]
    lines += [r"\hline", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def write_table(name: str, df: pd.DataFrame, header: Provenance | str, out_dir: Path | str) -> list[Path]:
    """Write `<out_dir>/<name>.md`, `.csv` and `.tex`, each atomically (a temp file beside it, then os.replace)."""
    if not name or "/" in name or name.startswith("."):
        raise UsageError(f"{name!r} is not a table name: use a plain file name such as table2")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot write under {out} ({exc.strerror}): choose a writable folder") from None
    lines = header.lines() if isinstance(header, Provenance) else str(header).splitlines()
    paths = []
    for ext, render in ((".md", to_markdown), (".csv", to_csv), (".tex", to_latex)):
        path = out / f"{name}{ext}"
        write_atomic(path, render(df, lines))
        paths.append(path)
    return paths


# --- the registry --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sources:
    """What a registered table is made from: the eval folder of each pool seed (one unless `--seeds`), and
    the expert's sub-goal lengths per split and task type (read from the dataset only when a table asks)."""

    eval_dirs: tuple[Path, ...]
    expert: Callable[[], Mapping[str, Mapping[str, float]]]

    @property
    def eval_dir(self) -> Path:
        """The one eval folder of a table that does not pool seeds."""
        if len(self.eval_dirs) > 1:
            raise UsageError(
                "--seeds pools the pool seeds in table3 only: add --table table3, or make the other tables for one "
                "seed (pool.seed=N)"
            )
        return self.eval_dirs[0]


@dataclass(frozen=True)
class TableSpec:
    """A table `hplan tables` makes: what it shows, the planners whose runs it reads on both valid splits
    (what its make target evaluates; empty: whichever runs exist) and how it is made."""

    name: str
    summary: str
    planners: tuple[str, ...]
    make: Callable[[Sources], tuple[pd.DataFrame, Provenance]]


TABLES: dict[str, TableSpec] = {}


def register(name: str, summary: str, planners: Sequence[str], make: Callable[[Sources], Any]) -> None:
    """Add a table to `hplan tables` (and `hplan estimate --table` when it names its planners)."""
    if name in TABLES:
        raise ValueError(f"table {name!r} is registered twice")
    TABLES[name] = TableSpec(name, summary, tuple(planners), make)


def table_spec(name: str) -> TableSpec:
    """The registered table `name`; another name is a UsageError listing the tables there are."""
    if name not in TABLES:
        raise UsageError(
            f"unknown table {name!r}: choose {', '.join(TABLES)} (`hplan tables --list` says what each shows)"
        )
    return TABLES[name]


register(
    "table2",
    "SR and GC per planner on both valid splits, the paper's Table 2 beside",
    PLANNERS,
    lambda src: table2(src.eval_dir),
)
register(
    "table3",
    "the ablation (w/o Adapter, w/o hindsight), SR and GC, paper's Table 3; --seeds pools seeds",
    tuple(ABLATIONS),
    lambda src: table3(src.eval_dirs),
)
register(
    "table4",
    "average sub-goal length per task type, expert and as planned (paper's Table 4)",
    tuple(ABLATIONS),
    lambda src: table4(src.expert(), src.eval_dir, planners=tuple(ABLATIONS)),
)
register(
    "table5",
    "SR per task type on valid_seen for the three ablation variants (paper's Table 5)",
    tuple(ABLATIONS),
    lambda src: table5(src.eval_dir),
)
register(
    "failures",
    "episodes per failure category, per planner and split",
    (),
    lambda src: failures(src.eval_dir),
)
register(
    "adapter",
    "the Adapter's accuracy per PDDL key, first and last planning step",
    (),
    lambda src: adapter(src.eval_dir),
)
