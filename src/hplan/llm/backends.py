"""LLM backends: one request/response shape, and litellm behind retries, a concurrency limit, a spend
budget and the response cache.

API keys come only from the environment (litellm reads OPENAI_API_KEY and friends itself); nothing here
takes a key as an argument, and every error text kept or logged, and every answer, goes through `redact`
first. A missing or refused key stops a run at once: no retry can supply one.
"""

from __future__ import annotations

import abc
import asyncio
import enum
import itertools
import logging
import os
import random
import re
import socket
import warnings
from collections.abc import Callable, Sequence
from contextvars import ContextVar
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar
from urllib.parse import urlparse

from hplan.errors import HplanError, UsageError

if TYPE_CHECKING:
    from hplan.llm.cache import ResponseCache

log = logging.getLogger(__name__)

MAX_BACKOFF_S = 60.0
CLAIM_POLL_S = 0.05  # how often a request claimed by another process is looked up again
_RETRY_STATUS = {408, 409, 429}
_SECRET_ENV_NAME = re.compile(r"(KEY|TOKEN|SECRET|PASSWORD)$", re.IGNORECASE)
_SECRET_FIELD = re.compile(r"(?i)(api[_-]?key|authorization)(['\"]?\s*[:=]\s*['\"]?)(bearer\s+)?[^\s'\",}]+")
_SECRET_TOKEN = re.compile(r"\bsk-[A-Za-z0-9_\-*]{8,}")
Prices = tuple[float, float]  # USD per million prompt and completion tokens (llm.price_in/out_per_mtok)


@dataclass(frozen=True)
class Request:
    """One chat completion request; also (with the api_base left out) the response cache's key."""

    model: str
    messages: tuple[tuple[str, str], ...]  # (role, content) pairs
    n: int = 1
    temperature: float = 0.0
    max_tokens: int = 256
    stop: tuple[str, ...] = ()


@dataclass(frozen=True)
class Completion:
    """The n answers to a request, what they cost, and whether they came from the cache."""

    texts: list[str]
    prompt_tokens: int
    completion_tokens: int
    cost_usd: float
    cached: bool = False


class Claim(enum.Enum):
    """What the response cache grants a request it has no answer for (`ResponseCache.claim`)."""

    OURS = "ours"  # this process asks it now: `put` its answer or `release` the claim
    BUSY = "busy"  # another live process (or task of this one) is asking it: ask again shortly


@dataclass(frozen=True)
class Failure:
    """A request left unanswered once its retries ran out: the last error (redacted) and the attempts."""

    error: str
    attempts: int


class LLMCallFailed(HplanError):
    """One request got no answer; `failure` says why. A batch turns this into a `Failure` in its slot."""

    def __init__(self, failure: Failure):
        self.failure = failure
        super().__init__(f"LLM call failed after {failure.attempts} attempt(s): {failure.error}")


class BudgetExceeded(HplanError):
    """The spend reached max_cost_usd: the run stops; answers so far are in the cache for a rerun."""


# Every request any backend is asked while this holds a list is appended to it (`hplan estimate` records the
# requests of an offline run this way); None, the default, records nothing.
RECORDING: ContextVar[list[Request] | None] = ContextVar("hplan_recording", default=None)


@dataclass
class UsageTotals:
    """What a backend has spent and saved so far (summed over its lifetime)."""

    calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    cache_hits: int = 0
    cache_misses: int = 0
    saved_cost_usd: float = 0.0
    failures: int = 0
    retries: int = 0

    def add(self, other: UsageTotals) -> None:
        """Count `other`'s use here too (a worker process's, returned with its records)."""
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def redact(text: str) -> str:
    """`text` with API keys masked: the values of secret-looking environment variables, `api_key=` and
    Authorization values, and `sk-…` tokens."""
    for name, value in os.environ.items():
        if len(value) >= 8 and _SECRET_ENV_NAME.search(name):
            text = text.replace(value, "***")
    text = _SECRET_FIELD.sub(lambda m: f"{m[1]}{m[2]}{m[3] or ''}***", text)
    return _SECRET_TOKEN.sub("sk-***", text)


class Backend(abc.ABC):
    """Answers `Request`s through the response cache when it has one; subclasses supply `_answer`, and the
    sync and batch forms come with it."""

    cache: ResponseCache | None = None
    totals: UsageTotals
    label: ClassVar[str]  # what the metrics and tables call this kind of backend
    # answers that cost nothing to compute again (the offline learner): the cache neither claims them nor
    # counts them as payments, and writes them in batches (`flush`)
    free: ClassVar[bool] = False
    model: str  # the model name its requests carry and the cache records

    @classmethod
    def describe(cls, llm: Any) -> str:
        """What made an `llm` config's answers, as every table and summary says it (known before the backend
        is built, so that a command's header builds nothing)."""
        return f"{llm.model} through {cls.label}"

    async def acomplete(self, request: Request) -> Completion:
        """The cached answer if there is one, else the backend's own, recorded in the cache. A paid request
        is claimed in the cache first: while another process or task asks it, this one waits for that answer
        rather than paying for it again."""
        if (recording := RECORDING.get()) is not None:
            recording.append(request)
        if self.cache is None or not self.cache.cacheable(request):
            return await self._answer(request)
        if self.free:
            claim = self.cache.get(request)
        else:
            while (claim := self.cache.claim(request)) is Claim.BUSY:
                await asyncio.sleep(CLAIM_POLL_S)
        if isinstance(claim, Completion):
            self.totals.cache_hits += 1
            self.totals.saved_cost_usd += claim.cost_usd
            return claim
        self.totals.cache_misses += 1
        try:
            completion = await self._answer(request)
        except BaseException:
            if not self.free:
                self.cache.release(request)
            raise
        self.cache.put(request, completion, later=self.free)
        return completion

    def check(self) -> None:
        """Refuse, before a run writes its first record, what would stop its first call (nothing, for a backend
        that needs nothing outside this process)."""
        return None

    def flush(self) -> None:
        """Write the free answers the cache holds back (before the records that used them are written)."""
        if self.cache is not None:
            self.cache.flush()

    def prepare(self, texts: Sequence[str]) -> None:
        """Get ready for prompts about these instructions (a run's episodes and examples) before the first
        request: nothing for a model behind an API; the offline learner encodes what it will ground."""
        return None

    @abc.abstractmethod
    async def _answer(self, request: Request) -> Completion:
        """The completion of one request (no cache); raises `LLMCallFailed` or `BudgetExceeded`."""

    def complete(self, request: Request) -> Completion:
        """`acomplete` for callers without an event loop."""
        return asyncio.run(self.acomplete(request))

    async def abatch(self, requests: Sequence[Request]) -> list[Completion | Failure]:
        """All requests at once (the backend bounds the concurrency), answers in input order; a request
        that fails takes a `Failure` in its slot. Raises `BudgetExceeded` once the in-flight ones are done."""
        results = await asyncio.gather(*(self.acomplete(r) for r in requests), return_exceptions=True)
        for result in results:
            if isinstance(result, BaseException) and not isinstance(result, LLMCallFailed):
                raise result
        return [r.failure if isinstance(r, LLMCallFailed) else r for r in results]


class EmptyResponseError(Exception):
    """The provider answered 200 with no usable text (retried like a malformed body)."""


class LiteLLMBackend(Backend):
    """Any litellm model (OpenAI, an OpenAI-compatible server at `api_base`, …).

    `model` is the name requests for this backend carry (`Request(backend.model, …)`); each call uses
    its request's model. A call costs what `price_usd` says: `prices` when given (a model litellm has no
    price for), else litellm's price table. Cache hits are served before the budget check, so a rerun past
    the budget still replays what was recorded.
    """

    def __init__(
        self,
        model: str,
        api_base: str | None = None,
        timeout_s: float = 60.0,
        max_retries: int = 6,
        concurrency: int = 8,
        max_cost_usd: float | None = None,
        cache: ResponseCache | None = None,
        backoff_s: float = 1.0,
        prices: Prices | None = None,
    ):
        if concurrency < 1:
            raise UsageError(f"llm concurrency must be at least 1, got {concurrency}")
        self.model = model
        self.api_base = api_base
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.concurrency = concurrency
        self.max_cost_usd = max_cost_usd
        self.cache = cache
        self.backoff_s = backoff_s
        self.prices = prices
        self.totals = UsageTotals()
        self._limit: tuple[asyncio.AbstractEventLoop, asyncio.Semaphore] | None = None
        self._keyed: set[str] = set()  # models whose key the environment was found to hold

    async def _answer(self, request: Request) -> Completion:
        """A litellm call, retried, within the concurrency limit and the budget."""
        async with self._semaphore():
            self._check_budget(request.model)
            self._check_key(request.model)
            return await self._call_with_retries(request)

    label = "litellm"

    def check(self) -> None:
        """A budget needs a price for the model, a provider its key, and an api_base a server that answers."""
        self._check_budget(self.model)
        self._check_key(self.model)
        if not self.api_base:
            return
        url = urlparse(self.api_base)
        try:
            port = url.port or (443 if url.scheme == "https" else 80)
            socket.create_connection((url.hostname or "", port), timeout=min(self.timeout_s, 10.0)).close()
        except (OSError, ValueError) as exc:
            why = getattr(exc, "strerror", None) or exc
            raise UsageError(
                f"cannot reach llm.api_base={redact(self.api_base)} ({why}): start the server there, or point "
                "llm.api_base at the one that serves the model"
            ) from None

    @classmethod
    def from_config(cls, llm: Any, cache: ResponseCache | None, encoder: Callable[[], Any]) -> LiteLLMBackend:
        """The backend an `llm` config describes (conf/llm/*.yaml name this as `backend._target_`); a model
        without api_base must be one litellm knows."""
        if not llm.api_base:
            check_model(llm.model)
        return cls(
            llm.model,
            api_base=llm.api_base,
            timeout_s=llm.timeout_s,
            max_retries=llm.max_retries,
            backoff_s=llm.backoff_s,
            concurrency=llm.concurrency,
            max_cost_usd=llm.max_cost_usd,
            cache=cache,
            prices=None if llm.price_in_per_mtok is None else (llm.price_in_per_mtok, llm.price_out_per_mtok),
        )

    def _semaphore(self) -> asyncio.Semaphore:
        """The concurrency limit of the running event loop (an asyncio semaphore is bound to one loop)."""
        loop = asyncio.get_running_loop()
        if self._limit is None or self._limit[0] is not loop:
            self._limit = (loop, asyncio.Semaphore(self.concurrency))
        return self._limit[1]

    def _check_budget(self, model: str) -> None:
        """Stop before a call once the budget is spent, and before the first when no price is known for
        `model`: its calls would count as free and the budget would never stop the run."""
        if self.max_cost_usd is None:
            return
        if price_usd(model, 0, 0, self.prices) is None:
            raise UsageError(
                f"llm.max_cost_usd={self.max_cost_usd:g} cannot be kept: litellm has no price for {model}; set "
                "llm.price_in_per_mtok and llm.price_out_per_mtok (USD per million prompt and completion tokens)"
            )
        if self.totals.cost_usd >= self.max_cost_usd:
            raise BudgetExceeded(
                f"LLM budget of ${self.max_cost_usd:.2f} reached (spent ${self.totals.cost_usd:.4f}); "
                "raise llm.max_cost_usd or rerun later (answers so far are cached)"
            )

    def _check_key(self, model: str) -> None:
        """Stop before the first call of `model` when its provider needs a key the environment lacks (a
        loopback server needs none): every call would fail, and retrying them would only wait."""
        if model in self._keyed or self._on_loopback():
            return
        litellm = _litellm()
        missing = litellm.validate_environment(model, api_base=self.api_base).get("missing_keys") or []
        if missing:
            provider = litellm.get_llm_provider(model, api_base=self.api_base)[1]
            anything = " (any value, if the server at llm.api_base needs no key)" if self.api_base else ""
            raise UsageError(f"no key for {provider}: set {' or '.join(missing)}{anything}")
        self._keyed.add(model)

    def _refused(self, model: str, status: int, message: str) -> UsageError:
        """The error for a key the provider refused (401, 403): no retry can fix it."""
        provider = _litellm().get_llm_provider(model, api_base=self.api_base)[1]
        return UsageError(
            f"no valid key for {provider} (the provider answered {status}: {message[:200]}): set "
            f"{provider.upper()}_API_KEY to a key it accepts"
        )

    async def _call_with_retries(self, request: Request) -> Completion:
        """One call, retried with exponential backoff (or the server's Retry-After) on transient errors."""
        for attempt in itertools.count(1):
            try:
                completion = await self._call(request)
            except Exception as error:  # every provider error ends as a retry or a Failure
                message = redact(f"{type(error).__name__}: {error}")[:500]
                if getattr(error, "status_code", None) in (401, 403):
                    raise self._refused(request.model, error.status_code, message) from None
                if attempt > self.max_retries or not _retryable(error):
                    self.totals.failures += 1
                    log.warning("LLM call to %s failed after %d attempt(s): %s", request.model, attempt, message)
                    raise LLMCallFailed(Failure(message, attempt)) from None
                delay = _retry_after_s(error)
                if delay is None:
                    delay = min(MAX_BACKOFF_S, self.backoff_s * 2 ** (attempt - 1)) * random.uniform(0.5, 1.0)
                self.totals.retries += 1
                log.info("LLM call attempt %d failed (%s); retrying in %.2fs", attempt, message, delay)
                await asyncio.sleep(delay)
            else:
                self.totals.calls += 1
                self.totals.prompt_tokens += completion.prompt_tokens
                self.totals.completion_tokens += completion.completion_tokens
                self.totals.cost_usd += completion.cost_usd
                return completion

    async def _call(self, request: Request) -> Completion:
        """One litellm call, its own retries off (ours above honour the budget and Retry-After)."""
        litellm = _litellm()
        response = await litellm.acompletion(
            model=request.model,
            messages=[{"role": role, "content": content} for role, content in request.messages],
            n=request.n,
            temperature=request.temperature,
            max_tokens=request.max_tokens,
            stop=list(request.stop) or None,
            api_base=self.api_base,
            timeout=self.timeout_s,
            max_retries=0,
            **self._loopback_key(),
        )
        texts = [choice.message.content for choice in response.choices]
        if not texts or not all(texts):
            raise EmptyResponseError(f"the response has {len(texts)} choice(s), some without text")
        return Completion(
            texts=[redact(text) for text in texts],  # an answer that echoes a key is kept without it
            prompt_tokens=response.usage.prompt_tokens,
            completion_tokens=response.usage.completion_tokens,
            cost_usd=self._cost_usd(request.model, response.usage.prompt_tokens, response.usage.completion_tokens),
        )

    def _cost_usd(self, model: str, prompt_tokens: int, completion_tokens: int) -> float:
        """A call's price; 0.0 for a model without one (then no budget is set: `_check_budget` refuses one)."""
        return price_usd(model, prompt_tokens, completion_tokens, self.prices) or 0.0

    def _on_loopback(self) -> bool:
        return urlparse(self.api_base or "").hostname in {"127.0.0.1", "localhost", "::1"}

    def _loopback_key(self) -> dict[str, str]:
        """A placeholder key for a loopback server when the environment has none (the OpenAI client
        refuses to send without one; the loopback server ignores it)."""
        if self._on_loopback() and not os.environ.get("OPENAI_API_KEY"):
            return {"api_key": "loopback-no-key"}
        return {}


def _litellm() -> Any:
    """litellm, imported on first use (it is slow to import) with its cost map read locally, not fetched."""
    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    # pydantic warns (lazily, on first calls) about litellm's own types: nothing a user can act on
    warnings.filterwarnings("ignore", message=r"Items? .* on TypedDict class .*ReadOnly", category=UserWarning)
    try:
        import litellm
    except ImportError:
        raise UsageError("the LLM backend needs litellm: pip install hplan (it depends on it)") from None
    litellm.suppress_debug_info = True
    return litellm


def check_model(model: str) -> None:
    """A model without api_base must be one litellm can route; else say what to write instead."""
    try:
        _litellm().get_llm_provider(model)
    except Exception:  # noqa: BLE001 - litellm raises several kinds for an unknown model
        raise UsageError(
            f"unknown LLM model {model!r}: name a litellm model (gpt-4-turbo, anthropic/<model>, ...) or set "
            "llm.api_base to an OpenAI-compatible server and the model to openai/<name>"
        ) from None


def price_usd(model: str, prompt_tokens: int, completion_tokens: int, prices: Prices | None = None) -> float | None:
    """What `model` charges for the tokens: at `prices` when given, else at litellm's price table; None when
    neither prices it (a local model's, say), never an invented price."""
    if prices is not None:
        return (prompt_tokens * prices[0] + completion_tokens * prices[1]) / 1e6
    try:
        prompt, completion = _litellm().cost_per_token(
            model=model, prompt_tokens=prompt_tokens, completion_tokens=completion_tokens
        )
    except Exception:  # noqa: BLE001 - litellm raises several kinds for a model it has no price for
        return None
    return prompt + completion


def token_counts(model: str, messages: Sequence[tuple[str, str]], reply: str) -> tuple[int, int]:
    """The tokens of a request's messages and of a reply, counted with `model`'s tokenizer as litellm counts
    them (litellm's default tokenizer for a model it does not know)."""
    litellm = _litellm()
    chat = [{"role": role, "content": content} for role, content in messages]
    return litellm.token_counter(model=model, messages=chat), litellm.token_counter(model=model, text=reply)


def _retryable(error: Exception) -> bool:
    """Rate limits, 5xx, timeouts, connection errors and malformed or empty bodies are worth a retry."""
    status = getattr(error, "status_code", None)
    if isinstance(status, int):
        return status in _RETRY_STATUS or status >= 500
    return isinstance(error, TimeoutError | ConnectionError | EmptyResponseError)


def _retry_after_s(error: Exception) -> float | None:
    """The Retry-After (seconds) the server sent with the error, if any."""
    response = getattr(error, "response", None)
    headers = getattr(response, "headers", None) or {}
    try:
        return min(MAX_BACKOFF_S, max(0.0, float(headers.get("retry-after"))))
    except (TypeError, ValueError):
        return None
