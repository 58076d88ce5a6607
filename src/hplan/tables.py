"""The paper's tables from evaluation run folders: `runs/eval/<planner>-<split>/metrics.json` in, pandas frames
out, written as Markdown, CSV and LaTeX, each with a header that says how it was made.

Every table function returns `(DataFrame, Provenance)`; `write_table` writes `<name>.md`, `.csv` and `.tex`.
Rates are shown in percent with one decimal, sub-goal lengths with two; a missing figure is "—" in Markdown
and LaTeX and an empty cell in CSV. The paper's published figures (PAPER_TABLE1 to PAPER_TABLE5, recorded below
with their source) stand beside ours in columns marked paper, and every header says the paper's setting.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from hplan.alfred.stats import PAPER_TABLE4
from hplan.alfred.vocab import TASK_TYPES
from hplan.errors import UsageError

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
                f"run {r.name}: planner {m.get('planner')}, split {m.get('split')}, {_episodes(m)} episodes, "
                f"created {m.get('created', 'unknown')}, git {m.get('git_commit', 'unknown')}, "
                f"config {m.get('config_hash', 'unknown')}"
                + (", with step-by-step instructions" if r.step_instructions else "")
            )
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


def _episodes(metrics: Mapping[str, Any]) -> Any:
    return metrics.get("episodes", (metrics.get("overall") or {}).get("episodes", "?"))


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


def load_run(eval_dir: Path, planner: str, split: str) -> Run:
    """Read `<eval_dir>/<planner>-<split>/metrics.json`; a missing or wrong one is a UsageError saying what to run."""
    name = run_name(planner, split)
    path = Path(eval_dir) / name / "metrics.json"
    make = f"run `hplan eval --split {split} planner={planner}`"
    if not path.is_file():
        raise UsageError(f"{path} is missing: {make} first")
    try:
        metrics = json.loads(path.read_text())
    except ValueError as exc:
        raise UsageError(f"{path} is not valid JSON ({exc}): {make} again") from None
    manifest = path.with_name("manifest.json")  # when and how long: kept apart so metrics.json is reproducible
    if manifest.is_file():
        metrics = {**json.loads(manifest.read_text()), **metrics}
    if metrics.get("split") != split or metrics.get("planner") != planner:
        raise UsageError(
            f"{path} holds planner {metrics.get('planner')} on {metrics.get('split')}, "
            f"not {planner} on {split}: {make} (with --overwrite) to replace it"
        )
    return Run(name, path, metrics, _planner_config(path.with_name("config.yaml"), make))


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
    """Planners with a `<planner>-<split>` folder holding metrics.json, for any of `splits`."""
    found = set()
    for path in Path(eval_dir).glob("*/metrics.json"):
        name = path.parent.name
        for split in splits:
            if not name.startswith(".") and name.endswith(f"-{split}"):
                found.add(name[: -len(split) - 1])
    return sorted(found)


def _num(x: Any, digits: int) -> float:
    return math.nan if x is None else round(float(x), digits)


def _pct(x: Any) -> float:
    """A rate in [0, 1] as percent with one decimal (NaN where missing)."""
    return math.nan if x is None else round(100 * float(x), 1)


def _ours(runs: Mapping[str, Run], splits: Sequence[str]) -> dict[str, float]:
    """Our SR and GC (%) per split (NaN for a split without a run)."""
    row: dict[str, float] = {}
    for split in splits:
        overall = runs[split].metrics.get("overall", {}) if split in runs else {}
        for metric in ("SR", "GC"):
            row[f"{split} {metric}"] = _pct(overall.get(metric))
    return row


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
    for planner in [*planners, *extras]:
        runs = {}
        for split in splits:
            if planner in planners or (eval_dir / run_name(planner, split) / "metrics.json").is_file():
                runs[split] = load_run(eval_dir, planner, split)
        used += runs.values()
        model = _paper_model(list(runs.values()))
        rows[planner] = {
            **_ours(runs, splits),
            "paper model": model,
            **_paper_rates(PAPER_TABLE2.get(model, {}), splits),
        }
    shown = {row["paper model"] for row in rows.values()}
    for model in [m for m in PAPER_TABLE2 if m not in shown]:
        rows[f"paper: {model}"] = {
            **_ours({}, splits),
            "paper model": model,
            **_paper_rates(PAPER_TABLE2[model], splits),
        }
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index.name = "planner"
    title = f"Table 2: SR and GC (%) on ALFRED {' and '.join(splits)} per planner, made by hplan.tables.table2"
    notes = [
        *_paper_lines(used, "Table 2 (the same low-level controller, HLSM)"),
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


def table3(eval_dir: Path | str = "runs/eval", splits: Sequence[str] = SPLITS) -> tuple[pd.DataFrame, Provenance]:
    """The ablation: SR and GC (%) of the Hindsight Planner, without the adapter and without hindsight, the
    paper's beside (Table 3), then each variant's SR minus the base method's, ours and the paper's."""
    eval_dir = Path(eval_dir)
    runs = {planner: {split: load_run(eval_dir, planner, split) for split in splits} for planner in ABLATIONS}
    used = [r for by_split in runs.values() for r in by_split.values()]
    base, paper_base = runs["hindsight"], PAPER_TABLE3["hindsight"]
    rows = {}
    for planner, label in ABLATIONS.items():
        paper = PAPER_TABLE3[planner]
        rows[label] = {**_ours(runs[planner], splits), **_paper_rates(paper, splits)}
        for split in splits:
            rows[label][f"Δ {split} SR"] = _pct(_difference(runs[planner][split], base[split]))
        for split in splits:
            key = f"{split} SR"
            rows[label][f"paper Δ {key}"] = round(paper[key] - paper_base[key], 2) if key in paper else math.nan
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index.name = "variant"
    title = f"Table 3: ablation, SR and GC (%) on ALFRED {' and '.join(splits)}, made by hplan.tables.table3"
    notes = [
        *_paper_lines(used, "Table 3 (the ablation)"),
        "Δ: the variant's SR minus the Hindsight Planner's on the same split, in points (ours from unrounded rates)",
        "the paper reports one run and no intervals: on about 820 episodes a 95 % interval on an SR near 20 % is "
        "about ± 2.7 points, wider than most of these differences",
    ]
    return df, Provenance(title, used, notes)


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
    """SR (%) per task type of the Hindsight Planner and its two ablations on `split`, the paper's beside (its
    Table 5, on valid_seen only; its "all" row is Table 3's valid_seen SR)."""
    eval_dir = Path(eval_dir)
    runs = {planner: load_run(eval_dir, planner, split) for planner in ABLATIONS}
    index = [*_task_types(list(runs.values()), "by_task_type"), "all"]
    data: dict[str, list[float]] = {}
    for planner, label in ABLATIONS.items():
        m = runs[planner].metrics
        by_type = {**(m.get("by_task_type") or {}), "all": m.get("overall") or {}}
        data[label] = [_pct((by_type.get(t) or {}).get("SR")) for t in index]
    for planner, label in ABLATIONS.items():
        paper = {**PAPER_TABLE5[planner], "all": PAPER_TABLE3[planner][f"{PAPER_TABLE5_SPLIT} SR"]}
        data[f"paper {label}"] = [paper.get(t, math.nan) if split == PAPER_TABLE5_SPLIT else math.nan for t in index]
    df = pd.DataFrame(data, index=index)
    df.index.name = "task type"
    title = f"Table 5: SR (%) per task type on ALFRED {split}, made by hplan.tables.table5"
    notes = _paper_lines(list(runs.values()), f"Table 5 (SR per task type on {PAPER_TABLE5_SPLIT})")
    if split == PAPER_TABLE5_SPLIT:
        notes.append(
            "paper columns: its task types Examine, Pick, Clean, Stack, Pick Two, Heat, Cool are "
            + ", ".join(_PAPER_TABLE5_COLUMNS)
            + f"; its all row is its Table 3 {PAPER_TABLE5_SPLIT} SR"
        )
    else:
        notes.append(f"the paper reports SR per task type on {PAPER_TABLE5_SPLIT} only, so its columns show —")
    return df, Provenance(title, list(runs.values()), notes)


def _decimals(column: pd.Series) -> int:
    """As many decimals as the column's rounded values carry: at least one, at most three."""
    places = [len(f"{round(v, 3):.3f}".rstrip("0").split(".")[1]) for v in column if isinstance(v, float) and v == v]
    return min(max([1, *places]), 3)


def _cell(value: Any, decimals: int) -> str:
    """A cell as text: — for a missing figure, a float with the column's decimals."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return MISSING
    return f"{value:.{decimals}f}" if isinstance(value, float) else str(value)


def _rows(df: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    head = [str(df.index.name or ""), *map(str, df.columns)]
    places = [_decimals(df[c]) for c in df.columns]
    body = [
        [str(idx), *(_cell(v, d) for v, d in zip(row, places, strict=True))]
        for idx, row in zip(df.index, df.itertuples(index=False), strict=True)
    ]
    return head, body


def to_markdown(df: pd.DataFrame, header: Sequence[str]) -> str:
    """The header as a blockquote (its first line, then the rest as a list), then a pipe table (figures
    right-aligned, text left)."""
    head, body = _rows(df)
    esc = [[c.replace("|", "\\|") for c in row] for row in [head, *body]]
    lines = [f"> {line}" if i == 0 else f"> - {line}" for i, line in enumerate(header)]
    align = [":---", *("---:" if pd.api.types.is_numeric_dtype(df[c]) else ":---" for c in df.columns)]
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
}


def _tex(text: str) -> str:
    return "".join(_LATEX.get(ch, ch) for ch in text)


def to_latex(df: pd.DataFrame, header: Sequence[str]) -> str:
    """The header as `%` lines, then a plain tabular (no packages needed)."""
    head, body = _rows(df)
    lines = [f"% {line}" for line in header]
    lines += [r"\begin{tabular}{l" + "r" * len(df.columns) + "}", r"\hline"]
    lines += [" & ".join(_tex(c) for c in head) + r" \\", r"\hline"]
    lines += [" & ".join(_tex(c) for c in row) + r" \\" for row in body]
    lines += [r"\hline", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
        _write_atomic(path, render(df, lines))
        paths.append(path)
    return paths
