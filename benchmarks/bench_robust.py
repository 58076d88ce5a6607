"""Benchmarks of the crash-safe pipeline (issue targets in brackets), printed, not asserted:

- the time overhead of crash-safe writing (each record appended whole and fsynced as it completes) on a
  500-episode offline eval, against the same run keeping its records in memory and writing them at the end
  [<= 5 %], both with a warm response cache, measured in one run;
- a 2-job joblib sweep (two shards, then `hplan merge`) against the same episodes in one eval.

Uses the project's default pool, collection and hindsight pool (made first when missing).
Run: `python benchmarks/bench_robust.py` (part of `make bench`).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hplan.artifacts import JsonlLog
from hplan.config import compose
from hplan.stages import pipeline

EPISODES = 500
SWEEP_EPISODES = 200


def timed_eval(cfg, durable: bool) -> float:
    appended = JsonlLog.append
    if not durable:
        JsonlLog.append = lambda self, *records: (
            self.records.extend(records),
            self.done.update(r[self.key] for r in records),
        )
    try:
        start = time.perf_counter()
        pipeline.evaluate(cfg, "valid_unseen")
        return time.perf_counter() - start
    finally:
        JsonlLog.append = appended


def bench_durability() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        base = compose([f"eval.limit={EPISODES}", f"eval.dir={tmp}/warm"])
        pipeline.make_pool(base)
        pipeline.collect(base)
        pipeline.relabel(base)
        timed_eval(base, durable=True)  # warms the response cache and the encoder
        durable = timed_eval(compose([f"eval.limit={EPISODES}", f"eval.dir={tmp}/durable"]), durable=True)
        plain = timed_eval(compose([f"eval.limit={EPISODES}", f"eval.dir={tmp}/plain"]), durable=False)
    print(
        f"{EPISODES}-episode offline eval: crash-safe {durable:.2f} s, in memory {plain:.2f} s, "
        f"overhead {100 * (durable / plain - 1):+.1f} %  [<= 5 %]"
    )


def bench_sweep() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        common = [f"eval.limit={SWEEP_EPISODES}", f"runs_dir={tmp}"]
        start = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "hplan", "eval", *common, f"eval.dir={tmp}/one"], check=True, capture_output=True
        )
        one = time.perf_counter() - start
        start = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "hplan",
                "sweep",
                *common,
                f"eval.dir={tmp}/two",
                "eval.num_shards=2",
                "eval.shard=0,1",
                "hydra/launcher=joblib",
                "hydra.launcher.n_jobs=2",
            ],
            check=True,
            capture_output=True,
        )
        subprocess.run(
            [sys.executable, "-m", "hplan", "merge", *common, f"eval.dir={tmp}/two", "eval.num_shards=2"],
            check=True,
            capture_output=True,
        )
        two = time.perf_counter() - start
        run = f"hindsight-valid_unseen-first{SWEEP_EPISODES}"
        same = (Path(tmp) / "one" / run / "metrics.json").read_text() == (
            Path(tmp) / "two" / run / "metrics.json"
        ).read_text()
    print(
        f"{SWEEP_EPISODES} episodes: one eval (its own worker processes) {one:.1f} s, 2-job joblib sweep + merge "
        f"{two:.1f} s (speed-up {one / two:.2f}x on this machine's cores; merged metrics identical: {same})"
    )


if __name__ == "__main__":
    bench_durability()
    bench_sweep()
