"""The planner's one door to language models: a prompt in, its reply out, every call counted by role.

The LLM layer knows prompts only as rendered chat messages (`ChatPrompt`), not what they are about: the
planner's prompts and the benchmark's words live on the planner's side (`hplan.planner.prompt`). `Calls`
parses each reply, keeps the unparsable ones and the request key of every call (what the response cache
files its prompt and reply under); `Meter` counts an episode's calls, tokens and cost.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

from hplan.llm.backends import Backend, Request
from hplan.llm.cache import request_key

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


@dataclass
class Made:
    """One call as `Calls` keeps it: its request key, and its reply when no parser accepted it."""

    key: str = ""
    failure: dict[str, str] | None = None


class Calls:
    """The parsed LLM calls of one episode (or one relabeling): each reply goes through its parser, and a
    reply no parser accepts is kept (role, raw text, error) in the order the calls were made, whatever
    order concurrent calls finish in."""

    def __init__(self, llm: LLM, meter: Meter | None = None):
        self.llm = llm
        self.meter = Meter() if meter is None else meter
        self._made: list[Made | Calls] = []  # each call in the order made, or a part attached
        self._taken = 0  # the calls whose keys `take_requests` has handed out

    def part(self) -> Calls:
        """Calls counted in this meter and listed where `attach` puts them, whenever they are made: work
        started early, or finishing late, keeps its place in the order."""
        return Calls(self.llm, self.meter)

    def attach(self, part: Calls) -> None:
        """List `part`'s calls here, after the calls made so far."""
        self._made.append(part)

    async def ask(self, prompt: ChatPrompt, parse: Callable[[str], T], fallback: T) -> T:
        made = Made()
        self._made.append(made)  # the call's place, taken before it awaits
        reply = await self.llm.ask(prompt, self.meter)
        made.key = reply.key
        try:
            return parse(reply.text)
        except ParseError as exc:
            made.failure = {"role": prompt.role, "raw": reply.text, "error": str(exc)}
            return fallback

    def made(self) -> list[Made]:
        """Every call, those of the attached parts in their places."""
        return [m for x in self._made for m in (x.made() if isinstance(x, Calls) else [x])]

    def take_requests(self) -> list[str]:
        """The request keys of the calls made since the last take, in call order: one planning step's."""
        made = self.made()
        keys, self._taken = [m.key for m in made[self._taken :]], len(made)
        return keys

    @property
    def parse_failures(self) -> list[dict[str, str]]:
        return [m.failure for m in self.made() if m.failure is not None]


@dataclass(frozen=True)
class Reply:
    """A call's reply and its request key (`hplan.llm.cache.request_key`)."""

    text: str
    key: str


class LLM:
    def __init__(self, backend: Backend, model: str, description: str, temperature: float = 0.0):
        self.backend = backend
        self.model = model
        self.description = description
        self.temperature = temperature

    async def ask(self, prompt: ChatPrompt, meter: Meter) -> Reply:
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
        return Reply(completion.texts[0], request_key(request))
