"""`hplan sweep`: a Hydra multirun of `hplan eval` over shards and/or variants, through Hydra's launcher
plugins (joblib on one machine, submitit on a SLURM cluster). Each job writes its own run folder; `hplan
merge` joins the shards. Jobs share the SQLite response cache, which is safe for concurrent writers.

Every job's config (and its shard of its split) is checked before any job starts, so a bad override is
refused whole with one line and exit 2, never half-way through a sweep with Hydra's traceback."""

from __future__ import annotations

import logging
import os
import sys

import hydra
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf

from hplan.config import CONF_DIR, compose, validate
from hplan.errors import UsageError


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def _job(cfg: DictConfig) -> dict:
    from hplan.stages.pipeline import evaluate

    OmegaConf.resolve(cfg)
    validate(cfg)
    OmegaConf.set_readonly(cfg, True)
    return evaluate(cfg, cfg.eval.split)["overall"]


def jobs(overrides: list[str]) -> list[list[str]]:
    """The override list of each job of the sweep, as Hydra's basic sweeper expands them."""
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
        return [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]
    except HydraException as exc:
        first = str(exc).strip().splitlines()[0]
        raise UsageError(f"invalid sweep override ({first}); see `hplan config groups`, `hplan config show`") from None


def run_sweep(overrides: list[str]) -> None:
    """Check every job, then hand Hydra `-m` and the overrides (it reads them from sys.argv). A job that
    fails raises its own error here (HYDRA_FULL_ERROR), for the CLI to report in one line. With one of
    Hydra's own flags (--help, --cfg job, ...) Hydra only prints: nothing to check."""
    from hplan.stages.pipeline import eval_episodes

    if not any(arg.startswith("-") for arg in overrides):
        for job in jobs(overrides):
            cfg = compose(job)
            eval_episodes(cfg, cfg.eval.split)
    sys.argv = ["hplan-sweep", "-m", *overrides]
    before = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    # Hydra points the root logger at the streams of the moment; a caller in this process (the Python API, a
    # test's CliRunner, whose streams close) gets its own logging back
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    try:
        _job()
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
        if before is None:
            del os.environ["HYDRA_FULL_ERROR"]
        else:
            os.environ["HYDRA_FULL_ERROR"] = before
