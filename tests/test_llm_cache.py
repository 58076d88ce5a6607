"""The SQLite response cache: keys, what is cached, first answer wins, many writers, claims (a request asked
twice at once is paid once), damaged, vanished and read-only files."""

from __future__ import annotations

import asyncio
import hashlib
import multiprocessing
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import pytest

from hplan.errors import UsageError
from hplan.llm.backends import Backend, Claim, Completion, Request, UsageTotals
from hplan.llm.cache import CLAIM_TIMEOUT_S, CacheLost, ResponseCache, request_key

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


class Gated(Backend):
    """A backend whose answer waits for `go`; it counts what it was asked and says so on `asked`."""

    def __init__(self, cache: ResponseCache, go: threading.Event, asked: threading.Event):
        self.cache, self.totals = cache, UsageTotals()
        self.go, self.asked, self.calls = go, asked, 0

    async def _answer(self, request: Request) -> Completion:
        self.calls += 1
        self.asked.set()
        await asyncio.to_thread(self.go.wait)
        return answer("the one answer")


def test_a_request_asked_twice_at_once_is_paid_once(tmp_path):
    path = tmp_path / "llm.sqlite"
    go, first_asked, second_asked = threading.Event(), threading.Event(), threading.Event()
    first = Gated(ResponseCache(path), go, first_asked)
    second = Gated(ResponseCache(path), go, second_asked)  # its own connection, as another process has
    claim = second.cache.claim

    def watched(request: Request) -> Completion | Claim:
        result = claim(request)
        if result is Claim.BUSY:
            second_asked.set()  # it found the request claimed: it waits, paying nothing
        return result

    second.cache.claim = watched
    results = {}
    a = threading.Thread(target=lambda: results.setdefault("first", first.complete(REQUEST)))
    a.start()
    assert first_asked.wait(timeout=60)
    b = threading.Thread(target=lambda: results.setdefault("second", second.complete(REQUEST)))
    b.start()
    assert second_asked.wait(timeout=60)  # either it waits on the claim or (the bug) it pays as well
    go.set()
    a.join()
    b.join()
    assert (first.calls, second.calls) == (1, 0)
    assert results["second"] == Completion(["the one answer"], 12, 3, 0.01, cached=True)
    assert ResponseCache(path).paid_twice() == 0


def test_a_claim_is_taken_over_only_from_an_owner_that_died_or_ran_out_of_time(tmp_path):
    path = tmp_path / "llm.sqlite"
    cache = ResponseCache(path)
    owner = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)

    def plant(host: str, pid: int, since: float) -> None:
        with sqlite3.connect(path) as db:
            db.execute("INSERT OR REPLACE INTO claims VALUES (?, ?, ?, ?)", (request_key(REQUEST), host, pid, since))

    plant(socket.gethostname(), owner.pid, time.time())
    assert cache.claim(REQUEST) is Claim.BUSY  # a live process asks it
    owner.stdin.close()
    owner.wait()
    assert cache.claim(REQUEST) is Claim.OURS  # its owner died: taken over
    plant("elsewhere", 1, time.time())
    assert cache.claim(REQUEST) is Claim.BUSY  # another host's owner cannot be checked: it is given time
    plant("elsewhere", 1, time.time() - CLAIM_TIMEOUT_S - 1)
    assert cache.claim(REQUEST) is Claim.OURS
    cache.put(REQUEST, answer("x"))
    assert cache.claim(REQUEST).texts == ["x"]


@pytest.mark.parametrize("how", ["deleted", "replaced"])
def test_a_cache_deleted_or_replaced_under_a_run_stops_its_next_write(tmp_path, how):
    path = tmp_path / "llm.sqlite"
    cache = ResponseCache(path)
    cache.put(REQUEST, answer("recorded"))
    path.unlink()
    if how == "replaced":
        ResponseCache(path).close()
    with pytest.raises(CacheLost, match=rf"{path} was deleted or replaced while this run wrote to it"):
        cache.put(Request("m", (("user", "next"),)), answer("would go nowhere"))
    assert CacheLost.exit_code == 1


def test_a_recorded_cache_is_read_without_changing_it(tmp_path):
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    with pytest.raises(UsageError, match="not a recorded response cache"):
        ResponseCache(empty, readonly=True)
    assert empty.stat().st_size == 0
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE x (y)")
    with pytest.raises(UsageError, match="not an LLM response cache"):
        ResponseCache(other, readonly=True)
    recorded = tmp_path / "llm.sqlite"
    writer = ResponseCache(recorded)
    writer.put(REQUEST, answer("kept"))
    writer.close()
    before = recorded.read_bytes()
    reader = ResponseCache(recorded, readonly=True)
    assert reader.answers() == {request_key(REQUEST): ["kept"]}
    reader.close()
    assert recorded.read_bytes() == before


def test_free_answers_are_written_in_batches_and_never_count_as_payments(tmp_path):
    path = tmp_path / "llm.sqlite"
    cache = ResponseCache(path)
    cache.put(REQUEST, answer("held back", cost=0.0), later=True)
    assert cache.get(REQUEST).texts == ["held back"]  # this process sees it at once
    assert ResponseCache(path).get(REQUEST) is None  # not on disk until flushed
    cache.flush()
    assert ResponseCache(path).get(REQUEST).texts == ["held back"]
    other = ResponseCache(path)  # a second process computed it too: the first answer stays, no payment counted
    other.put(REQUEST, answer("again", cost=0.0), later=True)
    other.close()  # closing writes what is held back
    assert ResponseCache(path).get(REQUEST).texts == ["held back"] and ResponseCache(path).paid_twice() == 0
