"""Benchmark of `hplan report` (issue 13; target in brackets), printed, not asserted:

- the report of the three ablation runs (hindsight, no_adapter, no_hindsight) on both valid splits
  [<= 30 s], and the size of its folder, in a temporary folder that is removed afterwards.

Run: `make bench` (or `python benchmarks/bench_report.py [OVERRIDES...]`: the six run folders in the eval.dir
those overrides name, e.g. runs/eval/offline/seed0 after `make table3`; without them it says so and measures
nothing).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

from hplan.config import compose
from hplan.report import build, describe
from hplan.tables import ABLATIONS, SPLITS, run_name


def main(eval_dir: Path) -> None:
    runs = [eval_dir / run_name(planner, split) for planner in ABLATIONS for split in SPLITS]
    missing = [str(r) for r in runs if not (r / "metrics.json").is_file()]
    if missing:  # full-split runs take long: the benchmark measures the ones `make table3` made
        print(f"bench_report: skipped, no finished run in {', '.join(missing)}: run `make table3` first")
        return
    with tempfile.TemporaryDirectory() as tmp:
        started, cpu = time.perf_counter(), time.process_time()
        built = build(runs, Path(tmp) / "report")
        wall, cpu = time.perf_counter() - started, time.process_time() - cpu
        lines = (Path(tmp) / "report" / "lines.js").stat().st_size
        print(f"hplan report of {len(runs)} runs ({built.episodes} episode pages) from {eval_dir}:")
        for line in describe(built):
            print(f"  {line}")
        print(
            f"  build {wall:.1f} s [<= 30 s] ({cpu:.1f} s of CPU; load average {os.getloadavg()[0]:.1f} on "
            f"{os.cpu_count()} cores), folder {built.bytes / 1e6:.1f} MB (lines.js {lines / 1e6:.1f} MB)"
        )


if __name__ == "__main__":
    main(Path(compose(sys.argv[1:]).eval.dir))
