"""Bad ALFRED data through the real command line, on a private copy of a few trajectories: every case ends in
one line naming the file (and the key), exit 2 for `replay` and exit 1 with every problem listed for `data
check`; nothing hangs, nothing fills memory, no traceback. Issue 9, "Bad data that escapes the one-line rule"."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from omegaconf import OmegaConf
from typer.testing import CliRunner

from hplan import cli
from hplan.alfred.metrics import EpisodeScore, summarize
from hplan.cli import app

runner = CliRunner()
SPLITS = ("valid_seen", "valid_unseen")


@pytest.fixture
def root(alfred_root: Path, tmp_path: Path) -> Path:
    """A private ALFRED root: the first two trials of each valid split, the layouts of their scenes, and an
    empty split (named so that it sorts first)."""
    dest = tmp_path / "alfred"
    official = json.loads((alfred_root / "splits" / "oct21.json").read_text())
    entries: dict[str, list[dict]] = {"empty": []}
    scenes = set()
    for split in SPLITS:
        tasks = sorted({e["task"] for e in official[split]})[:2]
        for task in tasks:
            (dest / "json_2.1.0" / split / task).mkdir(parents=True)
            shutil.copy(alfred_root / "json_2.1.0" / split / task / "traj_data.json", traj(dest, split, task))
            scenes.add(json.loads(traj(dest, split, task).read_text())["scene"]["floor_plan"])
        entries[split] = [{"task": t, "repeat_idx": 0} for t in tasks]
    (dest / "splits").mkdir()
    (dest / "splits" / "oct21.json").write_text(json.dumps(entries))
    (dest / "layouts").mkdir()
    for scene in scenes:
        for kind in ("objects", "openable"):
            shutil.copy(alfred_root / "layouts" / f"{scene}-{kind}.json", dest / "layouts")
    return dest


def traj(root: Path, split: str, task: str | None = None) -> Path:
    """A trajectory file of the private root (the first of `split` unless `task` is given)."""
    if task is None:
        task = json.loads((root / "splits" / "oct21.json").read_text())[split][0]["task"]
    return root / "json_2.1.0" / split / task / "traj_data.json"


def edit(path: Path, change: Callable[[dict], None]) -> None:
    """Rewrite a trajectory with `change` applied (json.dumps writes NaN and Infinity as JSON5 does)."""
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def hplan(root: Path, tmp_path: Path, *args: str):
    return runner.invoke(app, [*args, f"data.root={root}", f"data.cache_dir={tmp_path / 'cache'}",
                               f"runs_dir={tmp_path / 'runs'}"])  # fmt: skip


def one_line(result, code: int, *words: str) -> str:
    """The error line of a command that failed with `code`: one line, holding `words`, no traceback."""
    out = result.stderr  # the error line; stdout may hold the progress bar of what ran before it
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output and len(out.strip().splitlines()) == 1, result.output
    assert all(w in out for w in words), (words, result.output)
    return out


def replay_refuses(root: Path, tmp_path: Path, split: str, *words: str) -> str:
    out = one_line(hplan(root, tmp_path, "replay", "--split", split), 2, *words)
    assert not (tmp_path / "runs").exists(), "a refused replay writes nothing"
    return out


def check_lists(root: Path, tmp_path: Path, split: str, *words: str) -> list[str]:
    """`data check --split`: exit 1, the problem lines (each naming the file), and the count line."""
    result = hplan(root, tmp_path, "data", "check", "--split", split)
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    *problems, summary = result.output.strip().splitlines()
    assert f"{len(problems)} problem(s)" in summary, result.output
    assert any(all(w in p for w in words) for p in problems), (words, result.output)
    return problems


@pytest.mark.parametrize("split", SPLITS)
@pytest.mark.parametrize(
    "change, key",
    [
        (lambda d: d["scene"]["object_poses"][1]["position"].update(x=math.nan), "scene.object_poses[1].position.x"),
        (lambda d: d["scene"]["init_action"].update(z=math.inf), "scene.init_action.z"),
        (lambda d: d["scene"]["object_poses"][0]["position"].update(y=-math.inf), "scene.object_poses[0].position.y"),
    ],
    ids=["nan-pose", "infinite-start", "minus-infinity"],
)
def test_non_finite_coordinates_are_refused_with_their_key(root, tmp_path, split, change, key):
    edit(traj(root, split), change)
    replay_refuses(root, tmp_path, split, str(traj(root, split)), key, "finite number")
    check_lists(root, tmp_path, split, str(traj(root, split)), key)


@pytest.mark.parametrize("split", SPLITS)
def test_a_non_finite_coordinate_inside_an_object_id(root, tmp_path, split):
    def poison(d: dict) -> None:
        step = next(a for a in d["plan"]["low_actions"] if "objectId" in a["api_action"])
        object_type = step["api_action"]["objectId"].split("|")[0]
        step["api_action"]["objectId"] = f"{object_type}|NaN|+00.90|-01.00"

    edit(traj(root, split), poison)
    replay_refuses(root, tmp_path, split, "plan.low_actions[", "api_action.objectId", "finite")


def test_empty_low_actions_are_refused(root, tmp_path):
    edit(traj(root, "valid_seen"), lambda d: d["plan"].update(low_actions=[]))
    replay_refuses(root, tmp_path, "valid_seen", "plan.low_actions is empty")
    check_lists(root, tmp_path, "valid_seen", "plan.low_actions is empty")


def test_metrics_of_no_episodes_or_no_weight_are_valid_json():
    """Rates over nothing are null, never NaN (which json.dumps(allow_nan=False), like every hplan writer,
    refuses): no episodes at all (every one errored), or only episodes with no expert steps to weigh by."""
    nothing = summarize([])
    assert nothing["overall"] == {"episodes": 0, "SR": None, "GC": None, "PLWSR": None, "PLWGC": None}
    weightless = summarize([EpisodeScore("pick_and_place_simple", 1, 1, 0, 3)])["overall"]
    assert weightless["SR"] == 1.0 and weightless["PLWSR"] is None
    json.dumps([nothing, weightless], allow_nan=False)
    table = cli.metrics_table(nothing, "no episodes")
    assert [list(col.cells) for col in table.columns][2:] == [["—"]] * 4  # SR, GC, PLWSR, PLWGC of "all"


def test_high_descs_as_a_string_is_not_split_into_characters(root, tmp_path):
    edit(traj(root, "valid_unseen"), lambda d: d["turk_annotations"]["anns"][0].update(high_descs="Go left."))
    replay_refuses(root, tmp_path, "valid_unseen", "turk_annotations.anns[0].high_descs must be a list", "Go left.")


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda d: d["plan"]["low_actions"].__setitem__(3, {"api_action": "MoveAhead"}),
         ("plan.low_actions[3].api_action must be an object", '"MoveAhead"')),
        (lambda d: d["scene"]["object_poses"][2].update(position=[1, 2, 3]),
         ("scene.object_poses[2].position must be an object",)),
        (lambda d: d["turk_annotations"]["anns"][1].update(task_desc=7), ("turk_annotations.anns[1].task_desc",)),
        (lambda d: d["pddl_params"].update(object_sliced="no"), ("pddl_params.object_sliced must be true or false",)),
        (lambda d: d["scene"].update(floor_plan="../../etc"), ("scene.floor_plan must be FloorPlan<n>",)),
        (lambda d: d["plan"].update(low_actions={"0": {}}), ("plan.low_actions must be a list",)),
    ],
    ids=["api-action-string", "position-list", "task-desc-number", "sliced-string", "floor-plan-path", "low-dict"],
)  # fmt: skip
def test_a_wrong_type_names_its_key_path(root, tmp_path, change, words):
    edit(traj(root, "valid_seen"), change)
    replay_refuses(root, tmp_path, "valid_seen", str(traj(root, "valid_seen")), *words)


def test_a_symlink_loop_in_place_of_a_trajectory(root, tmp_path):
    path = traj(root, "valid_seen")
    path.unlink()
    os.symlink(path.name, path)  # points at itself
    out = replay_refuses(root, tmp_path, "valid_seen", str(path), "cannot be read", "symbolic links")
    assert "OSError" not in out


def test_a_directory_in_place_of_a_trajectory(root, tmp_path):
    path = traj(root, "valid_unseen")
    path.unlink()
    path.mkdir()
    replay_refuses(root, tmp_path, "valid_unseen", str(path), "is a directory, not a regular file")
    check_lists(root, tmp_path, "valid_unseen", str(path), "directory")


def test_an_unreadable_trajectory_is_named_as_unreadable(root, tmp_path, monkeypatch):
    path = traj(root, "valid_seen")
    path.chmod(0)
    if os.geteuid() == 0:  # root reads it anyway: make the open fail as it would for anyone else
        real_open = os.open

        def denied(file, *args, **kwargs):
            if Path(file) == path:
                raise PermissionError(13, "Permission denied", str(file))
            return real_open(file, *args, **kwargs)

        monkeypatch.setattr(os, "open", denied)
    out = replay_refuses(root, tmp_path, "valid_seen", str(path), "cannot be read (permission denied)", "chmod")
    assert "cannot write" not in out and "runs_dir" not in out


def _subprocess_replay(root: Path, tmp_path: Path, split: str) -> subprocess.CompletedProcess:
    """replay in its own process: were a FIFO to block or a device to be read, the timeout would end it."""
    cmd = [sys.executable, "-m", "hplan", "replay", "--split", split, f"data.root={root}",
           f"data.cache_dir={tmp_path / 'cache'}", f"runs_dir={tmp_path / 'runs'}"]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_a_fifo_in_place_of_a_trajectory_does_not_hang(root, tmp_path):
    path = traj(root, "valid_seen")
    path.unlink()
    os.mkfifo(path)
    done = _subprocess_replay(root, tmp_path, "valid_seen")
    assert done.returncode == 2 and "is a FIFO, not a regular file" in done.stderr and str(path) in done.stderr
    assert "Traceback" not in done.stderr


def test_a_symlink_to_dev_zero_is_not_read(root, tmp_path):
    path = traj(root, "valid_unseen")
    path.unlink()
    os.symlink("/dev/zero", path)
    done = _subprocess_replay(root, tmp_path, "valid_unseen")
    assert done.returncode == 2 and "is a device, not a regular file" in done.stderr
    assert "Traceback" not in done.stderr


def test_a_file_over_the_size_cap_is_refused_unread(root, tmp_path):
    path = traj(root, "valid_seen")
    os.truncate(path, 65 * 2**20)  # sparse: 65 MB long, nothing on disk
    replay_refuses(root, tmp_path, "valid_seen", str(path), "65.0 MB, over the data.max_file_mb=64 cap")


def test_the_size_cap_is_configurable(root, tmp_path):
    size_kb = traj(root, "valid_seen").stat().st_size / 1024
    tight = f"data.max_file_mb={size_kb / 2 / 1024}"
    out = one_line(hplan(root, tmp_path, "replay", "--split", "valid_seen", tight), 2, "over the data.max_file_mb")
    assert "raise data.max_file_mb" in out
    loose = f"data.max_file_mb={size_kb * 4 / 1024}"
    assert hplan(root, tmp_path, "data", "check", "--split", "valid_seen", loose).exit_code == 0


def test_data_check_without_split_reports_every_split(root, tmp_path):
    """The empty split sorts first: it is reported, and the splits after it are still checked."""
    edit(traj(root, "valid_unseen"), lambda d: d["scene"]["init_action"].update(x=math.nan))
    result = hplan(root, tmp_path, "data", "check")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert "split 'empty' is empty" in result.output
    assert "scene.init_action.x" in result.output and "2 problem(s) in empty, valid_seen, valid_unseen" in result.output


def test_data_check_lists_every_problem_of_every_file_with_file_and_key(root, tmp_path):
    seen, unseen = traj(root, "valid_seen"), traj(root, "valid_unseen")

    def two_problems(d: dict) -> None:
        d["scene"]["object_poses"][0]["position"]["z"] = math.nan
        d["turk_annotations"]["anns"][0]["high_descs"] = "one string"

    edit(seen, two_problems)
    edit(unseen, lambda d: d["plan"]["low_actions"][0].update(api_action=None))
    second = json.loads((root / "splits" / "oct21.json").read_text())["valid_seen"][1]["task"]
    scene = json.loads(traj(root, "valid_seen", second).read_text())["scene"]["floor_plan"]
    layout = root / "layouts" / f"{scene}-openable.json"  # checked: the scene of a valid trajectory
    layout.write_text(json.dumps({"Cabinet|+00.68|+00.50|-02.20": [math.nan, 1.0, 180, 30]}))
    result = hplan(root, tmp_path, "data", "check")
    assert result.exit_code == 1, result.output
    lines = result.output.strip().splitlines()
    expected = [
        (str(seen), "scene.object_poses[0].position.z"),
        (str(seen), "turk_annotations.anns[0].high_descs"),
        (str(layout), "Cabinet|+00.68|+00.50|-02.20[0]"),
        (str(unseen), "plan.low_actions[0].api_action must be an object"),
    ]
    for path, key in expected:
        assert any(line.startswith(path) and key in line for line in lines), (path, key, result.output)
    assert "5 problem(s)" in lines[-1]  # the four above and the empty split


def test_a_malformed_split_entry_names_its_index(root, tmp_path):
    split_file = root / "splits" / "oct21.json"
    splits = json.loads(split_file.read_text())
    splits["valid_seen"][1]["repeat_idx"] = "0"
    split_file.write_text(json.dumps(splits))
    replay_refuses(root, tmp_path, "valid_seen", str(split_file), "valid_seen[1] must be")
    check_lists(root, tmp_path, "valid_seen", "valid_seen[1] must be")


def _layout_of(root: Path, split: str) -> Path:
    scene = json.loads(traj(root, split).read_text())["scene"]["floor_plan"]
    return root / "layouts" / f"{scene}-openable.json"


def test_a_non_finite_layout_pose_is_named_by_replay_and_check(root, tmp_path):
    layout = _layout_of(root, "valid_seen")
    poses = json.loads(layout.read_text())
    rid = sorted(poses)[0]
    poses[rid][1] = math.inf
    layout.write_text(json.dumps(poses))
    replay_refuses(root, tmp_path, "valid_seen", str(layout), f"{rid}[1] must be a finite number, got Infinity")
    check_lists(root, tmp_path, "valid_seen", str(layout), f"{rid}[1]")


def test_a_fifo_in_place_of_a_layout_does_not_hang(root, tmp_path):
    layout = _layout_of(root, "valid_unseen")
    layout.unlink()
    os.mkfifo(layout)
    done = _subprocess_replay(root, tmp_path, "valid_unseen")
    assert done.returncode == 2 and "is a FIFO, not a regular file" in done.stderr and str(layout) in done.stderr
    assert "Traceback" not in done.stderr


def test_a_permission_error_elsewhere_is_not_called_a_write_error(root, tmp_path, monkeypatch):
    """Whatever raises it (an input or an output), the last-resort handler names the file, not a fix that
    assumes it was being written."""

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", "/somewhere/pool.jsonl")

    monkeypatch.setattr(cli, "read_split_file", denied)
    out = one_line(hplan(root, tmp_path, "data", "check"), 2, "cannot access /somewhere/pool.jsonl (permission denied)")
    assert "cannot write" not in out


def test_json_writers_refuse_nan_rather_than_write_invalid_json(tmp_path):
    from hplan.artifacts import dumps, write_json
    from hplan.config import compose, config_hash

    with pytest.raises(ValueError, match="not JSON compliant"):
        write_json(tmp_path / "metrics.json", {"overall": {"SR": math.nan}})
    assert not (tmp_path / "metrics.json").exists()
    with pytest.raises(ValueError, match="not JSON compliant"):
        dumps({"kind": "episode", "x": math.inf})
    cfg = compose([])
    with pytest.raises(ValueError, match="not JSON compliant"):
        config_hash(OmegaConf.merge(cfg, {"executor": {"grid": math.nan}}))


def test_bad_data_found_inside_a_sweep_job_is_one_line(root, tmp_path):
    """A layout problem surfaces only while a job runs, in a joblib worker: it crosses back whole (the error
    pickles) and ends the sweep with its one line and exit 2, not Hydra's or joblib's traceback."""
    layout = _layout_of(root, "valid_seen")
    layout.write_text(json.dumps({"Cabinet|x|0|0": [1.0, 2.0]}))
    cmd = [sys.executable, "-m", "hplan", "sweep", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
           "planner=oracle", "eval.split=valid_seen", "eval.num_shards=2", "eval.shard=0,1", f"data.root={root}",
           f"data.cache_dir={tmp_path / 'cache'}", f"runs_dir={tmp_path / 'runs'}",
           f"llm.cache_path={tmp_path / 'llm.sqlite'}"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {layout}: Cabinet|x|0|0 must be an objectId"), done.stderr
