"""The paper's method, checked against its text: relabeling shown the ground-truth rollout, W distinct
proposals from a deterministic model over HTTP, a critic that learns its examples' values, an offline
learner that reads only the rendered prompt, the legal-space mapper on actions, ground-truth critic values."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import records

from hplan.alfred.pddl import PddlArgs
from hplan.alfred.rollout import Subgoal
from hplan.config import compose
from hplan.llm.server import LoopbackServer
from hplan.planner.base import legal
from hplan.planner.examples import gt_critic_samples
from hplan.planner.offline import InContextLearner, OfflineBackend
from hplan.planner.prompt import (
    Prompt,
    Sample,
    Step,
    critic_text,
    parse_actions,
    parse_messages,
    parse_value,
)
from hplan.pool import as_sample
from hplan.records import hindsight_sample
from hplan.retrieval import LegalSpaceMapper, load_encoder
from hplan.stages import pipeline


@pytest.fixture(scope="module")
def encoder(cache_dir):
    """The encoder as the stages build it: its vectors in the shared store, each text computed once a run."""
    return load_encoder(cache_dir=cache_dir / "encoders", store=True)


def g(text: str) -> Subgoal:
    return Subgoal.parse(text)


def steps(*texts: str) -> tuple[Step, ...]:
    return tuple(Step(g(t)) for t in texts)


def test_relabel_prompts_show_the_ground_truth_rollout_for_every_pool_task(base, prompts, tmp_path):
    cfg = compose([*base, f"relabel.path={tmp_path / 'hind.jsonl'}"])
    pipeline.relabel(cfg)
    rollouts = records(Path(cfg.collect.dir) / "rollouts.jsonl")
    pool = {r["episode_id"]: r for r in records(Path(cfg.pool.path))}
    out = records(Path(cfg.relabel.path))
    # every pool task yields an actor and a critic sample, the successful rollouts too (the algorithm)
    assert sorted(r["id"] for r in out) == sorted(
        f"{r['episode_id']}#{k}" for r in rollouts for k in ("hindsight", "critic")
    )
    assert any(r["rollout_success"] for r in out) and not all(r["rollout_success"] for r in out)
    by_task = {}
    for p in prompts:
        by_task.setdefault(p.query.task, []).append(p)
    for r in rollouts:
        sample = pool[r["episode_id"]]
        renamed = PddlArgs(**sample["pddl"]).task_text()
        asked = by_task[renamed]
        assert [p.role for p in asked] == ["think", "completion", "critic_relabel"]
        truth = "\n".join(s["subgoal"] for s in sample["steps"])
        for p in asked:
            user = p.messages()[1][1]
            assert f"\n{truth}\n" in user, f"{p.role} prompt without the ground-truth rollout"
            assert user.startswith("Here are 2 examples:\n\nTask: Put a fork on a table.") or p.role == "critic_relabel"
        assert "Ground truth rollout:" in asked[0].messages()[1][1]
        assert "Based on the Think and groundtruth rollout" in asked[1].messages()[1][1]
        assert "The **ground truth rollout** is:" in asked[2].messages()[1][1]
    hind = [r for r in out if r["kind"] == "hindsight"]
    # the relabeled rollout is the collected one with the completion appended
    for h in hind:
        n = len(h["steps"]) - len(h["completion"])
        assert [s["subgoal"] for s in h["steps"][n:]] == h["completion"] and h["completion"][-1] == "Stop : NIL"
    assert all(set(h["check"]) == {"success", "satisfied", "total"} for h in hind)


def test_require_replay_keeps_only_relabels_that_replay_to_success(base):
    hind = records(Path(compose(base).relabel.path))
    actors = [r for r in hind if r["kind"] == "hindsight"]
    replayed = [r for r in actors if r["check"]["success"]]
    assert 0 < len(replayed) < len(actors), "the test needs relabels of both kinds"
    typed = [hindsight_sample(r) for r in actors]
    assert all(pipeline.usable(r, require_replay=False) for r in typed)
    assert [r.to_dict() for r in typed if pipeline.usable(r, require_replay=True)] == replayed


def test_actors_propose_w_distinct_actions_from_a_deterministic_model(base, tmp_path):
    """A server that answers every sample of a request with the same text (a model at temperature 0):
    Actor_gt, asked for W = 2 actions in one reply, still gives two distinct proposals per state."""
    reply = "Act: OpenObject : Fridge\nAct: PickupObject : Apple"
    with LoopbackServer(fallback=reply) as server:
        cfg = compose(
            [
                *base,
                "llm=openai_compatible",
                f"llm.api_base={server.base_url}",
                "llm.model=openai/deterministic",
                "llm.max_retries=0",
                f"llm.cache_path={tmp_path / 'llm.sqlite'}",
                "planner=no_hindsight",
                "planner.max_planning_steps=3",
                "eval.limit=2",
            ]
        )
        pipeline.evaluate(cfg, "valid_seen")
    for r in records(pipeline.eval_dir(cfg, "valid_seen") / "episodes.jsonl"):
        for step in r["planning"]:
            first = step["search"][0]
            assert sorted(x["rollout"][0] for x in first) == ["OpenObject : Fridge", "PickupObject : Apple"]


def test_the_actor_reply_lists_the_actions_it_is_asked_for(encoder, tmp_path):
    example = Sample("Put a cold apple in the sink.", ("Apple", "Fridge"), PddlArgs("Apple", "SinkBasin"), steps(
        "PickupObject : Apple", "OpenObject : Fridge", "PutObject : Fridge", "Stop : NIL"))  # fmt: skip
    other = replace(example, steps=steps("PickupObject : Apple", "PutObject : SinkBasin", "Stop : NIL"))
    query = Sample(example.task, example.seen, example.pddl, steps("PickupObject : Apple"))
    prompt = Prompt("actor", (example, other), query, n=2)
    assert "Propose 2 different actions" in prompt.messages()[1][1]
    texts = OfflineBackend(encoder).complete(_request(prompt, n=3)).texts
    assert len(set(texts)) == 1  # deterministic: every sample alike
    assert parse_actions(texts[0], stop_at_stop=False) == [g("OpenObject : Fridge"), g("PutObject : SinkBasin")]


def _request(prompt: Prompt, n: int = 1):
    from hplan.llm.backends import Request

    return Request("offline", prompt.messages(), n=n)


def test_critic_values_follow_the_examples_values(encoder):
    learner = InContextLearner(encoder)
    task, seen = "Put a chilled mug in the cabinet.", ("Mug", "Fridge", "Cabinet")
    pddl = PddlArgs("Mug", "Cabinet", object_state="cool")
    plan = [g(x) for x in ("PickupObject : Mug", "OpenObject : Fridge", "PutObject : Fridge", "CloseObject : Fridge")]
    example = Sample(task, seen, pddl, steps("PickupObject : Mug", "OpenObject : Fridge"))
    query = Sample(task, seen, pddl, steps("PickupObject : Mug", "OpenObject : Fridge", "PutObject : Fridge"))

    def value(critic: str) -> float:
        a, b = parse_value(learner.answer(Prompt("critic", (replace(example, critic=critic),), query)))
        return a / b

    low, high = value(critic_text(plan, 1, 5)), value(critic_text(plan, 3, 4))
    assert low < high
    # a critic in other words (a real LLM's): its value still moves the answer the same way
    assert value("I did some of it, the value is 0/4=0") < value("I did most of it, the value is 2/4=0.5")
    # further along the plan is worth more
    behind = replace(query, steps=query.steps[:1])
    a, b = parse_value(learner.answer(Prompt("critic", (replace(example, critic=critic_text(plan, 2, 4)),), behind)))
    assert a / b < value(critic_text(plan, 2, 4))


def test_ground_truth_critic_samples_are_valued_over_the_whole_task():
    s = Sample("t", steps=steps("PickupObject : Mug", "OpenObject : Fridge", "PutObject : Fridge", "Stop : NIL"))
    half, whole = gt_critic_samples(s)
    assert parse_value(half.critic) == (1, 3) and len(half.steps) == 1
    assert parse_value(whole.critic) == (3, 3) and whole.steps == s.steps


def _planner_prompts(base, prompts) -> list[Prompt]:
    for overrides in (
        ["planner=hindsight", "planner/generator=llm", "planner.name=hindsight-gen"],
        ["planner=no_adapter"],
        ["planner=llm_planner", "planner.step_instructions=true", "planner.name=low-inst"],
    ):
        pipeline.evaluate(compose([*base, *overrides, "eval.limit=2"]), "valid_seen")
    return list(prompts)


def test_the_offline_learner_reads_only_the_rendered_messages(base, prompts, encoder, tmp_path):
    pipeline.relabel(compose([*base, f"relabel.path={tmp_path / 'hind.jsonl'}"]))
    seen = _planner_prompts(base, prompts)
    assert {p.role for p in seen} == {"adapter", "actor", "critic", "generator", "plan", "think", "completion",
                                      "critic_relabel"}  # fmt: skip
    learner = InContextLearner(encoder)
    for p in seen[::3]:
        back = parse_messages(p.messages())
        assert back.messages() == p.messages(), f"{p.role}: the rendering does not read back"
        # a prompt whose rendering is the same, built with fields the rendering leaves out changed
        hidden = replace(
            p,
            examples=tuple(
                replace(e, instructions=("secret",) if not p.instructions else e.instructions, state="secret")
                for e in p.examples
            ),  # fmt: skip
        )
        assert hidden.messages() == p.messages()
        assert learner.answer_messages(hidden.messages()) == learner.answer_messages(p.messages())


def test_low_inst_llm_planner_uses_the_instructions_it_is_shown(base):
    executed = {}
    for flag in ("false", "true"):
        cfg = compose([*base, "planner=llm_planner", f"planner.step_instructions={flag}", "eval.limit=20",
                       f"planner.name=llm_planner-uses-{flag}"])  # fmt: skip
        pipeline.evaluate(cfg, "valid_seen")
        executed[flag] = [r["executed"] for r in records(pipeline.eval_dir(cfg, "valid_seen") / "episodes.jsonl")]
    assert executed["false"] != executed["true"]


def test_the_legal_space_mapper_maps_actions_and_objects(encoder):
    mapper = LegalSpaceMapper(encoder, ["PickupObject", "PutObject", "OpenObject", "Stop"], ["Apple", "DiningTable"])
    (parsed,) = parse_actions("Pick up : apple")
    assert legal(mapper, parsed, ("Apple",)) == g("PickupObject : Apple")
    (parsed,) = parse_actions("Put : dining table")
    assert legal(mapper, parsed, ("DiningTable",)) == g("PutObject : DiningTable")


def test_the_offline_backend_refuses_messages_hplan_did_not_render(encoder):
    from hplan.errors import UsageError
    from hplan.llm.backends import Request

    with pytest.raises(UsageError, match="only prompts that hplan renders"):
        asyncio.run(OfflineBackend(encoder).acomplete(Request("offline", (("user", "hello"),))))


def test_relabeling_completes_a_suboptimal_rollout_from_its_state(encoder):
    """The appendix's own demonstration: the apple went into the fridge instead of the microwave."""
    learner = InContextLearner(encoder)
    truth = tuple(g(x) for x in (
        "PickupObject : Apple", "OpenObject : Microwave", "PutObject : Microwave", "CloseObject : Microwave",
        "ToggleObjectOn : Microwave", "ToggleObjectOff : Microwave", "OpenObject : Microwave",
        "PickupObject : Apple", "CloseObject : Microwave", "OpenObject : Fridge", "PutObject : Fridge",
        "CloseObject : Fridge", "Stop : NIL"))  # fmt: skip
    attempt = steps("PickupObject : Apple", "OpenObject : Fridge", "PutObject : Fridge", "CloseObject : Fridge")
    query = Sample("Pick up one heated Apple and put it on the Fridge.", steps=attempt, truth=truth)
    completion = parse_actions(learner.answer(Prompt("completion", (), replace(query, think="..."))))
    assert completion[:3] == [g("OpenObject : Fridge"), g("PickupObject : Apple"), g("CloseObject : Fridge")]
    assert completion[3:] == list(truth[1:])
    a, b = parse_value(learner.answer(Prompt("critic_relabel", (), query)))
    assert (a, b) == (1, 12)


def test_pool_samples_render_as_appendix_examples(base):
    pool = [as_sample(r) for r in pipeline.pool_samples(compose(base))]
    query = replace(pool[0], steps=())
    adapter = Prompt("adapter", tuple(pool[1:6]), query).messages()[1][1]
    assert adapter.startswith("Here are 5 examples:\n\nTask: ")
    assert "Act:" not in adapter and adapter.count("Predict:") == 6
    assert "Your task is: " in adapter and adapter.endswith("Predict:")
