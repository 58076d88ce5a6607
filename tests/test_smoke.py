"""The smoke experiment end to end through the command line: pool, collect, relabel, eval on both valid
splits (~20 episodes each), and the tables, on the offline default."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from hplan.cli import app


@pytest.mark.slow
def test_smoke_experiment_runs_end_to_end(alfred_root, cache_dir, tmp_path):
    common = [
        f"data.root={alfred_root}",
        f"data.cache_dir={cache_dir}",
        f"encoder.cache_dir={cache_dir / 'encoders'}",
        "experiment=smoke",
        f"runs_dir={tmp_path / 'runs'}",
        f"pool.path={tmp_path / 'gt.jsonl'}",
        f"llm.cache_path={tmp_path / 'llm.sqlite'}",
        "eval.processes=1",  # beside the other xdist worker, forked workers would only contend for the cores
    ]
    runner = CliRunner()
    for command in (["pool"], ["collect"], ["relabel"]):
        result = runner.invoke(app, [*command, *common])
        assert result.exit_code == 0, result.output
    for planner in ("hindsight", "no_adapter", "no_hindsight"):
        for split in ("valid_seen", "valid_unseen"):
            result = runner.invoke(app, ["eval", "--split", split, f"planner={planner}", *common])
            assert result.exit_code == 0, result.output
            assert "offline in-context backend (no LLM)" in result.output
    metrics = json.loads(
        (tmp_path / "runs" / "eval" / "offline" / "seed0" / "hindsight-valid_seen-first20" / "metrics.json").read_text()
    )
    assert metrics["episodes"] == 20 and metrics["llm"]["backend"] == "offline"
    assert metrics["llm_calls"]["per_episode_mean"]["adapter"] > 0
    refused = runner.invoke(app, ["tables", "--table", "table3", *common])
    assert refused.exit_code == 2 and "--allow-subset" in refused.output  # 20 episodes a split: a subset
    result = runner.invoke(app, ["tables", "--table", "table3", "--table", "table5", "--allow-subset", *common])
    assert result.exit_code == 0, result.output
    table = (tmp_path / "runs" / "tables" / "offline" / "table3.md").read_text()
    assert "offline in-context backend (no LLM)" in table and "w/o Adapter" in table
