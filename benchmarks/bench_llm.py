"""Benchmarks of the LLM layer (issue targets in brackets), printed, not asserted:

- 64 prompts through LiteLLMBackend to the loopback server at 1.0 s latency, concurrency 16 vs 1
  [ratio >= 10x];
- 300 prompts one after the other to the loopback server at no latency: the wall time a call costs on top of
  the model (litellm's work and the server's), which every test and benchmark over HTTP pays per call;
- encoding the 140-sample pool + the 1,641 valid_seen and valid_unseen task descriptions with the packaged
  encoder, cold (fresh cache dir: unpack the model, load it, encode) [<= 60 s] and warm (embeddings cached)
  [<= 2 s], each in a fresh process;
- the offline backend answering actor and critic prompts through the response cache [>= 1,000 prompts/s].

Run: `python benchmarks/bench_llm.py`.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import tempfile
import time

from hplan.llm.backends import LiteLLMBackend, Request
from hplan.llm.server import Faults, LoopbackServer

ENCODE = """
import json, sys, time
from pathlib import Path
from hplan.config import compose
from hplan.stages.pipeline import environment, episodes
from hplan.pool import choose
cfg = compose([f"data.cache_dir={sys.argv[2]}"])
pool = [e.task_desc for e in choose(episodes(cfg, "train"), 20, 0)]
queries = [e.task_desc for s in ("valid_seen", "valid_unseen") for e in episodes(cfg, s)]
t = time.perf_counter()
from hplan.retrieval import Retriever, cached_embeddings, load_encoder
encoder = load_encoder(cache_dir=sys.argv[1] + "/encoders")
retriever = Retriever(encoder, pool, range(len(pool)), sys.argv[1] + "/pool.npy")
neighbours = retriever.nearest(cached_embeddings(encoder, queries, sys.argv[1] + "/queries.npy"), k=5)
print(json.dumps({"seconds": time.perf_counter() - t, "pool": len(pool), "queries": neighbours.shape[0]}))
"""

OFFLINE = """
import json, sys, time
from pathlib import Path
from hplan.config import compose
from hplan.llm.backends import Request
from hplan.llm.cache import ResponseCache
from hplan.planner.offline import OfflineBackend
from hplan.planner.prompt import Prompt, Sample
from hplan.planner.examples import gt_critic_samples
from hplan.pool import as_sample, choose, sample_record
from hplan.retrieval import Retriever, load_encoder
from hplan.config import ExecutorConfig
from hplan.stages.pipeline import environment, episodes
cfg = compose([f"data.cache_dir={sys.argv[2]}"])
train = episodes(cfg, "train")
pool = [as_sample(sample_record(e, environment(cfg))) for e in choose(train, 20, 0)]
encoder = load_encoder(cache_dir=sys.argv[1] + "/encoders")
retriever = Retriever(encoder, [s.task for s in pool], range(len(pool)), sys.argv[1] + "/pool.npy")
queries = [s for s in pool]
prompts = []
for i, q in enumerate(queries * 8):
    examples = tuple(pool[j] for j in retriever.query([q.task], 3)[0][1:])
    query = Sample(q.task, q.seen, q.pddl, q.steps[: i % 6])
    critics = tuple(c for e in examples for c in gt_critic_samples(e))[:2]
    prompts.append(Prompt("actor", examples, query, n=2) if i % 2 else Prompt("critic", critics, query))
backend = OfflineBackend(encoder, ResponseCache(sys.argv[1] + "/llm.sqlite"))
out = {}
for label in ("cold", "warm"):
    t = time.perf_counter()
    for p in prompts:
        backend.complete(Request("offline", p.messages()))
    out[label] = len(prompts) / (time.perf_counter() - t)
print(json.dumps({"prompts": len(prompts), **out}))
"""


async def timed_batch(base_url: str, concurrency: int, n: int) -> float:
    """Wall seconds for n distinct prompts at the given concurrency."""
    backend = LiteLLMBackend("openai/offline", api_base=base_url, concurrency=concurrency, timeout_s=30.0)
    requests = [Request(backend.model, (("user", f"{concurrency}: prompt {i}"),)) for i in range(n)]
    start = time.perf_counter()
    results = await backend.abatch(requests)
    assert all(r.texts == ["1. go to the fridge"] for r in results), "a prompt went unanswered"
    return time.perf_counter() - start


def bench_concurrency() -> None:
    with LoopbackServer(fallback="1. go to the fridge", faults=Faults(latency_s=1.0)) as srv:
        asyncio.run(timed_batch(srv.base_url, 4, 4))  # warm-up: litellm's first import and call
        parallel = asyncio.run(timed_batch(srv.base_url, 16, 64))
        serial = asyncio.run(timed_batch(srv.base_url, 1, 64))
    print(
        f"64 prompts at 1.0 s latency: concurrency 16 {parallel:.2f} s, concurrency 1 {serial:.2f} s, "
        f"ratio {serial / parallel:.1f}x  [>= 10x]"
    )


def bench_call_overhead() -> None:
    with LoopbackServer(fallback="1. go to the fridge") as srv:
        asyncio.run(timed_batch(srv.base_url, 1, 4))  # warm-up
        serial = asyncio.run(timed_batch(srv.base_url, 1, 300))
    print(f"300 prompts one after the other at no latency: {serial / 300 * 1000:.1f} ms a call")


def run(code: str, *args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"benchmark failed:\n{done.stderr}")
    return json.loads(done.stdout.splitlines()[-1])


def bench_encoder(index_dir: str) -> None:
    with tempfile.TemporaryDirectory() as cache_dir:
        for label, target in (("cold", 60), ("warm", 2)):
            r = run(ENCODE, cache_dir, index_dir)
            print(
                f"encode the {r['pool']}-sample pool + {r['queries']} valid task descriptions, {label}: "
                f"{r['seconds']:.2f} s  [<= {target} s]"
            )


def bench_offline(index_dir: str) -> None:
    with tempfile.TemporaryDirectory() as cache_dir:
        r = run(OFFLINE, cache_dir, index_dir)
        print(
            f"offline backend, {r['prompts']} actor and critic prompts through the response cache: "
            f"{r['cold']:.0f} prompts/s answering, {r['warm']:.0f} prompts/s from the cache  [>= 1000/s]"
        )


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as index_dir:
        bench_concurrency()
        bench_call_overhead()
        bench_encoder(index_dir)
        bench_offline(index_dir)
