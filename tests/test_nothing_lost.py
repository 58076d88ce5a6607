"""Nothing lost, nothing paid twice (issue 9): every stage artifact is whole or says how to complete it, one
process writes an artifact at a time, a damaged line is set apart from the good records, a request asked by
two processes at once is paid once, and a response cache that vanishes under a run stops it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hplan.artifacts import JsonlLog, read_jsonl, write_jsonl
from hplan.cli import app
from hplan.errors import HplanWarning, UsageError
from hplan.llm.cache import ResponseCache

runner = CliRunner()
HEAD = {"kind": "header", "stage": "eval", "config_hash": "c0ffee"}


def hplan(*args: str):
    return runner.invoke(app, list(args))


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def wait_for(proc: subprocess.Popen, ready) -> None:
    """Poll until `ready()` holds (an event in a file the process writes); fail if the process ends first."""
    while not ready():
        assert proc.poll() is None, "the process ended before the awaited event"
        time.sleep(0.02)


def count_lines(path: Path) -> int:
    return len(path.read_bytes().splitlines()) if path.exists() else 0


# --- 1. whole or incomplete, through one mechanism -----------------------------------------------------


@pytest.mark.parametrize("stage", ["pool", "collect", "relabel", "eval"])
def test_a_stopped_artifact_of_any_stage_is_refused_with_the_command_that_completes_it(tmp_path, stage):
    path = tmp_path / f"{stage}.jsonl"
    log = JsonlLog(path, {**HEAD, "stage": stage}, expected=3)
    log.append({"episode_id": "a"})
    log.append({"episode_id": "b"})
    with pytest.raises(UsageError, match=rf"{path} is incomplete \(2 of 3 records\): run `hplan {stage}` again"):
        read_jsonl(path)
    log.append({"episode_id": "c"})
    assert [r.get("episode_id") for r in read_jsonl(path)] == [None, "a", "b", "c"]


def test_a_superseding_record_does_not_count_as_a_new_one(tmp_path):
    path = tmp_path / "episodes.jsonl"
    log = JsonlLog(path, HEAD, expected=2)
    log.append({"episode_id": "a", "errored": True})
    log.append({"episode_id": "a"})  # --retry-errored reran it
    with pytest.raises(UsageError, match=r"1 of 2 records"):
        read_jsonl(path)


def test_a_larger_count_on_resume_makes_a_finished_log_incomplete_until_done(tmp_path):
    path = tmp_path / "episodes.jsonl"
    JsonlLog(path, HEAD, expected=1).append({"episode_id": "a"})
    assert len(read_jsonl(path)) == 2
    log = JsonlLog(path, HEAD, expected=2)  # e.g. a larger --limit resumes the same run
    assert log.done == {"a"}
    with pytest.raises(UsageError, match=r"1 of 2 records"):
        read_jsonl(path)
    log.append({"episode_id": "b"})
    assert lines(path)[0]["expected"] == 2 and len(read_jsonl(path)) == 3


def test_an_artifact_without_a_count_is_not_taken_for_a_finished_one(tmp_path):
    path = tmp_path / "gt.jsonl"  # as the pool stage wrote it before completeness was recorded
    path.write_text(json.dumps({**HEAD, "stage": "pool"}) + "\n" + json.dumps({"episode_id": "a"}) + "\n")
    with pytest.raises(UsageError, match=r"incomplete \(1 of \? records\): run `hplan pool`"):
        read_jsonl(path)


def test_a_whole_artifact_says_its_count(tmp_path):
    path = tmp_path / "episodes.jsonl"
    write_jsonl(path, [HEAD, {"episode_id": "a"}, {"episode_id": "b"}])
    assert lines(path)[0]["expected"] == 2 and len(read_jsonl(path)) == 3


def _pool_cmd(data: list[str], path: Path) -> list[str]:
    return [sys.executable, "-m", "hplan", "pool", *data, f"pool.path={path}"]


def test_a_killed_pool_is_refused_downstream_and_resumed_to_the_uninterrupted_pool(alfred_root, cache_dir, tmp_path):
    data = [f"data.root={alfred_root}", f"data.cache_dir={cache_dir}"]
    whole = tmp_path / "whole.jsonl"
    pinned = {**os.environ, "GIT_DIR": os.devnull}  # the commit stamp: others may commit while the test runs
    assert subprocess.run(_pool_cmd(data, whole), capture_output=True, env=pinned).returncode == 0
    pool = tmp_path / "killed.jsonl"
    proc = subprocess.Popen(_pool_cmd(data, pool), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=pinned)
    wait_for(proc, lambda: count_lines(pool) > 20)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = len(pool.read_bytes().split(b"\n")) - 2  # whole lines after the header (a torn one is not whole)
    assert 20 <= kept < 140

    stage = hplan("collect", *data, f"pool.path={pool}", f"collect.dir={tmp_path / 'collect'}", "collect.limit=1",
                  f"llm.cache_path={tmp_path / 'llm.sqlite'}")  # fmt: skip
    assert stage.exit_code == 2, stage.output
    assert f"{pool} is incomplete ({kept} of 140 records): run `hplan pool`" in stage.output
    assert not (tmp_path / "collect" / "rollouts.jsonl").exists()

    resumed = subprocess.run(_pool_cmd(data, pool), capture_output=True, text=True, env=pinned)
    assert resumed.returncode == 0, resumed.stderr
    assert pool.read_bytes() == whole.read_bytes()


# --- 4. a torn or damaged line: repair what is torn, keep every good record -----------------------------


def test_a_last_record_without_its_newline_is_kept_and_the_next_goes_on_its_own_line(tmp_path, recwarn):
    path = tmp_path / "episodes.jsonl"
    JsonlLog(path, HEAD, expected=3).append({"episode_id": "a"})
    path.write_bytes(path.read_bytes().rstrip(b"\n"))  # a crash after the record, before its newline
    log = JsonlLog(path, HEAD, expected=3)
    assert log.done == {"a"} and not recwarn.list
    log.append({"episode_id": "b"})
    assert [r.get("episode_id") for r in lines(path)] == [None, "a", "b"]


def test_a_torn_last_line_is_dropped_with_a_warning(tmp_path):
    path = tmp_path / "episodes.jsonl"
    JsonlLog(path, HEAD, expected=3).append({"episode_id": "a"})
    with path.open("a") as f:
        f.write('{"episode_id": "b", "go')
    with pytest.warns(HplanWarning, match="dropped a torn last line"):
        log = JsonlLog(path, HEAD, expected=3)
    log.append({"episode_id": "c"})
    assert [r.get("episode_id") for r in lines(path)] == [None, "a", "c"]


def test_a_damaged_middle_line_is_named_and_repair_keeps_every_good_record(tmp_path):
    path = tmp_path / "episodes.jsonl"
    log = JsonlLog(path, HEAD, expected=4)
    for i in "abc":
        log.append({"episode_id": i})
    rows = path.read_bytes().split(b"\n")
    rows[2] = rows[2][:10] + b"\xff garbage"  # line 3, the record of b
    damaged = b"\n".join(rows)
    path.write_bytes(damaged)
    for attempt in (lambda: read_jsonl(path), lambda: JsonlLog(path, HEAD, expected=4)):
        with pytest.raises(UsageError, match=rf"{path}: line 3 is damaged .*`hplan repair {path}`") as error:
            attempt()
        assert "delete" not in str(error.value)
    assert path.read_bytes() == damaged  # refusing it changed nothing

    result = hplan("repair", str(path))
    assert result.exit_code == 0, result.output
    assert "kept 2 records, dropped line(s) 3" in result.output
    assert (tmp_path / "episodes.jsonl.damaged").read_bytes() == damaged  # the original, aside and whole
    log = JsonlLog(path, HEAD, expected=4)
    assert log.done == {"a", "c"}  # b is redone by the stage; a and c are kept
    again = hplan("repair", str(path))
    assert again.exit_code == 0 and "no damaged line" in again.output


def test_an_eval_resumes_a_log_that_lost_its_last_newline(cli_pipeline, tmp_path):
    common = cli_pipeline
    args = [*common, f"eval.dir={tmp_path}"]
    assert hplan("eval", "--limit", "4", *args).exit_code == 0
    log = tmp_path / "hindsight-valid_unseen-first4" / "episodes.jsonl"
    log.write_bytes(b"\n".join(log.read_bytes().splitlines()[:3]))  # stopped after two records, newline lost
    result = hplan("eval", "--limit", "4", *args)
    assert result.exit_code == 0, result.output
    ids = [r["episode_id"] for r in lines(log)[1:]]
    assert len(ids) == len(set(ids)) == 4


# --- 3. one writer per run folder; one payment per request ------------------------------------------------


def _eval(common: list[str], eval_dir: Path, cache: Path, limit: int = 10) -> list[str]:
    return [sys.executable, "-m", "hplan", "eval", "--limit", str(limit), *common, f"eval.dir={eval_dir}",
            f"llm.cache_path={cache}"]  # fmt: skip


def test_a_second_eval_on_a_run_folder_being_written_is_refused(cli_pipeline, tmp_path):
    common = cli_pipeline
    log = tmp_path / "hindsight-valid_unseen-first10" / "episodes.jsonl"
    JsonlLog(log, HEAD, expected=10)  # this process now writes that run
    done = subprocess.run(_eval(common, tmp_path, tmp_path / "llm.sqlite"), capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    assert f"{log} is being written by another hplan run (pid {os.getpid()}" in done.stderr
    assert "Traceback" not in done.stderr
    assert count_lines(log) == 1  # the header alone: the refused run wrote nothing
    assert not (tmp_path / "llm.sqlite").exists() or len(ResponseCache(tmp_path / "llm.sqlite")) == 0


def test_two_evals_at_once_record_each_episode_once_and_pay_each_request_once(cli_pipeline, tmp_path):
    """Paid answers (a litellm backend, served over HTTP; the offline learner's are free and never claimed):
    three runs sharing one response cache ask the server each distinct request once."""
    common = cli_pipeline
    from hplan.llm.server import LoopbackServer
    from hplan.planner.offline import VERSION

    cache = tmp_path / "shared.sqlite"
    with LoopbackServer(fallback="Act: Stop : NIL") as server:
        paid = ["llm=openai_compatible", f"llm.model=openai/offline-v{VERSION}", f"llm.api_base={server.base_url}"]
        # two runs on one folder (one of them waits its turn or is refused), a third on its own folder
        runs = [[*_eval(common, tmp_path / "one", cache), *paid], [*_eval(common, tmp_path / "one", cache), *paid],
                [*_eval(common, tmp_path / "other", cache), *paid]]  # fmt: skip
        procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for cmd in runs]
        outcomes = [(p.wait(), p.stderr.read()) for p in procs]
    for code, err in outcomes:
        assert code == 0 or (code == 2 and "is being written by another hplan run" in err), err
    assert outcomes[2][0] == 0
    one, other = (tmp_path / name / "hindsight-valid_unseen-first10" / "episodes.jsonl" for name in ("one", "other"))
    for log in (one, other):
        ids = [r["episode_id"] for r in lines(log)[1:]]
        assert len(ids) == len(set(ids)) == 10
    shared = ResponseCache(cache)
    assert len(shared) > 0 and shared.paid_twice() == 0, "a request was paid twice"
    assert server.counts["ok"] == len(shared), "the server answered a request more than once"


# --- 5. a response cache that vanishes or cannot be written ------------------------------------------------


def test_deleting_the_cache_under_a_run_stops_it(cli_pipeline, tmp_path):
    common = cli_pipeline
    cache = tmp_path / "doomed.sqlite"
    log = tmp_path / "hindsight-valid_unseen-first60" / "episodes.jsonl"
    proc = subprocess.Popen(_eval(common, tmp_path, cache, limit=60), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    wait_for(proc, lambda: count_lines(log) > 2)
    cache.unlink()
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err
    assert f"{cache} was deleted or replaced while this run wrote to it" in err and "Traceback" not in err
    ids = [r["episode_id"] for r in lines(log)[1:]]
    assert 2 <= len(ids) == len(set(ids)) < 60  # what was finished is kept


def test_a_directory_as_the_cache_is_a_clean_error(cli_pipeline, tmp_path):
    common = cli_pipeline
    result = hplan("eval", "--limit", "1", *common, f"llm.cache_path={tmp_path}", f"eval.dir={tmp_path / 'e'}")
    assert result.exit_code == 2 and f"{tmp_path} is a directory" in result.output


def test_a_read_only_cache_is_a_clean_error(cli_pipeline, tmp_path):
    common = cli_pipeline
    cache = tmp_path / "ro.sqlite"
    ResponseCache(cache).close()
    with read_only(cache):
        result = hplan("eval", "--limit", "1", *common, f"llm.cache_path={cache}", f"eval.dir={tmp_path / 'e'}")
    assert result.exit_code == 2, result.output
    assert f"{cache}: the LLM response cache is read-only" in result.output


class read_only:
    """A file no one may write while inside: mode 0444, and for root (whom modes do not stop) immutable."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self) -> None:
        self.path.chmod(0o444)
        if os.geteuid() == 0 and subprocess.run(["chattr", "+i", str(self.path)]).returncode != 0:
            pytest.skip("running as root without chattr: a read-only file cannot be made")

    def __exit__(self, *exc: object) -> None:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(self.path)])
        self.path.chmod(0o644)


def test_an_eval_without_its_key_stops_at_once(cli_pipeline, tmp_path):
    common = cli_pipeline
    args = ["eval", "--limit", "2", *common, "planner=llm_planner", "llm=gpt-4-turbo",
            f"llm.cache_path={tmp_path / 'llm.sqlite'}", f"eval.dir={tmp_path}"]  # fmt: skip
    result = runner.invoke(app, args, env={"OPENAI_API_KEY": None})
    assert result.exit_code == 2, result.output
    assert "no key for openai: set OPENAI_API_KEY" in result.output
    assert not (tmp_path / "llm_planner-valid_unseen-first2").exists()  # checked before the run wrote anything
