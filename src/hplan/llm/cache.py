"""The persistent LLM response cache: one SQLite file that many processes and threads can share.

Each paid answer is written, synced, as it arrives (the first answer to a request stays), so an interrupted
run loses nothing and a rerun replays it at no cost. A request is claimed before it is asked: a second
process (or task) asking the same request at the same moment waits for the first one's answer instead of
paying for it again, and takes the claim over when its owner died. A free answer (the offline learner's:
computing it again costs nothing) is neither claimed nor counted as a payment, and is held back to be
written in batches (`put(..., later=True)`, then `flush`, which the pipeline calls before it writes the
records that used them). The same key names a request to the loopback server,
which can serve a recorded cache to anyone.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from hplan.connections import ProcessConnection
from hplan.errors import HplanError, UsageError
from hplan.llm.backends import Claim, Completion, Request

_SCHEMA = (
    """
CREATE TABLE IF NOT EXISTS responses (
    key TEXT PRIMARY KEY,
    model TEXT NOT NULL,
    texts TEXT NOT NULL,
    prompt_tokens INTEGER NOT NULL,
    completion_tokens INTEGER NOT NULL,
    cost_usd REAL NOT NULL,
    paid INTEGER NOT NULL DEFAULT 1,  -- how often this request was answered (more than 1: paid twice)
    messages TEXT  -- the request's messages, JSON [[role, [paragraph id, ...]], ...] (NULL: not recorded)
)
""",
    """
CREATE TABLE IF NOT EXISTS paragraphs (  -- each paragraph of the messages once, as its lines
    id INTEGER PRIMARY KEY,
    digest BLOB NOT NULL UNIQUE,  -- the blake2b-128 of its text
    lines TEXT NOT NULL  -- JSON [line id, ...]
)
""",
    """
CREATE TABLE IF NOT EXISTS lines (  -- each line of the paragraphs once
    id INTEGER PRIMARY KEY,
    text TEXT NOT NULL UNIQUE
)
""",
    """
CREATE TABLE IF NOT EXISTS claims (  -- requests being asked right now, and by whom
    key TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    since REAL NOT NULL  -- when it was claimed (seconds since the epoch)
)
""",
)
# Messages are stored as their paragraphs ("\n\n"-separated) and the paragraphs as their lines, each once: a
# role's text and its retrieved examples repeat in every call of an episode, and a query repeats the lines of
# the last one (the task, what is known and seen, the sub-goals so far), so a call adds a few bytes.
PARAGRAPH = "\n\n"
# A claim older than this is taken over even when its owner cannot be seen to have died (another host): no
# call with its retries takes that long.
CLAIM_TIMEOUT_S = 1800.0
# How many values one `IN (...)` query binds: few queries, under SQLite's bound on parameters (32766 since 3.32).
_IN_CHUNK = 30000
FLUSH_EVERY = 1000  # free answers held back at most before they are written


@dataclass(frozen=True)
class Exchange:
    """A recorded request: its messages (None where the cache holds only the answer) and its answers."""

    messages: tuple[tuple[str, str], ...] | None
    texts: list[str]


@dataclass(frozen=True)
class Recorded:
    """Recorded requests as the cache stores them (`ResponseCache.recorded`): by key, the messages as
    [[role, [paragraph id, ...]], ...] (None where not recorded) and the answers; each paragraph's line ids; each
    line."""

    calls: dict[str, tuple[list[list[Any]] | None, list[str]]]
    paragraphs: dict[int, list[int]]
    lines: dict[int, str]


class CacheLost(HplanError):
    """The cache file was deleted or replaced under a running process: what it writes would be lost."""


@lru_cache(maxsize=256)  # a request is looked up, then recorded, then replied: its key is computed once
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
    since replaying one sample would hide the sampling. `readonly` opens a recorded cache only to read it
    (the loopback server's), never changing the file."""

    def __init__(self, path: str | Path, cache_sampled: bool = False, readonly: bool = False):
        self.path = Path(path)
        self.cache_sampled = cache_sampled
        self._lock = threading.Lock()
        self._host = socket.gethostname()
        self._later: dict[str, tuple[tuple, tuple]] = {}  # free answers not yet written: (messages, row)
        try:
            self._conn = ProcessConnection(self._connect_readonly if readonly else self._connect)
        except sqlite3.DatabaseError as error:
            raise self._unreadable(error) from None
        self._identity = _identity(self.path)
        self._ids: dict[tuple[str, str], int] = {}  # the ids of the paragraphs and lines committed, by their text

    @property
    def _db(self) -> sqlite3.Connection:
        return self._conn.db  # this process's own (a forked worker opens one)

    @property
    def _me(self) -> tuple[str, int]:
        """Who holds the claims this object takes: this host and process."""
        return self._host, os.getpid()

    def _connect(self) -> sqlite3.Connection:
        """The cache opened to read and write (created when missing), or a clear error for a path that cannot
        be one: a directory, a read-only file or folder, an unwritable place."""
        if self.path.is_dir():
            raise UsageError(f"{self.path} is a directory, not an LLM response cache: set llm.cache_path to a file")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise UsageError(
                f"cannot create {self.path.parent} ({error.strerror}): set llm.cache_path elsewhere"
            ) from None
        writable = os.access(self.path.parent, os.W_OK) and (not self.path.exists() or os.access(self.path, os.W_OK))
        if not writable:  # checked now, or the run would fail at its first answer
            raise UsageError(
                f"{self.path}: the LLM response cache is read-only: make it (and its folder) writable, or set "
                "llm.cache_path to a writable file"
            )
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        db.execute("PRAGMA busy_timeout = 60000")
        db.execute("PRAGMA journal_mode = WAL")
        for table in _SCHEMA:
            db.execute(table)
        if "messages" not in _columns(db):  # a cache made before hplan stored the messages
            db.execute("ALTER TABLE responses ADD COLUMN messages TEXT")
        return db

    def _connect_readonly(self) -> sqlite3.Connection:
        """The recorded cache opened read-only; an empty file or another database is refused untouched."""
        if not self.path.is_file() or self.path.stat().st_size == 0:
            raise UsageError(
                f"{self.path}: not a recorded response cache (empty, or not a file): record one with a run that "
                "sets llm.cache_path"
            )
        db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False)
        if db.execute("SELECT 1 FROM sqlite_master WHERE name = 'responses'").fetchone() is None:
            db.close()
            raise UsageError(f"{self.path} is an SQLite file but not an LLM response cache: name one a run recorded")
        return db

    def cacheable(self, request: Request) -> bool:
        """Whether this cache stores and serves `request`."""
        return request.temperature == 0 or self.cache_sampled

    def get(self, request: Request) -> Completion | None:
        """The recorded completion of `request` (marked cached), or None."""
        if not self.cacheable(request):
            return None
        with self._guard():
            return self._recorded(request_key(request))

    def _recorded(self, key: str) -> Completion | None:
        if (held := self._later.get(key)) is not None:
            _, (_, texts, prompt_tokens, completion_tokens, cost_usd) = held
            return Completion(json.loads(texts), prompt_tokens, completion_tokens, cost_usd, cached=True)
        row = self._db.execute(
            "SELECT texts, prompt_tokens, completion_tokens, cost_usd FROM responses WHERE key = ?", (key,)
        ).fetchone()
        return None if row is None else Completion(json.loads(row[0]), row[1], row[2], row[3], cached=True)

    def claim(self, request: Request) -> Completion | Claim:
        """The recorded completion of `request`, else the right to ask it: OURS when this process now holds
        its claim (a dead owner's, or one older than CLAIM_TIMEOUT_S, is taken over), BUSY while a live one
        holds it."""
        if (hit := self.get(request)) is not None:
            return hit
        key = request_key(request)
        with self._transaction(durable=False):
            if (hit := self._recorded(key)) is not None:  # answered since the look above
                return hit
            owner = self._db.execute("SELECT host, pid, since FROM claims WHERE key = ?", (key,)).fetchone()
            if owner is not None and _alive(*owner):
                return Claim.BUSY
            self._db.execute("INSERT OR REPLACE INTO claims VALUES (?, ?, ?, ?)", (key, *self._me, time.time()))
        return Claim.OURS

    def release(self, request: Request) -> None:
        """Give up this process's claim on `request` (its call failed): the next asker takes it."""
        with self._transaction(durable=False):
            self._db.execute(
                "DELETE FROM claims WHERE key = ? AND host = ? AND pid = ?", (request_key(request), *self._me)
            )

    def put(self, request: Request, completion: Completion, later: bool = False) -> None:
        """Record `completion` and drop the request's claim, unless the request is uncacheable; a request
        recorded already keeps its first answer and counts one more payment. `later`: a free answer, held
        back until `flush` (or FLUSH_EVERY of them) and never counted as a payment."""
        if not self.cacheable(request):
            return
        key = request_key(request)
        row = (
            request.model,
            json.dumps(completion.texts, ensure_ascii=False, allow_nan=False),
            completion.prompt_tokens,
            completion.completion_tokens,
            completion.cost_usd,
        )
        if later:
            with self._lock:
                self._later[key] = (request.messages, row)
            if len(self._later) >= FLUSH_EVERY:
                self.flush()
            return
        with self._transaction():
            ids = self._write_later()
            self._insert(key, request.messages, row, paid=True, new=ids)
            self._db.execute("DELETE FROM claims WHERE key = ?", (key,))
        self._ids |= ids

    def _insert(self, key: str, messages: tuple[tuple[str, str], ...], row: tuple, paid: bool, new: dict) -> None:
        """One answer recorded (in the caller's transaction), counted as one more payment when `paid`; the
        message ids it stores go into `new`, to remember once the transaction commits."""
        refs = self._store_messages(messages, new)
        self._db.execute(
            "INSERT INTO responses (key, model, texts, prompt_tokens, completion_tokens, cost_usd, paid, "
            "messages) VALUES (?, ?, ?, ?, ?, ?, 1, ?) ON CONFLICT(key) DO UPDATE SET "
            f"{'paid = paid + 1, ' if paid else ''}messages = coalesce(messages, excluded.messages)",
            (key, *row, refs),
        )

    def _store_messages(self, messages: tuple[tuple[str, str], ...], new: dict) -> str:
        """`messages` as the JSON of their paragraph ids, storing the paragraphs and lines not stored yet (in
        the caller's transaction); the ids it stores go into `new` (those stored earlier in the transaction,
        remembered once it commits)."""

        def line_id(text: str) -> int:
            if (found := self._ids.get(("line", text), new.get(("line", text)))) is None:
                self._db.execute("INSERT OR IGNORE INTO lines (text) VALUES (?)", (text,))
                found = self._db.execute("SELECT id FROM lines WHERE text = ?", (text,)).fetchone()[0]
                new[("line", text)] = found
            return found

        def paragraph_id(text: str) -> int:
            if (found := self._ids.get(("paragraph", text), new.get(("paragraph", text)))) is None:
                digest = hashlib.blake2b(text.encode(), digest_size=16).digest()
                lines = json.dumps([line_id(line) for line in text.split("\n")], separators=(",", ":"))
                self._db.execute("INSERT OR IGNORE INTO paragraphs (digest, lines) VALUES (?, ?)", (digest, lines))
                found = self._db.execute("SELECT id FROM paragraphs WHERE digest = ?", (digest,)).fetchone()[0]
                new[("paragraph", text)] = found
            return found

        refs = [[role, [paragraph_id(p) for p in content.split(PARAGRAPH)]] for role, content in messages]
        return json.dumps(refs, separators=(",", ":"))

    def recorded(self, keys: Iterable[str]) -> Recorded:
        """The recorded requests named by `keys` (a key not recorded is left out) as the cache stores them: their
        answers, their messages as paragraph ids where this hplan stored them (a cache made before it did holds
        answers only), those paragraphs as line ids, and those lines."""
        self.flush()
        with self._guard():
            with_messages = "messages" in _columns(self._db)
            column = "messages" if with_messages else "NULL"
            rows = self._rows(f"SELECT key, texts, {column} FROM responses WHERE key IN", keys)
            answers = _loads([texts for _, texts, _ in rows])
            refs = _loads([messages or "null" for _, _, messages in rows])
            calls = {key: (messages, texts) for (key, _, _), texts, messages in zip(rows, answers, refs, strict=True)}
            paragraph_ids = {i for messages, _ in calls.values() for _, ids in messages or () for i in ids}
            rows = self._rows("SELECT id, lines FROM paragraphs WHERE id IN", paragraph_ids)
            paragraphs = dict(zip((i for i, _ in rows), _loads([lines for _, lines in rows]), strict=True))
            line_ids = {i for ids in paragraphs.values() for i in ids}
            lines = dict(self._rows("SELECT id, text FROM lines WHERE id IN", line_ids))
        return Recorded(calls, paragraphs, lines)

    def exchanges(self, keys: Iterable[str]) -> dict[str, Exchange]:
        """The recorded requests named by `keys` (a key not recorded is left out), their messages as text."""
        found = self.recorded(keys)
        text = {i: "\n".join(found.lines[j] for j in ids) for i, ids in found.paragraphs.items()}
        return {
            key: Exchange(
                None if refs is None else tuple((role, PARAGRAPH.join(text[i] for i in ids)) for role, ids in refs),
                answers,
            )
            for key, (refs, answers) in found.calls.items()
        }

    def _rows(self, select: str, values: Iterable[Any]) -> list[tuple]:
        """`select ... IN (values)`, in chunks that SQLite's parameter limit allows."""
        values, rows = list(values), []
        for start in range(0, len(values), _IN_CHUNK):
            chunk = values[start : start + _IN_CHUNK]
            rows += self._db.execute(f"{select} ({','.join('?' * len(chunk))})", chunk).fetchall()
        return rows

    def flush(self) -> None:
        """Write the free answers held back, in one transaction."""
        if self._later:
            with self._transaction():
                ids = self._write_later()
            self._ids |= ids

    def _write_later(self) -> dict:
        """The free answers held back, recorded (in the caller's transaction); their new message ids."""
        ids: dict = {}
        for key, (messages, row) in self._later.items():
            self._insert(key, messages, row, paid=False, new=ids)
        self._later.clear()
        return ids

    def answers(self) -> dict[str, list[str]]:
        """Every recorded request key and its texts: what the loopback server replays."""
        self.flush()
        with self._guard():
            rows = self._db.execute("SELECT key, texts FROM responses").fetchall()
        return {key: json.loads(texts) for key, texts in rows}

    def paid_twice(self) -> int:
        """How many recorded requests were answered more than once (0 when no call was paid twice)."""
        self.flush()
        with self._guard():
            return self._db.execute("SELECT COUNT(*) FROM responses WHERE paid > 1").fetchone()[0]

    def __len__(self) -> int:
        self.flush()
        with self._guard():
            return self._db.execute("SELECT COUNT(*) FROM responses").fetchone()[0]

    def close(self) -> None:
        """Close the database connection."""
        self.flush()
        with self._lock:
            self._db.close()

    @contextmanager
    def _transaction(self, durable: bool = True) -> Iterator[None]:
        """One write transaction, committed only while the path still names the file this cache opened, and
        synced to disk when `durable` (an answer; a claim lost to a power cut costs nothing, so claiming
        costs no sync)."""
        with self._guard():
            self._db.execute(f"PRAGMA synchronous = {'FULL' if durable else 'NORMAL'}")
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield
                self._check_file()
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    @contextmanager
    def _guard(self) -> Iterator[None]:
        """Serialise this object's use of its connection, and turn a damaged file into a clear error."""
        with self._lock:
            try:
                yield
            except sqlite3.DatabaseError as error:
                self._check_file()  # a file replaced under the connection fails in odd ways: say what happened
                if isinstance(error, sqlite3.OperationalError):
                    raise
                raise self._unreadable(error) from None

    def _check_file(self) -> None:
        """Stop once the path no longer names the file this cache opened: a cache deleted or replaced under a
        run would take every later answer with it."""
        if _identity(self.path) != self._identity:
            raise CacheLost(
                f"{self.path} was deleted or replaced while this run wrote to it: the answers recorded there "
                "are gone, and this run stops so that no more are lost (its finished records are kept); run "
                "the same command again to resume with a new cache"
            )

    def _unreadable(self, error: sqlite3.DatabaseError) -> UsageError:
        return UsageError(
            f"{self.path}: not a usable LLM response cache ({error}): move it aside, or set llm.cache_path to "
            "another file, to start a new cache"
        )


def _loads(texts: list[str]) -> list[Any]:
    """Many JSON texts decoded in one call (much faster than one call each)."""
    return json.loads(f"[{','.join(texts)}]")


def _columns(db: sqlite3.Connection) -> set[str]:
    return {row[1] for row in db.execute("PRAGMA table_info(responses)")}


def _identity(path: Path) -> tuple[int, int] | None:
    """The device and inode `path` names now (None once it is gone)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


def _alive(host: str, pid: int, since: float) -> bool:
    """Whether a claim's owner may still answer it: a process of this host that still runs, or one elsewhere
    (which cannot be checked) for CLAIM_TIMEOUT_S."""
    if time.time() - since > CLAIM_TIMEOUT_S:
        return False
    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it runs, under another user
        return True
    return True
