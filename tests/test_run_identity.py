"""Run identities that never mix (issue 13 §3): a run's folder and header carry everything its results depend
on (planner, model, executor, pool, split, episode subset), a config mismatch names the keys that differ, a
run that cannot start leaves nothing behind, `--overwrite` sets the earlier run aside, `replay` refuses an
existing folder before it works, and a run whose every episode errored ends in one message, exit 1."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
from conftest import records
from omegaconf import OmegaConf
from typer.testing import CliRunner

from hplan.artifacts import JsonlLog, header
from hplan.cli import app
from hplan.errors import UsageError
from hplan.llm.server import Faults, LoopbackServer

runner = CliRunner()
LOCAL = "openai/local-model-a"  # a model litellm has no price for


def hplan(*args: str):
    return runner.invoke(app, list(args))


def ok(result) -> str:
    assert result.exit_code == 0, result.output
    return result.output


def refused(result, code: int = 2) -> str:
    """The one error line of a command the CLI ended with `code` (an exception it did not map would be
    `result.exception` itself, not SystemExit), its wrapping undone."""
    assert result.exit_code == code and isinstance(result.exception, SystemExit), result.output
    assert result.output.count("error:") == 1, result.output
    return " ".join(result.output.split())  # rich wraps long lines


@pytest.fixture(scope="module")
def tiny(base, alfred_root, tmp_path_factory) -> list[str]:
    """The base pipeline on a split file whose valid_unseen holds three episodes (with its own data index), so
    that a whole-split run takes seconds."""
    root = tmp_path_factory.mktemp("tiny")
    official = json.loads((alfred_root / "splits" / "oct21.json").read_text())
    (root / "split.json").write_text(json.dumps({"valid_unseen": official["valid_unseen"][:3]}))
    return [*base, f"data.split_file={root / 'split.json'}", f"data.cache_dir={root / 'cache'}"]


def folders(runs: Path) -> list[str]:
    """The run folders under runs/eval, as paths relative to it."""
    return sorted(str(p.parent.relative_to(runs / "eval")) for p in (runs / "eval").glob("**/episodes.jsonl"))


# --- the episode subset ------------------------------------------------------------------------------------


def test_a_limit_run_never_touches_the_whole_run_and_tables_refuse_it_unless_asked(tiny, tmp_path):
    runs = tmp_path / "runs"
    args = ["--split", "valid_unseen", *tiny, "planner=oracle", f"runs_dir={runs}"]
    ok(hplan("eval", *args))
    whole = runs / "eval/offline/seed0/oracle-valid_unseen"
    before = {name: (whole / name).read_bytes() for name in ("episodes.jsonl", "metrics.json")}
    assert json.loads(before["metrics.json"])["episodes"] == 3

    ok(hplan("eval", "--limit", "2", *args))
    assert folders(runs) == ["offline/seed0/oracle-valid_unseen", "offline/seed0/oracle-valid_unseen-first2"]
    assert {name: (whole / name).read_bytes() for name in before} == before  # untouched
    subset = json.loads((whole.with_name("oracle-valid_unseen-first2") / "metrics.json").read_text())
    assert subset["episodes"] == 2 and subset["split_episodes"] == 3

    # with the whole run beside it, a table takes the whole run
    table = ok(hplan("tables", "--table", "failures", *tiny, f"runs_dir={runs}"))
    assert "run oracle-valid_unseen:" in table and "first2" not in table and "SUBSET" not in table
    # with only the subset run, a table refuses it unless asked, and then says so
    (whole / "metrics.json").unlink()
    text = refused(hplan("tables", "--table", "failures", *tiny, f"runs_dir={runs}"))
    assert "would take runs over part of their split" in text and "oracle-valid_unseen-first2 (2 of 3 episodes)" in text
    assert "--allow-subset" in text
    table = ok(hplan("tables", "--table", "failures", "--allow-subset", *tiny, f"runs_dir={runs}"))
    assert "run oracle-valid_unseen-first2:" in table and "SUBSET RUNS: oracle-valid_unseen-first2" in table


# --- the model ---------------------------------------------------------------------------------------------


def local(server: LoopbackServer, model: str, tmp_path: Path) -> list[str]:
    return ["llm=openai_compatible", f"llm.model={model}", f"llm.api_base={server.base_url}", "llm.max_retries=0",
            f"llm.cache_path={tmp_path / 'llm.sqlite'}", "planner=llm_planner", "planner.max_planning_steps=2",
            "eval.concurrency=1", f"runs_dir={tmp_path / 'runs'}"]  # fmt: skip


def test_two_models_run_in_two_folders_never_mixed(base, tmp_path):
    runs = tmp_path / "runs"
    with LoopbackServer(fallback="Act: Stop : NIL") as server:
        ok(hplan("eval", "--limit", "1", *base, *local(server, "openai/model-a", tmp_path)))
        first = next((runs / "eval").glob("**/episodes.jsonl")).read_bytes()
        ok(hplan("eval", "--limit", "1", *base, *local(server, "openai/Llama-3:8b", tmp_path)))
    assert folders(runs) == [
        "openai-Llama-3-8b/seed0/llm_planner-valid_unseen-first1",
        "openai-model-a/seed0/llm_planner-valid_unseen-first1",
    ]
    a, b = (runs / "eval" / f / "episodes.jsonl" for f in folders(runs)[::-1])
    assert a.read_bytes() == first  # the second model's run wrote nothing beside the first's
    assert [json.loads(p.read_text().splitlines()[0])["config"]["llm.model"] for p in (a, b)] == [
        "openai/model-a",
        "openai/Llama-3:8b",
    ]


# --- a run that cannot start -------------------------------------------------------------------------------


def closed_port() -> int:
    """A port on which nothing listens (taken from the OS, then let go)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    "broken, fixed, words",
    [
        (["llm.api_base=http://127.0.0.1:{closed}/v1"], [], "cannot reach llm.api_base=http://127.0.0.1:"),
        (["llm.max_cost_usd=5"], ["llm.max_cost_usd=5", "llm.price_in_per_mtok=1", "llm.price_out_per_mtok=2"],
         f"cannot be kept: litellm has no price for {LOCAL}"),
        (["planner=hindsight", "relabel.path=nowhere/hind.jsonl"], ["planner=hindsight"],
         "nowhere/hind.jsonl is missing: run `hplan relabel` first"),
    ],
    ids=["endpoint-unreachable", "budget-without-price", "hindsight-pool-missing"],
)  # fmt: skip
def test_a_run_that_cannot_start_leaves_nothing_behind(base, tmp_path, broken, fixed, words):
    with LoopbackServer(fallback="Act: Stop : NIL") as server:
        args = ["eval", "--limit", "1", *base, *local(server, LOCAL, tmp_path)]
        broken = [b.format(closed=closed_port()) for b in broken]  # a port closed now, not at collection
        text = refused(hplan(*args, *broken))
        assert words in text
        assert not (tmp_path / "runs").exists()  # no folder, no header, no lock
        ok(hplan(*args, *fixed))  # the corrected command runs
        assert server.counts["ok"] > 0
    [run] = folders(tmp_path / "runs")
    assert len(records(tmp_path / "runs" / "eval" / run / "episodes.jsonl")) == 1


def test_a_new_log_whose_block_fails_before_a_record_is_removed_with_the_folders_it_made(tmp_path):
    path = tmp_path / "eval" / "seed0" / "run" / "episodes.jsonl"
    head = {"kind": "header", "stage": "eval", "config_hash": "c0ffee"}
    with pytest.raises(RuntimeError), JsonlLog(path, head, expected=2):
        (tmp_path / "eval" / "seed0" / "shard1").mkdir()  # another process's run, made meanwhile
        raise RuntimeError("the first episode failed")
    assert sorted(p.name for p in tmp_path.glob("**/*")) == ["eval", "seed0", "shard1"]
    with pytest.raises(RuntimeError), JsonlLog(path, head, expected=2) as log:
        log.append({"episode_id": "a"})
        raise RuntimeError("the second episode failed")
    assert len(JsonlLog(path, head, expected=2).records) == 1  # a log with a record is kept


# --- a config mismatch -------------------------------------------------------------------------------------


def test_a_config_mismatch_names_the_keys_that_differ(tmp_path):
    def made(width: int, model: str) -> dict:
        return header("eval", OmegaConf.create({"planner": {"width": width, "depth": 2}, "llm.model": model}))

    path = tmp_path / "episodes.jsonl"
    JsonlLog(path, made(2, "gpt-4-turbo"), expected=1).append({"episode_id": "a"})
    with pytest.raises(UsageError) as refusal:
        JsonlLog(path, made(3, "gpt-4o"), expected=1, fix="start over")
    assert str(refusal.value) == (
        f"{path} was made with another config (llm.model: gpt-4-turbo → gpt-4o, planner.width: 2 → 3; its value "
        "→ this run's): start over"
    )
    old = tmp_path / "old.jsonl"  # a header from before hplan kept the config: only its hash to show
    old.write_text(json.dumps({"kind": "header", "stage": "eval", "config_hash": "c0ffee"}) + "\n")
    with pytest.raises(UsageError, match=r"made with another config \(hash c0ffee vs [0-9a-f]+\)"):
        JsonlLog(old, made(3, "gpt-4o"), expected=1)


def test_eval_names_the_differing_key_and_overwrite_sets_the_earlier_run_aside(tiny, tmp_path):
    args = ["eval", "--limit", "2", *tiny, "planner=oracle", f"runs_dir={tmp_path}"]
    ok(hplan(*args))
    run = tmp_path / "eval/offline/seed0/oracle-valid_unseen-first2"
    original = (run / "episodes.jsonl").read_bytes()
    assert "set aside" not in ok(hplan(*args))  # a finished run is reused
    assert (run / "episodes.jsonl").read_bytes() == original

    text = refused(hplan(*args, "executor.max_fails=5"))
    assert f"{run}/episodes.jsonl was made with another config (executor.max_fails: 10 → 5;" in text
    assert "pass --overwrite to start this run over" in text
    text = " ".join(ok(hplan(*args, "executor.max_fails=5", "--overwrite")).split())
    assert f"the earlier run {run} is set aside, whole, in {run}.old" in text
    assert (run.with_name(f"{run.name}.old") / "episodes.jsonl").read_bytes() == original
    assert json.loads((run / "episodes.jsonl").read_text().splitlines()[0])["config"]["executor"]["max_fails"] == 5


# --- replay ------------------------------------------------------------------------------------------------


def test_replay_refuses_an_existing_folder_before_it_replays_anything(tiny, tmp_path, monkeypatch):
    from hplan.stages import replay

    args = ["replay", "--limit", "1", *tiny, f"runs_dir={tmp_path}"]
    ok(hplan(*args))
    replayed = []
    real = replay.replay_episode
    monkeypatch.setattr(replay, "replay_episode", lambda *a: replayed.append(a) or real(*a))
    text = refused(hplan(*args))
    assert "valid_unseen-expert exists already" in text and replayed == []
    ok(hplan(*args, "--overwrite"))
    assert len(replayed) == 1


# --- every episode errored ---------------------------------------------------------------------------------


def test_a_run_whose_every_episode_errored_ends_in_one_message(base, tmp_path):
    with LoopbackServer(fallback="x", faults=Faults(error_rate=1.0)) as server:
        result = hplan("eval", "--limit", "2", *base, *local(server, LOCAL, tmp_path))
    text = refused(result, code=1)
    assert "every episode of" in text and "errored (2 in all)" in text
    assert "rerun with --retry-errored" in text and "SR —%, 0 failed, 2 errored" in text
    [run] = folders(tmp_path / "runs")
    kept = records(tmp_path / "runs" / "eval" / run / "episodes.jsonl")
    assert [r["errored"] for r in kept] == [True, True]  # kept, for --retry-errored
    assert not (tmp_path / "runs" / "eval" / run / "metrics.json").exists()
