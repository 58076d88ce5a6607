"""The Hindsight Planner's pipeline on real episodes with the offline backend: pool, leave-one-out collection,
the ablations' prompts, the oracle, greedy beam search, resume."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from conftest import records

from hplan.config import compose
from hplan.stages import pipeline
from hplan.stages.replay import run_replay


def test_pool_has_twenty_per_task_type(base):
    pool = records(Path(compose(base).pool.path))
    assert len(pool) == 140
    assert set(Counter(r["task_type"] for r in pool).values()) == {20}
    assert len({r["task"] for r in pool}) == 140
    assert all(r["steps"][-1]["subgoal"] == "Stop : NIL" and r["seen"] for r in pool)


def test_collection_leaves_each_task_out_of_its_own_prompts(base, prompts):
    cfg = compose([*base, "collect.limit=3", f"collect.dir={compose(base).runs_dir}/collect-loo"])
    pipeline.collect(cfg)
    pool = {r["task_desc"]: r["task"] for r in records(Path(cfg.pool.path))}
    assert prompts
    for p in prompts:
        own = pool[p.query.task]
        assert all(pool.get(e.task) != own for e in p.examples), "a pool task saw its own sample"


def test_no_adapter_sends_no_knowledge(base, prompts):
    cfg = compose([*base, "planner=no_adapter", "eval.limit=3"])
    metrics = pipeline.evaluate(cfg, "valid_seen")
    assert "adapter" not in metrics["llm_calls"]["per_episode_mean"]
    assert prompts and not any(p.role == "adapter" for p in prompts)
    assert not any("Your knowledge about this task" in m for p in prompts for _, m in p.messages())


def test_no_hindsight_prompts_hold_no_hindsight_sample(base, prompts):
    hind = [r for r in records(Path(compose(base).relabel.path)) if r["kind"] == "hindsight"]
    renamed = {r["task_renamed"] for r in hind}

    def texts():
        return "\n".join(m for p in prompts for _, m in p.messages())

    pipeline.evaluate(compose([*base, "planner=hindsight", "eval.limit=3"]), "valid_seen")
    assert any(f"Task: {t}" in texts() for t in renamed), "the control run should show hindsight samples"
    prompts.clear()
    pipeline.evaluate(compose([*base, "planner=no_hindsight", "eval.limit=3"]), "valid_seen")
    assert prompts and not any(f"Task: {t}" in texts() for t in renamed)


def test_oracle_equals_type_level_expert_replay(base, valid_seen, tmp_path):
    cfg = compose([*base, "planner=oracle", "eval.limit=60"])
    oracle = pipeline.evaluate(cfg, "valid_seen")
    replay = run_replay(cfg, valid_seen[:60], "expert-types", tmp_path / "replay")
    assert oracle["overall"] == replay["overall"]


def test_beam_search_of_width_one_is_greedy(base):
    cfg = compose(
        [*base, "planner.breadth=1", "planner.width=1", "planner.depth=1", "eval.limit=4", "planner.name=greedy"]
    )
    pipeline.evaluate(cfg, "valid_unseen")
    for r in records(pipeline.eval_dir(cfg, "valid_unseen") / "episodes.jsonl"):
        for step in r["planning"]:
            (only,) = step["search"][0]
            assert only["rollout"] == [step["choice"]]


def test_resumed_eval_gives_the_same_metrics(base):
    full = pipeline.evaluate(compose([*base, "eval.limit=6", "planner.name=full"]), "valid_unseen")
    pipeline.evaluate(compose([*base, "eval.limit=3", "planner.name=resumed"]), "valid_unseen")
    resumed = pipeline.evaluate(compose([*base, "eval.limit=6", "planner.name=resumed"]), "valid_unseen")
    for key in ("overall", "by_task_type", "llm_calls", "subgoal_length", "end_reasons"):
        assert full[key] == resumed[key], key


def test_eval_refuses_a_log_of_another_config(base):
    pipeline.evaluate(compose([*base, "eval.limit=1", "planner.name=mixed"]), "valid_unseen")
    with pytest.raises(Exception, match="another config"):
        pipeline.evaluate(compose([*base, "eval.limit=1", "planner.name=mixed", "planner.depth=1"]), "valid_unseen")


def test_llm_generator_predicts_results_the_critic_sees(base, prompts):
    cfg = compose([*base, "planner/generator=llm", "eval.limit=2", "planner.name=llm-generator"])
    metrics = pipeline.evaluate(cfg, "valid_unseen")
    assert metrics["llm_calls"]["per_episode_mean"]["generator"] > 0
    generated = [p for p in prompts if p.role == "generator"]
    assert generated and all(p.query.proposal is not None for p in generated)
    critic = [p for p in prompts if p.role == "critic"]
    assert critic and all(p.query.steps for p in critic)


def test_low_inst_llm_planner_shows_step_by_step_instructions(base, prompts):
    for flag in ("false", "true"):
        prompts.clear()
        cfg = compose([*base, "planner=llm_planner", f"planner.step_instructions={flag}", "eval.limit=2",
                       f"planner.name=llm_planner-{flag}"])  # fmt: skip
        pipeline.evaluate(cfg, "valid_unseen")
        user = [m for p in prompts for role, m in p.messages() if role == "user"]
        shown = [m.count("Step-by-step instructions:") for m in user]
        # every example and the query carry them with the flag, none without
        assert all(n == (len(p.examples) + 1 if flag == "true" else 0) for n, p in zip(shown, prompts, strict=True))


def test_concurrent_beam_levels_give_the_records_of_a_sequential_search(base, tmp_path):
    """The offline answers served over HTTP: one call at a time (a sequential search) and up to 8 at once,
    each answer 20 ms late so that many are in flight together, give the same records, and both the offline
    run's plans."""
    from hplan.llm.cache import ResponseCache
    from hplan.llm.server import Faults, LoopbackServer
    from hplan.planner.offline import VERSION

    common = [*base, "eval.limit=3", f"llm.cache_path={tmp_path / 'offline.sqlite'}"]
    offline = compose([*common, "planner.name=offline-answers"])
    pipeline.evaluate(offline, "valid_seen")
    answers = ResponseCache(tmp_path / "offline.sqlite").answers()
    runs = {}
    for concurrency, latency_s in ((1, 0.0), (8, 0.02)):
        with LoopbackServer(answers=answers, faults=Faults(latency_s=latency_s)) as server:
            cfg = compose([*common, "llm=openai_compatible", f"llm.api_base={server.base_url}",
                           f"llm.model=openai/offline-v{VERSION}", f"llm.concurrency={concurrency}",
                           f"llm.cache_path={tmp_path / f'http-{concurrency}.sqlite'}",
                           f"planner.name=http-{concurrency}"])  # fmt: skip
            pipeline.evaluate(cfg, "valid_seen")
        runs[concurrency] = records(pipeline.eval_dir(cfg, "valid_seen") / "episodes.jsonl")
    assert [{**r, "planner": ""} for r in runs[1]] == [{**r, "planner": ""} for r in runs[8]]
    plans = [
        (r["planning"], r["executed"], r["goal"])
        for r in records(pipeline.eval_dir(offline, "valid_seen") / "episodes.jsonl")
    ]
    assert [(r["planning"], r["executed"], r["goal"]) for r in runs[8]] == plans
