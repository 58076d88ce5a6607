"""An offline eval's results depend on nothing but its command (issue 9 item 2, issue 11 §2): from fresh
caches, runs with 1, 2 or 4 threads, in one process or over 2 or 3 worker processes, write the same
episodes.jsonl and metrics.json, byte for byte; and with fresh response caches (the encoder's vectors, already
shown not to depend on threads, copied from the first run), so do a run after a shorter one (--limit 3, its own
folder, whose episodes are the longer run's first) and a run killed with SIGKILL after k records (its workers
die with it) and rerun.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ended, worker_pids

from hplan.config import compose
from hplan.stages import pipeline

SPLIT, LIMIT = "valid_seen", 12
RESULTS = ("episodes.jsonl", "metrics.json")


@pytest.fixture(scope="module")
def data(alfred_root, cache_dir, tmp_path_factory) -> list[str]:
    """Overrides naming the data and a pool made once, in this process (the pool does not involve the encoder)."""
    pool = tmp_path_factory.mktemp("determinism") / "gt.jsonl"
    data = [f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"pool.path={pool}"]
    pipeline.make_pool(compose(data))
    return data


def hplan_eval(
    data: list[str], work: Path, limit: int, threads: int = 2, processes: int = 2, yielding: bool = False
) -> subprocess.Popen:
    """The eval in its own process (its episodes over `processes` worker processes), with its own LLM and
    encoder caches under `work` (fresh on first use). The commit stamp is pinned: others may commit while the
    test runs, and it is provenance, not a result. A `yielding` run (and its workers) runs at the lowest CPU
    priority: the test watching it then sees each of its records as it comes, on a loaded machine too."""
    command = [
        *(sys.executable, "-m", "hplan", "eval", "--split", SPLIT, "--limit", str(limit), *data),
        *("planner=no_hindsight", "eval.concurrency=2", f"eval.processes={processes}"),
        *(f"runs_dir={work}", f"eval.dir={work}/eval"),
        *(f"llm.cache_path={work}/llm.sqlite", f"encoder.cache_dir={work}/encoders"),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "GIT_DIR": os.devnull}
    return subprocess.Popen(
        command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        preexec_fn=(lambda: os.nice(19)) if yielding else None,
    )  # fmt: skip


def finish(proc: subprocess.Popen) -> None:
    _, err = proc.communicate()
    assert proc.returncode == 0, err


def records(work: Path) -> int:
    """The records in the run's episodes.jsonl so far (its run folder is the one under eval.dir)."""
    path = next((work / "eval").glob("*/episodes.jsonl"), None)
    return len(path.read_bytes().splitlines()) - 1 if path else 0


def results(work: Path, limit: int = LIMIT) -> dict[str, bytes]:
    """The result files of the run of the first `limit` episodes under `work`."""
    (folder,) = (work / "eval").glob(f"*-first{limit}")
    return {name: (folder / name).read_bytes() for name in RESULTS}


def calls(work: Path) -> int:
    """The calls the run's manifest counts (answered or found in the cache), checked against its metrics'."""
    (folder,) = (work / "eval").glob(f"*-first{LIMIT}")
    cache = json.loads((folder / "manifest.json").read_text())["cache"]
    total = json.loads((folder / "metrics.json").read_text())["llm_calls"]["total"]
    assert cache["hits"] + cache["misses"] == total
    return total


@pytest.mark.slow
def test_results_do_not_depend_on_resumes_kills_threads_or_processes(data, tmp_path):
    finish(hplan_eval(data, tmp_path / "whole", LIMIT, processes=1))
    whole = results(tmp_path / "whole")

    for threads, processes in ((1, 2), (4, 3)):
        finish(hplan_eval(data, tmp_path / f"threads-{threads}", LIMIT, threads, processes))
        assert results(tmp_path / f"threads-{threads}") == whole, f"{threads} threads, {processes} processes vs 2, 1"
        assert calls(tmp_path / f"threads-{threads}") == calls(tmp_path / "whole"), "the workers' calls are counted"

    for work in ("longer", "killed"):
        shutil.copytree(tmp_path / "whole" / "encoders", tmp_path / work / "encoders")
    finish(hplan_eval(data, tmp_path / "longer", 3))  # a run of its own, beside the longer one's
    finish(hplan_eval(data, tmp_path / "longer", LIMIT))
    assert results(tmp_path / "longer") == whole, "--limit 3, then --limit 12"
    shorter = results(tmp_path / "longer", 3)["episodes.jsonl"].splitlines()[1:]
    assert shorter == whole["episodes.jsonl"].splitlines()[1:4], "the first 3 episodes, as the longer run has them"

    killed = tmp_path / "killed"
    # killed once k records are on disk and its workers run: the next episodes are mid-way, their answers cached
    for k in (1, 5):
        proc = hplan_eval(data, killed, LIMIT, yielding=True)
        while records(killed) < k or not (left := worker_pids(proc.pid)):
            assert proc.poll() is None, f"the eval ended before its record {k}: {proc.communicate()[1]}"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert records(killed) < LIMIT
        assert left and all(ended(pid) for pid in left), "a worker outlived the killed run"
    finish(hplan_eval(data, killed, LIMIT))
    assert results(killed) == whole, "killed after 1 and 5 records, rerun"
