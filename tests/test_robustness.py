"""Runs that survive: determinism, kill-and-resume, torn writes, injected LLM faults, the budget guard,
sharding and merging, bad input. All through the real command line and the real litellm client."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import GatedServer, ended, hears_ctrl_c, worker_pids
from typer.testing import CliRunner

from hplan.cli import app
from hplan.config import compose
from hplan.llm.cache import ResponseCache
from hplan.llm.server import Faults, LoopbackServer

runner = CliRunner()


def hplan(*args: str):
    return runner.invoke(app, list(args))


def run_dir(runs: Path, limit: int, planner: str = "hindsight", split: str = "valid_unseen") -> Path:
    """The folder of a `--limit` run (`-first<limit>`) under `runs`."""
    return runs / "eval" / "offline" / f"{planner}-{split}-first{limit}"


def test_same_command_twice_gives_identical_files(cli_pipeline, tmp_path):
    common = cli_pipeline
    outs = []
    for name, concurrency in (("a", 4), ("b", 4), ("c", 1)):
        runs = tmp_path / name
        result = hplan("eval", "--limit", "8", *common, f"runs_dir={runs}", f"eval.dir={runs}/eval/offline",
                       f"eval.concurrency={concurrency}")  # fmt: skip
        assert result.exit_code == 0, result.output
        outs.append(run_dir(runs, 8))
    for other in outs[1:]:
        for name in ("episodes.jsonl", "metrics.json"):
            assert (outs[0] / name).read_bytes() == (other / name).read_bytes(), name


def _eval_args(common: list[str], runs: Path, cache: Path, limit: int) -> list[str]:
    return ["eval", "--limit", str(limit), *common, f"runs_dir={runs}", f"eval.dir={runs}/eval/offline",
            f"llm.cache_path={cache}", "eval.concurrency=2"]  # fmt: skip


@pytest.mark.slow
def test_sigkill_and_resume_loses_nothing_and_pays_nothing_twice(cli_pipeline, tmp_path):
    common = cli_pipeline
    limit = 24
    whole = tmp_path / "whole"
    done = hplan(*_eval_args(common, whole, tmp_path / "whole.sqlite", limit))  # the reference, in this process
    assert done.exit_code == 0, done.output
    runs, cache = tmp_path / "killed", tmp_path / "killed.sqlite"
    log = run_dir(runs, limit) / "episodes.jsonl"
    rng = random.Random(7)
    for kill_after in (2, 9, 17):  # records written before the kill; the kill lands a random moment later
        proc = subprocess.Popen(
            [sys.executable, "-m", "hplan", *_eval_args(common, runs, cache, limit)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        while proc.poll() is None and (not log.exists() or len(log.read_text().splitlines()) <= kill_after):
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.3))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with log.open("a") as f:  # and a crash in the middle of a write
        f.write('{"kind": "episode", "episode_id": "torn')
    resumed = hplan(*_eval_args(common, runs, cache, limit))
    assert resumed.exit_code == 0, resumed.output
    warned = [line for line in resumed.stderr.splitlines() if "torn" in line]  # one line, not Python's three
    assert warned == [f"warning: {log}: dropped a torn last line (the run was stopped mid-write)"]
    ids = [json.loads(x)["episode_id"] for x in log.read_text().splitlines()[1:]]
    assert len(ids) == len(set(ids)) == limit
    for name in ("episodes.jsonl", "metrics.json"):
        assert (run_dir(runs, limit) / name).read_bytes() == (run_dir(whole, limit) / name).read_bytes(), name
    killed_cache, whole_cache = ResponseCache(cache), ResponseCache(tmp_path / "whole.sqlite")
    assert killed_cache.paid_twice() == 0, "an LLM call was answered twice"
    assert len(killed_cache) == len(whole_cache)


@pytest.fixture(scope="module")
def recorded(cli_pipeline, tmp_path_factory):
    """The offline answers of a 100-episode LLM-Planner eval (few calls an episode), to serve over HTTP."""
    common = cli_pipeline
    runs = tmp_path_factory.mktemp("recorded")
    result = hplan(
        "eval", "--limit", "100", *common, "planner=llm_planner", f"runs_dir={runs}", f"eval.dir={runs}/eval/offline"
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((run_dir(runs, 100, "llm_planner") / "metrics.json").read_text())
    return ResponseCache(compose(common).llm.cache_path).answers(), metrics


def _remote(common: list[str], base_url: str, runs: Path, *extra: str) -> list[str]:
    from hplan.planner.offline import VERSION

    return [*common, "llm=openai_compatible", f"llm.model=openai/offline-v{VERSION}", f"llm.api_base={base_url}",
            "llm.cache_path=null", f"runs_dir={runs}", f"eval.dir={runs}/eval", *extra]  # fmt: skip


@pytest.mark.slow
def test_a_100_episode_eval_survives_injected_faults(cli_pipeline, recorded, tmp_path):
    common = cli_pipeline
    answers, clean = recorded
    faults = Faults(rate_limit_rate=0.08, error_rate=0.08, malformed_rate=0.03, empty_rate=0.03, reset_rate=0.03,
                    timeout_rate=0.01, wrong_format_rate=0.02, retry_after_s=0.01, stall_s=3.0, seed=3)  # fmt: skip
    runs = tmp_path / "faulty"
    with LoopbackServer(answers=answers, faults=faults) as server:
        args = _remote(
            common,
            server.base_url,
            runs,
            "planner=llm_planner",
            "llm.max_retries=3",
            "llm.backoff_s=0.05",  # what is checked is what the faults leave, not how long a retry waits
            "llm.timeout_s=1",
            "llm.concurrency=16",
            "eval.concurrency=16",
        )
        result = hplan("eval", "--limit", "100", *args)
        assert result.exit_code == 0, result.output
        counts = dict(server.counts)
    run = runs / "eval" / "llm_planner-valid_unseen-first100"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["episodes"] + metrics["errored"] == 100
    assert metrics["parse_failures"] > 0  # the wrong-format replies, kept with their raw text
    assert counts["429"] and counts["500"] and counts["reset"] and counts["malformed"]
    assert metrics["llm_faults"]["retries"] > 0
    sr, clean_sr = metrics["overall"]["SR"], clean["overall"]["SR"]
    print(
        f"\nfault injection: server {counts}; {metrics['llm_faults']}; errored {metrics['errored']}, "
        f"parse failures {metrics['parse_failures']}; SR {sr:.3f} vs clean {clean_sr:.3f}"
    )
    if metrics["errored"]:
        with LoopbackServer(answers=answers) as server:
            again = hplan(
                "eval",
                "--limit",
                "100",
                "--retry-errored",
                *_remote(common, server.base_url, runs, "planner=llm_planner", "llm.concurrency=16"),
            )
        assert again.exit_code == 0, again.output
        assert json.loads((run / "metrics.json").read_text())["errored"] == 0


@pytest.mark.slow
def test_budget_guard_stops_and_a_bigger_budget_finishes(cli_pipeline, tmp_path):
    common = cli_pipeline
    runs = tmp_path / "budget"
    with LoopbackServer(fallback="Act: Stop : NIL") as server:
        args = [*common, "llm=openai_compatible", "llm.model=openai/gpt-4-turbo", f"llm.api_base={server.base_url}",
                "llm.cache_path=null", f"runs_dir={runs}", f"eval.dir={runs}/eval", "eval.concurrency=1",
                "planner=llm_planner"]  # fmt: skip
        stopped = hplan("eval", "--limit", "6", *args, "llm.max_cost_usd=0.00001")
        assert stopped.exit_code == 1 and "budget" in stopped.output and "resume with" in stopped.output
        log = runs / "eval" / "llm_planner-valid_unseen-first6" / "episodes.jsonl"
        assert len(log.read_text().splitlines()) - 1 < 6
        finished = hplan("eval", "--limit", "6", *args, "llm.max_cost_usd=100")
        assert finished.exit_code == 0, finished.output
    ids = [json.loads(x)["episode_id"] for x in log.read_text().splitlines()[1:]]
    assert len(ids) == len(set(ids)) == 6


def test_shards_merge_into_the_whole_run(cli_pipeline, tmp_path):
    common = cli_pipeline
    whole, sharded = tmp_path / "whole", tmp_path / "sharded"
    assert hplan("eval", "--limit", "9", *common, f"eval.dir={whole}").exit_code == 0
    for i in range(3):
        result = hplan("eval", "--limit", "9", *common, f"eval.dir={sharded}", f"eval.shard={i}", "eval.num_shards=3")
        assert result.exit_code == 0, result.output
    merged = hplan("merge", *common, f"eval.dir={sharded}", "eval.limit=9", "eval.num_shards=3")
    assert merged.exit_code == 0, merged.output
    for name in ("episodes.jsonl", "metrics.json"):
        a = (whole / "hindsight-valid_unseen-first9" / name).read_text()
        b = (sharded / "hindsight-valid_unseen-first9" / name).read_text()
        assert a == b, name
    again = hplan("merge", *common, f"eval.dir={sharded}", "eval.limit=9", "eval.num_shards=3")
    assert again.exit_code == 0, again.output  # the first merge's folder is set aside whole, not deleted
    aside = sharded / "hindsight-valid_unseen-first9.old" / "episodes.jsonl"
    assert aside.read_text() == (whole / "hindsight-valid_unseen-first9" / "episodes.jsonl").read_text()
    (sharded / "hindsight-valid_unseen-first9-shard1of3" / "episodes.jsonl").write_text(
        (sharded / "hindsight-valid_unseen-first9-shard1of3" / "episodes.jsonl").read_text().splitlines()[0] + "\n"
    )
    broken = hplan("merge", *common, f"eval.dir={sharded}", "eval.limit=9", "eval.num_shards=3")
    assert broken.exit_code == 2 and "shard1of3/episodes.jsonl is incomplete (0 of 3 records)" in broken.output


@pytest.mark.slow
def test_joblib_sweep_over_two_shards(cli_pipeline, tmp_path):
    common = cli_pipeline
    out = tmp_path / "sweep"
    args = [*common, f"runs_dir={tmp_path}", f"eval.dir={out}", "eval.limit=6", "eval.num_shards=2", "eval.shard=0,1",
            "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]  # fmt: skip
    done = subprocess.run([sys.executable, "-m", "hplan", "sweep", *args], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    merged = hplan("merge", *common, f"eval.dir={out}", "eval.limit=6", "eval.num_shards=2")
    assert merged.exit_code == 0, merged.output
    assert json.loads((out / "hindsight-valid_unseen-first6" / "metrics.json").read_text())["episodes"] == 6


# --- bad input ---------------------------------------------------------------------------------------


def _usage_error(result, *words: str) -> None:
    assert result.exit_code == 2, result.output
    assert all(w in result.output for w in words), result.output


def test_a_pool_from_another_config_is_refused(cli_pipeline):
    common = cli_pipeline
    _usage_error(hplan("pool", *common, "pool.seed=1"), "another config", "gt.jsonl")


def test_a_corrupted_cache_is_named(cli_pipeline, tmp_path):
    common = cli_pipeline
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"this is not a database" * 100)
    _usage_error(hplan("eval", "--limit", "1", *common, f"llm.cache_path={bad}", f"eval.dir={tmp_path}"),
                 "bad.sqlite", "move it aside")  # fmt: skip


@pytest.mark.parametrize(
    "override, words",
    [
        ("planner.width=0", ("planner.width=0",)),
        ("planner.depth=-1", ("planner.depth=-1",)),
        ("planner=nope", ("planner",)),
        ("eval.shard=3", ("eval.shard",)),
    ],
)
def test_invalid_overrides(cli_pipeline, tmp_path, override, words):
    common = cli_pipeline
    _usage_error(hplan("eval", *common, override, f"eval.dir={tmp_path}"), "invalid config", *words)


def test_unknown_model_without_api_base(cli_pipeline, tmp_path):
    common = cli_pipeline
    result = hplan("eval", "--limit", "1", *common, "llm=openai_compatible", "llm.api_base=null",
                   "llm.model=no-such-model-anywhere", f"eval.dir={tmp_path}")  # fmt: skip
    _usage_error(result, "unknown LLM model", "api_base")


def test_read_only_runs_dir(cli_pipeline, tmp_path):
    common = cli_pipeline
    target = Path("/proc/hplan-runs")  # writable by nobody, root included
    _usage_error(hplan("eval", "--limit", "1", *common, f"eval.dir={target}"), "cannot write", str(target))
    assert not target.exists()


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_says_how_to_resume(cli_pipeline, tmp_path):
    """The answers come over HTTP from a server that holds every request after the 20th until the test lets
    them through: the run is stopped part way whatever the machine's speed."""
    common = cli_pipeline
    from hplan.planner.offline import VERSION

    runs = tmp_path / "interrupted"
    log = runs / "eval" / "llm_planner-valid_unseen-first40" / "episodes.jsonl"
    with GatedServer(open_for=20, fallback="Act: Stop : NIL") as server:
        cmd = [sys.executable, "-m", "hplan", "eval", "--limit", "40", *common, "planner=llm_planner",
               "llm=openai_compatible", f"llm.model=openai/offline-v{VERSION}", f"llm.api_base={server.base_url}",
               f"llm.cache_path={tmp_path / 'c.sqlite'}", f"runs_dir={runs}", f"eval.dir={runs}/eval",
               "eval.concurrency=2"]  # fmt: skip
        try:
            proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=hears_ctrl_c
            )
            while proc.poll() is None and (not log.exists() or len(log.read_text().splitlines()) <= 3):
                time.sleep(0.02)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 130, err
            assert "Ctrl-C" in err and "resume with: hplan eval" in err
            lines = log.read_text().splitlines()
            assert all(json.loads(x) for x in lines) and 3 <= len(lines) - 1 < 40  # whole records only
            assert not (log.parent / "metrics.json").exists()
            server.gate.set()
            resumed = hplan(*cmd[3:])  # the same command, in this process
        finally:
            server.gate.set()
    assert resumed.exit_code == 0, resumed.output
    ids = [json.loads(x)["episode_id"] for x in log.read_text().splitlines()[1:]]
    assert len(ids) == len(set(ids)) == 40


@pytest.mark.slow
def test_ctrl_c_stops_the_worker_processes_too(cli_pipeline, tmp_path):
    """A terminal's Ctrl-C reaches the whole process group: the run stops handing out episodes, its workers
    finish theirs and exit, and only whole records are left, for the same command to resume."""
    runs = tmp_path / "runs"
    log = run_dir(runs, 60) / "episodes.jsonl"
    cmd = [sys.executable, "-m", "hplan", "eval", "--limit", "60", *cli_pipeline, "eval.processes=2",
           "eval.concurrency=2", f"llm.cache_path={tmp_path / 'c.sqlite'}", f"runs_dir={runs}",
           f"eval.dir={runs}/eval/offline"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=hears_ctrl_c, start_new_session=True
    )
    while proc.poll() is None and (not log.exists() or len(log.read_text().splitlines()) <= 3):
        time.sleep(0.02)
    workers = worker_pids(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Ctrl-C" in err and "resume with: hplan eval" in err and "Traceback" not in err, err
    assert len(workers) == 2 and all(ended(pid) for pid in workers)
    lines = log.read_text().splitlines()
    assert all(json.loads(x) for x in lines) and 3 <= len(lines) - 1 < 60  # whole records only
    resumed = subprocess.run(cmd, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    ids = [json.loads(x)["episode_id"] for x in log.read_text().splitlines()[1:]]
    assert len(ids) == len(set(ids)) == 60
