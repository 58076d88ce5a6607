"""Shared fixtures: the real ALFRED data (../shared/alfred or $HPLAN_ALFRED_ROOT) and composed configs."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import pytest

from hplan.alfred.dataset import Episode, load_episodes
from hplan.config import PROJECT_ROOT, compose

DATA_ROOT = Path(os.environ.get("HPLAN_ALFRED_ROOT", PROJECT_ROOT.parent / "shared" / "alfred"))


@pytest.fixture(scope="session")
def alfred_root() -> Path:
    """The ALFRED root; in CI a missing one is a failure, elsewhere the data tests skip."""
    if not (DATA_ROOT / "splits" / "oct21.json").is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(f"ALFRED data root {DATA_ROOT} is missing in CI: set HPLAN_ALFRED_ROOT")
        pytest.skip(f"ALFRED data not found at {DATA_ROOT} (set HPLAN_ALFRED_ROOT)")
    return DATA_ROOT


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="session")
def cfg(alfred_root: Path, cache_dir: Path):
    return compose([f"data.root={alfred_root}", f"data.cache_dir={cache_dir}"])


@pytest.fixture(scope="session")
def valid_seen(cfg) -> list[Episode]:
    return load_episodes(Path(cfg.data.root), cfg.data.split_file, "valid_seen", Path(cfg.data.cache_dir))


@pytest.fixture(scope="session")
def valid_unseen(cfg) -> list[Episode]:
    return load_episodes(Path(cfg.data.root), cfg.data.split_file, "valid_unseen", Path(cfg.data.cache_dir))


def first(episodes: list[Episode], task_type: str, **pddl: object) -> Episode:
    """The first episode of a task type whose pddl_params have the given values."""
    return next(
        e for e in episodes if e.trial.task_type == task_type and all(e.trial.pddl[k] == v for k, v in pddl.items())
    )


def mini_root(alfred_root: Path, dest: Path, tasks: list[str], split: str = "valid_seen") -> Path:
    """A small ALFRED root with copies of a few real trials, for tests that break files."""
    entries = []
    for task in tasks:
        src = alfred_root / "json_2.1.0" / split / task / "traj_data.json"
        (dest / "json_2.1.0" / split / task).mkdir(parents=True)
        shutil.copy(src, dest / "json_2.1.0" / split / task / "traj_data.json")
        entries.append({"task": task, "repeat_idx": 0})
    (dest / "splits").mkdir()
    (dest / "splits" / "oct21.json").write_text(json.dumps({split: entries, "empty": []}))
    shutil.copytree(alfred_root / "layouts", dest / "layouts")
    return dest


@pytest.fixture(scope="session")
def base(alfred_root, cache_dir, tmp_path_factory) -> list[str]:
    """Overrides for a small, isolated pipeline (its own pool, caches and runs): the pool, a collection on
    14 pool tasks (two of each type) and their relabeling, made once for the session."""
    from hplan.stages import pipeline

    work = tmp_path_factory.mktemp("pipeline")
    overrides = [
        f"data.root={alfred_root}",
        f"data.cache_dir={cache_dir}",
        f"runs_dir={work / 'runs'}",
        f"pool.path={work / 'gt.jsonl'}",
        f"relabel.path={work / 'hind.jsonl'}",
        f"llm.cache_path={work / 'llm.sqlite'}",
        f"encoder.cache_dir={cache_dir / 'encoders'}",
        "collect.limit=14",
    ]
    cfg = compose(overrides)
    pipeline.make_pool(cfg)
    pipeline.collect(cfg)
    pipeline.relabel(cfg)
    return overrides


@pytest.fixture
def prompts(monkeypatch) -> list:
    """Every prompt the planner sends while the test runs."""
    from hplan.llm.client import LLM

    seen: list = []
    original = LLM.ask

    async def spy(self, prompt, meter):
        seen.append(prompt)
        return await original(self, prompt, meter)

    monkeypatch.setattr(LLM, "ask", spy)
    return seen


def records(path: Path) -> list[dict]:
    """The records of a JSONL artifact, its header left out."""
    return [r for r in (json.loads(x) for x in path.read_text().splitlines()) if r.get("kind") != "header"]


@pytest.fixture(scope="session")
def cli_pipeline(alfred_root: Path, cache_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    """A pool, 14 collected rollouts and their hindsight pool, made once for the session with `hplan pool`,
    `collect` and `relabel` as a user types them (the modules that run the CLI share them): their root and the
    overrides that point at them."""
    from typer.testing import CliRunner

    from hplan.cli import app

    root = tmp_path_factory.mktemp("cli-pipeline")
    common = [
        f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"encoder.cache_dir={cache_dir / 'encoders'}",
        f"pool.path={root / 'gt.jsonl'}", f"relabel.path={root / 'hind.jsonl'}", f"collect.dir={root / 'collect'}",
        f"llm.cache_path={root / 'llm.sqlite'}", "collect.limit=14",
    ]  # fmt: skip
    for command in ("pool", "collect", "relabel"):
        result = CliRunner().invoke(app, [command, *common])
        assert result.exit_code == 0, result.output
    return root, common


def episode_record(goal: tuple[int, int] | None = (0, 1), **fields):
    """A whole episode record (hplan.records.EpisodeRecord) with made-up ids; `goal`: (satisfied, total)."""
    from hplan.env import GoalScore
    from hplan.records import EpisodeRecord

    ids = {"episode_id": "valid_seen/pick_and_place_simple-x/trial_T0/0", "split": "valid_seen", "task": "x",
           "trial_id": "trial_T0", "repeat_idx": 0, "scene": "FloorPlan1",
           "task_type": "pick_and_place_simple"}  # fmt: skip
    return EpisodeRecord(
        **{**ids, "planner": "hindsight", "goal": GoalScore(*goal) if goal else None, "end_reason": "stop", **fields}
    )


def hears_ctrl_c() -> None:
    """A child's SIGINT restored to Python's default (a KeyboardInterrupt), for tests that send it: a shell
    starts background jobs with SIGINT ignored, and a child would inherit that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
