"""The `hplan` command line. Each command composes the Hydra config from the package's conf/ with the
overrides given after its options (`hplan replay --split valid_seen executor.max_fails=5`) and calls one
stage, in the workspace (`--workdir`, $HPLAN_HOME, else the current folder). `hplan config groups` and `hplan
config show` show the configuration itself."""

from __future__ import annotations

import os
import shlex
import sys
import warnings
from collections.abc import Callable
from functools import partial, wraps
from pathlib import Path
from typing import Any, NoReturn

import typer
from omegaconf import OmegaConf
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from typer.core import TyperCommand

from hplan import __version__
from hplan.alfred.dataset import Episode, check_split, config_episodes, read_split_file
from hplan.alfred.stats import split_stats
from hplan.alfred.vocab import TASK_TYPES
from hplan.config import compose, config_groups, slug, workspace
from hplan.errors import HplanError, HplanWarning, Interrupted, RunFailed, UsageError
from hplan.intervals import METRICS
from hplan.llm.backends import BudgetExceeded
from hplan.llm.cli import app as llm_app


class OverridesCommand(TyperCommand):
    """A command that takes Hydra overrides (`key=value` words) after its options: its usage line says so.
    Only the overrides are extra arguments, so a mistyped option is "No such option", not an override."""

    def collect_usage_pieces(self, ctx: typer.Context) -> list[str]:
        return [*super().collect_usage_pieces(ctx), "[OVERRIDES]..."]


OVERRIDES: dict[str, Any] = {
    "cls": OverridesCommand,
    "context_settings": {"allow_extra_args": True},
    "epilog": "OVERRIDES are Hydra's key=value words, e.g. planner=no_adapter llm=gpt-4-turbo executor.max_fails=5: "
    "`hplan config groups` lists the groups (planner=, llm=, ...) and their options, `hplan config show "
    "[OVERRIDES]` prints the config they make.",
}
app = typer.Typer(help="The Hindsight Planner on ALFRED.", no_args_is_help=True)
data_app = typer.Typer(help="ALFRED's data: statistics and validation.", no_args_is_help=True)
config_app = typer.Typer(help="The configuration: groups, options and the composed config.", no_args_is_help=True)
app.add_typer(data_app, name="data")
app.add_typer(config_app, name="config")
app.add_typer(llm_app, name="llm")
console = Console()
errors = Console(stderr=True)


def reports_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn an HplanError into one red line on stderr and its exit code (2 for usage errors), and Ctrl-C into
    one that says how to resume (exit 130)."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except HplanError as exc:
            _fail(exc)
        except HplanWarning as exc:  # a warning Python's filter turned into an error (-W error)
            _fail(RunFailed(f"{exc} (a warning; Python's warning filter made it an error and the run stop)"))
        except KeyboardInterrupt:  # a stage without a count of its own to report (pool, relabel)
            _fail(Interrupted("stopped by Ctrl-C; what was finished is kept"))
        except PermissionError as exc:
            # reading or writing: the data layer names unreadable inputs itself, so this is mostly an output
            errors.print(
                f"[bold red]error:[/] cannot access {exc.filename} (permission denied): fix its permissions or "
                "choose another place (runs_dir=..., data.root=...)",
                highlight=False,
                soft_wrap=True,
            )
            raise typer.Exit(2) from None

    return wrapper


def _show_warning(
    python: Callable[..., None],
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: str | None = None,
) -> None:
    """hplan's own warnings as one yellow line on stderr; any other as Python shows it (`python`, with
    `warnings.showwarning`'s arguments)."""
    if issubclass(category, HplanWarning):
        errors.print(f"[bold yellow]warning:[/] {message}", highlight=False, soft_wrap=True)
    else:
        python(message, category, filename, lineno, file, line)


def _fail(exc: HplanError) -> NoReturn:
    """The error's red line, how to resume a run that stopped, and its exit code."""
    errors.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
    if isinstance(exc, Interrupted | BudgetExceeded):
        errors.print(f"resume with: {shlex.join(['hplan', *sys.argv[1:]])}", highlight=False, soft_wrap=True)
    raise typer.Exit(exc.exit_code) from None


def episodes_of(cfg: Any, split: str, limit: int | None = None) -> list[Episode]:
    episodes = config_episodes(cfg.data, split)
    return episodes[:limit] if limit else episodes


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def pct(x: float | None) -> str:
    """A rate as percent; — where it is undefined (no episodes)."""
    return "—" if x is None else f"{100 * x:.2f}"


def metrics_table(metrics: dict[str, Any], title: str) -> Table:
    """The metrics overall and per task type, each with its 95 % interval where the run has them (eval)."""
    ci = metrics.get("ci")
    caption = ci and f"below each rate: its {ci['method']}"
    table = Table(title=title, title_justify="left", caption=caption, caption_justify="left")
    for col in ("task type", "episodes", "SR %", "GC %", "PLWSR %", "PLWGC %"):
        table.add_column(col, justify="left" if col == "task type" else "right")
    rows = [*metrics["by_task_type"].items(), ("all", metrics["overall"])]
    for name, m in rows:
        bounds = (ci["overall"] if name == "all" else ci["by_task_type"].get(name, {})) if ci else {}
        cells = [pct(m[k]) + (f"\n{100 * b[0]:.1f}–{100 * b[1]:.1f}" if (b := bounds.get(k)) else "") for k in METRICS]
        table.add_row(name, str(m["episodes"]), *cells, style="bold" if name == "all" else None)
    return table


def _print_version(value: bool) -> None:
    if value:
        console.print(f"hplan {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
@reports_errors
def main(
    ctx: typer.Context,
    workdir: Path = typer.Option(
        None,
        help="The workspace: data/ and runs/ go in it and every relative path is read under it "
        "(default: $HPLAN_HOME, else the current folder).",
        show_default=False,
    ),
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print hplan's version and exit."
    ),
) -> None:
    """Run the command in the workspace, hplan's warnings shown as one line, and return to the folder it
    started in after it, Python's warnings as they were (so that the CLI leaves a Python process that calls it
    as it was)."""
    ctx.call_on_close(partial(os.chdir, os.getcwd()))
    os.chdir(workspace(workdir))
    ctx.call_on_close(partial(setattr, warnings, "showwarning", warnings.showwarning))
    warnings.showwarning = partial(_show_warning, warnings.showwarning)


@app.command(**OVERRIDES)
@reports_errors
def replay(
    ctx: typer.Context,
    split: str = typer.Option("valid_unseen", help="A split of the split file."),
    plan: str = typer.Option(
        "expert", help="expert (the expert's instances), expert-types (types only) or stop (Stop at once)."
    ),
    name: str = typer.Option(None, help="The run's name under runs/replay/ (default: <split>-<plan>)."),
    limit: int = typer.Option(None, min=1, help="Only the first N episodes."),
    overwrite: bool = typer.Option(False, help="Replace an existing run of that name."),
) -> None:
    """Replay the expert rollout of every episode through the symbolic executor and score it."""
    from hplan.stages.replay import run_replay

    cfg = compose(ctx.args)
    episodes = episodes_of(cfg, split, limit)
    out = Path(cfg.runs_dir) / "replay" / (name or f"{split}-{plan}")
    with progress_bar() as bar:
        metrics = run_replay(
            cfg, episodes, plan, out, overwrite, _counting_bar(bar, f"replay {split} ({plan})", len(episodes))
        )
    console.print(
        metrics_table(metrics, f"replay --plan {plan} on {split}: symbolic executor, {len(episodes)} episodes")
    )
    if metrics["failure_causes"]:
        causes = ", ".join(f"{k} {v}" for k, v in metrics["failure_causes"].items())
        console.print(f"failed sub-goals by cause: {causes}")
    console.print(f"wrote {out}/episodes.jsonl and metrics.json")


@data_app.command("stats", **OVERRIDES)
@reports_errors
def data_stats(ctx: typer.Context, split: str = typer.Option("valid_seen", help="A split of the split file.")) -> None:
    """Episodes, trials and scenes per task type, and the expert's mean sub-goal lengths (Table 4)."""
    cfg = compose(ctx.args)
    df = split_stats(episodes_of(cfg, split))
    table = Table(
        title=f"{split}: expert interaction sub-goals without Stop (paper Table 4 beside)", title_justify="left"
    )
    headers = ["task type", "episodes", "trials", "scenes", "per trial", "per episode", "expert L", "paper"]
    for col in headers:
        table.add_column(col, justify="left" if col == "task type" else "right")
    for name, r in df.iterrows():
        paper = "" if r["paper_table4"] != r["paper_table4"] else f"{r['paper_table4']:.2f}"
        counts = [f"{r[c]:.0f}" for c in ("episodes", "trials", "scenes")]
        lengths = [f"{r[c]:.2f}" for c in ("subgoals_per_trial", "subgoals_per_episode")]
        lengths.append(f"{r['expert_L_per_trial']:.1f}")
        table.add_row(str(name), *counts, *lengths, paper)
    console.print(table)


@data_app.command("check", **OVERRIDES)
@reports_errors
def data_check(
    ctx: typer.Context,
    split: list[str] = typer.Option(None, help="Splits to check (repeatable; default: every split of the file)."),
) -> None:
    """Validate every file of the chosen splits; list each problem and go on. Exit 1 if any."""
    cfg = compose(ctx.args)
    root, cap = Path(cfg.data.root), cfg.data.max_file_mb
    splits = split or sorted(read_split_file(root, cfg.data.split_file, cap))
    problems = 0
    for name in splits:
        for err in check_split(root, cfg.data.split_file, name, cap):
            problems += 1
            console.print(f"{err.path}: {err.problem}", highlight=False, soft_wrap=True)
    if problems:
        console.print(f"[bold red]{problems} problem(s)[/] in {', '.join(splits)}")
        raise typer.Exit(1)
    console.print(f"[green]no problems[/] in {', '.join(splits)}")


@config_app.command("groups")
@reports_errors
def show_groups() -> None:
    """Each config group a command takes (planner=, llm=, ...) with its options; * marks the default."""
    rows = config_groups()
    width = max(len(name) for name, _, _ in rows) + 2
    for name, options, chosen in rows:
        marked = ", ".join(f"{o}*" if o == chosen else o for o in options)
        console.print(f"{name + '=':<{width}}{marked}", highlight=False, soft_wrap=True)
    console.print("(* the default; a group without one is off unless given)", highlight=False)


@config_app.command("show", **OVERRIDES)
@reports_errors
def show_config(ctx: typer.Context) -> None:
    """The config these overrides make, resolved: what a command given them runs with."""
    cfg = compose(ctx.args)
    typer.echo(f"# workspace {os.getcwd()}: the relative paths below are read under it")
    typer.echo(OmegaConf.to_yaml(cfg), nl=False)


def _counting_bar(bar: Progress, description: str, total: int, label: str = "SR") -> Callable[[dict[str, Any]], None]:
    """A progress task and the callback that advances it, showing the running success rate of the episodes
    scored so far and, apart from the failed ones, those that errored (LLM calls failed: not scored)."""
    task = bar.add_task(description, total=total, status="")
    done = {"ok": 0, "failed": 0, "errored": 0}

    def tick(record: dict[str, Any]) -> None:
        outcome = "errored" if record.get("errored") else "ok" if record.get("goal", {}).get("success") else "failed"
        done[outcome] += 1
        scored = done["ok"] + done["failed"]
        status = f"{label} {pct(done['ok'] / scored if scored else None)}%, {done['failed']} failed"
        errored = f", [yellow]{done['errored']} errored[/]" if done["errored"] else ""
        bar.update(task, advance=1, status=status + errored)

    return tick


def _describe(cfg: Any) -> str:
    from hplan.models import backend_class

    return f"planner {cfg.planner.name}, {backend_class(cfg.llm).describe(cfg.llm)}, symbolic executor"


@app.command(**OVERRIDES)
@reports_errors
def pool(ctx: typer.Context) -> None:
    """Draw the few-shot pool: pool.per_type train trajectories per task type (the paper's 20, 140 in all)."""
    from hplan.stages.pipeline import make_pool

    cfg = compose(ctx.args)
    path = make_pool(cfg)
    console.print(f"pool: {path} ({cfg.pool.per_type} per task type, seed {cfg.pool.seed})")


def _over_pool(ctx: typer.Context, stage: str) -> None:
    """Run `stage` (collect or relabel) over the pool tasks with a progress bar."""
    from hplan.stages import pipeline

    cfg = compose(ctx.args)
    total = cfg.collect.limit or len(TASK_TYPES) * cfg.pool.per_type
    label = "SR" if stage == "collect" else "collected SR"
    with progress_bar() as bar:
        out = getattr(pipeline, stage)(cfg, _counting_bar(bar, f"{stage} ({_describe(cfg)})", total, label))
    console.print(f"wrote {out}")


@app.command(**OVERRIDES)
@reports_errors
def collect(ctx: typer.Context) -> None:
    """Run the planner on the pool tasks (leave-one-out, Actor_gt only): the rollouts to relabel."""
    _over_pool(ctx, "collect")


@app.command(**OVERRIDES)
@reports_errors
def relabel(ctx: typer.Context) -> None:
    """Relabel the collected rollouts into hindsight samples (Think, completion, critic value; each checked)."""
    _over_pool(ctx, "relabel")


@app.command("eval", **OVERRIDES)
@reports_errors
def evaluate(
    ctx: typer.Context,
    split: str = typer.Option(None, help="A split of the split file (default: eval.split)."),
    limit: int = typer.Option(None, min=1, help="Only the first N episodes (eval.limit): a run of its own, -first<N>."),
    retry_errored: bool = typer.Option(False, help="Rerun the episodes an earlier run marked errored."),
    overwrite: bool = typer.Option(False, help="Start the run over; the earlier one is set aside whole, not deleted."),
) -> None:
    """Deploy the planner on every episode of a split: episodes.jsonl and metrics.json in the run's folder under
    eval.dir (<planner>-<split>, -first<N> for --limit); an unfinished run resumes, a finished one is reused."""
    from hplan.stages.pipeline import eval_dir, eval_episodes
    from hplan.stages.pipeline import evaluate as run_eval

    overrides = list(ctx.args) + ([f"eval.limit={limit}"] if limit else [])
    cfg = compose(overrides)
    split = split or cfg.eval.split
    total = len(eval_episodes(cfg, split))
    with progress_bar() as bar:
        tick, say = _counting_bar(bar, f"eval {split}", total), partial(console.print, highlight=False, soft_wrap=True)
        metrics = run_eval(cfg, split, tick, retry_errored, overwrite, say)
    from hplan.tables import coverage

    console.print(metrics_table(metrics, f"eval on {split}: {_describe(cfg)}, {coverage(metrics)}"))
    calls = ", ".join(f"{k} {v:.1f}" for k, v in metrics["llm_calls"]["per_episode_mean"].items())
    console.print(f"LLM calls per episode: {calls}; parse failures {metrics['parse_failures']}")
    if metrics["errored"]:
        console.print(
            f"[yellow]{metrics['errored']} episode(s) errored[/] (LLM calls failed past the retry budget): "
            "rerun with --retry-errored"
        )
    console.print(f"wrote {eval_dir(cfg, split)}/episodes.jsonl and metrics.json")


@app.command(**OVERRIDES)
@reports_errors
def merge(ctx: typer.Context, split: str = typer.Option(None, help="The split (default: eval.split).")) -> None:
    """Join the shard runs of an eval (eval.num_shards=N) into one run, checking none is missing or doubled."""
    from hplan.stages.pipeline import eval_dir
    from hplan.stages.pipeline import merge as run_merge

    cfg = compose(ctx.args)
    split = split or cfg.eval.split
    metrics = run_merge(cfg, split)
    console.print(metrics_table(metrics, f"merged {cfg.eval.num_shards} shards of {split}: {_describe(cfg)}"))
    console.print(f"wrote {eval_dir(compose([*ctx.args, 'eval.num_shards=1', 'eval.shard=0']), split)}")


@app.command()
@reports_errors
def repair(path: Path = typer.Argument(..., help="A JSONL artifact: a pool, rollouts.jsonl, episodes.jsonl.")) -> None:
    """Keep every good record of a JSONL artifact with damaged lines; the original is kept beside it."""
    from hplan.artifacts import repair_jsonl

    kept, dropped, aside = repair_jsonl(path)
    if aside is None:
        console.print(f"{path}: no damaged line, {kept} records; left as it was", highlight=False, soft_wrap=True)
        return
    console.print(
        f"{path}: kept {kept} records, dropped line(s) {', '.join(map(str, dropped))}; the original is {aside}. "
        "Run its stage again to redo what was dropped.",
        highlight=False,
        soft_wrap=True,
    )


# Hydra's own flags (--help, --cfg job, ...) reach Hydra
@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []})
@reports_errors
def sweep(ctx: typer.Context) -> None:
    """A Hydra multirun of `hplan eval` (joblib launcher locally, hydra/launcher=slurm on a cluster), e.g.
    `hplan sweep hydra/launcher=joblib eval.num_shards=2 eval.shard=0,1`; then `hplan merge`."""
    from hplan.sweep import run_sweep

    run_sweep(list(ctx.args))


@app.command()
@reports_errors
def compare(
    run_a: Path = typer.Argument(..., help="A run folder (e.g. runs/eval/offline/seed0/hindsight-valid_seen)."),
    run_b: Path = typer.Argument(..., help="The run folder to compare it with."),
    intersect: bool = typer.Option(False, help="Compare runs over different episodes on those both ran."),
) -> None:
    """A against B on the same episodes, paired: SR and GC differences with intervals, McNemar, wins each way."""
    from hplan import compare as c

    result = c.compare(c.load(run_a), c.load(run_b), intersect)
    console.print(c.table(result))
    for line in c.notes(result):
        console.print(line, highlight=False, soft_wrap=True)


def _table_names(incomplete: str) -> list[str]:
    """Shell completion of `--table`: the registered tables."""
    from hplan.tables import TABLES

    return [name for name in TABLES if name.startswith(incomplete)]


@app.command()
@reports_errors
def report(
    runs: list[Path] = typer.Argument(None, help="Eval run folders (default: every finished run under eval.dir)."),
    out: Path = typer.Option(None, help="The report's folder (default: runs/report; an earlier report is replaced)."),
) -> None:
    """A static HTML report of eval runs, one folder that opens from disk: metrics with intervals, provenance,
    plots, and an episode browser with every planning step and its prompts and replies from the cache."""
    from hplan import report as r

    cfg = compose([])
    built = r.build(runs or r.runs_under(Path(cfg.eval.dir)), out or Path(cfg.runs_dir) / "report")
    for line in r.describe(built):
        console.print(line, highlight=False, soft_wrap=True)


@app.command(**OVERRIDES)
@reports_errors
def tables(
    ctx: typer.Context,
    which: list[str] = typer.Option(
        None,
        "--table",
        help="A registered table (repeatable; default all; `--list` names them).",
        autocompletion=_table_names,
    ),
    listing: bool = typer.Option(False, "--list", help="List the registered tables and exit."),
    out: Path = typer.Option(None, help="Where the .md, .csv and .tex files go (default: runs/tables/<model>)."),
    seeds: str = typer.Option(None, help="table3 over these pool seeds, e.g. 0,1,2 (each seed's eval.dir)."),
    allow_subset: bool = typer.Option(
        False, help="Table a run over part of its split (--limit) where no whole-split run exists; the header says so."
    ),
) -> None:
    """Write the paper's tables from the eval runs of whole splits (Markdown, CSV, LaTeX, each with how it was
    made)."""
    from hplan import tables as t
    from hplan.stages.pipeline import episodes

    if listing:
        width = max(map(len, t.TABLES))
        for spec in t.TABLES.values():
            reads = ", ".join(spec.planners) or "every run present"
            console.print(f"{spec.name:<{width}}  {spec.summary} (reads: {reads})", soft_wrap=True, highlight=False)
        return
    specs = [t.table_spec(name) for name in which or t.TABLES]
    cfg = compose(ctx.args)
    dirs = [compose([*ctx.args, f"pool.seed={s}"]).eval.dir for s in _seed_list(seeds)] if seeds else [cfg.eval.dir]
    sources = t.Sources(
        tuple(Path(d) for d in dirs),
        lambda: {s: split_stats(episodes(cfg, s))["subgoals_per_episode"].drop("all").to_dict() for s in t.SPLITS},
    )
    out = out or Path(cfg.runs_dir) / "tables" / slug(cfg.llm.model)
    for spec in specs:
        df, prov = spec.make(sources)
        if not allow_subset:
            t.refuse_subsets(prov)
        paths = t.write_table(spec.name, df, prov, out)
        console.print(f"{spec.name}: " + ", ".join(str(p) for p in paths))
        console.print(t.to_markdown(df, prov.lines()), markup=False, highlight=False)


def _seed_list(text: str) -> list[int]:
    """`--seeds 0,1,2` as pool seeds."""
    try:
        seeds = [int(part) for part in text.split(",")]
    except ValueError:
        raise UsageError(f"--seeds {text!r}: give pool seeds separated by commas, e.g. --seeds 0,1,2") from None
    if len(set(seeds)) < 2:
        raise UsageError(f"--seeds {text!r}: give at least two different pool seeds, e.g. --seeds 0,1,2")
    return seeds


@app.command(**OVERRIDES)
@reports_errors
def robustness(
    ctx: typer.Context,
    split: str = typer.Option("valid_seen", help="A split of the split file."),
    limit: int = typer.Option(None, min=1, help="Only the first N episodes (a quick look)."),
) -> None:
    """SR against the executor's failure rate: hindsight, llm_planner and open_loop at interact_failure_prob
    0, 0.05, 0.1, 0.2, 0.3 (runs reused), then a table with intervals and a plot (PNG, SVG)."""
    from hplan import robustness as r

    overrides = list(ctx.args) + ([f"eval.limit={limit}"] if limit else [])

    def done(planner: str, rate: float, metrics: dict[str, Any]) -> None:
        console.print(f"{planner} at {r.KNOB}={rate:g}: SR {pct(metrics['overall']['SR'])} % ({metrics['episodes']})")

    folder = r.run_grid(overrides, split, done=done)
    cfg = compose(overrides)
    paths = r.write(folder, split, Path(cfg.runs_dir) / "tables" / slug(cfg.llm.model))
    console.print("robustness: " + ", ".join(str(p) for p in paths))


@app.command(**OVERRIDES)
@reports_errors
def estimate(
    ctx: typer.Context,
    split: str = typer.Option(None, help="The eval's split (default: eval.split)."),
    table: str = typer.Option(None, help="A table's make target instead: table2, table3, table4 or table5."),
    limit: int = typer.Option(None, min=1, help="Sample about N episodes per split and scale to the whole split."),
) -> None:
    """The bill before the run: calls, tokens and $ for the model llm= names, from an offline run of the same
    stages in a private folder (`hplan estimate --table table3 --limit 20 llm=gpt-4-turbo`)."""
    from hplan import estimate as e

    with progress_bar() as bar:
        bill = e.estimate(
            list(ctx.args), split, table, limit, lambda what, total: _counting_bar(bar, what, total, "offline SR")
        )
    console.print(e.table(bill))
    for line in e.notes(bill):
        console.print(line, highlight=False, soft_wrap=True, markup=False)
