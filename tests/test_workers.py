"""A stage's work over forked worker processes (`hplan.stages.workers`): results in order, failures that
reach the run, and caches whose SQLite connections do not cross the fork."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import threading

import pytest
from conftest import hears_ctrl_c

from hplan.connections import ProcessConnection
from hplan.errors import RunFailed
from hplan.llm.backends import Completion, Request
from hplan.llm.cache import ResponseCache
from hplan.stages.workers import ordered


def _square(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


def test_results_come_back_in_order_from_the_workers():
    with ordered(_square, list(range(40)), processes=3) as done:
        results = list(done)
    assert [r for r, _ in results] == [x * x for x in range(40)]
    assert os.getpid() not in {pid for _, pid in results}, "the items ran in worker processes"


def _negate(x: int) -> tuple[int, int]:
    return -x, os.getpid()


def test_two_runs_in_two_threads_each_get_their_own_work():
    got: dict[str, list[int]] = {}

    def run(name: str, work) -> None:
        with ordered(work, list(range(30)), processes=2) as done:
            got[name] = [r for r, _ in done]

    threads = [threading.Thread(target=run, args=a) for a in (("square", _square), ("negate", _negate))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == {"square": [x * x for x in range(30)], "negate": [-x for x in range(30)]}


def test_one_process_or_one_item_runs_here():
    for items, processes in (([1, 2, 3], 1), ([5], 4)):
        with ordered(_square, items, processes) as done:
            assert {pid for _, pid in done} == {os.getpid()}


def _fails_at_3(x: int) -> int:
    if x == 3:
        raise ValueError(f"item {x} is bad")
    return x


def _dies_at_3(x: int) -> int:
    if x == 3:
        os._exit(1)  # as a worker killed by the OOM killer would vanish
    return x


def test_an_error_in_a_worker_reaches_the_run():
    with pytest.raises(ValueError, match="item 3 is bad"), ordered(_fails_at_3, list(range(8)), 2) as done:
        list(done)


def test_a_worker_that_dies_fails_the_run_with_a_way_to_resume():
    with pytest.raises(RunFailed, match="worker process died.*run the same command again"):
        with ordered(_dies_at_3, list(range(8)), 2) as done:
            list(done)


def _request(i: int) -> Request:
    return Request("m", (("user", f"question {i}"),))


def test_workers_and_the_run_share_a_response_cache(tmp_path):
    """The workers write through connections of their own (one inherited across the fork would corrupt the
    file or drop its locks); the run's own connection still works after them."""
    cache = ResponseCache(tmp_path / "llm.sqlite")
    cache.put(_request(0), Completion(["zero"], 1, 1, 0.0))

    def answer(i: int) -> str:
        assert cache.get(_request(0)) is not None
        cache.put(_request(i), Completion([f"answer {i}"], 1, 1, 0.0), later=True)
        cache.flush()
        return cache.get(_request(i)).texts[0]

    with ordered(answer, list(range(1, 9)), processes=2) as done:
        assert list(done) == [f"answer {i}" for i in range(1, 9)]
    cache.put(_request(9), Completion(["nine"], 1, 1, 0.0))
    assert len(cache) == 10 and cache.paid_twice() == 0
    cache.close()
    reopened = ResponseCache(tmp_path / "llm.sqlite")
    assert [reopened.get(_request(i)).texts[0] for i in (0, 4, 9)] == ["zero", "answer 4", "nine"]


def test_a_forked_process_opens_a_connection_of_its_own(tmp_path):
    opened: list[int] = []

    def connect() -> sqlite3.Connection:
        opened.append(os.getpid())
        return sqlite3.connect(tmp_path / "x.sqlite", isolation_level=None)

    conn = ProcessConnection(connect)
    conn.db.execute("CREATE TABLE t (x)")
    ours = id(conn.db)

    def use(x: int) -> tuple[bool, int]:
        conn.db.execute("INSERT INTO t VALUES (?)", (x,))
        return id(conn.db) != ours, len(opened)

    with ordered(use, [1, 2, 3, 4], processes=2) as done:
        assert all(own and count == 2 for own, count in done), "each worker opened one connection of its own"
    assert id(conn.db) == ours and opened == [os.getpid()]
    assert sorted(x for (x,) in conn.db.execute("SELECT x FROM t")) == [1, 2, 3, 4]


SECOND_CTRL_C = """
import os, re, signal, sys, time
from pathlib import Path
from hplan.stages.workers import ordered

def run_ignores_ctrl_c():
    status = Path(f"/proc/{os.getppid()}/status").read_text()
    return int(re.search(r"SigIgn:\\s*(\\w+)", status).group(1), 16) >> (signal.SIGINT - 1) & 1

def work(i):
    if i == 1:  # Ctrl-C, again and again, once the run waits for this item in its shutdown
        while not run_ignores_ctrl_c():  # the shutdown has begun (without the fix: never, and the test times out)
            time.sleep(0.01)
        for _ in range(20):
            os.kill(os.getppid(), signal.SIGINT)
            time.sleep(0.01)
    return i

try:
    with ordered(work, [0, 1, 2, 3], 2) as done:
        for _ in done:
            raise KeyboardInterrupt  # the first Ctrl-C
except KeyboardInterrupt:
    print("stopped")
"""


def test_a_second_ctrl_c_does_not_strand_the_workers():
    """The run waits for the items in flight; Ctrl-C pressed again meanwhile must not cut that wait short, or
    the workers are never told to stop and the run hangs at its exit."""
    done = subprocess.run([sys.executable, "-c", SECOND_CTRL_C], capture_output=True, text=True, timeout=120,
                          preexec_fn=hears_ctrl_c)  # fmt: skip
    assert done.returncode == 0 and done.stdout == "stopped\n", done.stderr
