"""The report's plots, drawn with matplotlib and returned as SVG text to inline in the page (no files, no
scripts): SR and GC per task type and run, the LLM use per episode, the sub-goal lengths against the expert's."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from hplan.alfred.vocab import TASK_TYPES

# the paper's short names of the task types (its Table 5), so that the axis labels fit
SHORT = {
    "look_at_obj_in_light": "Examine",
    "pick_and_place_simple": "Pick",
    "pick_two_obj_and_place": "Pick Two",
    "pick_and_place_with_movable_recep": "Stack",
    "pick_clean_then_place_in_recep": "Clean",
    "pick_cool_then_place_in_recep": "Cool",
    "pick_heat_then_place_in_recep": "Heat",
}


def svg(fig: Figure) -> str:
    """The figure as SVG markup (without the XML prolog, to sit inside HTML), with fixed ids so that the same
    figures give the same text; text stays text (small, searchable)."""
    buffer = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": "hplan", "svg.fonttype": "none"}):
        fig.savefig(buffer, format="svg", metadata={"Date": None, "Creator": None}, bbox_inches="tight")
    text = buffer.getvalue()
    return text[text.index("<svg") :]


def _bars(ax: Axes, groups: Sequence[str], series: Mapping[str, Sequence[float]], errors=None) -> None:
    """Grouped bars: one group per label in `groups`, one bar per series; `errors`: per series the (2, n)
    distances below and above each bar (95 % intervals), NaN where there is none."""
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for i, (name, values) in enumerate(series.items()):
        yerr = None if errors is None else errors[name]
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, label=name, yerr=yerr, capsize=2)
    ax.set_xticks(x, groups, rotation=30, ha="right")
    ax.grid(axis="y", alpha=0.3)


def rates(runs: Mapping[str, Mapping], metric: str) -> str:
    """`metric` (SR or GC) per task type, one bar per run, with its 95 % interval where metrics.json has one."""
    types = [t for t in TASK_TYPES if any(t in (m.get("by_task_type") or {}) for m in runs.values())]
    series, errors = {}, {}
    for label, m in runs.items():
        values = [100 * ((m.get("by_task_type") or {}).get(t) or {}).get(metric, np.nan) for t in types]
        values.append(100 * (m.get("overall") or {}).get(metric, np.nan))
        ci = m.get("ci") or {}
        bounds = [((ci.get("by_task_type") or {}).get(t) or {}).get(metric) for t in types]
        bounds.append((ci.get("overall") or {}).get(metric))
        lo = [np.nan if b is None else 100 * b[0] for b in bounds]
        hi = [np.nan if b is None else 100 * b[1] for b in bounds]
        series[label] = values
        errors[label] = np.clip([np.subtract(values, lo), np.subtract(hi, values)], 0, None)
    fig = Figure(figsize=(9, 3.6))
    ax = fig.subplots()
    _bars(ax, [SHORT[t] for t in types] + ["all"], series, errors)
    ax.set_ylabel(f"{metric} (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{metric} per task type (bars: 95 % intervals, bootstrap clustered by trial)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return svg(fig)


def per_episode(episodes: Mapping[str, pd.DataFrame], column: str, label: str) -> str:
    """The distribution of `column` over each run's episodes (errored ones left out), one box per run."""
    values = [df[column].dropna().astype(float).to_numpy() for df in episodes.values()]
    fig = Figure(figsize=(4.6, 3.2))
    ax = fig.subplots()
    ax.boxplot(values, tick_labels=list(episodes), showmeans=True)
    ax.tick_params(axis="x", labelrotation=30, labelsize=7)
    ax.set_ylabel(label)
    ax.set_title(f"{label} per episode", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    return svg(fig)


def lengths(split: str, episodes: Mapping[str, pd.DataFrame], expert: Mapping[str, float]) -> str:
    """Mean executed sub-goals (Stop left out) per task type on `split`, each run's beside the expert's."""
    types = [t for t in TASK_TYPES if t in expert]
    series = {f"expert ({split})": [expert[t] for t in types]}
    for label, df in episodes.items():
        means = df.dropna(subset=["subgoals"]).groupby("task_type")["subgoals"].mean()
        series[label] = [float(means.get(t, np.nan)) for t in types]
    fig = Figure(figsize=(9, 3.4))
    ax = fig.subplots()
    _bars(ax, [SHORT[t] for t in types], series)
    ax.set_ylabel("sub-goals per episode")
    ax.set_title(f"{split}: sub-goal length against the expert's (interaction sub-goals, Stop left out)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return svg(fig)
