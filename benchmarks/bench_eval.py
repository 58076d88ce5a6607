"""The offline loop (issue 11 §1), printed, not asserted, each command in its own process as a user types it:

- `make table3` from scratch: pool, collect, relabel, then the six evals (hindsight, no_adapter,
  no_hindsight on valid_seen and valid_unseen) and the table, in a fresh workspace [<= 5 min wall];
- the offline Hindsight Planner eval of valid_unseen with a cold LLM cache and a warm encoder cache (the same
  command again in that workspace, with a fresh response cache and run folder) [<= 25 s wall];
- with `--old COMMIT`: that commit's code (checked out with `git worktree` into a temporary folder) on the
  same eval in the same workspace, whether its episodes.jsonl is byte-identical to this code's, and how many
  episodes agree in every field both codes write (later schemas add fields).
  Without it, the figure recorded for the code before issue 11's speedups is printed beside.

    python benchmarks/bench_eval.py [--old eff3704] [--limit N]   (--limit: N episodes a split, a quick look)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# that commit's warm-encoder eval of valid_unseen, 2 cores, unloaded (measured in the session that made it;
# run with --old eff3704 to time it beside the new code instead)
RECORDED = ("eff3704", 119.0)
SPLITS = ("valid_seen", "valid_unseen")
PLANNERS = ("hindsight", "no_adapter", "no_hindsight")


def hplan(src: Path, work: Path, *args: str) -> float:
    """Seconds one `hplan` command of the code under `src` takes in the workspace `work` (the commit stamp
    pinned, so that two codes' files compare byte for byte)."""
    alfred = os.environ.get("HPLAN_ALFRED_ROOT", str(ROOT.parent / "shared" / "alfred"))
    env = {**os.environ, "PYTHONPATH": str(src), "HPLAN_HOME": str(work), "GIT_DIR": os.devnull,
           "HPLAN_ALFRED_ROOT": alfred}  # fmt: skip
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "hplan", *args], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"hplan {' '.join(args)} failed:\n{done.stderr[-2000:]}")
    return time.perf_counter() - t


def warm_eval(src: Path, work: Path, name: str, limit: list[str]) -> tuple[float, bytes]:
    """The hindsight eval of valid_unseen with a fresh response cache and run folder: wall s, episodes.jsonl."""
    runs = work / f"runs-{name}"
    seconds = hplan(src, work, "eval", "--split", "valid_unseen", *limit, f"runs_dir={runs}",
                    f"llm.cache_path={work}/llm-{name}.sqlite")  # fmt: skip
    (folder,) = (runs / "eval/offline/seed0").glob("hindsight-valid_unseen*")  # -first<N> with --limit
    return seconds, (folder / "episodes.jsonl").read_bytes()


def main(old: str | None, limit: int | None) -> None:
    src = ROOT / "src"
    cut = ["--limit", str(limit)] if limit else []
    with tempfile.TemporaryDirectory(prefix="bench-eval-") as tmp:
        work = Path(tmp) / "work"
        work.mkdir()
        stages = {stage: hplan(src, work, stage) for stage in ("pool", "collect", "relabel")}
        for planner in PLANNERS:
            for split in SPLITS:
                args = ("eval", "--split", split, *cut, f"planner={planner}")
                stages[f"eval {planner} {split}"] = hplan(src, work, *args)
        stages["tables"] = hplan(src, work, "tables", "--table", "table3", *(["--allow-subset"] if limit else []))
        total = sum(stages.values())
        print(f"make table3 from scratch (offline backend, {limit or 'all'} episodes a split): {total:.0f} s "
              f"[<= 300 s]: " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))  # fmt: skip
        new_s, new_records = warm_eval(src, work, "new", cut)
        what = f"offline hindsight eval of valid_unseen ({limit or 'all'} episodes), cold LLM cache, warm encoder"
        if old is None:
            print(f"{what}: {new_s:.1f} s [<= 25 s]; recorded before: {RECORDED[1]:.0f} s at {RECORDED[0]}")
            return
        tree = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), old], check=True,
                       capture_output=True)  # fmt: skip
        try:
            old_s, old_records = warm_eval(tree / "src", work, "old", cut)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=True)
        pairs = zip(old_records.splitlines()[1:], new_records.splitlines()[1:], strict=True)
        same = [agree(json.loads(a), json.loads(b)) for a, b in pairs]
        print(
            f"{what}: {new_s:.1f} s, {old} {old_s:.1f} s: {new_s / old_s:.2f}x [<= 25 s]; episodes.jsonl "
            f"byte-identical: {new_records == old_records}; episodes that agree in every field both codes write: "
            f"{sum(same)} of {len(same)}"
        )


def agree(old: Any, new: Any) -> bool:
    """Whether two records agree in every field both have (a later schema adds fields: a version, request keys)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return all(agree(old[k], new[k]) for k in old.keys() & new.keys())
    if isinstance(old, list) and isinstance(new, list):
        return len(old) == len(new) and all(agree(a, b) for a, b in zip(old, new, strict=True))
    return old == new


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", help="a commit to measure in the same run (e.g. eff3704)")
    parser.add_argument("--limit", type=int, help="episodes a split (default: all)")
    main(**vars(parser.parse_args()))
