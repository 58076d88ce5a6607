"""Shared fixtures: the real ALFRED data (../shared/alfred or $HPLAN_ALFRED_ROOT) and composed configs."""

from __future__ import annotations

import fcntl
import json
import os
import select
import shutil
import signal
import sqlite3
import threading
from collections.abc import Callable
from contextlib import closing
from pathlib import Path

import pytest

from hplan.alfred.dataset import Episode, load_episodes
from hplan.config import PROJECT_ROOT, compose
from hplan.llm.server import LoopbackServer

DATA_ROOT = Path(os.environ.get("HPLAN_ALFRED_ROOT", PROJECT_ROOT.parent / "shared" / "alfred"))
# pytest-xdist's workers start with COLUMNS=80 and LINES=24 (execnet sets them); without them, as in one
# process, the CLI's console reads each test's own terminal size (CliRunner's env) instead of a fixed 80
if os.environ.get("PYTEST_XDIST_WORKER"):
    for name in ("COLUMNS", "LINES"):
        os.environ.pop(name, None)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow tests first: under pytest-xdist the longest start at once, and the short ones fill the
    workers in around them."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session")
def alfred_root() -> Path:
    """The ALFRED root; in CI a missing one is a failure, elsewhere the data tests skip."""
    if not (DATA_ROOT / "splits" / "oct21.json").is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(f"ALFRED data root {DATA_ROOT} is missing in CI: set HPLAN_ALFRED_ROOT")
        pytest.skip(f"ALFRED data not found at {DATA_ROOT} (set HPLAN_ALFRED_ROOT)")
    return DATA_ROOT


def shared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder the whole test run shares: under pytest-xdist the parent of every worker's own base
    folder, else the session's base folder."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def built_once(tmp_path_factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None]) -> Path:
    """A folder `build` fills once for the whole test run: the first xdist worker to get here builds it while
    the others wait on its lock; a build that failed part way is redone."""
    root = shared(tmp_path_factory) / name
    with (root.parent / f"{name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (root / ".built").is_file():
            shutil.rmtree(root, ignore_errors=True)
            root.mkdir()
            build(root)
            (root / ".built").touch()
    return root


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The data and encoder caches, shared by every test (and xdist worker) of the run."""
    path = shared(tmp_path_factory) / "cache"
    path.mkdir(exist_ok=True)
    return path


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


def _pipeline(alfred_root: Path, cache_dir: Path, root: Path) -> list[str]:
    """Overrides naming a pool, a collection on 14 pool tasks (two of each type) and their hindsight pool
    under `root`, with the data and encoder caches. The stages run in one process: beside the other xdist
    workers, forked workers would only contend for the cores, each loading the encoder for the texts it meets
    (the tests of the worker processes name eval.processes)."""
    return [
        f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"encoder.cache_dir={cache_dir / 'encoders'}",
        f"pool.path={root / 'gt.jsonl'}", f"relabel.path={root / 'hind.jsonl'}", f"collect.dir={root / 'collect'}",
        f"llm.cache_path={root / 'llm.sqlite'}", "collect.limit=14", "eval.processes=1",
    ]  # fmt: skip


@pytest.fixture(scope="session")
def pipeline_root(alfred_root: Path, cache_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The pool, collection and hindsight pool, made once for the whole test run with `hplan pool`, `collect`
    and `relabel` as a user types them, then an eval of the first 60 valid_unseen episodes: its vectors (their
    texts, the hindsight pool's) are then in the shared encoder cache, and the tests that run such evals as a
    user does, each a fresh process, do not each load the encoder for them. Read-only: the fixtures below give
    each session a copy of its own."""
    from typer.testing import CliRunner

    from hplan.cli import app

    def build(root: Path) -> None:
        overrides = _pipeline(alfred_root, cache_dir, root)
        runs = root / "runs"  # the eval's answers in a response cache of their own: the copies below leave it
        evals = ["eval", "--limit", "60", f"runs_dir={runs}", f"llm.cache_path={runs / 'llm.sqlite'}"]
        for command in (["pool"], ["collect"], ["relabel"], evals):
            result = CliRunner().invoke(app, [*command, *overrides])
            assert result.exit_code == 0, result.output

    return built_once(tmp_path_factory, "pipeline", build)


def _own_copy(alfred_root: Path, cache_dir: Path, root: Path, dest: Path) -> list[str]:
    """Overrides naming a copy, at `dest`, of the pipeline's pool, collection and hindsight pool: each worker's
    own, since a stage run on them (a refused config, an estimate completing the pool) takes their writer's lock,
    and another worker's run would then be refused. The response cache is copied with SQLite's backup, whole even
    while the builder's connection still holds answers in its write-ahead log."""
    shutil.copytree(root, dest, ignore=shutil.ignore_patterns("llm.sqlite*", ".*", "runs"))
    with closing(sqlite3.connect(root / "llm.sqlite")) as src, closing(sqlite3.connect(dest / "llm.sqlite")) as dst:
        src.backup(dst)
    return _pipeline(alfred_root, cache_dir, dest)


@pytest.fixture(scope="session")
def base(alfred_root, cache_dir, pipeline_root, tmp_path_factory) -> list[str]:
    """Overrides for a small, isolated pipeline: this session's own copy of the pool, collection and hindsight
    pool, with its own runs folder and response cache."""
    work = tmp_path_factory.mktemp("base")
    return [*_own_copy(alfred_root, cache_dir, pipeline_root, work / "pipeline"), f"runs_dir={work / 'runs'}"]


@pytest.fixture
def prompts(monkeypatch) -> list:
    """Every prompt the planner sends while the test runs: its stages keep their work in this process (one
    core, unless a test names eval.processes), where the spy sees it."""
    from hplan.llm.client import LLM
    from hplan.stages import workers

    monkeypatch.setattr(workers, "cores", lambda: 1)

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
def cli_pipeline(alfred_root: Path, cache_dir: Path, pipeline_root: Path, tmp_path_factory) -> list[str]:
    """Overrides for a copy of the pool, collection and hindsight pool of this session's own, for the modules
    that run the CLI (each names its own runs folder)."""
    return _own_copy(alfred_root, cache_dir, pipeline_root, tmp_path_factory.mktemp("cli-pipeline") / "pipeline")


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


class GatedServer(LoopbackServer):
    """A loopback server that answers `open_for` requests (all, by default, until `hold`), then holds every later
    one until `gate` is set: a test stops a run part way by an event it controls, whatever the machine's speed."""

    def __init__(self, open_for: int | None = None, **kwargs):
        super().__init__(**kwargs)
        self.open_for = open_for
        self.gate = threading.Event()
        self._count = 0
        self._count_lock = threading.Lock()

    @property
    def asked(self) -> int:
        """The requests read so far (held ones included)."""
        with self._count_lock:
            return self._count

    def hold(self) -> None:
        """Hold every request from now on (until `gate` is set)."""
        with self._count_lock:
            self.open_for = self._count

    def respond(self, body: bytes) -> tuple[int, dict[str, str], bytes]:
        with self._count_lock:
            self._count += 1
            held = self.open_for is not None and self._count > self.open_for
        if held:
            self.gate.wait()
        return super().respond(body)


def worker_pids(pid: int) -> list[int]:
    """The child processes of `pid` (a run's workers)."""
    return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def ended(pid: int) -> bool:
    """Whether process `pid` has ended, awaited (a pidfd turns readable at its exit, reaped or not); False if it
    still runs a minute on."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        return bool(select.select([fd], [], [], 60)[0])
    finally:
        os.close(fd)
