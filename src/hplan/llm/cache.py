"""The persistent LLM response cache: one SQLite file that many processes and threads can share.

Each answer is written as it arrives (INSERT OR IGNORE: the first answer to a request stays), so an
interrupted run loses nothing and a rerun replays it at no cost. The same key names a request to the
loopback server, which can serve a recorded cache to anyone.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hplan.errors import UsageError
from hplan.llm.backends import Completion, Request

_SCHEMA = """
CREATE TABLE IF NOT EXISTS responses (
    key TEXT PRIMARY KEY,
    model TEXT NOT NULL,
    texts TEXT NOT NULL,
    prompt_tokens INTEGER NOT NULL,
    completion_tokens INTEGER NOT NULL,
    cost_usd REAL NOT NULL,
    paid INTEGER NOT NULL DEFAULT 1  -- how often this request was answered (more than 1: paid twice)
)
"""


def request_key(request: Request) -> str:
    """The sha256 of the request's canonical JSON. `openai/x` and `x` are one request on the wire (litellm
    sends both as `x`), so the prefix is dropped; the api_base is not part of a request."""
    payload = {
        "model": request.model.removeprefix("openai/"),
        "messages": [[role, content] for role, content in request.messages],
        "n": request.n,
        "temperature": float(request.temperature),
        "max_tokens": request.max_tokens,
        "stop": list(request.stop),
    }
    canonical = json.dumps(payload, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    return hashlib.sha256(canonical.encode()).hexdigest()


class ResponseCache:
    """Completions by request key. Sampled requests (temperature > 0) are left out unless `cache_sampled`,
    since replaying one sample would hide the sampling."""

    def __init__(self, path: str | Path, cache_sampled: bool = False):
        self.path = Path(path)
        self.cache_sampled = cache_sampled
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        with self._guard():
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA busy_timeout = 60000")
            self._db.execute("PRAGMA journal_mode = WAL")
            self._db.execute(_SCHEMA)

    def cacheable(self, request: Request) -> bool:
        """Whether this cache stores and serves `request`."""
        return request.temperature == 0 or self.cache_sampled

    def get(self, request: Request) -> Completion | None:
        """The recorded completion of `request` (marked cached), or None."""
        if not self.cacheable(request):
            return None
        with self._guard():
            row = self._db.execute(
                "SELECT texts, prompt_tokens, completion_tokens, cost_usd FROM responses WHERE key = ?",
                (request_key(request),),
            ).fetchone()
        if row is None:
            return None
        return Completion(json.loads(row[0]), row[1], row[2], row[3], cached=True)

    def put(self, request: Request, completion: Completion) -> None:
        """Record `completion` unless the request is uncacheable; a request recorded already keeps its first
        answer and counts one more payment."""
        if not self.cacheable(request):
            return
        with self._guard():
            self._db.execute(
                "INSERT INTO responses VALUES (?, ?, ?, ?, ?, ?, 1) ON CONFLICT(key) DO UPDATE SET paid = paid + 1",
                (
                    request_key(request),
                    request.model,
                    json.dumps(completion.texts, ensure_ascii=False, allow_nan=False),
                    completion.prompt_tokens,
                    completion.completion_tokens,
                    completion.cost_usd,
                ),
            )

    def answers(self) -> dict[str, list[str]]:
        """Every recorded request key and its texts: what the loopback server replays."""
        with self._guard():
            rows = self._db.execute("SELECT key, texts FROM responses").fetchall()
        return {key: json.loads(texts) for key, texts in rows}

    def paid_twice(self) -> int:
        """How many recorded requests were answered more than once (0 when no call was paid twice)."""
        with self._guard():
            return self._db.execute("SELECT COUNT(*) FROM responses WHERE paid > 1").fetchone()[0]

    def __len__(self) -> int:
        with self._guard():
            return self._db.execute("SELECT COUNT(*) FROM responses").fetchone()[0]

    def close(self) -> None:
        """Close the database connection."""
        with self._lock:
            self._db.close()

    @contextmanager
    def _guard(self) -> Iterator[None]:
        """Serialise this object's use of its connection, and turn a damaged file into a clear error."""
        with self._lock:
            try:
                yield
            except sqlite3.OperationalError:
                raise
            except sqlite3.DatabaseError as error:
                raise UsageError(
                    f"{self.path}: not a readable LLM response cache ({error}); delete the file to start afresh"
                ) from None
