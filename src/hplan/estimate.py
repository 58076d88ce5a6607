"""The bill before the run (`hplan estimate`): the calls, tokens and dollars a model would spend on one eval or
on a whole table target, measured on an offline run of the same stages.

The stages (collect and relabel when the target needs the hindsight pool, then each eval) run with the
offline backend in a private temporary folder: its own collection, hindsight pool, response cache and
embeddings, and a copy of the user's few-shot pool when it is the one the config makes, so the user's runs
and caches are never written (only ALFRED's per-split index, a function of the data alone, is shared
through data.cache_dir). Every request they make is recorded (`backends.RECORDING`) and, for the target
model,

- its messages are counted with the model's tokenizer through litellm (`token_counts`);
- its reply is the offline learner's, counted the same way and capped at the request's max_tokens (the
  role's `MAX_TOKENS`): a real model's replies may be longer, so the bill with every reply at max_tokens
  is given too;
- a request identical to one made before in the estimate is a cache hit: the response cache answers it
  without a call (none when the target caches nothing);
- the calls made are priced by `price_usd` (llm.price_*_per_mtok, else litellm's price table).

With `limit`, each split is sampled (every K-th episode, about `limit` of them, spread over the split), and
collect and relabel run on `limit` pool tasks (task types in turn, as collect.limit takes them); each job's
figures are scaled to the whole. The offline learner's trajectories stand in for the model's, so the
figures are an estimate.
"""

from __future__ import annotations

import re
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from rich import box
from rich.table import Table

from hplan.config import compose
from hplan.errors import UsageError
from hplan.llm.backends import RECORDING, Request, price_usd, token_counts
from hplan.llm.cache import ResponseCache, request_key
from hplan.models import backend_class
from hplan.planner.offline import OfflineBackend
from hplan.planner.prompt import role_of
from hplan.retrieval import VectorStore, encoder_name
from hplan.stages import pipeline
from hplan.tables import SPLITS, TABLES

# The planners each table's make target evaluates, on both valid splits, after collect and relabel (Makefile):
# the registered tables that name theirs.
TARGETS: dict[str, tuple[str, ...]] = {name: spec.planners for name, spec in TABLES.items() if spec.planners}
POOL_TASKS = "pool"
NOTE = (
    "This is an estimate: the offline learner (no LLM) planned these episodes, and a real model's trajectories "
    "differ (other actions, more or fewer steps, longer replies), so its calls, tokens and cost will too."
)
Progress = Callable[[str, int], pipeline.Tick]  # a job's description and size -> the tick its records call


@dataclass(frozen=True)
class Job:
    """One stage run a target makes: collect or relabel over the pool tasks, or an eval of a planner on a split
    (`choice` is the planner= option; None: the default planner)."""

    stage: str
    split: str = POOL_TASKS
    choice: str | None = None


@dataclass
class Use:
    """The target model's use over some requests: calls per role, how many the cache answers, and the tokens
    and dollars of the calls made (dollars None for a model without a price)."""

    calls: Counter[str] = field(default_factory=Counter)
    hits: float = 0
    prompt_tokens: float = 0
    completion_tokens: float = 0
    cost_usd: float | None = 0.0
    ceiling_usd: float | None = 0.0  # the same calls with every reply at its max_tokens

    def scaled(self, factor: float) -> Use:
        return Use(
            Counter({role: n * factor for role, n in self.calls.items()}),
            self.hits * factor,
            self.prompt_tokens * factor,
            self.completion_tokens * factor,
            None if self.cost_usd is None else self.cost_usd * factor,
            None if self.ceiling_usd is None else self.ceiling_usd * factor,
        )

    def __add__(self, other: Use) -> Use:
        return Use(
            self.calls + other.calls,
            self.hits + other.hits,
            self.prompt_tokens + other.prompt_tokens,
            self.completion_tokens + other.completion_tokens,
            _add(self.cost_usd, other.cost_usd),
            _add(self.ceiling_usd, other.ceiling_usd),
        )


def _add(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a + b


@dataclass(frozen=True)
class Row:
    """One job's figures: `use` over the `measured` episodes (pool tasks) of the `total` it covers."""

    stage: str
    planner: str
    split: str
    measured: int
    total: int
    use: Use

    @property
    def name(self) -> str:
        """The job as the table names it: the stage, or the planner an eval runs."""
        return self.planner if self.stage == "eval" else self.stage

    @property
    def per_episode(self) -> Use:
        return self.use.scaled(1 / self.measured)

    @property
    def whole(self) -> Use:
        """The figures scaled to every episode of the split."""
        return self.use.scaled(self.total / self.measured)


@dataclass(frozen=True)
class Estimate:
    model: str
    rows: list[Row]
    priced_by: str  # where the prices come from, or why there are none
    cached: bool  # whether the target's response cache answers repeated requests
    budget_usd: float | None  # the target's llm.max_cost_usd
    seconds: float

    @property
    def total(self) -> Use:
        use = Use()
        for row in self.rows:
            use = use + row.whole
        return use


class Ledger:
    """The target model's view of recorded requests: each distinct request counted once (role, prompt and
    reply tokens), and a repeat of one seen before a cache hit when the target caches answers."""

    def __init__(self, llm: DictConfig, replies: ResponseCache):
        self.model = llm.model
        self.prices = None if llm.price_in_per_mtok is None else (llm.price_in_per_mtok, llm.price_out_per_mtok)
        self.cached = bool(llm.cache_path) and (llm.temperature == 0 or llm.cache_sampled)
        self.replies = replies  # the offline run's answers
        self._seen: dict[str, tuple[str, int, int]] = {}

    def use(self, requests: Sequence[Request]) -> Use:
        use = Use()
        for request in requests:
            key = request_key(request)
            seen = key in self._seen
            if not seen:
                self._seen[key] = self._count(request)
            role, prompt, completion = self._seen[key]
            use.calls[role] += 1
            if seen and self.cached:
                use.hits += 1
                continue
            use.prompt_tokens += prompt
            use.completion_tokens += completion
            use.cost_usd = _add(use.cost_usd, price_usd(self.model, prompt, completion, self.prices))
            ceiling = price_usd(self.model, prompt, request.max_tokens * request.n, self.prices)
            use.ceiling_usd = _add(use.ceiling_usd, ceiling)
        return use

    def _count(self, request: Request) -> tuple[str, int, int]:
        answer = self.replies.get(request)
        assert answer is not None, "the offline backend caches every answer it gives"
        prompt, reply = token_counts(self.model, request.messages, answer.texts[0])
        return role_of(request.messages[0][1]) or "unknown", prompt, min(reply, request.max_tokens) * request.n

    def priced_by(self) -> str:
        per_mtok = [price_usd(self.model, *tokens, self.prices) for tokens in ((10**6, 0), (0, 10**6))]
        if None in per_mtok:
            return (
                f"no price: litellm has none for {self.model}; set llm.price_in_per_mtok and "
                "llm.price_out_per_mtok (USD per million prompt and completion tokens) to price it"
            )
        source = "llm.price_in_per_mtok / price_out_per_mtok" if self.prices else "litellm's price table"
        return f"{source}, ${per_mtok[0]:.2f} / ${per_mtok[1]:.2f} per million prompt / completion tokens"


def estimate(
    args: Sequence[str],
    split: str | None = None,
    table: str | None = None,
    limit: int | None = None,
    progress: Progress = lambda description, total: lambda record: None,
) -> Estimate:
    """The bill of `hplan eval --split <split> <args>` (the stages it needs included), or of a table's make
    target with `table`, for the model `args` name; `limit` samples each split and the pool tasks."""
    started = time.monotonic()
    target = compose(args)
    if issubclass(backend_class(target.llm), OfflineBackend):
        raise UsageError(
            "hplan estimate prices a model, not the offline backend: add llm=gpt-4-turbo, or llm=openai_compatible "
            "llm.model=openai/<name> with llm.price_in_per_mtok and llm.price_out_per_mtok"
        )
    jobs = _jobs(target, args, split, table)
    rest = [a for a in args if not re.match(r"[+~]*(llm[=.]|planner=)", a)]
    with tempfile.TemporaryDirectory(prefix="hplan-estimate-") as tmp, _replies(Path(tmp)) as replies:
        private = [*rest, *_private(Path(tmp))]
        cfg = compose(private)
        theirs = compose(rest)
        _pool(cfg, Path(theirs.pool.path))
        _vectors(cfg, Path(theirs.encoder.cache_dir))
        pool = len(pipeline.read_records(Path(cfg.pool.path), "few-shot pool", "hplan pool"))
        tasks = min(pool, cfg.collect.limit or pool)  # the pool tasks the target collects and relabels
        collected = min(tasks, limit or tasks)
        private.append(f"collect.limit={collected}")
        ledger = Ledger(target.llm, replies)
        rows = [_run(job, private, limit, (collected, tasks), ledger, progress) for job in jobs]
    return Estimate(
        target.llm.model, rows, ledger.priced_by(), ledger.cached, target.llm.max_cost_usd, time.monotonic() - started
    )


def _jobs(target: DictConfig, args: Sequence[str], split: str | None, table: str | None) -> list[Job]:
    """What the target runs: a table's planners on both valid splits, or one eval; collect and relabel first
    when the hindsight pool is needed (every table target makes it)."""
    choice = next((a.split("=", 1)[1] for a in args if a.startswith("planner=")), None)
    if table is None:
        evals = [Job("eval", split or target.eval.split, choice)]
        needs_pool = bool(target.planner.get("hindsight", False))
    elif table not in TARGETS:
        raise UsageError(f"unknown table {table!r}: choose {', '.join(TARGETS)}")
    elif split or choice:
        raise UsageError(f"--table {table} runs its own planners on {' and '.join(SPLITS)}: drop --split and planner=")
    else:
        evals = [Job("eval", s, p) for p in TARGETS[table] for s in SPLITS]
        needs_pool = True
    return [Job("collect"), Job("relabel"), *evals] if needs_pool else evals


def _private(tmp: Path) -> list[str]:
    """Overrides that put everything an offline run writes under `tmp`, and keep it in this process, where its
    requests are recorded (`RECORDING`)."""
    return [
        "llm=offline",
        "eval.processes=1",
        f"llm.cache_path={tmp / 'llm.sqlite'}",
        f"runs_dir={tmp / 'runs'}",
        f"pool.path={tmp / 'gt.jsonl'}",
        f"collect.dir={tmp / 'collect'}",
        f"relabel.path={tmp / 'hind.jsonl'}",
        f"eval.dir={tmp / 'eval'}",
        f"encoder.cache_dir={tmp / 'encoders'}",
    ]


def _pool(cfg: DictConfig, theirs: Path) -> None:
    """The private pool: a copy of the user's pool when it is the one this config makes (theirs is only read),
    else made afresh (no LLM call: it costs only time)."""
    if theirs.is_file():
        shutil.copyfile(theirs, cfg.pool.path)
        try:
            pipeline.make_pool(cfg)  # completes a stopped pool; refuses another config's
            return
        except UsageError:
            Path(cfg.pool.path).unlink()
    pipeline.make_pool(cfg)


def _vectors(cfg: DictConfig, theirs: Path) -> None:
    """The private encoder cache starts with the vectors of the user's (only read), so that the run encodes
    only texts no run of theirs has: the encoder is not loaded at all when they have every one."""
    name = encoder_name(cfg.encoder.model)
    store = VectorStore.path_of(name, theirs)
    if store.is_file():
        VectorStore.of(name, Path(cfg.encoder.cache_dir)).add_from(store)


@contextmanager
def _replies(tmp: Path) -> Iterator[ResponseCache]:
    """The private response cache the offline run records its answers in, closed before `tmp` goes."""
    cache = ResponseCache(tmp / "llm.sqlite")
    try:
        yield cache
    finally:
        cache.close()


def _run(
    job: Job, private: list[str], limit: int | None, tasks: tuple[int, int], ledger: Ledger, progress: Progress
) -> Row:
    """Run one job offline, recording its requests: its row for the target model. An eval samples its split
    with `limit`; collect and relabel run over `tasks` (those collected, of the pool tasks the target's)."""
    cfg = compose(private if job.choice is None else [*private, f"planner={job.choice}"])
    if job.stage == "eval":
        total = len(pipeline.episodes(cfg, job.split)[: cfg.eval.limit])
        stride = max(1, total // limit) if limit else 1  # the sample: shard 0 of `stride` shards
        cfg = OmegaConf.merge(cfg, {"eval": {"num_shards": stride, "shard": 0}})
        measured = len(pipeline.eval_episodes(cfg, job.split))
        tick = progress(f"offline eval {cfg.planner.name} {job.split}", measured)
        requests = recorded(lambda: pipeline.evaluate(cfg, job.split, tick))
    else:
        measured, total = tasks
        tick = progress(f"offline {job.stage}", measured)
        requests = recorded(lambda: getattr(pipeline, job.stage)(cfg, tick))
    return Row(job.stage, cfg.planner.name, job.split, measured, total, ledger.use(requests))


def recorded(run: Callable[[], Any]) -> list[Request]:
    """Every request a backend is asked while `run` runs."""
    requests: list[Request] = []
    token = RECORDING.set(requests)
    try:
        run()
    finally:
        RECORDING.reset(token)
    return requests


# --- the bill, printed ----------------------------------------------------------------------------------------


def _usd(x: float | None) -> str:
    """Dollars, to the cent below $1,000 (an estimate's thousands have no cents worth showing)."""
    if x is None:
        return "unknown"
    return f"${x:,.0f}" if x >= 1000 else f"${x:,.2f}"


def table(e: Estimate) -> Table:
    """Each job's figures over its whole split, and per episode below them; then the target's total."""
    title = f"estimate for {e.model}: calls, cache hits, tokens and dollars"
    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    for col in ("job", "split", "episodes", "calls", "hits", "prompt", "compl.", "$"):
        t.add_column(col, justify="left" if col in ("job", "split") else "right", no_wrap=True)
    for r in e.rows:
        episodes = str(r.total) if r.measured == r.total else f"{r.measured} of {r.total}"
        t.add_row(r.name, r.split, episodes, *_figures(r.whole))
        t.add_row("  per ep.", "", "", *_figures(r.per_episode), style="dim")
    t.add_row("total", "", "", *_figures(e.total), style="bold")
    return t


def _figures(use: Use) -> list[str]:
    """Calls, cache hits, prompt and completion tokens, and dollars, the counts in k and M."""
    counts = (use.calls.total(), use.hits, use.prompt_tokens, use.completion_tokens)
    return [*map(_short, counts), _usd(use.cost_usd)]


def _short(x: float) -> str:
    """A count in three or four figures: 1,234, 12.3k, 1.2M."""
    for size, unit, least in ((1e6, "M", 1e6), (1e3, "k", 1e4)):
        if x >= least:
            return f"{x / size:.1f}{unit}"
    return f"{x:,.0f}"


def notes(e: Estimate) -> list[str]:
    """What the figures rest on: calls by role, prices, how tokens and hits are counted, sampling, budget."""
    lines = ["calls per episode by role:"]
    for r in e.rows:
        roles = ", ".join(f"{role} {n:.1f}" for role, n in sorted(r.per_episode.calls.items()))
        lines.append(f"  {r.stage} {r.name + ' ' if r.stage == 'eval' else ''}{r.split}: {roles or 'none'}")
    total = e.total
    lines += [
        f"prices: {e.priced_by}",
        f"tokens: litellm.token_counter for {e.model} on each request's messages; completion tokens are the offline "
        f"learner's reply counted the same way, at most its role's max_tokens (every reply at max_tokens: "
        f"{_usd(total.ceiling_usd)})",
        "cache hits: requests identical to an earlier one in this bill, answered by the response cache without a "
        "call (from an empty cache); tokens and $ are those of the calls made"
        if e.cached
        else "cache hits: none, the target caches no answers (llm.cache_path null, or temperature > 0 without "
        "llm.cache_sampled): every repeat is paid",
    ]
    sampled = {r.split: f"{r.split} {r.measured} of {r.total}" for r in e.rows if r.measured < r.total}
    if sampled:
        lines.append(
            f"sampled ({', '.join(sampled.values())}): every K-th episode of a split, pool tasks as collect.limit "
            "takes them (task types in turn); figures scaled to the whole"
        )
    if any(r.stage != "eval" for r in e.rows):
        lines.append("collect and relabel run once per model and pool; `make` reuses them, and every eval, once made")
    if e.budget_usd is not None and total.cost_usd is None:
        lines.append(
            f"budget: llm.max_cost_usd={e.budget_usd:g} needs a price: the run refuses to start until "
            "llm.price_in_per_mtok and llm.price_out_per_mtok are set"
        )
    elif e.budget_usd is not None and total.cost_usd > e.budget_usd:
        lines.append(
            f"budget: llm.max_cost_usd={e.budget_usd:g} stops the run once that is spent; raise it to finish in one "
            "go (a rerun resumes from the cache)"
        )
    lines += [NOTE, f"estimated in {e.seconds:.0f} s"]
    return lines
