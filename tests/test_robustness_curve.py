"""The robustness study: runs at several executor failure rates, their table with intervals and the plot."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from hplan import robustness
from hplan.errors import UsageError

EXECUTOR = {"max_steps": 1000, "max_fails": 10, "interact_failure_prob": 0.0, "nav_failure_prob": 0.0, "seed": 0}


def write_run(folder: Path, planner: str, rate: float, sr: float) -> None:
    run = folder / f"interact{rate:g}" / f"{planner}-valid_seen"
    run.mkdir(parents=True)
    metrics = {
        "stage": "eval",
        "split": "valid_seen",
        "planner": planner,
        "episodes": 40,
        "llm": {"backend": "offline", "model": "offline", "description": "offline in-context backend (no LLM)"},
        "executor": {**EXECUTOR, "interact_failure_prob": rate},
        "overall": {"episodes": 40, "SR": sr, "GC": sr, "PLWSR": sr, "PLWGC": sr},
        "ci": {"overall": {"SR": [sr - 0.1, sr + 0.1]}},
    }
    (run / "metrics.json").write_text(json.dumps(metrics))


@pytest.fixture
def grid(tmp_path: Path) -> Path:
    for rate in robustness.RATES:
        write_run(tmp_path, "hindsight", rate, 0.5 - rate)
        write_run(tmp_path, "open_loop", rate, 0.4 - 1.2 * rate)
    return tmp_path


def test_table_has_a_row_per_rate_and_the_interval_of_each_planner(grid):
    df, prov = robustness.table(grid, "valid_seen", planners=("hindsight", "open_loop"))
    assert list(df.index) == ["0", "0.05", "0.1", "0.2", "0.3"]
    assert df.loc["0.2", "hindsight"] == 30.0 and df.loc["0.2", "hindsight lo"] == 20.0
    assert df.loc["0.3", "open_loop hi"] == pytest.approx(14.0)
    assert "interact_failure_prob" in str(prov) and "clustered by trial" in str(prov)


def test_write_gives_the_table_and_a_png_and_svg_plot(grid, tmp_path):
    out = tmp_path / "tables"
    paths = robustness.write(grid, "valid_seen", out, planners=("hindsight", "open_loop"))
    assert [p.name for p in paths] == [f"robustness.{e}" for e in ("md", "csv", "tex", "png", "svg")]
    assert paths[3].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and paths[3].stat().st_size > 10_000
    svg = paths[4].read_text()
    assert "<svg" in svg and "hindsight" in svg and "open_loop" in svg and "40 episodes per run" in svg
    assert "| 0.1 | 40.0 [30.0, 50.0] | 28.0 [18.0, 38.0] |" in paths[0].read_text()
    assert not list(out.glob(".*"))  # no temporary files left
    again = robustness.write(grid, "valid_seen", out, planners=("hindsight", "open_loop"))
    assert again[4].read_text() == svg  # the SVG is reproducible


def test_no_runs_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match="hplan robustness --split valid_seen"):
        robustness.table(tmp_path, "valid_seen")


def test_run_grid_runs_each_planner_at_each_rate(alfred_root, cache_dir, tmp_path):
    """The oracle (no LLM) on 4 episodes at two rates: one eval folder per rate, the rate in its config."""
    overrides = [f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"runs_dir={tmp_path}", "eval.limit=4"]
    seen = []

    def done(planner: str, rate: float, metrics: dict) -> None:
        seen.append((planner, rate, metrics["overall"]["SR"]))

    folder = robustness.run_grid(overrides, "valid_seen", rates=(0.0, 0.5), planners=("oracle",), done=done)
    assert [(p, r) for p, r, _ in seen] == [("oracle", 0.0), ("oracle", 0.5)]
    assert seen[0][2] >= seen[1][2]
    df, _ = robustness.table(folder, "valid_seen", planners=("oracle",))
    assert list(df.index) == ["0", "0.5"] and isinstance(df, pd.DataFrame)
    assert (folder / "interact0.5" / "oracle-valid_seen-first4" / "episodes.jsonl").is_file()
