"""`hplan compare RUN_A RUN_B` on constructed run folders."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import episode_record
from typer.testing import CliRunner

from hplan.cli import app
from hplan.compare import compare, load
from hplan.intervals import mcnemar

TYPES = ("pick_and_place_simple", "look_at_obj_in_light")


def episode(i: int, success: bool) -> dict:
    trial = f"trial_T{i // 2}"  # two annotations per trial, trials of two task types in turn
    task_type = TYPES[(i // 2) % 2]
    return episode_record(
        episode_id=f"valid_seen/{task_type}-x/{trial}/{i % 2}",
        trial_id=trial,
        task_type=task_type,
        goal=(int(success), 1),
        expert_len=40,
        low_steps=60,
    ).to_dict()


def write_run(folder: Path, planner: str, records: list[dict]) -> Path:
    folder.mkdir(parents=True)
    head = {"kind": "header", "stage": "eval", "planner": planner, "split": "valid_seen", "key": "episode_id",
            "expected": len({r["episode_id"] for r in records}), "config_hash": planner}  # fmt: skip
    (folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [head, *records]))
    return folder


def outcomes(tmp_path: Path) -> tuple[Path, Path]:
    """A solves 14 of 40 episodes that B fails and B 3 that A fails; 10 both, 13 neither."""
    pattern = [(True, False)] * 14 + [(False, True)] * 3 + [(True, True)] * 10 + [(False, False)] * 13
    a = [episode(i, sa) for i, (sa, _) in enumerate(pattern)]
    b = [episode(i, sb) for i, (_, sb) in enumerate(pattern)]
    return write_run(tmp_path / "a", "hindsight", a), write_run(tmp_path / "b", "no_adapter", b[::-1])


def test_compare_pairs_episodes_and_tests_success(tmp_path):
    a, b = outcomes(tmp_path)
    result = compare(load(a), load(b))
    overall = result.results["all"]
    assert (overall.a_only, overall.b_only, overall.both, overall.neither) == (14, 3, 10, 13)
    assert overall.sr_diff == pytest.approx((24 - 13) / 40)
    assert overall.p_value == mcnemar(14, 3) and overall.significant
    assert overall.sr_ci[0] > 0 and overall.gc_ci[0] > 0
    assert set(result.results) == {"all", *TYPES}
    assert sum(p.episodes for name, p in result.results.items() if name != "all") == 40


def test_compare_command_prints_the_table(tmp_path):
    a, b = outcomes(tmp_path)
    result = CliRunner().invoke(app, ["compare", str(a), str(b)], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    assert f"{mcnemar(14, 3):.3g}" in result.output and "+27.5 *" in result.output
    assert "McNemar" in result.output and "clustered" in result.output


def test_different_episodes_are_refused_unless_intersected(tmp_path):
    a, _ = outcomes(tmp_path)
    short = write_run(tmp_path / "short", "open_loop", [episode(i, i % 3 == 0) for i in range(30)])
    refused = CliRunner().invoke(app, ["compare", str(a), str(short)])
    assert refused.exit_code == 2
    assert "10 only in the first" in refused.stderr and "--intersect" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    result = compare(load(a), load(short), intersect=True)
    assert result.results["all"].episodes == 30 and result.only_a == 10


def test_errored_episodes_are_left_out_and_counted(tmp_path):
    a, b = outcomes(tmp_path)
    records = [json.loads(line) for line in (b / "episodes.jsonl").read_text().splitlines()]
    errored = {**records[1], "errored": True, "error": "rate limit"}
    errored.pop("goal")
    (b / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [records[0], errored, *records[2:]]))
    result = compare(load(a), load(b))
    assert result.results["all"].episodes == 39 and result.errored == 1


def test_not_a_run_folder(tmp_path):
    a, _ = outcomes(tmp_path)
    result = CliRunner().invoke(app, ["compare", str(a), str(tmp_path / "missing")])
    assert result.exit_code == 2 and "is not a run folder" in result.stderr
