"""The SQLite response cache: keys, what is cached, first answer wins, many writers, damaged files."""

from __future__ import annotations

import hashlib
import multiprocessing
import sqlite3
import threading

import pytest

from hplan.errors import UsageError
from hplan.llm.backends import Completion, Request
from hplan.llm.cache import ResponseCache, request_key

REQUEST = Request("gpt-4-turbo", (("system", "You plan."), ("user", "Put a mug in the sink.")), stop=("\n\n",))


def answer(text: str, cost: float = 0.01) -> Completion:
    return Completion([text], prompt_tokens=12, completion_tokens=3, cost_usd=cost)


def test_key_is_stable_and_covers_every_request_field():
    # a changed canonical form would orphan every recorded cache: pin it
    canonical = (
        '{"max_tokens":256,"messages":[["system","You plan."],["user","Put a mug in the sink."]],'
        '"model":"gpt-4-turbo","n":1,"stop":["\\n\\n"],"temperature":0.0}'
    )
    assert request_key(REQUEST) == hashlib.sha256(canonical.encode()).hexdigest()
    variants = [
        Request("gpt-4", REQUEST.messages, stop=REQUEST.stop),
        Request(REQUEST.model, REQUEST.messages[::-1], stop=REQUEST.stop),
        Request(REQUEST.model, REQUEST.messages, n=2, stop=REQUEST.stop),
        Request(REQUEST.model, REQUEST.messages, temperature=0.7, stop=REQUEST.stop),
        Request(REQUEST.model, REQUEST.messages, max_tokens=64, stop=REQUEST.stop),
        Request(REQUEST.model, REQUEST.messages),
    ]
    assert len({request_key(v) for v in variants} | {request_key(REQUEST)}) == len(variants) + 1
    # what litellm sends for openai/x is what it sends for x; integer and float temperature are one value
    assert request_key(Request("openai/gpt-4-turbo", REQUEST.messages, stop=REQUEST.stop)) == request_key(REQUEST)
    assert request_key(Request(REQUEST.model, REQUEST.messages, temperature=0, stop=REQUEST.stop)) == request_key(
        REQUEST
    )


def test_round_trip_persists_and_marks_cached(tmp_path):
    path = tmp_path / "sub" / "llm.sqlite"
    cache = ResponseCache(path)
    assert cache.get(REQUEST) is None
    cache.put(REQUEST, answer("1. find a mug"))
    cache.close()

    reopened = ResponseCache(path)
    hit = reopened.get(REQUEST)
    assert hit == Completion(["1. find a mug"], 12, 3, 0.01, cached=True)
    assert reopened.get(Request(REQUEST.model, REQUEST.messages)) is None  # other stop: other request
    assert reopened.answers() == {request_key(REQUEST): ["1. find a mug"]}


def test_wal_mode_is_on(tmp_path):
    ResponseCache(tmp_path / "llm.sqlite").close()
    with sqlite3.connect(tmp_path / "llm.sqlite") as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_first_answer_wins(tmp_path):
    cache = ResponseCache(tmp_path / "llm.sqlite")
    cache.put(REQUEST, answer("first"))
    cache.put(REQUEST, answer("second"))
    assert cache.get(REQUEST).texts == ["first"]
    assert len(cache) == 1


def test_sampled_requests_are_cached_only_when_asked(tmp_path):
    sampled = Request(REQUEST.model, REQUEST.messages, n=3, temperature=0.8)
    plain = ResponseCache(tmp_path / "a.sqlite")
    plain.put(sampled, Completion(["a", "b", "c"], 12, 9, 0.02))
    assert plain.get(sampled) is None and len(plain) == 0

    opted_in = ResponseCache(tmp_path / "b.sqlite", cache_sampled=True)
    opted_in.put(sampled, Completion(["a", "b", "c"], 12, 9, 0.02))
    assert opted_in.get(sampled).texts == ["a", "b", "c"]


def _write_many(path: str, worker: int) -> None:
    """Each worker writes its own 40 answers and 40 shared ones (the same texts in every worker)."""
    cache = ResponseCache(path)
    for i in range(40):
        cache.put(Request("m", (("user", f"own {worker} {i}"),)), answer(f"own {worker} {i}"))
        cache.put(Request("m", (("user", f"shared {i}"),)), answer(f"shared {i}"))
    cache.close()


def test_many_processes_and_threads_write_one_file(tmp_path):
    path = str(tmp_path / "llm.sqlite")
    context = multiprocessing.get_context("spawn")
    processes = [context.Process(target=_write_many, args=(path, w)) for w in range(4)]
    threads = [threading.Thread(target=_write_many, args=(path, w)) for w in range(4, 8)]
    for worker in processes + threads:
        worker.start()
    for worker in processes + threads:
        worker.join()
    assert all(p.exitcode == 0 for p in processes)

    cache = ResponseCache(path)
    assert len(cache) == 8 * 40 + 40
    assert cache.get(Request("m", (("user", "own 6 39"),))).texts == ["own 6 39"]
    assert cache.get(Request("m", (("user", "shared 7"),))).texts == ["shared 7"]


def test_damaged_file_names_the_file_and_the_fix(tmp_path):
    path = tmp_path / "llm.sqlite"
    path.write_bytes(b"this is not sqlite at all, just bytes " * 100)
    with pytest.raises(UsageError, match=r"llm\.sqlite: not a usable LLM response cache .*move it aside") as error:
        ResponseCache(path)
    assert "delete" not in str(error.value)  # never advise throwing away what may be recorded answers
