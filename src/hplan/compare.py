"""`hplan compare RUN_A RUN_B`: two evaluation runs on the episodes both ran, paired (hplan.intervals): the SR
and GC differences A − B with paired trial-clustered bootstrap intervals, the exact McNemar test on success,
and how many episodes each won, overall and per task type.

Runs over different episodes are refused unless asked to intersect; an episode either run marked errored
has no outcome there and is left out of the pairs (and counted)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from rich.table import Table

from hplan import results
from hplan.errors import UsageError
from hplan.intervals import PAIRED_METHOD, Paired, compare_records
from hplan.records import Header


@dataclass(frozen=True)
class RunRecords:
    """A run folder's episodes (hplan.results.load: the last record of each) and its header."""

    folder: Path
    head: Header
    records: pd.DataFrame

    @property
    def label(self) -> str:
        return f"{self.folder} ({self.head.planner or '?'} on {self.head.split or '?'})"


def load(folder: Path) -> RunRecords:
    """The episodes of a finished run folder; anything else is refused with what to name instead."""
    head, records = results.episode_records(folder)  # read once, for its header and its frame
    return RunRecords(Path(folder), head, results.frame(records, results.failure_of(folder)))


def both_completed(a: pd.DataFrame, b: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The episodes both runs completed (not errored), in A's order, A's rows and B's."""
    done_b = b[~b["errored"]].set_index("episode_id", drop=False)
    common = a[~a["errored"] & a["episode_id"].isin(done_b.index)].reset_index(drop=True)
    return common, done_b.loc[common["episode_id"]].reset_index(drop=True)


@dataclass(frozen=True)
class Comparison:
    a: RunRecords
    b: RunRecords
    results: dict[str, Paired]  # "all", then per task type
    only_a: int  # episodes only A ran (left out with --intersect)
    only_b: int
    errored: int  # episodes both ran that either marked errored


def compare(a: RunRecords, b: RunRecords, intersect: bool = False) -> Comparison:
    """A against B on their common episodes; different episode sets are refused unless `intersect`."""
    ids_a, ids_b = set(a.records["episode_id"]), set(b.records["episode_id"])
    only_a, only_b = ids_a - ids_b, ids_b - ids_a
    if (only_a or only_b) and not intersect:
        example = sorted(only_a or only_b)[0]
        raise UsageError(
            f"{a.folder} and {b.folder} ran different episodes ({len(only_a)} only in the first, {len(only_b)} "
            f"only in the second, e.g. {example}): pass --intersect to compare them on the "
            f"{len(ids_a & ids_b)} they share"
        )
    pairs_a, pairs_b = both_completed(a.records, b.records)
    if pairs_a.empty:
        raise UsageError(f"{a.folder} and {b.folder} have no completed episode in common: compare runs of one split")
    results = compare_records(pairs_a, pairs_b)
    return Comparison(a, b, results, len(only_a), len(only_b), len(ids_a & ids_b) - len(pairs_a))


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:+.1f}"


def _interval(ci: list[float] | None) -> str:
    return "—" if ci is None else f"[{_pct(ci[0])}, {_pct(ci[1])}]"


def table(c: Comparison) -> Table:
    """The comparison as a console table: one row for all episodes, then one per task type."""
    t = Table(title=f"A = {c.a.label}\nB = {c.b.label}", title_justify="left")
    for col in ("task type", "episodes", "A SR %", "B SR %", "A won", "B won", "both", "neither", "Δ SR (A − B)",
                "95 % CI", "McNemar p", "Δ GC", "95 % CI "):  # fmt: skip
        t.add_column(col, justify="left" if col == "task type" else "right")
    for name, p in c.results.items():
        t.add_row(
            name,
            str(p.episodes),
            "—" if p.sr_a is None else f"{100 * p.sr_a:.1f}",
            "—" if p.sr_b is None else f"{100 * p.sr_b:.1f}",
            str(p.a_only),
            str(p.b_only),
            str(p.both),
            str(p.neither),
            _pct(p.sr_diff) + (" *" if p.significant else ""),
            _interval(p.sr_ci),
            f"{p.p_value:.3g}",
            _pct(p.gc_diff),
            _interval(p.gc_ci),
            style="bold" if name == "all" else None,
        )
    return t


def notes(c: Comparison) -> list[str]:
    """What the table rests on: the method, the episodes left out, what a mark means."""
    lines = [
        f"{PAIRED_METHOD}; differences in points, A − B",
        "*: SR differs at 0.05 (McNemar p < 0.05); per task type the tests are not corrected for multiplicity; "
        "an interval over few trials is unreliable and collapses to a point over one",
    ]
    if c.only_a or c.only_b:
        lines.append(f"--intersect: left out {c.only_a} episodes only A ran and {c.only_b} only B ran")
    if c.errored:
        lines.append(f"left out {c.errored} episodes that either run marked errored (no outcome)")
    return lines
