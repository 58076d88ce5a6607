"""Run folders and their files: JSONL artifacts with a header record, JSON summaries.

A run folder is assembled under a temporary name beside its final place and renamed into place at the end,
so a stopped or failed run never leaves a half-written folder, and an existing run is never overwritten
unless asked (then the old one is swapped out whole).

A JSONL artifact (the pool, the collected rollouts, the hindsight pool, an eval's episodes) is written whole
(`write_jsonl`) or appended record by record by one process at a time (`JsonlLog`); either way its header
says how many records the finished artifact holds. `read_jsonl` refuses one that falls short (a stopped
stage) with the command that completes it, and names a damaged line with `hplan repair`, which keeps every
good record and puts the original beside them.
"""

from __future__ import annotations

import fcntl
import itertools
import json
import os
import re
import shutil
import socket
import subprocess
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from omegaconf import DictConfig, OmegaConf

from hplan import __version__
from hplan.config import PROJECT_ROOT, config_hash
from hplan.errors import HplanWarning, UsageError
from hplan.files import umask, write_atomic
from hplan.records import Header, check_version


def _git(*args: str) -> str | None:
    """What `git <args>` prints in the project's checkout; None outside one (hplan installed from a wheel)."""
    if PROJECT_ROOT is None:
        return None
    try:
        # --no-optional-locks: `git status` would refresh the checkout's index under index.lock, and a user's
        # git command at that moment would fail on the lock
        out = subprocess.run(
            ["git", "--no-optional-locks", "-C", str(PROJECT_ROOT), *args], capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def git_commit() -> str:
    """The project's commit, or "unknown" outside a git checkout."""
    return (_git("rev-parse", "--short", "HEAD") or "").strip() or "unknown"


def git_dirty() -> bool | None:
    """Whether the project's git tree has uncommitted changes (None outside a git checkout)."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return None if status is None else bool(status.strip())


def header(stage: str, cfg: DictConfig, **extra: Any) -> dict[str, Any]:
    """The first record of every JSONL artifact (hplan.records.Header): what made it, so runs with other
    configs never mix. It keeps the hashed config itself, so that a refusal names the keys that differ."""
    return Header(
        stage=stage,
        config_hash=config_hash(cfg),
        config=OmegaConf.to_container(cfg, resolve=True),
        git_commit=git_commit(),
        hplan_version=__version__,
        **extra,
    ).to_dict()


def _flat(node: Any, prefix: str = "") -> dict[str, Any]:
    """A config as dotted keys: {"planner": {"width": 2}} is {"planner.width": 2}."""
    if not isinstance(node, dict) or not node:
        return {prefix: node}
    return {k: v for key, value in node.items() for k, v in _flat(value, f"{prefix}.{key}" if prefix else key).items()}


def differences(old: dict[str, Any], new: dict[str, Any], most: int = 6) -> str:
    """The keys two configs disagree on, each as `key: old → new` (`—` where one has no such key), at most
    `most` of them and how many more."""
    a, b = _flat(old), _flat(new)
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k, _NONE) != b.get(k, _NONE))
    text = ", ".join(f"{k}: {_shown(a.get(k, _NONE))} → {_shown(b.get(k, _NONE))}" for k in keys[:most])
    return text + (f" and {len(keys) - most} more" if len(keys) > most else "")


_NONE = object()  # a key one config has and the other lacks


def mismatch(path: Path, old: dict[str, Any], head: dict[str, Any], fix: str) -> UsageError:
    """The refusal of an artifact whose header `old` is of another config than `head`: the keys that differ,
    then `fix` (a header from before hplan kept its config has only its hash to show)."""
    if "config" not in old:
        return UsageError(
            f"{path} was made with another config (hash {old.get('config_hash')} vs {head['config_hash']}): "
            "choose another output path, or move that file aside"
        )
    return UsageError(
        f"{path} was made with another config ({differences(old['config'], head['config'])}; its value → "
        f"this run's): {fix}"
    )


def _shown(value: Any) -> str:
    """A config value as an override writes it (null, true, [1, 2]); — for a missing key."""
    if value is _NONE:
        return "—"
    return json.dumps(value) if value is None or isinstance(value, bool | list) else str(value)


def dumps(record: dict[str, Any]) -> str:
    return json.dumps(record, sort_keys=True, ensure_ascii=False, allow_nan=False)


def write_json(path: Path, payload: Any) -> None:
    """Replace `path` atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(payload, indent=2, sort_keys=True, allow_nan=False) + "\n")


def read_json(path: Path, make: str) -> dict[str, Any]:
    """A JSON summary (metrics.json, manifest.json); a missing, damaged or newer-schema one is refused, naming
    the command (`make`) that writes it."""
    try:
        payload = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path} is missing: run `{make}` first") from None
    except (OSError, ValueError) as exc:
        raise UsageError(f"{path} cannot be read as JSON ({exc}): run `{make}` again") from None
    if not isinstance(payload, dict):
        raise UsageError(f"{path} is not an hplan summary (not a JSON object): run `{make}` again")
    check_version(payload, path)
    return payload


def write_jsonl(path: Path, records: list[dict[str, Any]], key: str = "episode_id") -> None:
    """Write a whole artifact at once (inside a run folder); its header, the first record, gets the count of
    records by `key` that it holds, as every JSONL artifact's does."""
    head, *rest = records
    with path.open("w") as f:
        for record in (_counted(head, len({r[key] for r in rest}), key), *rest):
            f.write(dumps(record) + "\n")


def _counted(head: dict[str, Any], expected: int, key: str) -> dict[str, Any]:
    """`head` saying how many distinct records (by `key`) the finished artifact holds: what readers check."""
    return {**head, "expected": expected, "key": key}


def _record(line: bytes) -> dict[str, Any] | None:
    """The record a line holds, or None for a damaged or torn one."""
    try:
        record = json.loads(line)
    except ValueError:  # also undecodable bytes
        return None
    return record if isinstance(record, dict) else None


def _scan(path: Path) -> tuple[list[dict[str, Any]], int, bytes]:
    """The records of a JSONL file's whole lines, the byte offset where they end, and its unterminated last
    line (b"" when the file ends with a newline). A damaged whole line is refused with its number and the
    command that keeps every good record."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UsageError(f"{path} does not exist: run the stage that writes it first") from None
    except OSError as exc:
        raise UsageError(f"cannot read {path} ({exc.strerror}): point the stage at a readable file") from None
    *lines, tail = data.split(b"\n")
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        record = _record(line)
        if record is None:
            raise UsageError(
                f"{path}: line {number} is damaged (not a JSON record): run `hplan repair {path}` to keep every "
                "good record (the original is kept beside it), then the same stage again"
            )
        records.append(record)
    return records, len(data) - len(tail), tail


def read_jsonl(path: Path, make: str | None = None) -> list[dict[str, Any]]:
    """The records of a finished JSONL artifact, header first. One still being written, or stopped short of the
    count its header expects, is refused with the command that completes it (`make`, else its stage's)."""
    records, _, tail = _scan(path)
    if (last := _record(tail)) is not None:
        records.append(last)  # whole, only its newline is missing
    for record in records:
        check_version(record, path)
    head = records[0] if records else {}
    command = make or (f"hplan {head['stage']}" if "stage" in head else "the stage that writes it")
    if head.get("kind") != "header":
        raise UsageError(f"{path} has no header record (empty, or not hplan's): run `{command}` to write it")
    have, expected = len({r.get(head.get("key")) for r in records[1:]}), head.get("expected")
    if expected is None or have < expected:
        raise UsageError(
            f"{path} is incomplete ({have} of {'?' if expected is None else expected} records): run `{command}` "
            "again with the same options and overrides to complete it"
        )
    return records


def repair_jsonl(path: Path) -> tuple[int, list[int], Path | None]:
    """Keep the good records of a damaged JSONL artifact: the original moves aside (never lost) and the whole
    records take its place. Returns how many were kept, the numbers of the lines dropped, and where the
    original went (None when nothing was damaged and the file is left as it was)."""
    if not path.is_file():
        raise UsageError(f"{path} is not a file: name a JSONL artifact (a pool, rollouts.jsonl, episodes.jsonl)")
    _lock(path)  # not while a run appends to it
    lines = path.read_bytes().split(b"\n")
    good, dropped = [], []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        if _record(line) is None:
            dropped.append(number)
        else:
            good.append(line)
    if not good or _record(good[0]).get("kind") != "header":
        raise UsageError(f"{path}: its header line is damaged, so nothing says what made it: move it aside and rerun")
    if not dropped:
        return len(good) - 1, [], None
    aside = free_name(path, ".damaged")
    shutil.copy2(path, aside)
    write_atomic(path, b"".join(line + b"\n" for line in good))
    return len(good) - 1, dropped, aside


def free_name(path: Path, suffix: str) -> Path:
    """The first name beside `path` not taken of `<name><suffix>`, `<name><suffix>1`, `<name><suffix>2`, ...:
    where an original is put aside, never over another."""
    names = (path.with_name(f"{path.name}{suffix}{n or ''}") for n in itertools.count())
    return next(name for name in names if not name.exists())


def is_set_aside(folder: Path) -> bool:
    """Whether `folder` is an earlier run set aside (`set_aside`, `run_folder`): kept, but no longer a run."""
    return re.fullmatch(r".+\.old\d*", folder.name) is not None


def set_aside(folder: Path, log: Path) -> Path:
    """Move a run folder to a free name beside it (`<name>.old`, `.old1`, ...), never deleting it, and return
    where it went; refused while another process writes its log (`log`, inside it)."""
    log = log.resolve()  # the lock's key, before the folder moves
    _lock(log)
    aside = free_name(folder, ".old")
    os.replace(folder, aside)
    _unlock(log)
    return aside


def refuse_existing(final: Path, overwrite: bool) -> None:
    """Refuse to replace an existing run folder unless `overwrite`: a stage calls it before its work, too, so
    that a run which would be refused at the end is refused before it starts."""
    if final.exists() and not overwrite:
        raise UsageError(f"{final} exists already: pass --name to make another run, or --overwrite to replace it")


@contextmanager
def run_folder(final: Path, cfg: DictConfig, overwrite: bool = False):
    """Yield a temporary folder to fill; on success it becomes `final` (with the resolved config beside), and an
    earlier `final` (replaced with `overwrite`) is set aside whole beside it (`<name>.old`, `.old1`, ...)."""
    refuse_existing(final, overwrite)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.tmp"))
        tmp.chmod(0o777 & ~umask())  # a run folder as any new folder (0755 for umask 022), not mkdtemp's 0700
    except OSError as exc:
        raise UsageError(f"cannot write under {final.parent} ({exc.strerror}): choose a writable runs_dir") from None
    try:
        (tmp / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
        yield tmp
        if final.exists():
            os.replace(final, free_name(final, ".old"))  # the earlier run is set aside whole, never deleted
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


# The artifact locks this process holds, each until it exits: a lock that lived only as long as its log object
# could outlive it in a traceback or vanish with a stray reference, and a process writes one artifact at a time.
_HELD: dict[Path, IO[str]] = {}


def _lock(path: Path) -> None:
    """Take the lock of the artifact at `path` (the file `.<name>.lock` beside it) for the rest of this process,
    or refuse: two processes appending to one artifact would record every item twice."""
    key = path.resolve()
    if key in _HELD:
        return
    lock = path.with_name(f".{path.name}.lock").open("a+")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        owner = lock.read().strip() or "another process"
        lock.close()
        raise UsageError(
            f"{path} is being written by another hplan run ({owner}): wait for it to finish (one run at a time "
            "per output; the shards of an eval, eval.shard=i, have outputs of their own)"
        ) from None
    lock.truncate(0)
    lock.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    lock.flush()
    _HELD[key] = lock


def _unlock(path: Path) -> None:
    """Let go of the lock `_lock(path)` took (for a log set aside or removed before this process ends)."""
    lock = _HELD.pop(path.resolve(), None)
    if lock is not None:
        lock.close()


class JsonlLog:
    """An append-only JSONL artifact that a stopped run resumes: a header, then one record per line, each
    written whole and fsynced. The header says how many distinct records (by `key`) the finished artifact
    holds, so that readers tell a finished artifact from a stopped one. One process writes it at a time.

    On reopening, a header from another config is refused (naming the keys that differ, and then `fix`), a
    last record that lost its newline gets it back, a torn last line (a crash mid-write) is dropped with a
    warning, and the expected count is updated.

    Used as a context manager, a log this process created is removed again, with its lock and the folders made
    for it, when the block fails before its first record: a run that could not start leaves nothing behind."""

    def __init__(
        self,
        path: Path,
        head: dict[str, Any],
        expected: int,
        key: str = "episode_id",
        fix: str = "choose another output path, or move that file aside",
    ):
        self.path = path
        self.key = key
        self.fix = fix
        # what this log creates: the topmost of its folders that is missing, else the file itself (None: it exists)
        missing = [p for p in (path, *path.parents) if not p.exists()]
        self._made = missing[-1] if missing else None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            _lock(path)
            self.records = self._open(_counted(head, expected, key))
        except OSError as exc:
            raise UsageError(f"cannot write {path} ({exc.strerror}): choose a writable runs_dir or path") from None
        self.done = {r[key] for r in self.records}

    def __enter__(self) -> JsonlLog:
        return self

    def __exit__(self, kind: type[BaseException] | None, *_: object) -> None:
        if kind is None or self._made is None or self.records:
            return
        _unlock(self.path)
        self.path.unlink(missing_ok=True)
        self.path.with_name(f".{self.path.name}.lock").unlink(missing_ok=True)
        folder = self.path.parent
        while folder != self._made.parent:  # only the folders it made, and only while empty (a shard beside
            try:  # may have made its own in one of them meanwhile)
                folder.rmdir()
            except OSError:
                break
            folder = folder.parent

    def _open(self, head: dict[str, Any]) -> list[dict[str, Any]]:
        """The records an earlier run left (none for a new log), with the file made ready to append to."""
        records, end, tail = _scan(self.path) if self.path.exists() else ([], 0, b"")
        if tail and (last := _record(tail)) is not None:  # a whole record that lost its newline
            records.append(last)
            with self.path.open("ab") as f:
                f.write(b"\n")
        elif tail:
            os.truncate(self.path, end)  # before the warning, which `-W error` makes an exception
            warnings.warn(
                f"{self.path}: dropped a torn last line (the run was stopped mid-write)", HplanWarning, stacklevel=3
            )
        if not records:  # new, or stopped before its header was written
            write_atomic(self.path, dumps(head) + "\n")
            return []
        for record in records:
            check_version(record, self.path)
        old = records[0]
        if old.get("kind") != "header":
            raise UsageError(f"{self.path} is not an hplan artifact (no header): choose another path or move it aside")
        if old.get("config_hash") != head["config_hash"]:
            raise mismatch(self.path, old, head, self.fix)
        counted = _counted(old, head["expected"], head["key"])
        if counted != old:
            write_atomic(self.path, "".join(dumps(r) + "\n" for r in [counted, *records[1:]]))
        return records[1:]

    def append(self, *records: dict[str, Any]) -> None:
        """Append `records` in one write, flushed to disk: after a crash a group is whole or torn (dropped)."""
        with self.path.open("ab") as f:
            f.write("".join(dumps(r) + "\n" for r in records).encode())
            f.flush()
            os.fsync(f.fileno())
        self.records.extend(records)
        self.done.update(r[self.key] for r in records)
