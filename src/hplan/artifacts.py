"""Run folders and their files: JSONL with a header record, JSON summaries, all written atomically.

A run folder is assembled under a temporary name beside its final place and renamed into place at the end,
so a stopped or failed run never leaves a half-written folder, and an existing run is never overwritten
unless asked (then the old one is swapped out whole).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from hplan import __version__
from hplan.config import PROJECT_ROOT, config_hash
from hplan.errors import UsageError


def git_commit() -> str:
    """The project's commit, or "unknown" outside a git checkout."""
    try:
        out = subprocess.run(
            ["git", "-C", str(PROJECT_ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def header(stage: str, cfg: DictConfig, **extra: Any) -> dict[str, Any]:
    """The first record of every JSONL artifact: what made it, so runs with other configs never mix."""
    return {
        "kind": "header",
        "stage": stage,
        "config_hash": config_hash(cfg),
        "git_commit": git_commit(),
        "hplan_version": __version__,
        **extra,
    }


def dumps(record: dict[str, Any]) -> str:
    return json.dumps(record, sort_keys=True, ensure_ascii=False, allow_nan=False)


def write_json(path: Path, payload: Any) -> None:
    """Replace `path` atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)


def write_jsonl(path: Path, records: Iterable[dict[str, Any]]) -> None:
    with path.open("w") as f:
        for record in records:
            f.write(dumps(record) + "\n")


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    try:
        with path.open() as f:
            return [json.loads(line) for line in f if line.strip()]
    except FileNotFoundError:
        raise UsageError(f"{path} does not exist: run the stage that writes it first") from None
    except ValueError as exc:
        raise UsageError(f"{path} is not valid JSONL ({exc}): rerun the stage that wrote it") from None


@contextmanager
def run_folder(final: Path, cfg: DictConfig, overwrite: bool = False):
    """Yield a temporary folder to fill; on success it becomes `final` (with the resolved config beside)."""
    if final.exists() and not overwrite:
        raise UsageError(f"{final} exists already: pass --name to make another run, or --overwrite to replace it")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.tmp"))
    except OSError as exc:
        raise UsageError(f"cannot write under {final.parent} ({exc.strerror}): choose a writable runs_dir") from None
    try:
        (tmp / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
        yield tmp
        if final.exists():
            old = final.with_name(f".{final.name}.old{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


class JsonlLog:
    """An append-only JSONL artifact that a stopped run resumes: header first, then one record per line,
    each written whole and flushed. On reopening, a header from another config is refused, and a torn last
    line (a crash mid-write) is dropped with a warning."""

    def __init__(self, path: Path, head: dict[str, Any], key: str = "episode_id"):
        self.path = path
        self.key = key
        self.records: list[dict[str, Any]] = []
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.exists():
                self._resume(head)
            else:
                with path.open("w") as f:
                    f.write(dumps(head) + "\n")
        except OSError as exc:
            raise UsageError(f"cannot write {path} ({exc.strerror}): choose a writable runs_dir or path") from None
        self.done = {r[key] for r in self.records}

    def _resume(self, head: dict[str, Any]) -> None:
        lines = self.path.read_text().split("\n")
        good: list[str] = []
        for i, line in enumerate(lines):
            if not line:
                continue
            try:
                record = json.loads(line)
            except ValueError:
                if i >= len(lines) - 2:  # only the last line can be torn
                    warnings.warn(
                        f"{self.path}: dropped a torn last line (the run was stopped mid-write)", stacklevel=2
                    )
                    fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.")
                    with os.fdopen(fd, "w") as f:
                        f.write("".join(x + "\n" for x in good))
                    os.replace(tmp, self.path)
                    break
                raise UsageError(
                    f"{self.path}: line {i + 1} is not JSON: delete the file to start the stage afresh"
                ) from None
            good.append(line)
            if i == 0:
                if record.get("config_hash") != head["config_hash"]:
                    raise UsageError(
                        f"{self.path} was made with another config (hash {record.get('config_hash')} vs "
                        f"{head['config_hash']}): use another output path or delete it"
                    )
            else:
                self.records.append(record)

    def append(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.records.append(record)
        self.done.add(record[self.key])
