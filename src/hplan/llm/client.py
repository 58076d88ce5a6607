"""The planner's one door to language models: a prompt in, its reply out, every call counted by role.

The LLM layer knows prompts only as rendered chat messages (`ChatPrompt`), not what they are about: the
planner's prompts and the benchmark's words live on the planner's side (`hplan.planner.prompt`). `Calls`
parses each reply and keeps the unparsable ones; `Meter` counts an episode's calls, tokens and cost.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

from hplan.llm.backends import Backend, Request

T = TypeVar("T")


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


class ParseError(ValueError):
    """A reply in no format its role accepts; the caller counts it and keeps the raw text."""


class ChatPrompt(Protocol):
    """What the LLM layer needs of a prompt: its role (for counting), its rendered chat messages and the
    reply's token budget. The planner's prompts (`hplan.planner.prompt.Prompt`) are such prompts."""

    role: str

    def messages(self) -> tuple[tuple[str, str], ...]: ...

    @property
    def max_tokens(self) -> int: ...


class Calls:
    """The parsed LLM calls of one episode (or one relabeling): each reply goes through its parser, and a
    reply no parser accepts is kept (role, raw text, error) in the order the calls were made, whatever
    order concurrent calls finish in."""

    def __init__(self, llm: LLM):
        self.llm = llm
        self.meter = Meter()
        self._failures: list[dict[str, str] | None] = []

    async def ask(self, prompt: ChatPrompt, parse: Callable[[str], T], fallback: T) -> T:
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

    async def ask(self, prompt: ChatPrompt, meter: Meter) -> str:
        """The reply to one rendered prompt (one sample: an Actor asked for n actions lists them in it)."""
        request = Request(
            self.model,
            prompt.messages(),
            temperature=self.temperature,
            max_tokens=prompt.max_tokens,
        )
        completion = await self.backend.acomplete(request)
        meter.calls[prompt.role] += 1
        meter.prompt_tokens += completion.prompt_tokens
        meter.completion_tokens += completion.completion_tokens
        meter.costs.append(completion.cost_usd)
        return completion.texts[0]
