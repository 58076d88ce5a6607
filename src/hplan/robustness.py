"""Robustness to a worse controller (`hplan robustness`, `make robustness`): the planners on one split at
several rates of the executor's seeded failure model (`executor.interact_failure_prob`: an interaction whose
preconditions hold fails anyway), then a table of SR with 95 % intervals and a plot of SR against the rate,
one line per planner with its interval as a band (PNG and SVG).

The paper's argument is that a closed-loop planner recovers from failures; an open-loop one cannot. Each
rate's runs live in their own eval folder, `<runs_dir>/robustness/<llm>/seed<pool.seed>/interact<rate>/`, so
a rerun reuses every finished run."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd
from omegaconf import DictConfig

from hplan import intervals as iv
from hplan.config import compose, slug
from hplan.errors import UsageError
from hplan.tables import Provenance, Run, find_run, load_run, write_table

RATES: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.3)
PLANNERS: tuple[str, ...] = ("hindsight", "llm_planner", "open_loop")
KNOB = "executor.interact_failure_prob"


def root(cfg: DictConfig) -> Path:
    """Where the robustness runs of this LLM and pool go, one eval folder per rate below."""
    return Path(cfg.runs_dir) / "robustness" / slug(cfg.llm.model) / f"seed{cfg.pool.seed}"


def rate_dir(cfg: DictConfig, rate: float) -> Path:
    return root(cfg) / f"interact{rate:g}"


def run_grid(
    overrides: Sequence[str],
    split: str,
    rates: Sequence[float] = RATES,
    planners: Sequence[str] = PLANNERS,
    done: Callable[[str, float, dict[str, Any]], None] = lambda planner, rate, metrics: None,
) -> Path:
    """`hplan eval` of every planner at every rate (finished runs are reused, stopped ones resumed); the root
    folder of the runs."""
    from hplan.stages.pipeline import evaluate

    base = compose(list(overrides))
    for rate in rates:
        for planner in planners:
            cfg = compose([*overrides, f"planner={planner}", f"{KNOB}={rate}", f"eval.dir={rate_dir(base, rate)}"])
            done(planner, rate, evaluate(cfg, split))
    return root(base)


def _runs(folder: Path, split: str, planners: Sequence[str]) -> dict[float, dict[str, Run]]:
    """The runs under `folder` by their executor's failure rate (read from each run's metrics.json)."""
    found: dict[float, dict[str, Run]] = {}
    for rate_folder in sorted(p for p in folder.glob("interact*") if p.is_dir()):
        for planner in planners:
            if find_run(rate_folder, planner, split):  # a --limit run (-first<N>) where there is no whole one
                run = load_run(rate_folder, planner, split)
                rate = float(run.metrics["executor"]["interact_failure_prob"])
                found.setdefault(rate, {})[planner] = replace(run, name=f"{run.name} at {rate:g}")
    if not found:
        raise UsageError(f"no robustness runs of {split} under {folder}: run `hplan robustness --split {split}` first")
    return dict(sorted(found.items()))


def table(folder: Path, split: str, planners: Sequence[str] = PLANNERS) -> tuple[pd.DataFrame, Provenance]:
    """SR (%) with its 95 % interval per failure rate (rows) and planner (columns)."""
    runs = _runs(Path(folder), split, planners)
    rows: dict[str, dict[str, float]] = {}
    for rate, by_planner in runs.items():
        rows[f"{rate:g}"] = {}
        for planner in planners:
            run = by_planner.get(planner)
            figures, ci = (run.figures(), run.interval("SR") or [None, None]) if run else ({}, [None, None])
            rows[f"{rate:g}"].update(
                {planner: _pct(figures.get("SR")), f"{planner} lo": _pct(ci[0]), f"{planner} hi": _pct(ci[1])}
            )
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index.name = "interact_failure_prob"
    used = [r for by_planner in runs.values() for r in by_planner.values()]
    title = f"Robustness: SR (%) on ALFRED {split} against the executor's interaction failure rate, hplan.robustness"
    notes = [
        f"rows: {KNOB}, the probability that an interaction whose preconditions hold fails anyway (seeded per "
        "episode); navigation never fails here; every other setting as in each run's line below",
        f"[lo, hi]: {iv.METHOD}",
    ]
    return df, Provenance(title, used, notes)


def _pct(x: Any) -> float:
    return float("nan") if x is None else round(100 * float(x), 1)


def plot(df: pd.DataFrame, title: str, out: Path) -> list[Path]:
    """SR against the failure rate, one line per planner and its interval as a band: `out`.png and .svg."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    planners = [c for c in df.columns if not c.endswith((" lo", " hi"))]
    rates = [float(r) for r in df.index]
    fig, ax = plt.subplots(figsize=(7.6, 4.2))
    for planner in planners:
        (line,) = ax.plot(rates, df[planner], marker="o", label=planner)
        ax.fill_between(rates, df[f"{planner} lo"], df[f"{planner} hi"], color=line.get_color(), alpha=0.18)
    ax.set_xlabel("executor interaction failure rate (interact_failure_prob)")
    ax.set_ylabel("success rate SR (%)")
    ax.set_xticks(rates)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(title="planner", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(f"{title}\nbands: 95 % intervals, bootstrap clustered by trial", fontsize=9)
    fig.tight_layout()
    paths = [out.with_suffix(".png"), out.with_suffix(".svg")]
    with matplotlib.rc_context({"svg.hashsalt": "hplan"}):
        for path, metadata in zip(paths, ({"Software": None}, {"Date": None, "Creator": None}), strict=True):
            tmp = path.with_name(f".{path.name}.tmp")  # whole or not at all
            fig.savefig(tmp, format=path.suffix[1:], dpi=150, metadata=metadata)
            os.replace(tmp, path)
    plt.close(fig)
    return paths


def write(folder: Path, split: str, out_dir: Path, planners: Sequence[str] = PLANNERS) -> list[Path]:
    """The table (robustness.md, .csv, .tex) and the plot (robustness.png, .svg) in `out_dir`."""
    df, prov = table(folder, split, planners)
    paths = write_table("robustness", df, prov, out_dir)
    episodes = sorted({r.metrics.get("episodes") for r in prov.runs})
    label = f"{split}, {', '.join(map(str, episodes))} episodes per run"
    return paths + plot(df, f"SR against the executor's failure rate ({label})", Path(out_dir) / "robustness")
