"""Components by configuration: every planner and LLM config composes and builds, and a new planner is one
class and one YAML (the toy planner in tests/toy, found through Hydra's search path)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from conftest import records

from hplan.config import CONF_DIR, build, compose
from hplan.llm.backends import Backend
from hplan.models import backend_class
from hplan.planner.base import Planner
from hplan.stages import pipeline

TOY = Path(__file__).parent / "toy"


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


@pytest.mark.parametrize("planner", options("planner"))
@pytest.mark.parametrize("llm", options("llm"))
def test_every_planner_and_llm_config_composes_and_builds(planner, llm):
    cfg = compose([f"planner={planner}", f"llm={llm}"])
    built = build(cfg.planner, "planner")
    assert isinstance(built, Planner) and built.name == cfg.planner.name
    assert build(cfg.env, "env") is not None
    assert issubclass(backend_class(cfg.llm), Backend)


def test_a_new_planner_is_one_class_and_one_yaml(alfred_root, cache_dir, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TOY))
    where = [f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"runs_dir={tmp_path}"]
    cfg = compose([*where, f"hydra.searchpath=[file://{TOY / 'conf'}]", "planner=toy", "eval.limit=3"])
    metrics = pipeline.evaluate(cfg, "valid_seen")
    assert metrics["planner"] == "toy" and metrics["episodes"] == 3
    runs = records(pipeline.eval_dir(cfg, "valid_seen") / "episodes.jsonl")
    assert all(r["executed"][-1] == "Stop : NIL" and r["executed"][0].startswith("PickupObject") for r in runs)
    assert "toy_planner" in sys.modules


def test_an_unknown_planner_parameter_is_refused_with_its_name():
    from hplan.errors import UsageError

    with pytest.raises(UsageError, match="planner.breadth=0: must be an integer >= 1"):
        compose(["planner.breadth=0"])
    with pytest.raises(UsageError, match="unexpected keyword argument 'replan'"):
        compose(["+planner.replan=false"])
