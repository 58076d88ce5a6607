"""SQLite connections that never cross a fork.

The caches (the LLM response cache, the encoder's vector store) are files many processes share, and an
offline run's worker processes are forked from the run (`hplan.stages.workers`). SQLite forbids using a
connection in a process forked after it was opened, so each process opens its own on first use. The one a
child inherits is kept, never used and never closed, for the child's lifetime: closing it would release the
locks the child holds on the file through its own connection (POSIX locks belong to the process, not to
the descriptor).
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Callable


class ProcessConnection:
    """A connection that `connect` opens, one per process: `db` is this process's."""

    def __init__(self, connect: Callable[[], sqlite3.Connection]):
        self._connect = connect
        self._pid = os.getpid()
        self._db = connect()
        self._inherited: list[sqlite3.Connection] = []

    @property
    def db(self) -> sqlite3.Connection:
        if self._pid != os.getpid():
            self._inherited.append(self._db)
            self._db, self._pid = self._connect(), os.getpid()
        return self._db
