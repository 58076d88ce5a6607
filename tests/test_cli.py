"""The command line end to end: replay's artifacts and acceptance figures, bad input, overrides."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from conftest import mini_root
from typer.testing import CliRunner

from hplan.cli import app

runner = CliRunner()


def hplan(*args: str):
    return runner.invoke(app, list(args))


def test_replay_writes_episodes_and_metrics(alfred_root, cache_dir, tmp_path):
    data = [f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"runs_dir={tmp_path}"]
    args = ["replay", "--split", "valid_seen", "--limit", "12", *data]
    result = hplan(*args)
    assert result.exit_code == 0, result.output
    run = tmp_path / "replay" / "valid_seen-expert"
    lines = [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines()]
    assert lines[0]["kind"] == "header" and lines[0]["config_hash"]
    assert len(lines) == 13 and all(r["goal"]["success"] for r in lines[1:])
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["overall"]["episodes"] == 12 and metrics["overall"]["SR"] == 1.0
    assert (run / "config.yaml").is_file()
    assert "SR %" in result.output
    again = hplan(*args)
    assert again.exit_code == 2 and "exists already" in again.output


@pytest.mark.slow
@pytest.mark.parametrize("split", ["valid_seen", "valid_unseen"])
def test_expert_replay_succeeds_on_every_episode(split, alfred_root, cache_dir, tmp_path):
    result = hplan(
        "replay", "--split", split, f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"runs_dir={tmp_path}"
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "replay" / f"{split}-expert" / "metrics.json").read_text())
    assert metrics["overall"]["SR"] == 1.0 and metrics["overall"]["GC"] == 1.0
    assert metrics["failure_causes"] == {}


@pytest.mark.slow
@pytest.mark.parametrize("split", ["valid_seen", "valid_unseen"])
def test_type_level_replay_ceiling_is_at_least_95_percent(split, alfred_root, cache_dir, tmp_path):
    result = hplan(
        "replay",
        "--split",
        split,
        "--plan",
        "expert-types",
        f"data.root={alfred_root}",
        f"data.cache_dir={cache_dir}",
        f"runs_dir={tmp_path}",
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "replay" / f"{split}-expert-types" / "metrics.json").read_text())
    assert metrics["overall"]["SR"] >= 0.95


def test_data_stats_prints_table4(alfred_root, cache_dir):
    result = hplan("data", "stats", "--split", "valid_seen", f"data.root={alfred_root}", f"data.cache_dir={cache_dir}")
    assert result.exit_code == 0, result.output
    assert "12.83" in result.output and "12.78" in result.output


def _bad(root: Path, tmp_path: Path, *args: str):
    runs = tmp_path / "runs"
    result = hplan(
        "replay",
        "--split",
        "valid_seen",
        *args,
        f"data.root={root}",
        f"data.cache_dir={tmp_path / 'c'}",
        f"runs_dir={runs}",
    )
    assert result.exit_code == 2, result.output
    assert not (runs / "replay" / "valid_seen-expert").exists()
    assert not list(runs.glob("replay/.*")), "no half-written run folder"
    return result.output


def test_missing_data_root(tmp_path):
    out = _bad(tmp_path / "nowhere", tmp_path)
    assert "does not exist" in out and "HPLAN_ALFRED_ROOT" in out


def test_unknown_split(alfred_root, tmp_path):
    result = hplan("replay", "--split", "valid_nope", f"data.root={alfred_root}", f"data.cache_dir={tmp_path}")
    assert result.exit_code == 2 and "unknown split 'valid_nope'" in result.output


def test_empty_split(alfred_root, valid_seen, tmp_path):
    root = mini_root(alfred_root, tmp_path / "alfred", [valid_seen[0].trial.task])
    result = hplan("replay", "--split", "empty", f"data.root={root}", f"data.cache_dir={tmp_path / 'c'}")
    assert result.exit_code == 2 and "is empty" in result.output


@pytest.mark.parametrize(
    "breakage, message",
    [
        (lambda d, text: text[: len(text) // 2], "not valid JSON"),
        (lambda d, text: json.dumps({k: v for k, v in d.items() if k != "scene"}), "missing key scene"),
        (lambda d, text: text.replace(d["pddl_params"]["object_target"], "Gizmo", 1), "unknown object type 'Gizmo'"),
        (lambda d, text: b"\xff\xfe" + text.encode(), "not UTF-8"),
    ],
    ids=["truncated", "no-scene", "unknown-type", "not-utf8"],
)
def test_broken_trajectory_file(breakage, message, alfred_root, valid_seen, tmp_path):
    task = valid_seen[0].trial.task
    root = mini_root(alfred_root, tmp_path / "alfred", [task])
    path = root / "json_2.1.0" / "valid_seen" / task / "traj_data.json"
    text = path.read_text()
    broken = breakage(json.loads(text), text)
    path.write_bytes(broken if isinstance(broken, bytes) else broken.encode())
    out = _bad(root, tmp_path)
    assert message in out and "traj_data.json" in out
    assert len(out.strip().splitlines()) <= 3  # one message (rich may wrap it)


def test_invalid_override_is_a_usage_error(alfred_root, tmp_path):
    for override in ("executor.max_fails=0", "executor.nope=1", "executor.interact_failure_prob=2"):
        result = hplan("replay", f"data.root={alfred_root}", override, f"runs_dir={tmp_path}")
        assert result.exit_code == 2 and "invalid config" in result.output, override


def test_data_check_exit_codes(alfred_root, valid_seen, tmp_path):
    tasks = [valid_seen[0].trial.task]
    root = mini_root(alfred_root, tmp_path / "alfred", tasks)
    assert hplan("data", "check", "--split", "valid_seen", f"data.root={root}").exit_code == 0
    path = root / "json_2.1.0" / "valid_seen" / tasks[0] / "traj_data.json"
    path.write_text("{")
    result = hplan("data", "check", "--split", "valid_seen", f"data.root={root}")
    assert result.exit_code == 1 and "1 problem" in result.output


@pytest.mark.parametrize(
    "workdir, env",
    [(["--workdir", "ws"], {}), ([], {"HPLAN_HOME": "ws"}), (["--workdir", "ws"], {"HPLAN_HOME": "elsewhere"})],
    ids=["option", "HPLAN_HOME", "option-over-HPLAN_HOME"],
)
def test_workspace_holds_data_and_runs(workdir, env, alfred_root, tmp_path, monkeypatch):
    """The data cache and the runs go into the workspace, wherever the command is typed; the CLI returns to
    the folder it started in and leaves Python's warnings as it found them (it may run inside a Python
    process)."""
    here = tmp_path / "here"
    (here / "ws").mkdir(parents=True)
    monkeypatch.chdir(here)
    args = [*workdir, "replay", "--split", "valid_seen", "--limit", "2", f"data.root={alfred_root}"]
    showwarning = warnings.showwarning
    result = runner.invoke(app, args, env=env)
    assert result.exit_code == 0, result.output
    assert warnings.showwarning is showwarning
    assert json.loads((here / "ws/runs/replay/valid_seen-expert/metrics.json").read_text())["overall"]["SR"] == 1.0
    assert list((here / "ws/data/cache").glob("index-valid_seen-*"))
    assert sorted(p.name for p in here.iterdir()) == ["ws"] and Path.cwd() == here


def test_missing_workspace_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = hplan("--workdir", "nowhere", "replay")
    assert result.exit_code == 2 and "workspace" in result.output and "nowhere" in result.output
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_in_a_stage_without_its_own_count_says_how_to_resume(monkeypatch):
    """relabel and pool stop on Ctrl-C with the stage's own records whole; the CLI says so and how to resume."""
    from hplan.stages import pipeline

    def interrupted(cfg, tick):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "relabel", interrupted)
    monkeypatch.setattr("sys.argv", ["hplan", "relabel", "pool.seed=3"])
    result = CliRunner().invoke(app, ["relabel", "pool.seed=3"])
    assert result.exit_code == 130, result.output
    assert "stopped by Ctrl-C; what was finished is kept" in result.output
    assert "resume with: hplan relabel pool.seed=3" in result.output


def test_ctrl_c_during_the_clis_imports_is_one_line():
    """A Ctrl-C that lands while `hplan` imports its CLI (here: raised by the import of typer, in a fresh
    process) ends in one line and exit 130, not in Python's traceback."""
    code = (
        "import builtins, sys; real = builtins.__import__\n"
        "def stopped(name, *a, **k):\n"
        "    if name == 'typer': raise KeyboardInterrupt\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = stopped\n"
        "sys.argv = ['hplan', '--help']\n"
        "from hplan.__main__ import main; main()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 130, done.stderr
    assert done.stderr == "error: stopped by Ctrl-C before the command began: nothing was done\n"


def test_a_warning_that_python_makes_an_error_is_one_line_and_exit_1(capsys):
    """With `-W error` (or PYTHONWARNINGS=error) hplan's own warning stops the command: one line, no
    traceback."""
    import typer

    from hplan.cli import reports_errors
    from hplan.errors import HplanWarning

    @reports_errors
    def command() -> None:
        warnings.warn("runs/x/episodes.jsonl: dropped a torn last line", HplanWarning, stacklevel=1)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(typer.Exit) as stopped:
            command()
    assert stopped.value.exit_code == 1
    err = capsys.readouterr().err
    assert err.startswith("error: runs/x/episodes.jsonl: dropped a torn last line (a warning;")
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
