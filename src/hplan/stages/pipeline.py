"""The pipeline's stages, each a function of the config that reads and writes files:

pool (data/pools/gt-*.jsonl) -> collect (runs/collect/<...>/rollouts.jsonl) -> relabel (data/pools/hind-*.jsonl)
-> eval (runs/eval/<model>/seed<N>/<planner>-<split>[-first<N>][-shard<i>of<n>]/episodes.jsonl + metrics.json).

Every JSONL artifact starts with a header holding the config that made it and its hash; a stage resumes an
artifact of the same config where it stopped and refuses one of another config, naming the keys that differ.
Everything a stage needs (its pools, its model, the LLM's key, price and endpoint) is checked before its first
record, and a stage that cannot start leaves nothing behind.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf

from hplan.alfred.dataset import Episode, config_episodes, split_entries
from hplan.alfred.metrics import EpisodeScore, summarize
from hplan.artifacts import (
    JsonlLog,
    git_commit,
    git_dirty,
    header,
    mismatch,
    read_json,
    read_jsonl,
    run_folder,
    set_aside,
    write_json,
    write_jsonl,
)
from hplan.config import build, check_at_most
from hplan.env import Environment
from hplan.errors import Interrupted, RunFailed, UsageError
from hplan.evidence import evidence
from hplan.llm.backends import Backend, BudgetExceeded, LLMCallFailed, UsageTotals
from hplan.llm.client import LLM
from hplan.models import Models, backend_class
from hplan.planner import hindsight
from hplan.planner.base import Context, Planner, run_episode
from hplan.planner.examples import Library, build_library
from hplan.pool import choose, sample_record
from hplan.records import (
    ActorSample,
    CriticSample,
    EpisodeRecord,
    Header,
    HindsightSample,
    Manifest,
    Metrics,
    PoolSample,
    hindsight_sample,
    parse,
)
from hplan.results import latest
from hplan.stages import workers

T = TypeVar("T")
R = TypeVar("R")
# A stage's progress callback, called with each finished record as written (its JSON form: the CLI's progress bar
# reads replay's plain records the same way).
Tick = Callable[[dict[str, Any]], None]
# What the results depend on: an artifact's header hashes exactly these, so where files go, caches, timeouts
# and concurrency can change between a run and its resumption.
RESULT_KEYS = (
    "data.split_file",
    "env._target_",
    "executor",
    "llm.backend",
    "llm.model",
    "llm.temperature",
    "encoder.model",
    "pool.per_type",
    "pool.seed",
    "planner",
)


def _node(cfg: DictConfig, *keys: str) -> DictConfig:
    """The part of the config an artifact depends on (its header hash covers exactly this)."""
    parts = {}
    for k in keys:
        value = OmegaConf.select(cfg, k)
        parts[k] = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
    return OmegaConf.create(parts)


def episodes(cfg: DictConfig, split: str) -> list[Episode]:
    return config_episodes(cfg.data, split)


def environment(cfg: DictConfig) -> Environment:
    """The world the stages run episodes in (`env`: by default ALFRED's scenes in the symbolic executor)."""
    return build(cfg.env, "env")


# --- pool -------------------------------------------------------------------------------------------


def make_pool(cfg: DictConfig) -> Path:
    """The ground-truth pool, written once per pool config: a finished one is reused, a stopped one resumed to
    completion (the draw is seeded, so the resumed pool is the one an uninterrupted run writes)."""
    path = Path(cfg.pool.path)
    head = header("pool", _node(cfg, "pool.per_type", "pool.seed", "executor", "data.split_file"))
    chosen = choose(episodes(cfg, "train"), cfg.pool.per_type, cfg.pool.seed)
    env = environment(cfg)
    with JsonlLog(path, head, expected=len(chosen)) as log:
        for e in chosen:
            if e.id not in log.done:
                log.append(sample_record(e, env).to_dict())
    return path


def read_records(path: Path, stage: str, make: str) -> list[dict[str, Any]]:
    """The records of a finished artifact, its header left out; a missing or unfinished one is refused with
    the command that makes or completes it."""
    if not path.is_file():
        raise UsageError(f"{path} is missing: run `{make}` first (it writes the {stage})")
    return read_jsonl(path, make)[1:]


def pool_samples(cfg: DictConfig) -> list[PoolSample]:
    """The finished few-shot pool's samples."""
    path = Path(cfg.pool.path)
    return parse(PoolSample.from_dict, read_records(path, "few-shot pool", "hplan pool"), path)


def usable(record: HindsightSample, require_replay: bool) -> bool:
    """Whether a hindsight record becomes an in-context example: a critic sample whose critic parsed; an
    actor sample, or with `relabel.require_replay` only one whose relabeled rollout replays to success."""
    if isinstance(record, CriticSample):
        return bool(record.critic)
    return record.check.success or not require_replay


def library(cfg: DictConfig, models: Models, hindsight: bool) -> Library:
    gt = pool_samples(cfg)
    path = Path(cfg.relabel.path)
    rows = read_records(path, "hindsight pool", "hplan relabel") if hindsight else []
    hind = [h for h in parse(hindsight_sample, rows, path) if usable(h, cfg.relabel.require_replay)]
    return build_library(gt, hind, models.encoder, Path(cfg.encoder.cache_dir))


# --- running episodes ---------------------------------------------------------------------------------


def context(cfg: DictConfig, models: Models, planner: Planner, leave_out: bool) -> Context:
    """What the planner draws on: nothing for one that uses no examples (the oracle loads no model)."""
    if not planner.uses_examples:
        return Context()
    return Context(models.llm, models.mapper, library(cfg, models, planner.uses_hindsight), leave_out)


def ready(llm: LLM | None) -> None:
    """What the first LLM call needs (a price for a budget, a key, a reachable endpoint), checked before a
    stage with work to do writes its first record; nothing without an LLM."""
    if llm is not None:
        llm.backend.check()


def run_all(
    cfg: DictConfig, todo: list[Episode], log: JsonlLog, planner: Planner, ctx: Context, tick: Tick
) -> list[EpisodeRecord]:
    """Run `todo` (up to eval.concurrency at once) and append each record whole, in episode order; the
    records appended. With free answers (the offline learner's, or no LLM) the chunks of eval.concurrency
    episodes go over eval.processes worker processes (`hplan.stages.workers`): the records are the same.

    An episode whose LLM calls exhaust their retries is recorded as errored (not as a task failure). The
    budget guard and Ctrl-C stop the run cleanly: the episodes in flight are dropped whole, to be rerun
    when the same command resumes."""
    env = environment(cfg)
    backend = ctx.llm.backend if ctx.llm is not None else None
    if todo and ctx.llm is not None and ctx.library is not None:
        tasks = [e.task_desc for e in todo]
        ctx.library.prepare(tasks)
        ctx.llm.backend.prepare([*tasks, *ctx.library.texts()])

    async def run(chunk: list[Episode]) -> list[EpisodeRecord | BaseException]:
        """The chunk's episodes at once, an errored record for each whose LLM calls failed."""
        results = await asyncio.gather(*(run_episode(planner, e, env, ctx) for e in chunk), return_exceptions=True)
        return [
            EpisodeRecord(**e.ids(), errored=True, error=str(r)) if isinstance(r, LLMCallFailed) else r
            for e, r in zip(chunk, results, strict=True)
        ]

    size = cfg.eval.concurrency
    chunks = [todo[start : start + size] for start in range(0, len(todo), size)]
    appended: list[EpisodeRecord] = []
    try:
        with over_workers(cfg, backend, run, chunks) as done:
            for results in done:
                failed = [r for r in results if isinstance(r, BaseException) and not isinstance(r, BudgetExceeded)]
                if failed:
                    raise failed[0]
                if stop := next((r for r in results if isinstance(r, BudgetExceeded)), None):
                    raise BudgetExceeded(f"{stop} ({len(log.done)} episodes done, the rest left for a resumed run)")
                written = [r.to_dict() for r in results]
                log.append(*written)  # one write and one fsync for the chunk, each record whole
                appended.extend(results)
                for record in written:
                    tick(record)
    except KeyboardInterrupt:
        raise Interrupted(f"stopped by Ctrl-C with {len(log.done)} episodes done in {log.path}") from None
    return appended


def processes(cfg: DictConfig, backend: Backend | None) -> int:
    """How many processes a stage's work goes over: eval.processes (null: one per core) where its answers are
    free, else one (a paid backend's budget and claims are one process's to keep)."""
    return (cfg.eval.processes or workers.cores()) if backend is None or backend.free else 1


@contextmanager
def over_workers(
    cfg: DictConfig, backend: Backend | None, job: Callable[[T], Awaitable[R]], items: Sequence[T]
) -> Iterator[Iterator[R]]:
    """`job` of each of `items`, in order, over `processes` (`hplan.stages.workers`): each one's answers on
    disk before it is handed back, and what `backend` used for it in a worker counted in this run's totals."""

    def tallied(done: Iterator[tuple[R, UsageTotals | None]]) -> Iterator[R]:
        for result, spent in done:
            if backend is not None and spent is not None:
                backend.totals.add(spent)
            yield result

    with workers.ordered(partial(_counted, backend, job), items, processes(cfg, backend)) as done:
        yield tallied(done)


def _counted(backend: Backend | None, job: Callable[[T], Awaitable[R]], item: T) -> tuple[R, UsageTotals | None]:
    """`job(item)` run to its end, its answers on disk; and, in a worker, what `backend` used for it there (the
    run's own totals, which its budget reads, count what it does itself)."""
    if backend is None:
        return asyncio.run(job(item)), None
    if workers.in_worker():
        backend.totals = UsageTotals()
    result = asyncio.run(job(item))
    backend.flush()  # the answers a record used are on disk before it is
    return result, backend.totals if workers.in_worker() else None


# --- collect -----------------------------------------------------------------------------------------


def collect(cfg: DictConfig, tick: Tick = lambda r: None) -> Path:
    """The planner on the pool tasks in their training scenes: Actor_gt alone proposes the W actions and
    each task's own sample is left out of its prompts."""
    gt = pool_samples(cfg)
    by_id = {e.id: e for e in episodes(cfg, "train")}
    # collect.limit takes the pool's task types in turn, so a small collection covers every type
    turns = sorted(range(len(gt)), key=lambda i: (sum(r.task_type == gt[i].task_type for r in gt[:i]), i))
    todo = [by_id[gt[i].episode_id] for i in turns][: cfg.collect.limit]
    if "hindsight" not in cfg.planner:
        raise UsageError(f"collect runs the Hindsight Planner or an ablation of it, not planner={cfg.planner.name}")
    ccfg = OmegaConf.merge(cfg, {"planner": {"hindsight": False, "name": "collect"}})
    out = Path(cfg.collect.dir) / "rollouts.jsonl"
    planner = build(ccfg.planner, "planner")
    ctx = context(cfg, Models(cfg), planner, leave_out=True)
    with JsonlLog(out, header("collect", _node(ccfg, *RESULT_KEYS)), expected=len(todo)) as log:
        left = [e for e in todo if e.id not in log.done]
        if left:
            ready(ctx.llm)
        run_all(ccfg, left, log, planner, ctx, tick)
    return out


# --- relabel -----------------------------------------------------------------------------------------


def relabel(cfg: DictConfig, tick: Tick = lambda r: None) -> Path:
    """Hindsight samples from the collected rollouts (the paper's Algorithm "Hindsight Prompt", in
    `hplan.planner.hindsight`): every pool task's rollout gets a Think, a completion and a critic, each
    prompt shown the task's ground-truth rollout."""
    path = Path(cfg.collect.dir) / "rollouts.jsonl"
    rollouts = parse(EpisodeRecord.from_dict, read_records(path, "collected rollouts", "hplan collect"), path)
    by_task = {r.episode_id: r for r in pool_samples(cfg)}
    train = {e.id: e for e in episodes(cfg, "train")}
    models = Models(cfg)
    env = environment(cfg)
    out = Path(cfg.relabel.path)
    head = header("relabel", _node(cfg, *RESULT_KEYS, "collect.limit"))
    with JsonlLog(out, head, expected=2 * sum(not r.errored for r in rollouts), key="id") as log:
        todo = [r for r in rollouts if r.episode_id + "#hindsight" not in log.done and not r.errored]
        if todo:
            ready(models.llm)

        def job(r: EpisodeRecord) -> Awaitable[tuple[ActorSample, CriticSample]]:
            return hindsight.relabel(models.llm, models.mapper, by_task[r.episode_id], r, train[r.episode_id], env)

        with over_workers(cfg, models.llm.backend, job, todo) as done:
            for r, samples in zip(todo, done, strict=True):
                log.append(*(sample.to_dict() for sample in samples))  # its two records whole or neither
                tick(r.to_dict())
    return out


# --- eval --------------------------------------------------------------------------------------------


def eval_subset(cfg: DictConfig, split: str) -> list[str]:
    """The episodes of `split` a run owns, in the words its folder name and header carry: `first<N>` where
    eval.limit leaves part of the split out, `shard<i>of<n>` for a shard; none for the whole split."""
    total = len(split_entries(Path(cfg.data.root), cfg.data.split_file, split, cfg.data.max_file_mb))  # one each
    first = min(cfg.eval.limit or total, total)
    words = [f"first{first}"] if first < total else []
    if cfg.eval.num_shards > 1:
        words.append(f"shard{cfg.eval.shard}of{cfg.eval.num_shards}")
    return words


def eval_dir(cfg: DictConfig, split: str) -> Path:
    """A run's folder: `<planner>-<split>` and its subset (`-first5`, `-shard0of4`) under eval.dir (one per model
    and pool seed), so that runs over other episodes never share files."""
    return Path(cfg.eval.dir) / "-".join([cfg.planner.name, split, *eval_subset(cfg, split)])


def eval_episodes(cfg: DictConfig, split: str) -> list[Episode]:
    """The episodes of `split` this run owns: the first eval.limit, then every num_shards-th from shard."""
    first = episodes(cfg, split)[: cfg.eval.limit]
    n = cfg.eval.num_shards
    check_at_most("eval.num_shards", n, len(first), f"no more shards than the {len(first)} episodes of {split}")
    return first[cfg.eval.shard :: n]


def eval_header(cfg: DictConfig, split: str) -> dict[str, Any]:
    """A run's identity: the config its results depend on, with its split and episode subset."""
    keys = [*RESULT_KEYS]
    if build(cfg.planner, "planner").uses_hindsight:
        keys += ["collect.limit", "relabel.require_replay"]  # what the hindsight pool was made from
    subset = {"eval.split": split, "eval.episodes": "-".join(eval_subset(cfg, split)) or "all"}
    return header("eval", OmegaConf.merge(_node(cfg, *keys), subset), split=split, planner=cfg.planner.name)


# What to do when a run folder holds a run of another config.
START_OVER = "pass --overwrite to start this run over (the earlier one is set aside whole), or give it another eval.dir"


def evaluate(
    cfg: DictConfig,
    split: str,
    tick: Tick = lambda r: None,
    retry_errored: bool = False,
    overwrite: bool = False,
    say: Callable[[str], None] = lambda line: None,
) -> dict[str, Any]:
    """Deploy the planner on the episodes of `split` this run owns (`eval_episodes`): episodes.jsonl,
    metrics.json and manifest.json in its folder (`eval_dir`). A finished run is reused and a stopped one
    resumed; with `overwrite` the earlier run is set aside whole (`say` is told where) and this one starts over.
    Everything the run needs is checked before it writes anything."""
    eps = eval_episodes(cfg, split)
    out = eval_dir(cfg, split)
    head = eval_header(cfg, split)
    models = Models(cfg)
    planner = build(cfg.planner, "planner")
    ctx = context(cfg, models, planner, leave_out=False)
    if overwrite and out.exists():
        ready(ctx.llm)  # it starts over: check that it can before the earlier run moves
        say(f"the earlier run {out} is set aside, whole, in {set_aside(out, out / 'episodes.jsonl')}")
    with JsonlLog(out / "episodes.jsonl", head, expected=len(eps), fix=START_OVER) as log:
        have = latest(parse(EpisodeRecord.from_dict, log.records, log.path))
        done = {i for i, r in have.items() if not (retry_errored and r.errored)}
        for r in have.values():
            tick(r.to_dict())
        todo = [e for e in eps if e.id not in done]
        if todo:
            ready(ctx.llm)
        started = time.time()
        have.update((r.episode_id, r) for r in run_all(cfg, todo, log, planner, ctx, tick))  # the latest wins
    order = {e.id: i for i, e in enumerate(eps)}
    records = sorted((r for i, r in have.items() if i in order), key=lambda r: order[r.episode_id])
    scored(records, out)
    totals = models.totals()
    # what the LLM layer absorbed in this run (always 0 with the offline backend)
    faults = {"retries": totals.retries if totals else 0, "failed_calls": totals.failures if totals else 0}
    metrics = replace(eval_metrics(cfg, split, records, head), llm_faults=faults).to_dict()
    write_json(out / "metrics.json", metrics)
    write_json(out / "manifest.json", manifest(models, started).to_dict())
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    return metrics


def scored(records: list[EpisodeRecord], run: Path) -> None:
    """Refuse a run in which every episode errored: there is nothing to score (its records are kept)."""
    if records and all(r.errored for r in records):
        raise RunFailed(
            f"every episode of {run} errored ({len(records)} in all), so nothing was scored and no metrics were "
            f"written (the first: {records[0].error}): make the LLM answer, then rerun with --retry-errored"
        )


def merge(cfg: DictConfig, split: str) -> dict[str, Any]:
    """Join the eval.num_shards shard runs of `split` into one run, checking that they share one config and
    that every episode is there exactly once."""
    n = cfg.eval.num_shards
    if n < 2:
        raise UsageError("nothing to merge: set eval.num_shards to the number of shards the runs used")
    whole = OmegaConf.merge(cfg, {"eval": {"num_shards": 1, "shard": 0}})
    head = eval_header(whole, split)
    records: list[EpisodeRecord] = []
    faults: list[dict[str, int]] = []
    walls = 0.0
    for i in range(n):
        one = OmegaConf.merge(cfg, {"eval": {"shard": i}})
        shard = eval_dir(one, split)
        path = shard / "episodes.jsonl"
        rows = read_jsonl(path)
        if rows[0].get("config_hash") != (want := eval_header(one, split))["config_hash"]:
            raise mismatch(path, rows[0], want, f"rerun shard {i} with this config")
        records += latest(parse(EpisodeRecord.from_dict, rows[1:], path)).values()
        make = f"hplan eval eval.shard={i}"
        if (shard / "metrics.json").is_file():
            faults.append(Metrics.from_dict(read_json(shard / "metrics.json", make)).llm_faults)
        if (shard / "manifest.json").is_file():
            walls += Manifest.from_dict(read_json(shard / "manifest.json", make)).wall_s
    counts = Counter(r.episode_id for r in records)
    wanted = [e.id for e in episodes(cfg, split)[: cfg.eval.limit]]
    missing = [i for i in wanted if i not in counts]
    doubled = [i for i, c in counts.items() if c > 1 or i not in set(wanted)]
    if missing or doubled:
        raise UsageError(
            f"the {n} shards of {split} do not add up: {len(missing)} episodes missing "
            f"(e.g. {missing[:1]}), {len(doubled)} doubled or foreign (e.g. {doubled[:1]}): rerun the shards"
        )
    order = {e: i for i, e in enumerate(wanted)}
    records.sort(key=lambda r: order[r.episode_id])
    out = eval_dir(whole, split)
    scored(records, out)
    with run_folder(out, cfg, overwrite=True) as tmp:
        write_jsonl(tmp / "episodes.jsonl", [head, *(r.to_dict() for r in records)])
        faults_sum = {k: sum(f.get(k, 0) for f in faults) for k in ("retries", "failed_calls")}
        metrics = replace(eval_metrics(cfg, split, records, head), llm_faults=faults_sum).to_dict()
        write_json(tmp / "metrics.json", metrics)
        merged = Manifest(created=_now(), wall_s=walls, git_commit=git_commit(), git_dirty=git_dirty(), merged_shards=n)
        write_json(tmp / "manifest.json", merged.to_dict())
    return metrics


def _now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def manifest(models: Models, started: float) -> Manifest:
    """What varies between runs of one config, kept out of metrics.json: when, how long, at which commit and
    whether the tree was clean, what the cache saved and what this run paid."""
    totals = models.totals()
    return Manifest(
        created=_now(),
        wall_s=round(time.time() - started, 3),
        git_commit=git_commit(),
        git_dirty=git_dirty(),
        cache={"hits": totals.cache_hits, "misses": totals.cache_misses} if totals else {"hits": 0, "misses": 0},
        paid_usd=totals.cost_usd if totals else 0.0,
        answered_calls=totals.calls if totals else 0,
    )


def eval_metrics(cfg: DictConfig, split: str, records: list[EpisodeRecord], head: dict) -> Metrics:
    """The run's metrics.json; the backend is described from its class, so that a run without LLM calls (the
    oracle, a merge) builds no backend and opens no cache."""
    backend, made = backend_class(cfg.llm), Header.from_dict(head)
    beyond = evidence(records, episodes(cfg, split))  # intervals, split size, failure categories: hplan.evidence
    errored = [r.episode_id for r in records if r.errored]
    records = [r for r in records if not r.errored]
    scores = [
        EpisodeScore(r.task_type, r.goal.satisfied, r.goal.total, r.expert_len, r.low_steps)
        for r in records
        if r.goal is not None
    ]
    calls = Counter()
    for r in records:
        calls.update(r.llm.calls)
    n = max(len(records), 1)
    per_episode = {role: c / n for role, c in sorted(calls.items())}
    per_episode["total"] = sum(calls.values()) / n
    lengths: dict[str, list[int]] = {}
    for r in records:
        lengths.setdefault(r.task_type, []).append(r.subgoals)
    return Metrics(
        stage="eval",
        split=split,
        planner=cfg.planner.name,
        episodes=len(records),
        llm={"backend": backend.label, "model": cfg.llm.model, "description": backend.describe(cfg.llm)},
        executor=dict(cfg.executor),
        **summarize(scores),
        **beyond,
        subgoal_length={t: sum(v) / len(v) for t, v in sorted(lengths.items())},
        llm_calls={"per_episode_mean": per_episode, "total": sum(calls.values())},
        tokens={
            "prompt": sum(r.llm.prompt_tokens for r in records),
            "completion": sum(r.llm.completion_tokens for r in records),
        },
        cost_usd=sum(r.llm.cost_usd for r in records),
        parse_failures=sum(len(r.parse_failures) for r in records),
        end_reasons=dict(sorted(Counter(r.end_reason for r in records).items())),
        errored=len(errored),  # episodes whose LLM calls failed past the retry budget: `--retry-errored`
        errored_episodes=errored,
        git_commit=made.git_commit,
        config_hash=made.config_hash,
    )
