"""A stage's work over forked worker processes, one per core, the results handed back in order.

Only work whose LLM answers cost nothing runs this way (the offline learner's, or none): a paid backend's
budget and its claims on requests are one process's to keep, and its calls wait on the network, where
concurrency within the process already overlaps them. The workers are forked once the run is prepared (its
models loaded, its texts encoded), so they start at once and share those pages; each opens its own
connections to the caches (`hplan.connections`). A worker leaves Ctrl-C to the run, which stops handing out
work and waits for what is in flight; it dies with the run, so a killed run leaves no worker behind.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from multiprocessing import get_context
from typing import Any, TypeVar

from hplan.errors import RunFailed

T = TypeVar("T")
R = TypeVar("R")
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
# the work and its items while the workers are forked, so that they inherit them (only an item's index is sent);
# the lock keeps another thread's run from changing them until the fork is done
_job: tuple[Callable[[Any], Any], Sequence[Any]] | None = None
_forking = threading.Lock()
_in_worker = False


def cores() -> int:
    """The cores this process may run on (its affinity: a SLURM job's allocation, a taskset), not the machine's."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def in_worker() -> bool:
    """Whether this process is a worker of `ordered` (what it counts must be handed back to the run)."""
    return _in_worker


def _start(parent: int) -> None:
    """A worker's first act: Ctrl-C is the run's to handle, and the worker dies with the run."""
    global _in_worker
    _in_worker = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # what a worker prints (a library's warning) goes straight to the terminal: the run's console wraps the
    # streams under a lock that a thread of the run (its progress bar) may have held at the fork
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    if sys.platform == "linux":
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the run died before the line above could take effect
        os._exit(1)


def _run(index: int) -> Any:
    work, items = _job  # type: ignore[misc]  # set by `ordered` before the fork
    return work(items[index])


@contextmanager
def ordered(work: Callable[[T], R], items: Sequence[T], processes: int) -> Iterator[Iterator[R]]:
    """`work` of each of `items`, in order: in this process for one process or one item, else over up to
    `processes` forked workers, each taking the next item when it is done. Leaving the block hands out no
    more items and waits for those in flight (a second Ctrl-C does not cut that short). A worker that dies
    (killed, out of memory) fails the run."""
    global _job
    if processes <= 1 or len(items) <= 1:
        yield map(work, items)
        return
    pool = ProcessPoolExecutor(
        min(processes, len(items)), mp_context=get_context("fork"), initializer=_start, initargs=(os.getpid(),)
    )
    try:
        with _forking:
            _job = (work, items)
            try:
                results = pool.map(_run, range(len(items)))  # with fork, the first submit starts every worker
            finally:
                _job = None
        yield _results(results)
    finally:
        with _deaf_to_ctrl_c():  # a second Ctrl-C cutting this short would leave the workers waiting for work
            pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def _deaf_to_ctrl_c() -> Iterator[None]:
    """Ctrl-C ignored inside (where this thread may set signal handlers: the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _results(results: Iterator[R]) -> Iterator[R]:
    try:
        yield from results
    except BrokenProcessPool:
        raise RunFailed(
            "a worker process died (killed by a signal: out of memory, or a crash it printed above): what was "
            "finished is kept; run the same command again to resume, with eval.processes=1 to run in one process"
        ) from None
