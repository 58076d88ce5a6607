"""The offline in-context backend: it learns from its examples (and only them), grounds ambiguous words,
and its recorded answers parse identically when litellm fetches them over HTTP."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from hplan.alfred.pddl import PddlArgs
from hplan.config import compose
from hplan.llm.backends import LiteLLMBackend, Request
from hplan.llm.cache import ResponseCache
from hplan.llm.server import LoopbackServer
from hplan.planner.examples import gt_critic_samples
from hplan.planner.offline import OfflineBackend
from hplan.planner.prompt import Prompt, Sample, Step, parse_action, parse_pddl, parse_value
from hplan.pool import as_sample
from hplan.records import PoolSample
from hplan.retrieval import load_encoder
from hplan.sim.executor import start_episode
from hplan.stages import pipeline


@pytest.fixture(scope="module")
def encoder(cache_dir):
    """The encoder as the stages build it: its vectors in the shared store, each text computed once a run."""
    return load_encoder(cache_dir=cache_dir / "encoders", store=True)


@pytest.fixture(scope="module")
def pool(alfred_root, cache_dir, tmp_path_factory) -> list[PoolSample]:
    path = tmp_path_factory.mktemp("pool") / "gt.jsonl"
    cfg = compose([f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"pool.path={path}"])
    pipeline.make_pool(cfg)
    return pipeline.pool_samples(cfg)


def greedy_rollout(backend: OfflineBackend, episode, examples, cfg, knowledge: PddlArgs) -> bool:
    """Run the actor alone, taking its first proposal each step; whether the episode succeeds."""
    from hplan.alfred.goals import goal_conditions

    ex = start_episode(episode.trial, Path(cfg.data.root), cfg.executor, episode.id)
    steps: tuple[Step, ...] = ()
    for _ in range(30):
        query = Sample(episode.task_desc, tuple(ex.seen_types()), knowledge, steps)
        action = parse_action(backend.learner.answer(Prompt("actor", tuple(examples), query)))
        steps = (*steps, Step(action, ex.step(action).message))
        if ex.done:
            break
    s, ts = goal_conditions(episode.trial.task_type, episode.trial.pddl, ex.world)
    return s == ts


def test_actor_needs_examples_of_the_right_task_type(encoder, pool, valid_unseen, cfg):
    backend = OfflineBackend(encoder)
    task_type = "pick_cool_then_place_in_recep"
    episodes = [e for e in valid_unseen if e.trial.task_type == task_type and not e.trial.pddl["object_sliced"]][:5]
    right = [as_sample(r) for r in pool if r.task_type == task_type and not r.pddl.object_sliced][:2]
    wrong = [as_sample(r) for r in pool if r.task_type in ("pick_and_place_simple", "look_at_obj_in_light")][:2]
    with_right = [greedy_rollout(backend, e, right, cfg, PddlArgs.of_trial(e.trial)) for e in episodes]
    with_wrong = [greedy_rollout(backend, e, wrong, cfg, PddlArgs.of_trial(e.trial)) for e in episodes]
    assert sum(with_right) >= 4, with_right  # unseen scenes: valid_unseen shares none with train
    assert not any(with_wrong), with_wrong


def test_changing_the_examples_changes_the_answer(encoder, pool):
    backend = OfflineBackend(encoder)
    query = Sample(
        "Put a cold apple in the sink.",
        ("Apple", "Fridge", "SinkBasin"),
        PddlArgs("Apple", "SinkBasin", object_state="cool"),
        (Step(parse_action("PickupObject : Apple")),),
    )
    by_type = {}
    for task_type in ("pick_cool_then_place_in_recep", "pick_heat_then_place_in_recep"):
        examples = tuple(as_sample(r) for r in pool if r.task_type == task_type and not r.pddl.object_sliced)[:2]
        by_type[task_type] = parse_action(backend.learner.answer(Prompt("actor", examples, query)))
    assert by_type["pick_cool_then_place_in_recep"].target == "Fridge"
    assert by_type["pick_heat_then_place_in_recep"].target == "Microwave"


def test_adapter_grounds_the_papers_ambiguous_instruction(encoder):
    backend = OfflineBackend(encoder)
    examples = (
        Sample(
            "Put a cold apple on the small table.",
            ("Apple", "SideTable", "Fridge"),
            PddlArgs("Apple", "SideTable", object_state="cool"),
        ),
        Sample(
            "Place a chilled tomato on the counter.",
            ("Tomato", "CounterTop", "Fridge"),
            PddlArgs("Tomato", "CounterTop", object_state="cool"),
        ),
        Sample(
            "Put a hot potato on the dining table.",
            ("Potato", "DiningTable", "Microwave"),
            PddlArgs("Potato", "DiningTable", object_state="heat"),
        ),
    )
    query = Sample("Put a chilled potato on the small black table", ("Potato", "SideTable", "DiningTable", "Fridge"))
    pred = parse_pddl(backend.learner.answer(Prompt("adapter", examples, query)))
    assert (pred.object_target, pred.parent_target, pred.object_state) == ("Potato", "SideTable", "cool")
    assert not pred.object_sliced and not pred.two_object


def test_offline_and_litellm_over_http_parse_identically(encoder, pool, tmp_path):
    """Record the offline answers, serve them from the loopback server, fetch them with the real litellm
    client: every parsed result is the same."""
    samples = [as_sample(r) for r in pool]
    prompts = []
    for i, s in enumerate(samples[::10]):
        examples = tuple(samples[(i + 1) : (i + 4)])
        query = Sample(s.task, s.seen, s.pddl, s.steps[:2])
        prompts += [
            Prompt("adapter", examples, Sample(s.task, s.seen)),
            Prompt("actor", examples, query),
            Prompt("critic", tuple(c for e in examples for c in gt_critic_samples(e)), query),
        ]
    cache = ResponseCache(tmp_path / "offline.sqlite")
    offline = OfflineBackend(encoder, cache)
    parse = {"adapter": parse_pddl, "actor": parse_action, "critic": parse_value}

    def request(model, p):
        return Request(model, p.messages(), max_tokens=64)

    direct = [parse[p.role](offline.complete(request("offline", p)).texts[0]) for p in prompts]
    with LoopbackServer(answers=cache.answers()) as server:
        remote = LiteLLMBackend("openai/offline", api_base=server.base_url, max_retries=0)
        answers = asyncio.run(remote.abatch([request("openai/offline", p) for p in prompts]))
    over_http = [parse[p.role](a.texts[0]) for p, a in zip(prompts, answers, strict=True)]
    assert over_http == direct
    assert remote.totals.calls == len(prompts)
