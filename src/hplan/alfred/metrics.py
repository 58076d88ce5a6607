"""ALFRED's metrics (models/eval): SR, GC (micro-average), and their path-length-weighted forms.

Per episode: (s, ts) from the final state, L = the expert's low-level length, t = the steps the agent
executed (failed ones count, Stop does not). spl = success·min(1, L/t), gc_spl = (s/ts)·min(1, L/t);
PLWSR = Σ spl·L / Σ L and PLWGC = Σ gc_spl·L / Σ L. ALFRED has no guard for t = 0; hplan takes t as at
least 1 there (an episode that did nothing and succeeded keeps its full weight). A rate over nothing (no
episodes, or no expert steps to weigh by) is undefined: null in metrics.json, never NaN, which is not JSON.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd


@dataclass(frozen=True)
class EpisodeScore:
    task_type: str
    satisfied: int  # s
    total: int  # ts
    expert_len: int  # L
    steps: int  # t

    @property
    def success(self) -> bool:
        return self.satisfied == self.total

    @property
    def path_weight(self) -> float:
        return min(1.0, self.expert_len / max(self.steps, 1))


def _ratio(num: float, den: float) -> float | None:
    return float(num / den) if den else None


def _summary(df: pd.DataFrame) -> dict[str, float | int | None]:
    weight = df["L"].sum()
    return {
        "episodes": int(len(df)),
        "SR": _ratio(df["success"].sum(), len(df)),
        "GC": _ratio(df["s"].sum(), df["ts"].sum()),
        "PLWSR": _ratio((df["success"] * df["pw"] * df["L"]).sum(), weight),
        "PLWGC": _ratio((df["s"] / df["ts"] * df["pw"] * df["L"]).sum(), weight),
    }


def frame(scores: list[EpisodeScore]) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "task_type": [e.task_type for e in scores],
            "s": [e.satisfied for e in scores],
            "ts": [e.total for e in scores],
            "L": [e.expert_len for e in scores],
            "t": [e.steps for e in scores],
            "success": [float(e.success) for e in scores],
            "pw": [e.path_weight for e in scores],
        }
    )


def summarize(scores: list[EpisodeScore]) -> dict:
    """Overall and per-task-type metrics, as fractions in [0, 1] (None where undefined: no episodes)."""
    df = frame(scores)
    return {
        "overall": _summary(df),
        "by_task_type": {t: _summary(g) for t, g in sorted(df.groupby("task_type"), key=lambda kv: kv[0])},
    }
