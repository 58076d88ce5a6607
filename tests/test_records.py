"""The typed records: each survives record -> dict -> record, an artifact of a newer schema_version is refused
naming its file, one without a version reads as version 1; hplan.results reads a run as frames; a run's files
are readable by the group."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest
from conftest import episode_record

from hplan import results
from hplan.alfred.pddl import PddlArgs
from hplan.artifacts import JsonlLog, read_json, read_jsonl, write_json
from hplan.config import compose
from hplan.env import GoalScore
from hplan.errors import UsageError
from hplan.records import (
    SCHEMA_VERSION,
    ActorSample,
    Candidate,
    CriticSample,
    EpisodeRecord,
    Header,
    Manifest,
    Metrics,
    ParseFailure,
    PlanningStep,
    PoolSample,
    SampleStep,
    Usage,
    hindsight_sample,
)

PDDL = PddlArgs(object_target="Vase", parent_target="CoffeeTable")
IDS = {"episode_id": "train/x/trial_T1/0", "split": "train", "task": "x", "trial_id": "trial_T1", "repeat_idx": 0,
       "scene": "FloorPlan1", "task_type": "pick_and_place_simple"}  # fmt: skip
BEAM = PlanningStep(
    choice="PickupObject : Vase", success=True, feedback="OK", cause="", steps=7, adapter=PDDL,
    search=[[Candidate(["PickupObject : Vase"], 0.5), Candidate(["Stop : NIL"], 0.0)]], requests=["k1", "k2"],
)  # fmt: skip
NO_ADAPTER = PlanningStep(choice="Stop : NIL", success=True, feedback="OK", cause="", steps=0, search=[])
PLANNED = PlanningStep(choice="OpenObject : Fridge", success=False, feedback="no", cause="blocked", steps=3,
                       plan=["OpenObject : Fridge", "Stop : NIL"])  # fmt: skip
USAGE = Usage({"actor": 3, "critic": 2}, 100, 20, 0.25)
FAILURE = ParseFailure("actor", "???", "no action")
STEPS = [SampleStep("PickupObject : Vase", "OK"), SampleStep("Stop : NIL", "OK")]
HIND = {**IDS, "task_desc": "put a vase", "task_renamed": "Put a Vase", "pddl": PDDL, "seen": ["Vase"],
        "rollout_success": False, "steps": STEPS}  # fmt: skip

RECORDS = {
    "episode": episode_record(
        planning=[BEAM, NO_ADAPTER, PLANNED],
        executed=["PickupObject : Vase"],
        low_steps=10,
        failed_actions=1,
        expert_len=40,
        llm=USAGE,
        parse_failures=[FAILURE],
    ),  # fmt: skip
    "errored episode": EpisodeRecord(**IDS, errored=True, error="rate limit"),
    "pool sample": PoolSample(
        **IDS,
        task_desc="put a vase",
        high_descs=["go", "put"],
        task_renamed="Put a Vase",
        pddl=PDDL,
        seen=["Vase", "CoffeeTable"],
        steps=STEPS,
    ),  # fmt: skip
    "actor sample": ActorSample(
        id="x#hindsight",
        **HIND,
        think="I should",
        completion=["Stop : NIL"],
        check=GoalScore(1, 2),
        llm=USAGE,
        parse_failures=[FAILURE],
    ),  # fmt: skip
    "critic sample": CriticSample(id="x#critic", **HIND, critic="the value is 1/2=0.5"),
    "header": Header(
        stage="eval",
        config_hash="abc",
        git_commit="eff3704",
        hplan_version="0.1",
        split="valid_seen",
        planner="hindsight",
        expected=3,
        key="episode_id",
    ),  # fmt: skip
    "manifest": Manifest(
        created="2025-01-01T00:00:00Z",
        wall_s=1.5,
        git_commit="eff3704",
        git_dirty=None,
        cache={"hits": 1, "misses": 2},
        paid_usd=0.0,
        answered_calls=2,
    ),  # fmt: skip
}
READERS = {
    "episode": EpisodeRecord.from_dict,
    "errored episode": EpisodeRecord.from_dict,
    "pool sample": PoolSample.from_dict,
    "actor sample": hindsight_sample,
    "critic sample": hindsight_sample,
    "header": Header.from_dict,
    "manifest": Manifest.from_dict,
}


@pytest.mark.parametrize("name", list(RECORDS))
def test_every_record_survives_the_round_trip_through_json(name):
    record = RECORDS[name]
    written = json.loads(json.dumps(record.to_dict()))
    assert READERS[name](written) == record
    assert written["schema_version"] == SCHEMA_VERSION


def test_a_step_leaves_out_the_fields_its_planner_does_not_use():
    assert set(PLANNED.to_dict()) == {"choice", "success", "feedback", "cause", "steps", "plan"}
    assert NO_ADAPTER.to_dict()["adapter"] is None and NO_ADAPTER.to_dict()["search"] == []  # no_adapter: null
    assert "requests" in BEAM.to_dict() and "requests" not in NO_ADAPTER.to_dict()
    errored = RECORDS["errored episode"].to_dict()
    assert set(errored) == {"kind", *IDS, "errored", "error", "schema_version"}


def test_metrics_round_trip_from_a_real_run(oracle_run):
    metrics = json.loads((oracle_run / "metrics.json").read_text())
    assert Metrics.from_dict(metrics).to_dict() == metrics
    rows = read_jsonl(oracle_run / "episodes.jsonl")
    assert [EpisodeRecord.from_dict(r).to_dict() for r in rows[1:]] == rows[1:]


def test_an_unversioned_artifact_reads_as_version_1(tmp_path):
    old = {k: v for k, v in RECORDS["episode"].to_dict().items() if k != "schema_version"}
    assert EpisodeRecord.from_dict(old).schema_version == 1
    path = tmp_path / "metrics.json"
    write_json(path, {"stage": "eval"})
    assert read_json(path, "hplan eval") == {"stage": "eval"}


def test_a_newer_schema_version_is_refused_naming_the_file(tmp_path, oracle_run):
    newer = SCHEMA_VERSION + 1
    run = tmp_path / "run"
    run.mkdir()
    lines = (oracle_run / "episodes.jsonl").read_text().splitlines()
    head = {**json.loads(lines[0]), "schema_version": newer}
    (run / "episodes.jsonl").write_text("\n".join([json.dumps(head), *lines[1:]]) + "\n")
    for attempt in (
        lambda: results.load(run),
        lambda: read_jsonl(run / "episodes.jsonl"),
        lambda: JsonlLog(run / "episodes.jsonl", head, expected=3),
    ):
        with pytest.raises(UsageError, match=rf"episodes.jsonl was written with schema_version {newer}.*upgrade hplan"):
            attempt()
    write_json(run / "metrics.json", {"schema_version": newer})
    with pytest.raises(UsageError, match=r"metrics.json was written with schema_version .*upgrade hplan"):
        read_json(run / "metrics.json", "hplan eval")


def test_a_record_that_misses_a_field_is_refused_naming_the_file(tmp_path, oracle_run):
    run = tmp_path / "run"
    run.mkdir()
    head, first, *rest = (oracle_run / "episodes.jsonl").read_text().splitlines()
    broken = {k: v for k, v in json.loads(first).items() if k != "goal"}
    (run / "episodes.jsonl").write_text("\n".join([head, json.dumps(broken), *rest]) + "\n")
    with pytest.raises(UsageError, match=r"episodes.jsonl holds a record this hplan cannot read"):
        results.load(run)


@pytest.fixture(scope="module")
def oracle_run(alfred_root, cache_dir, tmp_path_factory) -> Path:
    """A 3-episode oracle eval (no pool, no LLM) written under umask 022."""
    from hplan.stages.pipeline import eval_dir, evaluate

    work = tmp_path_factory.mktemp("records")
    cfg = compose([f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"runs_dir={work / 'runs'}",
                   "planner=oracle", "eval.limit=3", f"llm.cache_path={work / 'llm.sqlite'}"])  # fmt: skip
    before = os.umask(0o022)
    try:
        evaluate(cfg, "valid_seen")
    finally:
        os.umask(before)
    return eval_dir(cfg, "valid_seen")


def test_results_load_one_row_per_episode_with_its_outcome(oracle_run):
    df = results.load(oracle_run)
    assert list(df.columns) == list(results.COLUMNS) and len(df) == 3
    rows = read_jsonl(oracle_run / "episodes.jsonl")[1:]
    metrics = json.loads((oracle_run / "metrics.json").read_text())
    assert list(df["episode_id"]) == [r["episode_id"] for r in rows]
    assert list(df["success"]) == [r["goal"]["success"] for r in rows]
    assert list(df["planning_steps"]) == [len(r["planning"]) for r in rows]
    assert list(df["failure"]) == [metrics["failure_of"][r["episode_id"]] for r in rows]
    assert df["gc"].iloc[0] == rows[0]["goal"]["satisfied"] / rows[0]["goal"]["total"]
    assert not df["errored"].any() and (df["llm_calls"] == 0).all()  # the oracle asks no LLM
    steps = results.load_steps(oracle_run)
    assert list(steps.columns) == list(results.STEP_COLUMNS)
    assert len(steps) == sum(len(r["planning"]) for r in rows)
    assert list(steps["choice"][: len(rows[0]["planning"])]) == [s["choice"] for s in rows[0]["planning"]]


def test_an_errored_episode_is_a_row_without_an_outcome():
    df = results.frame([RECORDS["errored episode"], RECORDS["episode"]])
    assert list(df["errored"]) == [True, False]
    assert df["success"].isna().tolist() == [True, False] and df["llm_calls"].iloc[1] == 5


def test_a_run_is_readable_by_the_group(oracle_run, alfred_root, cache_dir, tmp_path):
    """Files 0644 and folders 0755 under umask 022 (not mkstemp's 0600 nor mkdtemp's 0700)."""
    from typer.testing import CliRunner

    from hplan.cli import app

    for name in ("episodes.jsonl", "metrics.json", "manifest.json"):
        assert stat.S_IMODE((oracle_run / name).stat().st_mode) == 0o644, name
    before = os.umask(0o022)
    try:
        args = ["replay", "--split", "valid_seen", "--limit", "2", "--name", "modes", f"runs_dir={tmp_path}",
                f"data.root={alfred_root}", f"data.cache_dir={cache_dir}"]  # fmt: skip
        result = CliRunner().invoke(app, args)
    finally:
        os.umask(before)
    assert result.exit_code == 0, result.output
    out = tmp_path / "replay" / "modes"
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    assert {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir()} == dict.fromkeys(
        ["episodes.jsonl", "metrics.json", "config.yaml"], 0o644
    )


def test_git_dirty_tells_a_changed_tree_from_a_clean_one(tmp_path, monkeypatch):
    import subprocess

    from hplan import artifacts

    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    (tmp_path / "tracked.txt").write_text("one\n")
    subprocess.run([*git, "add", "tracked.txt"], check=True)
    subprocess.run([*git, "commit", "-qm", "one"], check=True)
    monkeypatch.setattr(artifacts, "PROJECT_ROOT", tmp_path)
    assert artifacts.git_dirty() is False
    (tmp_path / "untracked.txt").write_text("new\n")
    assert artifacts.git_dirty() is False  # untracked files are not the tree's changes
    (tmp_path / "tracked.txt").write_text("two\n")
    assert artifacts.git_dirty() is True
    monkeypatch.setattr(artifacts, "PROJECT_ROOT", None)
    assert artifacts.git_dirty() is None and artifacts.git_commit() == "unknown"


def test_the_manifest_says_whether_the_tree_was_clean(oracle_run):
    manifest = Manifest.from_dict(json.loads((oracle_run / "manifest.json").read_text()))
    assert manifest.git_dirty in (True, False)  # this checkout is a git tree
    assert manifest.git_commit != "unknown"
