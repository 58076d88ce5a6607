"""The CLI shows itself (issue 10): usage lines name the overrides, `hplan config groups` and `hplan config show`
show the configuration, an unknown group or key keeps Hydra's whole message with what is valid, a mistyped
option is "No such option", --version, shell completion, and no third-party progress bar in the output."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf
from typer.testing import CliRunner

import hplan
from hplan.cli import app
from hplan.config import CONF_DIR, ExecutorConfig, compose

runner = CliRunner()

# the commands that compose the config from overrides given after their options
OVERRIDE_COMMANDS = [
    ["replay"],
    ["pool"],
    ["collect"],
    ["relabel"],
    ["eval"],
    ["merge"],
    ["tables"],
    ["data", "stats"],
    ["data", "check"],
    ["config", "show"],
]


def hplan_cli(*args: str, **kwargs):
    return runner.invoke(app, list(args), prog_name="hplan", **kwargs)


def options_on_disk(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def flat(output: str) -> str:
    """The output as one line, without rich's panel borders and wrapping."""
    return " ".join(output.replace("│", " ").split())


def refused(result, most_lines: int = 4) -> str:
    """A refusal: exit 2, no traceback, a few lines at most (one message that rich may wrap)."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit) and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) <= most_lines, result.output
    return flat(result.output)


@pytest.mark.parametrize("command", OVERRIDE_COMMANDS, ids=" ".join)
def test_usage_line_shows_overrides(command):
    result = hplan_cli(*command, "--help")
    assert result.exit_code == 0, result.output
    usage = next(line for line in result.output.splitlines() if "Usage:" in line)
    assert f"hplan {' '.join(command)} [OPTIONS] [OVERRIDES]..." in usage
    help_text = flat(result.output)
    assert "planner=" in help_text and "llm=" in help_text and "hplan config groups" in help_text


def test_top_help_names_the_workspace_and_completion():
    text = flat(hplan_cli("--help").output)
    assert "--workdir" in text and "$HPLAN_HOME" in text and "current folder" in text
    assert "--install-completion" in text and "--version" in text


def test_config_groups_lists_every_group_with_its_options_and_default():
    result = hplan_cli("config", "groups")
    assert result.exit_code == 0, result.output
    shown = {}
    for line in result.output.splitlines():
        if "=" in line:
            group, options = line.split("=", 1)
            shown[group] = [o.strip() for o in options.split(",")]
    defaults = {}
    for entry in yaml.safe_load((CONF_DIR / "config.yaml").read_text())["defaults"]:
        if isinstance(entry, dict):
            defaults |= entry
    groups = [str(p.relative_to(CONF_DIR)) for p in CONF_DIR.rglob("*") if p.is_dir() and any(p.glob("*.yaml"))]
    assert "planner" in groups and "llm" in groups
    for group in groups:
        names = [o.rstrip("*") for o in shown[group]]
        if group.startswith("hydra/"):  # Hydra's plugins add their own options beside hplan's
            assert set(options_on_disk(group)) <= set(names), group
        else:
            assert names == options_on_disk(group), group
        if defaults.get(group):
            assert f"{defaults[group]}*" in shown[group], group
    assert {"basic", "joblib"} <= {o.rstrip("*") for o in shown["hydra/launcher"]}


def test_config_show_prints_the_resolved_config():
    overrides = ["planner=oracle", "executor.max_fails=5", "runs_dir=elsewhere"]
    result = hplan_cli("config", "show", *overrides)
    assert result.exit_code == 0, result.output
    shown = yaml.safe_load(result.output)
    assert shown == OmegaConf.to_container(compose(overrides))
    assert shown["executor"]["max_fails"] == 5 and shown["eval"]["dir"].startswith("elsewhere/")
    assert f"workspace {os.getcwd()}" in result.output.splitlines()[0]


@pytest.mark.parametrize("group", ["planner", "llm", "experiment"])
def test_unknown_group_option_keeps_hydras_list_of_options(group):
    text = refused(hplan_cli("replay", "--split", "no_such_split", f"{group}=nope"))  # refused before the data
    assert f"Could not find '{group}/nope'" in text
    assert f"Available options in '{group}': {', '.join(options_on_disk(group))}" in text


def test_unknown_key_lists_the_valid_keys():
    text = refused(hplan_cli("replay", "executor.nope=1"))
    assert "Could not override 'executor.nope'" in text and "Key 'nope' not in 'ExecutorConfig'" in text
    assert f"valid keys: {', '.join(f.name for f in dataclasses.fields(ExecutorConfig))}" in text


def test_mistyped_option_is_no_such_option():
    text = refused(hplan_cli("replay", "--limt", "5"), most_lines=5)  # usage, hint, the message in a panel
    assert "No such option: --limt" in text and "--limit" in text
    assert "invalid configuration" not in text and "parsing override" not in text


def test_version():
    result = hplan_cli("--version")
    assert result.exit_code == 0 and result.output.strip() == f"hplan {hplan.__version__}"
    assert importlib.metadata.version("hplan") == hplan.__version__  # pyproject reads the same one


def test_shell_completion(monkeypatch):
    """The script for the shell named, whichever shell runs the tests (with shellingham installed, typer would
    otherwise detect the calling shell, `sh` under make, and ignore the name)."""
    monkeypatch.setenv("_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION", "1")
    script = hplan_cli("--show-completion", "bash")
    assert script.exit_code == 0 and "_HPLAN_COMPLETE=complete_bash" in script.output, script.output
    env = {"_HPLAN_COMPLETE": "complete_bash", "COMP_WORDS": "hplan con", "COMP_CWORD": "1"}
    assert hplan_cli(env=env).output.split() == ["config"]
    env = {"_HPLAN_COMPLETE": "complete_bash", "COMP_WORDS": "hplan replay --li", "COMP_CWORD": "2"}
    assert hplan_cli(env=env).output.split() == ["--limit"]


def test_no_third_party_progress_bar(tmp_path: Path):
    """Loading the sentence encoder (as every planning command does) prints nothing of its own: transformers'
    "Loading weights" bar is off. A fresh process, as the setting is read when huggingface_hub is imported."""
    code = (
        "import sys, hplan.cli; from hplan.retrieval import load_encoder; "
        "print(load_encoder(cache_dir=sys.argv[1]).encode(['put a washed apple in the fridge']).shape)"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "TQDM_", "TRANSFORMERS_"))}
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(1, 384)"
    assert "Loading weights" not in done.stderr and "it/s" not in done.stderr, done.stderr
