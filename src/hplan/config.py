"""Typed configuration: dataclass schemas in Hydra's ConfigStore, composed from the package's conf/ with user
overrides.

Every command calls `compose(overrides)`; the result is validated (types by OmegaConf, ranges here) and
read-only before any stage runs, so a bad override fails at once with exit code 2, with Hydra's whole message
(the options of a group, the keys of a node).

Paths in the config are relative: they are read under the workspace, the folder hplan runs in (`hplan
--workdir`, $HPLAN_HOME, else the current one; see `workspace`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, get_args, get_type_hints

from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.config_loader import ConfigLoader
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from hydra.core.object_type import ObjectType
from hydra.errors import HydraException, InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from hplan.errors import UsageError

PACKAGE_DIR = Path(__file__).resolve().parent
CONF_DIR = PACKAGE_DIR / "conf"  # package data: an installed wheel holds it too
# The source checkout hplan runs from (an editable install), or None when it is installed from a wheel: only a
# checkout has ALFRED's default place beside it and a git commit to record.
PROJECT_ROOT: Path | None = PACKAGE_DIR.parents[1] if (PACKAGE_DIR.parents[1] / "pyproject.toml").is_file() else None


@dataclass
class DataConfig:
    root: str = "???"
    split_file: str = "splits/oct21.json"
    cache_dir: str = "data/cache"
    # no ALFRED file comes near this (the largest, splits/oct21.json, is 2.7 MB; a trajectory at most 56 kB):
    # a larger one is damaged or not ALFRED's, and reading it could exhaust memory
    max_file_mb: float = 64.0


@dataclass
class ExecutorConfig:
    max_steps: int = 1000
    max_fails: int = 10
    grid: float = 0.25
    view_radius: float = 2.5
    visible_distance: float = 1.5
    interact_failure_prob: float = 0.0
    nav_failure_prob: float = 0.0
    seed: int = 0


@dataclass
class LLMConfig:
    name: str = "offline"  # names its response cache; the runs are named by the model (runs/eval/<model>/...)
    backend: Any = None  # the backend component (`_target_`: a backend class's from_config, `_partial_: true`)
    model: str = "offline"
    api_base: str | None = None
    timeout_s: float = 60.0
    max_retries: int = 6
    backoff_s: float = 1.0  # the first retry's wait (doubling each time, jittered) when the server names none
    concurrency: int = 8
    max_cost_usd: float | None = None
    # USD per million prompt / completion tokens, for a model litellm has no price for (both or neither)
    price_in_per_mtok: float | None = None
    price_out_per_mtok: float | None = None
    cache_path: str | None = None
    cache_sampled: bool = False
    temperature: float = 0.0


@dataclass
class EncoderConfig:
    model: str = "all-MiniLM-L6-v2"  # the packaged default, a local path, or a hub name
    cache_dir: str = "data/cache/encoders"


@dataclass
class PoolConfig:
    per_type: int = 20
    seed: int = 0
    path: str = "data/pools/gt.jsonl"


@dataclass
class CollectConfig:
    limit: int | None = None  # only the first N pool tasks (the smoke experiment)
    dir: str = "runs/collect/offline"


@dataclass
class RelabelConfig:
    path: str = "data/pools/hind-offline.jsonl"
    require_replay: bool = False  # keep only the relabeled rollouts that replay to success (the paper keeps all)


@dataclass
class EvalConfig:
    split: str = "valid_unseen"
    limit: int | None = None
    dir: str = "runs/eval/offline"
    concurrency: int = 8  # episodes planned at once (LLM calls overlap; the offline backend gains nothing)
    # worker processes where answers are free (offline backend, oracle): null, one per core this process may use
    processes: int | None = None
    shard: int = 0  # this run's share of the episodes: every num_shards-th, from shard
    num_shards: int = 1


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    llm: LLMConfig = field(default_factory=LLMConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    planner: Any = None  # a planner component: `_target_` and its parameters (conf/planner/<name>.yaml)
    env: Any = None  # the environment component (conf/env/<name>.yaml)
    pool: PoolConfig = field(default_factory=PoolConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    relabel: RelabelConfig = field(default_factory=RelabelConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    runs_dir: str = "runs"


def default_alfred_root() -> str:
    """ALFRED's root when $HPLAN_ALFRED_ROOT is unset: ../shared/alfred beside the checkout, or alfred/ in the
    workspace when hplan is installed from a wheel."""
    return f"{PROJECT_ROOT}/../shared/alfred" if PROJECT_ROOT else os.path.abspath("alfred")


def slug(text: str) -> str:
    """`text` as one readable path component: a model name such as openai/Meta-Llama-3-8B-Instruct becomes
    openai-Meta-Llama-3-8B-Instruct (letters, digits, `.`, `_` and `-` kept, any other run of characters one
    `-`, at most 80 characters)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.")[:80] or "unnamed"


ConfigStore.instance().store(name="base_config", node=Config)
if not OmegaConf.has_resolver("hplan_default_alfred_root"):
    OmegaConf.register_new_resolver("hplan_default_alfred_root", default_alfred_root)
if not OmegaConf.has_resolver("hplan_slug"):
    OmegaConf.register_new_resolver("hplan_slug", slug)


def workspace(workdir: str | Path | None = None) -> Path:
    """The folder hplan works in, where data/ and runs/ go and every relative path is read: `workdir`, else
    $HPLAN_HOME, else the current folder. The CLI changes into it; a Python caller may `os.chdir` to it."""
    path = Path(workdir or os.environ.get("HPLAN_HOME") or ".").expanduser().resolve()
    if not path.is_dir():
        raise UsageError(f"workspace {path} is not a folder: create it, or choose another (--workdir or HPLAN_HOME)")
    return path


def compose(overrides: list[str] | tuple[str, ...] = ()) -> DictConfig:
    """The resolved, validated, read-only config for `overrides` (Hydra override syntax)."""
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = hydra_compose(config_name="config", overrides=list(overrides))
        OmegaConf.resolve(cfg)
    except (HydraException, OmegaConfBaseException) as exc:
        raise UsageError(
            f"invalid configuration override: {explain(exc)} (see `hplan config groups` and `hplan config show`)"
        ) from None
    validate(cfg)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def explain(exc: HydraException | OmegaConfBaseException) -> str:
    """Hydra's whole message on one line, a group's options joined by commas, then OmegaConf's reason, and
    the valid keys of a node that has no such key (Hydra names only the one it could not find)."""
    parts = [_one_line(str(exc))] if isinstance(exc, HydraException) else []
    cause = exc if isinstance(exc, OmegaConfBaseException) else exc.__cause__
    if isinstance(cause, OmegaConfBaseException):
        parts.append(str(cause).strip().splitlines()[0])
        if isinstance(cause, ConfigKeyError | ConfigAttributeError) and isinstance(cause.parent_node, DictConfig):
            parts.append("valid keys: " + ", ".join(str(k) for k in cause.parent_node if k != "hydra"))
    return "; ".join(p for p in parts if p)


def _one_line(message: str) -> str:
    """Hydra's message without its config search path, its tab-indented lists joined by commas."""
    out = ""
    for line in message.split("\nConfig search path:")[0].strip().splitlines():
        text = line.strip()
        if not text:
            continue
        if line.startswith("\t") and not out.endswith(":"):
            out += f", {text}"
        elif out:
            out += f"{'' if out[-1] in '.:' else '.'} {text}"
        else:
            out = text
    return out


def config_groups() -> list[tuple[str, list[str], str | None]]:
    """Every config group of hplan's conf/ (and hydra/launcher, for sweeps): its name, its options and the
    one the default config chooses (None: none unless given)."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        loader = GlobalHydra.instance().config_loader()
        choices = hydra_compose(config_name="config", return_hydra_config=True).hydra.runtime.choices
        names = [*_subgroups(loader, ""), "hydra/launcher"]
        return [(name, loader.get_group_options(name), choices.get(name)) for name in names]


def _subgroups(loader: ConfigLoader, parent: str) -> list[str]:
    """The groups under `parent`, depth first, Hydra's own (hydra/...) left out."""
    out = []
    for name in loader.get_group_options(parent, results_filter=ObjectType.GROUP):
        group = f"{parent}/{name}" if parent else name
        if group != "hydra":
            out += [group, *_subgroups(loader, group)]
    return out


@dataclass(frozen=True)
class Range:
    """The values a numeric config field may take: finite, from `low` (excluded when `open_low`) to `high`."""

    low: float
    high: float = math.inf
    open_low: bool = False

    def holds(self, value: float) -> bool:
        above = value > self.low if self.open_low else value >= self.low
        return math.isfinite(value) and above and value <= self.high

    def __str__(self) -> str:
        if self.high == math.inf:
            return f"{'>' if self.open_low else '>='} {self.low:g}"
        return f"in {'(' if self.open_low else '['}{self.low:g}, {self.high:g}]"


POSITIVE = Range(0, open_low=True)
NON_NEGATIVE = Range(0)
AT_LEAST_ONE = Range(1)
PROBABILITY = Range(0, 1)

# The allowed range of every numeric field of the schema, checked once after composition (a test keeps this
# table and the schema in step). Bounds that depend on the data (shards per split, pool size per task type)
# are checked where the data is read, with `check_at_most`.
RANGES: dict[str, Range] = {
    "data.max_file_mb": POSITIVE,
    "executor.max_steps": AT_LEAST_ONE,
    "executor.max_fails": AT_LEAST_ONE,
    "executor.grid": POSITIVE,
    "executor.view_radius": NON_NEGATIVE,
    "executor.visible_distance": NON_NEGATIVE,
    "executor.interact_failure_prob": PROBABILITY,
    "executor.nav_failure_prob": PROBABILITY,
    "executor.seed": NON_NEGATIVE,
    "llm.timeout_s": POSITIVE,
    "llm.max_retries": NON_NEGATIVE,
    "llm.backoff_s": NON_NEGATIVE,
    "llm.concurrency": AT_LEAST_ONE,
    "llm.max_cost_usd": NON_NEGATIVE,
    "llm.price_in_per_mtok": NON_NEGATIVE,
    "llm.price_out_per_mtok": NON_NEGATIVE,
    "llm.temperature": Range(0, 2),  # OpenAI's range
    "pool.per_type": AT_LEAST_ONE,
    "pool.seed": NON_NEGATIVE,
    "collect.limit": AT_LEAST_ONE,
    "eval.limit": AT_LEAST_ONE,
    "eval.concurrency": AT_LEAST_ONE,
    "eval.processes": AT_LEAST_ONE,
    "eval.shard": NON_NEGATIVE,
    "eval.num_shards": AT_LEAST_ONE,
}


def numeric_fields(schema: type = Config, prefix: str = "") -> dict[str, tuple[type, bool]]:
    """Every int or float field of the schema by dotted key: (int or float, whether it may be null)."""
    out: dict[str, tuple[type, bool]] = {}
    hints = get_type_hints(schema)
    for f in fields(schema):
        kind, key = hints[f.name], prefix + f.name
        if is_dataclass(kind):
            out |= numeric_fields(kind, f"{key}.")
            continue
        kinds = set(get_args(kind)) or {kind}
        number = kinds - {type(None)}
        if number in ({int}, {float}):
            out[key] = (number.pop(), type(None) in kinds)
    return out


def validate(cfg: DictConfig) -> None:
    """What the types alone cannot express: every numeric field within its range, a shard within the
    shards, and a planner and an environment their classes accept. One UsageError (exit 2) names the first field that
    is out, with its range."""
    for key, (kind, nullable) in numeric_fields().items():
        value = OmegaConf.select(cfg, key)
        if not (nullable if value is None else RANGES[key].holds(value)):
            what = "an integer" if kind is int else "a finite number"
            _refuse(key, value, f"must be {what} {RANGES[key]}{' or null' if nullable else ''}")
    if (cfg.llm.price_in_per_mtok is None) != (cfg.llm.price_out_per_mtok is None):
        unset = "in" if cfg.llm.price_in_per_mtok is None else "out"
        _refuse(f"llm.price_{unset}_per_mtok", "null", "must be set with the other price (USD per million tokens)")
    if cfg.eval.shard >= cfg.eval.num_shards:
        _refuse("eval.shard", cfg.eval.shard, f"must be an integer >= 0 and < eval.num_shards ({cfg.eval.num_shards})")
    build(cfg.planner, "planner")  # its parameters are checked by the planner itself
    build(cfg.env, "env")


def check_field(key: str, value: object, kind: type, allowed: Range) -> None:
    """A component's parameter (a planner's width, say), checked when the component is built, with the same
    message as `validate`."""
    if not isinstance(value, kind) or isinstance(value, bool) or not allowed.holds(float(value)):  # type: ignore[arg-type]
        _refuse(key, value, f"must be {'an integer' if kind is int else 'a finite number'} {allowed}")


def build(node: DictConfig, key: str) -> Any:
    """The component a config node describes (`_target_` and its parameters), built by Hydra's instantiate;
    a parameter it does not take or refuses ends in one UsageError naming `key`."""
    try:
        return instantiate(node)
    except InstantiationException as exc:
        if isinstance(exc.__cause__, UsageError):
            raise exc.__cause__ from None
        first = str(exc.__cause__ or exc).strip().splitlines()[0]
        raise UsageError(f"invalid {key} config ({first}): see `hplan config show` for its keys") from None


def check_at_most(key: str, value: int, most: int, why: str) -> None:
    """A bound that only the data knows (the episodes of a split, the trials of a task type), checked before
    anything is written: exit 2 with the range, like `validate`."""
    if value > most:
        _refuse(key, value, f"must be an integer in [1, {most}] ({why})")


def _refuse(key: str, value: object, rule: str) -> None:
    raise UsageError(f"invalid config value {key}={value}: {rule}")


def config_hash(node: DictConfig) -> str:
    """A short stable hash of a config node, written into artifact headers so runs never mix."""
    text = json.dumps(OmegaConf.to_container(node, resolve=True), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
