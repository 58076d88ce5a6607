"""`hplan estimate` (issue 11 §4): the recorded requests of an offline run counted with litellm's tokenizer and
priced from litellm's table or the configured prices, sampled splits scaled to the whole, the user's files left
alone; and the budget guard for a priced model litellm does not know."""

from __future__ import annotations

import asyncio
import gc
import json
import sqlite3
from collections import Counter
from collections.abc import Iterator
from contextlib import closing
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hplan.cli import app
from hplan.config import compose
from hplan.errors import UsageError
from hplan.estimate import Estimate, Ledger, Row, Use, estimate, notes, recorded
from hplan.llm.backends import BudgetExceeded, Request
from hplan.llm.cache import ResponseCache, request_key
from hplan.llm.server import LoopbackServer
from hplan.models import Models
from hplan.planner.prompt import MAX_TOKENS, parse_messages
from hplan.retrieval import SentenceEncoder, VectorStore, encoder_name
from hplan.stages import pipeline

litellm = pytest.importorskip("litellm", reason="the estimate counts tokens with litellm")
LOCAL = "openai/my-local-model"  # a model litellm has no price for


def offline_eval(base: list[str], out: Path, *overrides: str) -> tuple[list[Request], list[dict]]:
    """An offline eval's recorded requests and its episode records."""
    cfg = compose([*base, f"eval.dir={out}", *overrides])
    requests = recorded(lambda: pipeline.evaluate(cfg, "valid_unseen"))
    lines = (pipeline.eval_dir(cfg, "valid_unseen") / "episodes.jsonl").read_text().splitlines()
    return requests, [json.loads(x) for x in lines[1:]]


@pytest.fixture(scope="module")
def replies(base) -> Iterator[ResponseCache]:
    """The offline answers the base pipeline's cache holds (every eval on it adds its own)."""
    cache = ResponseCache(compose(base).llm.cache_path)
    yield cache
    cache.close()


@pytest.fixture(scope="module")
def six(base, tmp_path_factory) -> tuple[list[Request], list[dict]]:
    """The requests and records of the no_hindsight planner on the first six valid_unseen episodes."""
    return offline_eval(base, tmp_path_factory.mktemp("six"), "planner=no_hindsight", "eval.limit=6")


def calls_of(records: list[dict]) -> Counter:
    calls: Counter = Counter()
    for r in records:
        calls.update(r["llm"]["calls"])
    return calls


def target(base: list[str], *overrides: str):
    return compose([*base, *overrides]).llm


def test_tokens_and_cost_are_litellms_for_gpt_4_turbo(base, six, replies):
    requests, records = six
    use = Ledger(target(base, "llm=gpt-4-turbo"), replies).use(requests)

    distinct = {request_key(r): r for r in requests}
    prompt = completion = 0
    for r in distinct.values():
        chat = [{"role": role, "content": content} for role, content in r.messages]
        reply = replies.get(r).texts[0]
        assert r.max_tokens % MAX_TOKENS[parse_messages(r.messages).role] == 0  # the role's, times the proposals
        prompt += litellm.token_counter(model="gpt-4-turbo", messages=chat)
        completion += min(litellm.token_counter(model="gpt-4-turbo", text=reply), r.max_tokens)
    price = litellm.model_cost["gpt-4-turbo"]
    assert use.calls == calls_of(records)  # every call the planner made, by role
    assert use.hits == len(requests) - len(distinct) > 0  # the repeats are answered by the cache
    assert (use.prompt_tokens, use.completion_tokens) == (prompt, completion)
    cost = prompt * price["input_cost_per_token"] + completion * price["output_cost_per_token"]
    assert use.cost_usd == pytest.approx(cost)
    ceiling = sum(r.max_tokens for r in distinct.values()) * price["output_cost_per_token"]
    assert use.ceiling_usd == pytest.approx(prompt * price["input_cost_per_token"] + ceiling)


def test_configured_prices_are_used_and_no_price_is_invented(base, six, replies):
    requests, _ = six
    priced = ["llm=openai_compatible", f"llm.model={LOCAL}", "llm.price_in_per_mtok=0.5", "llm.price_out_per_mtok=1.5"]
    use = Ledger(target(base, *priced), replies).use(requests)
    assert use.cost_usd == pytest.approx((use.prompt_tokens * 0.5 + use.completion_tokens * 1.5) / 1e6)
    turbo = Ledger(target(base, "llm=gpt-4-turbo", *priced[2:]), replies)
    assert turbo.use(requests).cost_usd == pytest.approx(use.cost_usd)  # they override litellm's table
    assert "llm.price_in_per_mtok" in turbo.priced_by() and "$0.50 / $1.50" in turbo.priced_by()

    unpriced = Ledger(target(base, *priced[:2]), replies)
    bare = unpriced.use(requests)
    assert bare.cost_usd is None and bare.ceiling_usd is None
    assert (bare.prompt_tokens, bare.completion_tokens) == (use.prompt_tokens, use.completion_tokens) != (0, 0)
    assert unpriced.priced_by().startswith(f"no price: litellm has none for {LOCAL}")


def test_nothing_is_a_hit_when_the_target_caches_nothing(base, six, replies):
    requests, _ = six
    cached = Ledger(target(base, "llm=gpt-4-turbo"), replies).use(requests)
    uncached = Ledger(target(base, "llm=gpt-4-turbo", "llm.cache_path=null"), replies).use(requests)
    assert uncached.hits == 0 and uncached.calls == cached.calls
    assert uncached.prompt_tokens > cached.prompt_tokens  # every repeat is sent again


def ended(base: list[str], tmp_path: Path) -> Path:
    """A copy of the encoder cache `base` names, as a workspace's is once its runs have ended (no write-ahead
    log beside the store): SQLite's backup, whole while other tests write to the original."""
    cfg = compose(base)
    name = encoder_name(cfg.encoder.model)
    src, dest = (VectorStore.path_of(name, d) for d in (Path(cfg.encoder.cache_dir), tmp_path / "encoders"))
    dest.parent.mkdir()
    with closing(sqlite3.connect(src)) as a, closing(sqlite3.connect(dest)) as b:
        a.backup(b)
    return dest.parent


def test_a_sample_is_every_kth_episode_scaled_to_the_split(base, six, tmp_path, monkeypatch):
    _, records = six
    encoders = ended(base, tmp_path)
    args = [*base, "llm=gpt-4-turbo", "planner=no_hindsight", "eval.limit=6", f"encoder.cache_dir={encoders}"]
    # the user's run encoded every text the private one needs: it starts with their vectors, loads no model
    monkeypatch.setattr(SentenceEncoder, "model", property(lambda _: pytest.fail("the encoder's model was loaded")))
    bill = estimate(args, split="valid_unseen", limit=3)
    assert [r.stage for r in bill.rows] == ["eval"]  # no_hindsight needs no hindsight pool
    [row] = bill.rows
    assert (row.measured, row.total) == (3, 6)
    # the private run makes the calls the planner makes on episodes 0, 2 and 4, and the split has twice as many
    assert row.use.calls == calls_of(records[::2])
    assert row.whole.calls == Counter({role: 2 * n for role, n in row.use.calls.items()})
    assert row.whole.prompt_tokens == 2 * row.use.prompt_tokens > 0
    assert row.whole.cost_usd == pytest.approx(2 * row.use.cost_usd)
    assert row.per_episode.prompt_tokens == pytest.approx(row.use.prompt_tokens / 3)
    assert bill.total.cost_usd == pytest.approx(row.whole.cost_usd)


def test_a_table_target_counts_collect_and_relabel_once(base):
    bill = estimate([*base, "llm=gpt-4-turbo"], table="table3", limit=1)
    jobs = [(r.stage, r.name, r.split) for r in bill.rows]
    assert jobs[:2] == [("collect", "collect", "pool"), ("relabel", "relabel", "pool")]
    planners = ("hindsight", "no_adapter", "no_hindsight")
    assert jobs[2:] == [("eval", p, s) for p in planners for s in ("valid_seen", "valid_unseen")]
    collect, relabel = bill.rows[:2]
    assert (collect.measured, collect.total) == (1, 14)  # the base config collects 14 pool tasks
    assert relabel.use.calls == Counter(think=1, completion=1, critic_relabel=1)
    assert bill.total.calls.total() == pytest.approx(sum(r.whole.calls.total() for r in bill.rows))


@pytest.mark.parametrize(
    ("cost", "says"),
    [(None, "llm.max_cost_usd=5 needs a price: the run refuses to start"), (12.0, "llm.max_cost_usd=5 stops the run")],
)
def test_the_notes_say_what_the_budget_will_do(cost, says):
    use = Use(Counter(actor=4), 1, 1000, 100, cost, cost)
    bill = Estimate("m", [Row("eval", "hindsight", "valid_seen", 2, 4, use)], "prices", True, 5.0, 1.0)
    assert any(line.startswith(f"budget: {says}") for line in notes(bill))
    assert not any("budget" in line for line in notes(replace(bill, budget_usd=None)))


def snapshot(*folders: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size) for f in folders for p in f.rglob("*") if p.is_file()}


def test_cli_prints_the_bill_and_leaves_the_users_files_alone(base, cache_dir, tmp_path):
    """The pools, response cache and encoder cache a user's run names are untouched (the encoder cache is a
    store of its own, with the shared one's vectors: other tests, in other workers, write to that meanwhile),
    the vector store read while a run holds it open, its last commits in its write-ahead log."""
    gc.collect()  # connections other tests left to the collector close now, not while this test looks
    work = Path(compose(base).pool.path).parent
    encoders, name = tmp_path / "encoders", encoder_name(compose(base).encoder.model)
    users = VectorStore.of(name, encoders)  # open until the test ends, as a run's would be
    users.add_from(VectorStore.path_of(name, cache_dir / "encoders"))
    assert users.path.with_name(users.path.name + "-wal").exists()
    before = snapshot(work, encoders)
    args = ["--split", "valid_unseen", "--limit", "2", *base, f"encoder.cache_dir={encoders}", "llm=gpt-4-turbo",
            "planner=no_hindsight", "eval.limit=4"]  # fmt: skip
    result = CliRunner().invoke(app, ["estimate", *args])
    assert result.exit_code == 0, result.output
    assert snapshot(work, encoders) == before
    assert "estimate for gpt-4-turbo" in result.output and "sampled (valid_unseen 2 of 4)" in result.output
    assert "litellm's price table, $10.00 / $30.00 per million" in result.output
    assert "a real model's trajectories differ" in result.output


@pytest.mark.parametrize(
    ("args", "says"),
    [
        ([], "prices a model, not the offline backend"),
        (["--table", "table9", "llm=gpt-4-turbo"], "unknown table 'table9'"),
        (["--table", "table3", "--split", "valid_seen", "llm=gpt-4-turbo"], "drop --split and planner="),
        (["--table", "table3", "planner=no_adapter", "llm=gpt-4-turbo"], "drop --split and planner="),
    ],
)
def test_cli_refuses_what_it_cannot_price(args, says):
    result = CliRunner().invoke(app, ["estimate", *args])
    assert result.exit_code == 2 and says in result.output and "Traceback" not in result.output


def test_one_price_alone_is_refused():
    with pytest.raises(UsageError, match="llm.price_out_per_mtok=null: must be set with the other price"):
        compose(["llm.price_in_per_mtok=1"])


def local_backend(server: LoopbackServer, tmp_path: Path, *overrides: str):
    """The backend `hplan eval` builds for a local model on the loopback server."""
    cfg = compose(["llm=openai_compatible", f"llm.model={LOCAL}", f"llm.api_base={server.base_url}",
                   f"llm.cache_path={tmp_path / 'llm.sqlite'}", "llm.concurrency=1", *overrides])  # fmt: skip
    return Models(cfg).llm.backend


def test_a_priced_local_model_stops_at_the_budget(tmp_path):
    requests = [Request(LOCAL, (("system", "You plan."), ("user", f"task {i}"))) for i in range(6)]
    prices = ["llm.price_in_per_mtok=1", "llm.price_out_per_mtok=2", "llm.max_cost_usd=0.00002"]
    with LoopbackServer(fallback="Act: Stop : NIL") as server:
        backend = local_backend(server, tmp_path, *prices)
        with pytest.raises(BudgetExceeded, match="budget of"):
            asyncio.run(backend.abatch(requests))
        # the server counts words as tokens: 4 prompt and 4 completion tokens a call, $1.2e-5 at these prices,
        # so the budget of $2e-5 is spent by the second call and the third is never asked
        assert server.counts == {"ok": 2}
    paid = [backend.cache.get(r) for r in requests[:2]]
    assert backend.totals.cost_usd == pytest.approx(
        sum((c.prompt_tokens + 2 * c.completion_tokens) / 1e6 for c in paid)
    )


def test_a_budget_without_a_price_is_refused_before_the_first_call(tmp_path):
    with LoopbackServer(fallback="Act: Stop : NIL") as server:
        with pytest.raises(UsageError, match=f"cannot be kept: litellm has no price for {LOCAL}; set llm.price_in"):
            local_backend(server, tmp_path, "llm.max_cost_usd=5").complete(Request(LOCAL, (("user", "hi"),)))
        free = local_backend(server, tmp_path / "free").complete(Request(LOCAL, (("user", "hi"),)))
        assert server.counts == {"ok": 1} and free.cost_usd == 0.0
