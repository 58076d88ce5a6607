"""`hplan report`: a static HTML report of one or more eval runs, one folder that opens from disk (no server,
no network, nothing fetched).

`index.html` holds what the runs are (provenance, as the tables say it), their metrics per task type with
95 % intervals side by side, the plots (matplotlib, inline SVG) and the episode browser: every episode of the
runs in one list, filtered in the page by split, task type, outcome and failure category (a few lines of plain
JavaScript, `report.js`). Each episode has a page of its own, `episodes/e<N>.html`, with one section per run:
the instruction, each planning step (the Adapter's prediction against the truth, the beam's rollouts with their
values and the choice, the executed sub-goal and the executor's feedback), the final goal conditions, and the
exact prompts and replies of each step, looked up in the run's response cache by the step's request keys.

The prompts are what makes a report large (about 100 calls of some 4 kB an episode, the same retrieved examples
and role texts in every episode of every run), so their lines are written once for the whole report, in
`lines.js`, and a page names them by index: each run's calls of an episode as their paragraphs (once each) of
line indices, deflated and base64 in the page, unpacked by the browser (`DecompressionStream`) when a step's
calls are opened. A run's table of planning steps, repetitive HTML, is deflated the same way and unpacked when
the page loads. Runs are read through `hplan.results`; the cache is opened read-only and never changed."""

from __future__ import annotations

import base64
import gc
import json
import os
import shutil
import tempfile
import time
import zlib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.resources import files
from pathlib import Path
from typing import Any

import jinja2
import pandas as pd
import yaml
from omegaconf import OmegaConf

from hplan import __version__, results
from hplan.alfred.dataset import Episode, config_episodes
from hplan.alfred.pddl import PddlArgs
from hplan.alfred.stats import subgoal_length
from hplan.alfred.vocab import TASK_TYPES
from hplan.artifacts import is_set_aside
from hplan.errors import UsageError
from hplan.failures import CATEGORIES
from hplan.intervals import METRICS
from hplan.llm.cache import PARAGRAPH, Recorded, ResponseCache
from hplan.planner.prompt import role_of
from hplan.report import plots
from hplan.tables import Provenance, Run, llm_label

MARKER = "report.json"  # what says a folder is an hplan report (so that a rebuild may replace it)
OUTCOMES = ("success", "failure", "errored")


@dataclass
class RunData:
    """One run as the report shows it: its label, folder, metrics.json (with manifest.json's fields), config,
    episodes and planning steps (hplan.results frames), and the recorded calls of its steps."""

    label: str
    path: Path
    metrics: dict[str, Any]
    config: dict[str, Any]
    episodes: pd.DataFrame
    steps: dict[str, list[dict[str, Any]]]  # episode id -> its planning steps, in order
    cache_note: str
    # the recorded calls coded for the pages (_code): request key -> (role, messages as [[role, [paragraph id,
    # ...]], ...] or None, replies as [[line index, ...], ...]); paragraph id -> [line index, ...]
    calls: dict[str, tuple[str, list[list[Any]] | None, list[list[int]]]] = field(default_factory=dict)
    paragraphs: dict[int, list[int]] = field(default_factory=dict)

    @property
    def split(self) -> str:
        return str(self.metrics.get("split"))

    def outcome(self, row: Mapping[str, Any]) -> str:
        return "errored" if row["errored"] else "success" if row["success"] else "failure"


@dataclass(frozen=True)
class Built:
    """What `build` wrote: the folder, its size, how many episode pages, how long it took."""

    out: Path
    bytes: int
    episodes: int
    runs: int
    seconds: float
    notes: list[str]


def runs_under(eval_dir: Path) -> list[Path]:
    """The finished eval runs in `eval_dir` (the folders holding a metrics.json, not those set aside), by name."""
    found = sorted(
        p.parent
        for p in eval_dir.glob("*/metrics.json")
        if not p.parent.name.startswith(".") and not is_set_aside(p.parent)
    )
    if not found:
        raise UsageError(f"no finished eval run in {eval_dir}: run `hplan eval` first, or name the run folders")
    return found


def build(run_dirs: Sequence[Path], out: Path) -> Built:
    """Write the report of `run_dirs` to `out` (whole or not at all; an earlier report there is replaced,
    anything else is refused)."""
    with _collector_paused():
        return _build(run_dirs, out)


@contextmanager
def _collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector paused: a build makes millions of small lists and dicts (the records,
    the calls) and frees few, so the collector would walk the growing heap again and again (half the time of
    a build of two full runs); the build leaves no cycles worth collecting before it ends."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _build(run_dirs: Sequence[Path], out: Path) -> Built:
    started = time.perf_counter()
    if not run_dirs:
        raise UsageError("name at least one run folder, e.g. hplan report runs/eval/offline/seed0/hindsight-valid_seen")
    if out.exists() and not (out / MARKER).is_file():
        raise UsageError(f"{out} exists and is not an hplan report: choose another --out")
    runs = [_load(Path(d)) for d in run_dirs]
    _label(runs)
    truth = _episodes(runs)
    lines = Lines()
    for run in runs:
        _recorded_calls(run, lines)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp"))
    try:
        pages = _write(runs, truth, lines, tmp)
        _replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return Built(out, size, pages, len(runs), time.perf_counter() - started, [r.cache_note for r in runs])


# --- reading the runs --------------------------------------------------------------------------------------------


def _load(path: Path) -> RunData:
    """A run folder through hplan.results (the frames of `load` and `load_steps`), with its metrics.json,
    manifest.json and config.yaml."""
    _, records = results.episode_records(path)  # read once for both frames
    metrics_path = path / "metrics.json"
    if not metrics_path.is_file():
        raise UsageError(
            f"{path} has no metrics.json (the run has not finished): run its `hplan eval` again to finish it"
        )
    metrics = json.loads(metrics_path.read_text())
    if (path / "manifest.json").is_file():
        metrics = {**json.loads((path / "manifest.json").read_text()), **metrics}
    config = yaml.safe_load((path / "config.yaml").read_text()) if (path / "config.yaml").is_file() else {}
    steps: dict[str, list[dict[str, Any]]] = {}
    for step in results.steps(records).to_dict("records"):
        steps.setdefault(step["episode_id"], []).append(step)
    episodes = results.frame(records, metrics.get("failure_of"))
    return RunData(path.name, path, metrics, config or {}, episodes, steps, "")


def _label(runs: list[RunData]) -> None:
    """Each run's label: its folder's name, with as many parent folders as make the labels distinct."""
    for depth in range(1, max(len(r.path.resolve().parts) for r in runs) + 1):
        labels = ["/".join(r.path.resolve().parts[-depth:]) for r in runs]
        if len(set(labels)) == len(labels):
            break
    for run, label in zip(runs, labels, strict=True):
        run.label = label


def _episodes(runs: Sequence[RunData]) -> dict[str, Episode]:
    """The runs' episodes by id, from the ALFRED data each run's config names: their instructions, ground
    truth and expert sub-goals."""
    sources = {(json.dumps(r.config.get("data"), sort_keys=True), r.split): r for r in runs}
    out = {}
    for run in sources.values():
        if not isinstance(run.config.get("data"), dict):
            raise UsageError(f"{run.path}/config.yaml is missing or has no data section: run its `hplan eval` again")
        out |= {e.id: e for e in config_episodes(OmegaConf.create(run.config["data"]), run.split)}
    return out


def _recorded_calls(run: RunData, lines: Lines) -> None:
    """The recorded requests of the run's steps, from the response cache its config names (read-only), coded
    with the report's `lines`."""
    keys = {k for steps in run.steps.values() for s in steps for k in s["requests"]}
    cache_path = Path(str((run.config.get("llm") or {}).get("cache_path", "")))
    if not keys:
        run.cache_note = (
            f"{run.label}: no request keys in its records (made before hplan recorded them, or no LLM calls): "
            "prompts not shown"
        )
        return
    if not cache_path.is_file():
        run.cache_note = f"{run.label}: its response cache {cache_path} is not here: every call is shown not cached"
        return
    cache = ResponseCache(cache_path, readonly=True)
    try:
        recorded = cache.recorded(sorted(keys))
    finally:
        cache.close()
    _code(run, recorded, lines)
    run.cache_note = f"{run.label}: {len(run.calls)} of {len(keys)} requests found in {cache_path}"


# --- writing ----------------------------------------------------------------------------------------------------


def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(files("hplan.report").joinpath("templates"))),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["pct"] = lambda x: "—" if x is None or x != x else f"{100 * x:.1f}"
    env.filters["interval"] = lambda ci: "" if not ci else f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
    env.filters["short"] = lambda t: plots.SHORT.get(t, t)
    env.filters["deflate"] = _deflate
    return env


def _write(runs: list[RunData], truth: Mapping[str, Episode], lines: Lines, out: Path) -> int:
    """The report's files in `out`; the number of episode pages."""
    env = _environment()
    templates = files("hplan.report").joinpath("templates")
    for asset in ("report.css", "report.js"):
        (out / asset).write_text(templates.joinpath(asset).read_text())
    ids = list(dict.fromkeys(i for r in runs for i in r.episodes["episode_id"]))
    page_of = {episode_id: f"episodes/e{n}.html" for n, episode_id in enumerate(ids)}
    rows = {r.label: {row["episode_id"]: row for row in r.episodes.to_dict("records")} for r in runs}
    (out / "episodes").mkdir()
    page = env.get_template("episode.html.j2")
    for episode_id in ids:
        sections = [_section(k, r, rows[r.label][episode_id], truth.get(episode_id)) for k, r in enumerate(runs)
                    if episode_id in rows[r.label]]  # fmt: skip
        html = page.render(episode_id=episode_id, episode=truth.get(episode_id), sections=sections, version=__version__)
        (out / page_of[episode_id]).write_text(html)
    (out / "lines.js").write_text(lines.script())
    index = env.get_template("index.html.j2").render(
        runs=runs,
        created=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        version=__version__,
        provenance=_provenance(runs).lines(),
        configs={r.label: yaml.safe_dump(r.config, sort_keys=False) for r in runs},
        comparison=_comparison(runs),
        failures=_failures(runs),
        figures=_figures(runs, truth),
        browser=_browser(runs, rows, ids, page_of, truth),
        categories=CATEGORIES,
        task_types=[t for t in TASK_TYPES if any((r.episodes["task_type"] == t).any() for r in runs)],
        splits=sorted({r.split for r in runs}),
        outcomes=OUTCOMES,
    )
    (out / "index.html").write_text(index)
    (out / MARKER).write_text(json.dumps({"hplan": __version__, "runs": [str(r.path) for r in runs]}, indent=2))
    return len(ids)


def _replace(tmp: Path, out: Path) -> None:
    """`tmp` becomes `out`; an earlier report there goes only once the new one is in place."""
    if out.exists():
        old = out.with_name(f".{out.name}.old{os.getpid()}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old)
    else:
        os.replace(tmp, out)


def _provenance(runs: Sequence[RunData]) -> Provenance:
    """How the runs were made, as the tables say it (hplan.tables.Provenance)."""
    table_runs = [
        Run(r.label, r.path / "metrics.json", r.metrics, r.config.get("planner") or {}) for r in runs
    ]  # fmt: skip
    return Provenance(f"hplan report of {len(runs)} run(s)", table_runs)


def _comparison(runs: Sequence[RunData]) -> list[dict[str, Any]]:
    """One row per task type and one overall: per run each metric, its interval and the episodes."""
    out = []
    for task_type in [*TASK_TYPES, None]:
        cells = []
        for r in runs:
            figures = (
                r.metrics.get("overall") if task_type is None else (r.metrics.get("by_task_type") or {}).get(task_type)
            ) or {}
            ci = r.metrics.get("ci") or {}
            bounds = (ci.get("overall") if task_type is None else (ci.get("by_task_type") or {}).get(task_type)) or {}
            cells.append({"episodes": figures.get("episodes"), **{m: (figures.get(m), bounds.get(m)) for m in METRICS}})
        if any(c["episodes"] for c in cells):
            out.append({"task_type": task_type or "all", "cells": cells})
    return out


def _failures(runs: Sequence[RunData]) -> list[tuple[str, str, list[int | None]]]:
    """The failure categories (hplan.failures) with each run's count; None where metrics.json has none."""
    return [(c, text, [(r.metrics.get("failures") or {}).get(c) for r in runs]) for c, text in CATEGORIES.items()]


def _figures(runs: Sequence[RunData], truth: Mapping[str, Episode]) -> list[tuple[str, str]]:
    """The plots as (caption, inline SVG)."""
    by_label = {r.label: r.metrics for r in runs}
    done = {r.label: r.episodes[~r.episodes["errored"]] for r in runs}
    backends = "; ".join(sorted({llm_label(r.metrics) for r in runs}))
    out = [
        ("Success rate per task type", plots.rates(by_label, "SR")),
        ("Goal-condition success per task type", plots.rates(by_label, "GC")),
        (f"LLM calls per episode ({backends})", plots.per_episode(done, "llm_calls", "LLM calls")),
        (
            f"Tokens per episode, prompt and completion ({backends})",
            plots.per_episode(
                {k: v.assign(tokens=v["prompt_tokens"] + v["completion_tokens"]) for k, v in done.items()},
                "tokens",
                "tokens",
            ),
        ),
        (f"Cost per episode in USD ({backends})", plots.per_episode(done, "cost_usd", "cost (USD)")),
    ]
    for split in sorted({r.split for r in runs}):
        ran = {i for r in runs if r.split == split for i in r.episodes["episode_id"]}
        of_split = [truth[i] for i in ran if i in truth]  # the expert on the episodes the runs ran
        expert = pd.Series([subgoal_length(e) for e in of_split], [e.trial.task_type for e in of_split])
        means = expert.groupby(level=0).mean().to_dict()
        split_runs = {r.label: done[r.label] for r in runs if r.split == split}
        out.append((f"Sub-goal length on {split}", plots.lengths(split, split_runs, means)))
    return out


def _browser(
    runs: Sequence[RunData],
    rows: Mapping[str, Mapping[str, Mapping[str, Any]]],
    ids: Sequence[str],
    page_of: Mapping[str, str],
    truth: Mapping[str, Episode],
) -> list[dict[str, Any]]:
    """The episode list: per episode its split, task type, instruction, and per run its outcome, failure
    category and page link; `tags` are what the filters match ("<run>:<outcome>", "<run>:<category>")."""
    out = []
    for episode_id in ids:
        first = next(rows[r.label][episode_id] for r in runs if episode_id in rows[r.label])
        cells, tags = [], []
        for k, r in enumerate(runs):
            row = rows[r.label].get(episode_id)
            if row is None:
                cells.append(None)
                continue
            outcome, category = r.outcome(row), row["failure"] or "unknown"
            cells.append({"outcome": outcome, "category": category, "href": f"{page_of[episode_id]}#r{k}"})
            tags += [f"{k}:{outcome}", f"{k}:{category}"]
        episode = truth.get(episode_id)
        out.append(
            {
                "id": episode_id,
                "split": first["split"],
                "task_type": first["task_type"],
                "instruction": episode.task_desc if episode else "",
                "cells": cells,
                "tags": " ".join(tags),
            }
        )
    return out


def _section(k: int, run: RunData, row: Mapping[str, Any], episode: Episode | None) -> dict[str, Any]:
    """One run's view of one episode: its outcome, its planning steps and its calls (packed)."""
    truth = PddlArgs.of_trial(episode.trial).as_dict() if episode else {}
    steps = run.steps.get(row["episode_id"], [])
    keys = [key for s in steps for key in s["requests"]]
    return {
        "anchor": f"r{k}",
        "label": run.label,
        "run": run,
        "row": row,
        "outcome": run.outcome(row),
        "category": CATEGORIES.get(row["failure"] or "", ""),
        "truth": truth,
        "steps": steps,
        "recorded": bool(keys),
        "calls": _pack([s["requests"] for s in steps], run),
    }


class Lines:
    """The report's lines of prompts and replies, each once, by index: `lines.js`, which every page loads."""

    def __init__(self) -> None:
        self.index: dict[str, int] = {}

    def of(self, text: str) -> int:
        return self.index.setdefault(text, len(self.index))

    def script(self) -> str:
        return f"const LINES = {json.dumps(list(self.index), ensure_ascii=False, separators=(',', ':'))};\n"


def _roles(recorded: Recorded) -> dict[str, str]:
    """Each recorded request's role, told by its first message (each distinct one read once)."""
    by_first: dict[tuple[int, ...], str] = {}
    out = {}
    for key, (refs, _) in recorded.calls.items():
        first = tuple(refs[0][1]) if refs else ()
        if first not in by_first:
            text = PARAGRAPH.join("\n".join(recorded.lines[j] for j in recorded.paragraphs[i]) for i in first)
            by_first[first] = role_of(text) or "unknown"
        out[key] = by_first[first]
    return out


def _code(run: RunData, recorded: Recorded, lines: Lines) -> None:
    """The run's recorded calls for its pages (RunData.calls, .paragraphs): their lines as the report's `lines`,
    each distinct reply split once."""
    line = {j: lines.of(text) for j, text in recorded.lines.items()}
    run.paragraphs = {i: [line[j] for j in ids] for i, ids in recorded.paragraphs.items()}
    replies: dict[str, list[int]] = {}
    for text in {t for _, texts in recorded.calls.values() for t in texts}:
        replies[text] = [lines.of(part) for part in text.split("\n")]
    roles = _roles(recorded)
    run.calls = {key: (roles[key], refs, [replies[t] for t in texts]) for key, (refs, texts) in recorded.calls.items()}


def _pack(steps: Sequence[Sequence[str]], run: RunData) -> str:
    """The calls of one run's episode for its page: JSON {"p": [[line index, ...] per paragraph], "s": [[call,
    ...] per step]}, a call [its request key's first 12 characters, role, [[role, [paragraph index, ...]], ...]
    or null where the cache holds no messages, [[line index, ...] per reply]], or its key alone where the cache
    does not hold it; each paragraph once, deflated and base64'd."""
    index: dict[int, int] = {}  # the cache's paragraph id -> its index in "p"

    def call(key: str) -> list[Any]:
        if key not in run.calls:
            return [key[:12]]
        role, refs, replies = run.calls[key]
        messages = (
            None if refs is None else [[who, [index.setdefault(i, len(index)) for i in ids]] for who, ids in refs]
        )
        return [key[:12], role, messages, replies]

    calls = [[call(key) for key in keys] for keys in steps]
    return _deflate(json.dumps({"p": [run.paragraphs[i] for i in index], "s": calls}, separators=(",", ":")))


def _deflate(text: str) -> str:
    """`text` deflated and base64'd, for the page's script to unpack."""
    return base64.b64encode(zlib.compress(text.encode(), 6)).decode("ascii")


def describe(built: Built) -> list[str]:
    """What a finished build says: where, how big, how long, and what each run's calls came from."""
    return [
        f"wrote {built.out}/index.html: {built.runs} run(s), {built.episodes} episode pages, "
        f"{built.bytes / 1e6:.1f} MB, in {built.seconds:.1f} s",
        *built.notes,
    ]
