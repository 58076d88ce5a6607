"""Concurrent beam levels (issue 11 §3): one Hindsight Planner episode against the loopback server at 1.0 s
latency per call, replaying the offline learner's recorded answers, with one call at a time (a sequential
search) and with the run's concurrency, after a warm-up run that pays the imports [target: concurrent <= 0.4x
sequential wall time, the same record].

    python benchmarks/bench_beam.py [OVERRIDES...]   (the pool and hindsight pool those overrides name: the
                                                      outputs of `hplan pool` and `hplan relabel` with them)
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from hplan.config import compose
from hplan.llm.cache import ResponseCache
from hplan.llm.server import Faults, LoopbackServer
from hplan.planner.offline import VERSION
from hplan.stages import pipeline


def main(overrides: list[str]) -> None:
    made = compose(overrides)
    with tempfile.TemporaryDirectory(prefix="bench-beam-") as tmp:
        work = Path(tmp)
        pools = [f"pool.path={Path(made.pool.path).resolve()}", f"relabel.path={Path(made.relabel.path).resolve()}"]
        base = [f"runs_dir={work}/runs", *pools, "eval.limit=1"]
        pipeline.evaluate(compose([*base, "llm=offline", f"llm.cache_path={work}/offline.sqlite"]), "valid_seen")
        answers = ResponseCache(work / "offline.sqlite").answers()
        walls, records = {}, {}
        with LoopbackServer(answers=answers, faults=Faults(latency_s=1.0)) as server:
            for concurrency in ("warm-up", 8, 1):  # the first pays the imports and the loading once
                http = [
                    "llm=openai_compatible",
                    f"llm.api_base={server.base_url}",
                    f"llm.model=openai/offline-v{VERSION}",
                    f"llm.concurrency={8 if concurrency == 'warm-up' else concurrency}",
                    f"llm.cache_path={work}/http-{concurrency}.sqlite",
                    f"planner.name=c{concurrency}",
                ]
                cfg = compose([*base, *http])
                t = time.perf_counter()
                pipeline.evaluate(cfg, "valid_seen")
                walls[concurrency] = time.perf_counter() - t
                lines = (pipeline.eval_dir(cfg, "valid_seen") / "episodes.jsonl").read_text().splitlines()
                records[concurrency] = {k: v for k, v in json.loads(lines[-1]).items() if k != "planner"}
    calls = sum(records[8]["llm"]["calls"].values())
    print(
        f"one Hindsight Planner episode (valid_seen #0), {calls} calls at 1.0 s latency: concurrent levels "
        f"{walls[8]:.1f} s, sequential {walls[1]:.1f} s: {walls[8] / walls[1]:.2f}x  [<= 0.40x]; "
        f"records identical: {records[1] == records[8]}"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
