"""The data layer on the real files: episodes, the rollout format, the index, stats and data check."""

from __future__ import annotations

import json
import os
import time
from dataclasses import fields
from pathlib import Path

import pytest
from conftest import mini_root

from hplan.alfred.dataset import check_split, load_episodes
from hplan.alfred.rollout import Subgoal
from hplan.alfred.stats import split_stats, subgoal_length
from hplan.alfred.vocab import INTERACTIONS
from hplan.errors import UsageError


def test_episode_counts_match_the_split_file(valid_seen, valid_unseen):
    assert (len(valid_seen), len({e.trial.task for e in valid_seen})) == (820, 251)
    assert (len(valid_unseen), len({e.trial.task for e in valid_unseen})) == (821, 255)
    assert {e.trial.scene.floor_plan for e in valid_unseen} == {
        "FloorPlan10",
        "FloorPlan219",
        "FloorPlan308",
        "FloorPlan424",
    }


def test_expert_rollout_is_in_the_papers_format(valid_seen):
    rollout = valid_seen[0].trial.expert
    assert rollout[-1] == Subgoal("Stop", "NIL")
    assert all(s.action in INTERACTIONS and s.instance for s in rollout[:-1])
    assert str(rollout[0]) == f"{rollout[0].action} : {rollout[0].target}"
    assert Subgoal.parse(str(rollout[0])) == rollout[0].typed()


def test_puts_into_a_sink_target_the_sink_basin(valid_seen):
    puts = [s for e in valid_seen for s in e.trial.expert if s.action == "PutObject" and s.instance.startswith("Sink|")]
    assert puts and {s.target for s in puts} == {"SinkBasin"}


def test_stats_sub_goal_lengths_equal_a_direct_count(alfred_root, valid_seen):
    """Table 4 from the files themselves, counted without the data layer."""
    per_type: dict[str, list[int]] = {}
    split = json.loads((alfred_root / "splits" / "oct21.json").read_text())["valid_seen"]
    for entry in split:
        path = alfred_root / "json_2.1.0" / "valid_seen" / entry["task"] / "traj_data.json"
        data = json.loads(path.read_text())
        n = sum(1 for a in data["plan"]["low_actions"] if a["api_action"]["action"] in INTERACTIONS)
        per_type.setdefault(data["task_type"], []).append(n)
    stats = split_stats(valid_seen)
    for task_type, lengths in per_type.items():
        assert abs(stats.loc[task_type, "subgoals_per_episode"] - sum(lengths) / len(lengths)) < 1e-9
    assert stats.loc["all", "episodes"] == 820
    assert round(stats.loc["pick_heat_then_place_in_recep", "subgoals_per_episode"], 2) == 12.83
    assert all(subgoal_length(e) == len(e.trial.expert) - 1 for e in valid_seen)


def test_index_is_reused_and_rebuilt_when_a_file_changes(alfred_root, valid_seen, tmp_path):
    task = valid_seen[0].trial.task
    root = mini_root(alfred_root, tmp_path / "alfred", [task])
    cache = tmp_path / "cache"
    load_episodes(root, "splits/oct21.json", "valid_seen", cache)
    index = next(cache.iterdir())
    built = index.stat().st_mtime_ns
    load_episodes(root, "splits/oct21.json", "valid_seen", cache)
    assert index.stat().st_mtime_ns == built  # reused
    traj = root / "json_2.1.0" / "valid_seen" / task / "traj_data.json"
    data = json.loads(traj.read_text())
    data["turk_annotations"]["anns"][0]["task_desc"] = "a changed description"
    traj.write_text(json.dumps(data))
    later = time.time() + 5
    os.utime(traj, (later, later))
    episodes = load_episodes(root, "splits/oct21.json", "valid_seen", cache)
    assert episodes[0].task_desc == "a changed description"
    # an index edited where it still parses (a scene is decoded only when first used) is rebuilt, not trusted
    scene = episodes[0].trial.scene
    edited = index.read_bytes().replace(b'\\"floor_plan\\":\\"', b'\\"floor_plan\\":1,\\"x\\":\\"', 1)
    assert edited != index.read_bytes()
    index.write_bytes(edited)
    assert load_episodes(root, "splits/oct21.json", "valid_seen", cache)[0].trial.scene == scene
    assert index.read_bytes() != edited


def test_a_split_loaded_again_is_taken_from_the_process_until_its_split_file_index_or_sources_change(
    alfred_root, valid_seen, tmp_path, monkeypatch
):
    from hplan.alfred import dataset

    root = mini_root(alfred_root, tmp_path / "alfred", [valid_seen[0].trial.task])
    cache = tmp_path / "cache"
    first = load_episodes(root, "splits/oct21.json", "valid_seen", cache)
    (index,) = cache.iterdir()
    read, original = [], dataset.read_data_file
    monkeypatch.setattr(dataset, "read_data_file", lambda path, *rest: read.append(path) or original(path, *rest))
    assert load_episodes(root, "splits/oct21.json", "valid_seen", cache)[0].trial is first[0].trial
    assert read == []  # neither the split file nor the index is read again
    later = index.stat().st_mtime_ns + 10**9
    os.utime(index, ns=(later, later))  # another process wrote it again
    again = load_episodes(root, "splits/oct21.json", "valid_seen", cache)[0].trial
    assert index in read and again is not first[0].trial
    assert [getattr(again, f.name) for f in fields(again)] == [getattr(first[0].trial, f.name) for f in fields(again)]
    traj = root / "json_2.1.0" / "valid_seen" / first[0].trial.task / "traj_data.json"
    data = json.loads(traj.read_text())
    data["turk_annotations"]["anns"][0]["task_desc"] = "a changed description"
    traj.write_text(json.dumps(data))
    assert load_episodes(root, "splits/oct21.json", "valid_seen", cache)[0].task_desc == "a changed description"
    split = root / "splits" / "oct21.json"
    entries = json.loads(split.read_text())
    entries["valid_seen"].append(entries["valid_seen"][0])
    split.write_text(json.dumps(entries))
    assert len(load_episodes(root, "splits/oct21.json", "valid_seen", cache)) == 2


def test_an_index_that_cannot_be_written_is_one_clear_error_and_leaves_nothing(alfred_root, valid_seen, tmp_path):
    root = mini_root(alfred_root, tmp_path / "alfred", [valid_seen[0].trial.task])
    cache = tmp_path / "cache"
    load_episodes(root, "splits/oct21.json", "valid_seen", cache)
    (index,) = cache.iterdir()
    index.unlink()
    index.mkdir()  # something in the index's way
    with pytest.raises(UsageError, match=f"{index}: the data index cannot be written.*move aside what is in"):
        load_episodes(root, "splits/oct21.json", "valid_seen", cache)
    assert [p.name for p in cache.iterdir()] == [index.name]  # no temporary copy of the index left behind
    (tmp_path / "a-file").touch()  # data.cache_dir naming a file
    with pytest.raises(UsageError, match="the data index cannot be written.*set data.cache_dir to a writable"):
        load_episodes(root, "splits/oct21.json", "valid_seen", tmp_path / "a-file")


def test_check_lists_every_problem_and_goes_on(alfred_root, valid_seen, tmp_path):
    tasks = sorted({e.trial.task for e in valid_seen})[:3]
    root = mini_root(alfred_root, tmp_path / "alfred", tasks)
    files = [root / "json_2.1.0" / "valid_seen" / t / "traj_data.json" for t in tasks]
    files[0].write_text(files[0].read_text()[:500])  # truncated
    data = json.loads(files[1].read_text())
    del data["scene"]
    files[1].write_text(json.dumps(data))
    problems = list(check_split(root, "splits/oct21.json", "valid_seen"))
    assert [Path(p.path) for p in problems] == files[:2]
    assert "not valid JSON" in problems[0].problem and "scene" in problems[1].problem
