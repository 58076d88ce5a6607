"""Overrides out of range through the real command line: one line naming the key, its value and its allowed
range, exit 2, no traceback, nothing written. Issue 9, "Overrides that bypass validation"."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import pytest
from conftest import mini_root
from typer.testing import CliRunner

from hplan.alfred.vocab import TASK_TYPES
from hplan.cli import app
from hplan.config import RANGES, compose, numeric_fields
from hplan.errors import UsageError

runner = CliRunner()


def hplan(*args: str):
    return runner.invoke(app, list(args))


def refused(result, *words: str) -> str:
    out = result.stderr  # the error line; stdout may hold the progress bar of what ran before it
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(out.strip().splitlines()) == 1, result.output
    assert all(w in out for w in words), (words, result.output)
    return out


@pytest.fixture
def places(tmp_path: Path) -> list[str]:
    """Every output of every stage under tmp_path, so that a test can tell nothing was written."""
    out = tmp_path / "out"
    return [f"runs_dir={out}/runs", f"pool.path={out}/gt.jsonl", f"relabel.path={out}/hind.jsonl",
            f"llm.cache_path={out}/llm.sqlite", f"data.cache_dir={tmp_path}/cache"]  # fmt: skip


def nothing_written(tmp_path: Path) -> None:
    assert not (tmp_path / "out").exists(), sorted(str(p) for p in (tmp_path / "out").rglob("*"))


@pytest.mark.parametrize(
    "command, override, words",
    [
        ("eval", "eval.limit=-1", ("eval.limit=-1", "must be an integer >= 1 or null")),
        ("eval", "eval.limit=0", ("eval.limit=0", ">= 1 or null")),
        ("collect", "collect.limit=-3", ("collect.limit=-3", ">= 1 or null")),
        ("pool", "pool.per_type=0", ("pool.per_type=0", ">= 1")),
        ("eval", "llm.max_cost_usd=-5", ("llm.max_cost_usd=-5.0", "must be a finite number >= 0 or null")),
        ("eval", "llm.temperature=nan", ("llm.temperature=nan", "in [0, 2]")),
        ("eval", "llm.temperature=-0.5", ("llm.temperature=-0.5", "in [0, 2]")),
        ("eval", "llm.timeout_s=0", ("llm.timeout_s=0.0", "> 0")),
        ("eval", "llm.timeout_s=-1", ("llm.timeout_s=-1.0", "> 0")),
        ("eval", "llm.timeout_s=inf", ("llm.timeout_s=inf", "finite number > 0")),
        ("eval", "llm.max_retries=-1", ("llm.max_retries=-1", ">= 0")),
        ("eval", "eval.num_shards=0", ("eval.num_shards=0", ">= 1")),
        ("eval", "eval.shard=2 eval.num_shards=2", ("eval.shard=2", "< eval.num_shards (2)")),
        ("replay", "data.max_file_mb=0", ("data.max_file_mb=0.0", "> 0")),
    ],
)
def test_an_out_of_range_override_is_refused_with_its_range(command, override, words, alfred_root, places, tmp_path):
    refused(hplan(command, f"data.root={alfred_root}", *places, *override.split()), *words)
    nothing_written(tmp_path)


def test_every_numeric_field_has_a_range_and_is_checked(alfred_root):
    """The mechanism, not the cases: a numeric field added to the schema without a range fails here, and
    each field just outside its range is refused naming it."""
    fields = numeric_fields()
    assert set(fields) == set(RANGES)
    for key, (kind, _) in fields.items():
        rule = RANGES[key]
        outside = [rule.low if rule.open_low else rule.low - 1]
        outside += [rule.high + 1] if rule.high < math.inf else []
        outside += [math.inf, math.nan] if kind is float else []
        for value in outside:
            text = str(kind(value))
            with pytest.raises(UsageError, match=re.escape(f"invalid config value {key}={text}: must be")) as info:
                compose([f"data.root={alfred_root}", f"{key}={text}"])
            assert str(rule) in str(info.value)


@pytest.fixture
def small_root(alfred_root: Path, tmp_path: Path) -> Path:
    """A private ALFRED root: 3 valid_seen episodes and, as its train split, one trial per task type."""
    root = mini_root(alfred_root, tmp_path / "alfred", _first_tasks(alfred_root, "valid_seen", 3))
    split_file = root / "splits" / "oct21.json"
    splits = json.loads(split_file.read_text())
    official = json.loads((alfred_root / "splits" / "oct21.json").read_text())["train"]
    train = [next(e["task"] for e in official if e["task"].startswith(f"{t}-")) for t in TASK_TYPES]
    for task in train:
        (root / "json_2.1.0" / "train" / task).mkdir(parents=True)
        src = alfred_root / "json_2.1.0" / "train" / task / "traj_data.json"
        shutil.copy(src, root / "json_2.1.0" / "train" / task / "traj_data.json")
    splits["train"] = [{"task": t, "repeat_idx": 0} for t in train]
    split_file.write_text(json.dumps(splits))
    return root


def _first_tasks(alfred_root: Path, split: str, n: int) -> list[str]:
    entries = json.loads((alfred_root / "splits" / "oct21.json").read_text())[split]
    return sorted({e["task"] for e in entries})[:n]


def test_more_shards_than_episodes_is_refused(small_root, places, tmp_path):
    for shards in ("4", "100000000"):
        out = refused(
            hplan("eval", "--split", "valid_seen", f"data.root={small_root}", *places, f"eval.num_shards={shards}"),
            f"eval.num_shards={shards}",
            "must be an integer in [1, 3]",
            "the 3 episodes of valid_seen",
        )
        assert "Traceback" not in out
    refused(
        hplan("eval", "--split", "valid_seen", "--limit", "2", f"data.root={small_root}", *places,
              "eval.num_shards=3"),
        "in [1, 2]",
    )  # fmt: skip
    nothing_written(tmp_path)


def test_a_pool_larger_than_the_train_split_is_refused_before_anything_is_written(small_root, places, tmp_path):
    for per_type in ("2", "100000"):
        refused(
            hplan("pool", f"data.root={small_root}", *places, f"pool.per_type={per_type}"),
            f"pool.per_type={per_type}",
            "must be an integer in [1, 1]",
            "1 train trials",
        )
        nothing_written(tmp_path)


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["eval.nope=1"], ("invalid configuration override", "eval.nope")),
        (["eval.limit=-1"], ("eval.limit=-1", ">= 1 or null")),
        (["eval.num_shards=2", "eval.shard=0,1,2"], ("eval.shard=2", "< eval.num_shards (2)")),
        (["eval.shard=range("], ("invalid sweep override",)),
        (["llm.temperature=0,nan"], ("llm.temperature=nan",)),
    ],
)
def test_an_invalid_sweep_is_refused_before_any_job_starts(overrides, words, alfred_root, places, tmp_path):
    refused(hplan("sweep", f"data.root={alfred_root}", *places, *overrides), *words)
    nothing_written(tmp_path)  # no sweep folder, no job's run folder


def test_a_sweep_with_more_shards_than_episodes_is_refused_whole(small_root, places, tmp_path):
    overrides = ["eval.split=valid_seen", "eval.num_shards=4", "eval.shard=0,1,2,3"]
    refused(hplan("sweep", f"data.root={small_root}", *places, *overrides), "eval.num_shards=4", "in [1, 3]")
    nothing_written(tmp_path)


def test_hydras_own_flags_still_reach_it(tmp_path):
    """The checks skip Hydra's flags (they print and run nothing): `hplan sweep --help` is Hydra's help."""
    result = hplan("sweep", "--help", f"runs_dir={tmp_path}")
    assert result.exit_code == 0 and "powered by Hydra" in result.output, result.output
