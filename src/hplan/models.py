"""The models of a run: the sentence encoder, the LLM behind its response cache, and the legal-space mapper,
each built on first use (a replay or an oracle run never loads torch or litellm).

The LLM's backend is the component `llm.backend` names (`_target_`: a backend class's `from_config`, e.g.
`hplan.planner.offline.OfflineBackend.from_config` or `hplan.llm.backends.LiteLLMBackend.from_config`), built
with the run's `llm` config, its response cache and (on demand) the encoder.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Any

from hydra.utils import get_method

from hplan.alfred.vocab import ACTIONS, OBJECT_TYPES
from hplan.config import build
from hplan.llm.backends import Backend, UsageTotals
from hplan.llm.cache import ResponseCache
from hplan.llm.client import LLM
from hplan.retrieval import Encoder, LegalSpaceMapper, load_encoder


def backend_class(llm: Any) -> type[Backend]:
    """The backend class an `llm` config names, without building it (its `from_config` is the target)."""
    return get_method(llm.backend._target_).__self__


class Models:
    def __init__(self, cfg: Any):
        self.cfg = cfg

    @cached_property
    def encoder(self) -> Encoder:
        return load_encoder(self.cfg.encoder.model, self.cfg.encoder.cache_dir, store=True)

    @cached_property
    def llm(self) -> LLM:
        c = self.cfg.llm
        cache = ResponseCache(Path(c.cache_path), c.cache_sampled) if c.cache_path else None
        backend = build(c.backend, "llm.backend")(c, cache, lambda: self.encoder)
        return LLM(backend, backend.model, type(backend).describe(c), c.temperature)

    def totals(self) -> UsageTotals | None:
        """What the LLM backend used, or None when the run never built one (oracle, replay)."""
        return self.llm.backend.totals if "llm" in vars(self) else None

    @cached_property
    def mapper(self) -> LegalSpaceMapper:
        return LegalSpaceMapper(self.encoder, ACTIONS, sorted(OBJECT_TYPES))
