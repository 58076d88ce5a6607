"""The planner's one door to language models: a `Prompt` in, texts out, every call counted by role.

`make_llm(cfg)` builds the backend the `llm` config group names: the offline in-context backend (the
default, no LLM) or litellm (any model string, `api_base` for a local server), both behind the response
cache, so that a rerun never pays twice and an offline run can be served to litellm over HTTP.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, TypeVar

from hplan.llm.backends import Backend, LiteLLMBackend, Request, UsageTotals, check_model
from hplan.llm.cache import ResponseCache
from hplan.llm.prompt import ParseError, Prompt
from hplan.retrieval import Encoder, LegalSpaceMapper, load_encoder

T = TypeVar("T")
MAX_TOKENS = {
    "adapter": 96,
    "actor": 24,
    "critic": 160,
    "think": 160,
    "completion": 256,
    "critic_relabel": 160,
    "plan": 256,
    "generator": 24,
}


@dataclass
class Meter:
    """One episode's LLM use."""

    calls: Counter = field(default_factory=Counter)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    costs: list[float] = field(default_factory=list)  # each call's cost when it was made (a cache hit keeps it)

    def as_dict(self) -> dict[str, Any]:
        """Reproducible: the same with a cold or a warm cache (what this run paid is the manifest's), and
        whatever order concurrent calls finished in (an exact sum)."""
        return {
            "calls": dict(sorted(self.calls.items())),
            "prompt_tokens": self.prompt_tokens,
            "completion_tokens": self.completion_tokens,
            "cost_usd": math.fsum(self.costs),
        }


class Calls:
    """The parsed LLM calls of one episode (or one relabeling): each reply goes through its parser, and a
    reply no parser accepts is kept (role, raw text, error) in the order the calls were made, whatever
    order concurrent calls finish in."""

    def __init__(self, llm: LLM):
        self.llm = llm
        self.meter = Meter()
        self._failures: list[dict[str, str] | None] = []

    async def ask(self, prompt: Prompt, parse: Callable[[str], T], fallback: T) -> T:
        slot = len(self._failures)
        self._failures.append(None)  # the call's place, taken before it awaits
        text = await self.llm.ask(prompt, self.meter)
        try:
            return parse(text)
        except ParseError as exc:
            self._failures[slot] = {"role": prompt.role, "raw": text, "error": str(exc)}
            return fallback

    @property
    def parse_failures(self) -> list[dict[str, str]]:
        return [f for f in self._failures if f is not None]


class LLM:
    def __init__(self, backend: Backend, model: str, description: str, temperature: float = 0.0):
        self.backend = backend
        self.model = model
        self.description = description
        self.temperature = temperature

    async def ask(self, prompt: Prompt, meter: Meter) -> str:
        """The reply to one rendered prompt (one sample: an Actor asked for n actions lists them in it)."""
        request = Request(
            self.model,
            prompt.messages(),
            temperature=self.temperature,
            max_tokens=MAX_TOKENS[prompt.role] * prompt.n,
        )
        completion = await self.backend.acomplete(request)
        meter.calls[prompt.role] += 1
        meter.prompt_tokens += completion.prompt_tokens
        meter.completion_tokens += completion.completion_tokens
        meter.costs.append(completion.cost_usd)
        return completion.texts[0]


def describe(llm_cfg: Any) -> str:
    """What made the answers, as every table and summary says it: the offline backend is never an LLM."""
    if llm_cfg.backend == "offline":
        from hplan.llm.offline import DESCRIPTION

        return DESCRIPTION
    return f"{llm_cfg.model} through litellm"


class Models:
    """The encoder, the LLM and the legal-space mapper of a run, each built on first use (a replay or an
    oracle run never loads torch or litellm)."""

    def __init__(self, cfg: Any):
        self.cfg = cfg

    @cached_property
    def encoder(self) -> Encoder:
        return load_encoder(self.cfg.encoder.model, self.cfg.encoder.cache_dir)

    @cached_property
    def llm(self) -> LLM:
        c = self.cfg.llm
        cache = ResponseCache(Path(c.cache_path), c.cache_sampled) if c.cache_path else None
        if c.backend == "offline":
            from hplan.llm.offline import VERSION, OfflineBackend

            model = f"{c.model}-v{VERSION}"  # a new learner never replays an old one's cached answers
            return LLM(OfflineBackend(self.encoder, cache), model, describe(c), c.temperature)
        if not c.api_base:
            check_model(c.model)
        backend = LiteLLMBackend(
            c.model,
            api_base=c.api_base,
            timeout_s=c.timeout_s,
            max_retries=c.max_retries,
            concurrency=c.concurrency,
            max_cost_usd=c.max_cost_usd,
            cache=cache,
            prices=None if c.price_in_per_mtok is None else (c.price_in_per_mtok, c.price_out_per_mtok),
        )
        return LLM(backend, c.model, describe(c), c.temperature)

    def totals(self) -> UsageTotals | None:
        """What the LLM backend used, or None when the run never built one (oracle, replay)."""
        return self.llm.backend.totals if "llm" in vars(self) else None

    @cached_property
    def mapper(self) -> LegalSpaceMapper:
        from hplan.alfred.vocab import ACTIONS, OBJECT_TYPES

        return LegalSpaceMapper(self.encoder, ACTIONS, sorted(OBJECT_TYPES))
