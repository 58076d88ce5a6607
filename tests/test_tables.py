"""The paper's tables from fabricated run folders: values in the right cells, honest headers, clear errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pandas as pd
import pytest
from conftest import episode_record

from hplan import tables
from hplan.alfred.vocab import TASK_TYPES
from hplan.errors import UsageError

OFFLINE = {"backend": "offline", "model": "offline", "description": "offline in-context backend (no LLM)"}
GPT4 = {"backend": "openai", "model": "gpt-4-turbo", "description": ""}
EXECUTOR = {
    "max_steps": 1000,
    "max_fails": 10,
    "grid": 0.25,
    "view_radius": 2.5,
    "visible_distance": 1.5,
    "interact_failure_prob": 0.0,
    "nav_failure_prob": 0.0,
    "seed": 0,
}


def rates(sr: float, gc: float, episodes: int = 10) -> dict:
    return {"episodes": episodes, "SR": sr, "GC": gc, "PLWSR": sr / 2, "PLWGC": gc / 2}


def write_run(
    eval_dir: Path, planner: str, split: str, sr: float = 0.31, gc: float = 0.45, config: str | None = None, **extra
) -> Path:
    """A metrics.json shaped like `hplan eval`'s, under <eval_dir>/<planner>-<split>/, and `config` as its
    config.yaml where given."""
    metrics = {
        "stage": "eval",
        "split": split,
        "planner": planner,
        "episodes": 20,
        "llm": OFFLINE,
        "executor": EXECUTOR,
        "overall": rates(sr, gc, 20),
        "by_task_type": {t: rates(0.1 * (i + 1), 0.5) for i, t in enumerate(TASK_TYPES)},
        "subgoal_length": {t: 2.0 + i + 0.123 for i, t in enumerate(TASK_TYPES)},
        "llm_calls": {"per_episode_mean": {"adapter": 1.0, "actor": 2.0, "critic": 3.0, "total": 6.0}, "total": 120},
        "tokens": {"prompt": 0, "completion": 0},
        "cost_usd": 0.0,
        "cache": {"hits": 0, "misses": 120},
        "git_commit": "abc1234",
        "config_hash": f"hash-{planner}-{split}",
        "created": "2026-12-12T20:00:00Z",
        "wall_s": 1.0,
    }
    metrics.update(extra)
    folder = eval_dir / f"{planner}-{split}"
    folder.mkdir(parents=True)
    (folder / "metrics.json").write_text(json.dumps(metrics))
    if config is not None:
        (folder / "config.yaml").write_text(config)
    return folder


def all_runs(eval_dir: Path, planners, splits=tables.SPLITS) -> None:
    for planner in planners:
        for split in splits:
            write_run(eval_dir, planner, split)


def read_csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, comment="#", index_col=0)


def test_table2_percent_cells_and_extra_planners(tmp_path):
    for i, planner in enumerate(tables.PLANNERS):
        write_run(tmp_path, planner, "valid_seen", sr=0.1 * i, gc=0.2 * i)
        write_run(tmp_path, planner, "valid_unseen", sr=0.05 * i, gc=0.3)
    write_run(tmp_path, "react", "valid_unseen", sr=0.123, gc=0.456)  # another planner, one split only
    df, prov = tables.table2(tmp_path)
    assert list(df.index) == [*tables.PLANNERS, "react", "paper: HLSM", "paper: Socratic-Planner"]
    assert df.loc["hindsight", "valid_seen SR"] == 0.0
    assert df.loc["llm_planner", "valid_seen GC"] == 20.0
    assert df.loc["oracle", "valid_seen SR"] == 30.0 and df.loc["oracle", "valid_unseen SR"] == 15.0
    assert df.loc["react", "valid_unseen SR"] == 12.3 and df.loc["react", "valid_unseen GC"] == 45.6
    assert math.isnan(df.loc["react", "valid_seen SR"])
    assert "paper valid_unseen SR" in df.columns
    assert len(prov.runs) == 9 and "run react-valid_unseen" in str(prov)


def test_header_names_backend_split_episodes_commit_and_offline_description(tmp_path):
    all_runs(tmp_path, tables.ABLATIONS)
    df, prov = tables.table3(tmp_path)
    assert list(df.index) == ["Hindsight Planner", "w/o Adapter", "w/o hindsight"]
    assert df.loc["w/o Adapter", "valid_unseen SR"] == 31.0 and df.loc["w/o Adapter", "valid_seen GC"] == 45.0
    text = str(prov)
    assert "LLM: offline in-context backend (no LLM)" in text
    assert "model offline" not in text and "DIFFERS" not in text
    assert "executor: max_steps=1000, max_fails=10" in text
    assert "splits: valid_seen, valid_unseen" in text
    assert "run no_hindsight-valid_unseen: planner no_hindsight, split valid_unseen, 20 episodes" in text
    assert "created 2026-12-12T20:00:00Z, git abc1234, config hash-no_adapter-valid_seen" in text
    assert "arXiv:2412.19562" in text


def test_mixed_settings_are_listed_per_run(tmp_path):
    write_run(tmp_path, "hindsight", "valid_seen", llm=GPT4)
    write_run(tmp_path, "hindsight", "valid_unseen", executor={**EXECUTOR, "max_fails": 5}, git_commit="def5678")
    for planner in ("llm_planner", "open_loop", "oracle"):
        all_runs(tmp_path, [planner])
    _, prov = tables.table2(tmp_path)
    text = str(prov)
    assert "LLM DIFFERS between runs:" in text and "executor DIFFERS between runs:" in text
    assert "LLM of hindsight-valid_seen: openai backend, model gpt-4-turbo" in text
    assert "LLM of oracle-valid_unseen: offline in-context backend (no LLM)" in text
    assert "executor of hindsight-valid_unseen: max_steps=1000, max_fails=5" in text
    assert "different git commits (abc1234, def5678)" in text


def test_missing_run_names_the_file_and_the_command(tmp_path):
    write_run(tmp_path, "hindsight", "valid_seen")
    with pytest.raises(UsageError) as err:
        tables.table3(tmp_path)
    message = str(err.value)
    assert str(tmp_path / "hindsight-valid_unseen" / "metrics.json") in message
    assert "run `hplan eval --split valid_unseen planner=hindsight` first" in message
    assert err.value.exit_code == 2


def test_a_run_folder_holding_another_run_is_refused(tmp_path):
    folder = write_run(tmp_path, "no_adapter", "valid_seen")
    (tmp_path / "hindsight-valid_seen").mkdir()
    (tmp_path / "hindsight-valid_seen" / "metrics.json").write_text((folder / "metrics.json").read_text())
    with pytest.raises(UsageError, match="holds planner no_adapter on valid_seen, not hindsight on valid_seen"):
        tables.load_run(tmp_path, "hindsight", "valid_seen")


def test_table4_expert_planned_and_paper_lengths(tmp_path):
    all_runs(tmp_path, ["hindsight"])
    expert = {
        "valid_seen": {"pick_and_place_simple": 2.51, "look_at_obj_in_light": 2.0},
        "valid_unseen": {"pick_and_place_simple": 2.49},
    }
    df, prov = tables.table4(expert, tmp_path)
    assert list(df.index) == list(TASK_TYPES)
    assert df.loc["pick_and_place_simple", "expert valid_seen"] == 2.51
    assert df.loc["pick_and_place_simple", "expert valid_unseen"] == 2.49
    assert math.isnan(df.loc["pick_heat_then_place_in_recep", "expert valid_seen"])
    assert df.loc["pick_two_obj_and_place", "hindsight valid_unseen"] == 4.12  # 2 + 2 + 0.123, two decimals
    assert df.loc["pick_heat_then_place_in_recep", "paper"] == 12.78
    assert df.loc["look_at_obj_in_light", "paper"] == 2.07
    assert "expert: lengths given by the caller for valid_seen, valid_unseen" in str(prov)
    paths = tables.write_table("table4", df, prov, tmp_path / "out")
    md = paths[0].read_text()
    assert "| look_at_obj_in_light | 2.00 | — | 2.12 | 2.12 | 2.07 |" in md


def test_table5_sr_per_task_type(tmp_path):
    all_runs(tmp_path, tables.ABLATIONS, splits=["valid_seen"])
    df, prov = tables.table5(tmp_path)
    assert list(df.index) == [*TASK_TYPES, "all"]
    assert df.loc["look_at_obj_in_light", "Hindsight Planner"] == 10.0
    assert df.loc["pick_heat_then_place_in_recep", "w/o hindsight"] == 70.0
    assert df.loc["all", "w/o Adapter"] == 31.0
    assert "paper w/o Adapter" in df.columns
    assert all(r.metrics["split"] == "valid_seen" for r in prov.runs)


def test_write_table_writes_three_formats_and_csv_parses_back(tmp_path):
    all_runs(tmp_path, tables.PLANNERS)
    df, prov = tables.table2(tmp_path)
    out = tmp_path / "tables"
    paths = tables.write_table("table2", df, prov, out)
    assert [p.name for p in paths] == ["table2.md", "table2.csv", "table2.tex"]
    assert sorted(p.name for p in out.iterdir()) == ["table2.csv", "table2.md", "table2.tex"]  # no temp files left

    md = (out / "table2.md").read_text().splitlines()
    assert md[0].startswith("> Table 2:") and "> - LLM: offline in-context backend (no LLM)" in md
    assert "| hindsight | 31.0 | 45.0 | 31.0 | 45.0 | — | — | Hindsight Planner | 25.61 | 34.95 | 19.00 | 29.90 |" in md
    assert "| open_loop | 31.0 | 45.0 | 31.0 | 45.0 | 0.0 | 0.0 | — | — | — | — | — |" in md
    assert "| paper: HLSM | — | — | — | — | — | — | HLSM | 29.63 | 38.74 | 18.28 | 31.24 |" in md

    csv = (out / "table2.csv").read_text()
    assert csv.startswith("# Table 2:") and "# LLM: offline in-context backend (no LLM)" in csv
    back = read_csv(out / "table2.csv")
    assert list(back.index) == [*tables.PLANNERS, "paper: HLSM", "paper: Socratic-Planner"]
    assert back.loc["open_loop", "valid_unseen GC"] == 45.0
    assert back.loc["llm_planner", "paper valid_unseen GC"] == 25.35
    assert back.loc["paper: Socratic-Planner", "paper model"] == "Socratic-Planner"
    assert back.loc[["open_loop", "oracle"], "paper valid_seen SR"].isna().all()
    assert back.loc[["paper: HLSM", "paper: Socratic-Planner"], "valid_seen SR"].isna().all()

    tex = (out / "table2.tex").read_text().splitlines()
    assert tex[0].startswith("% Table 2:") and "% LLM: offline in-context backend (no LLM)" in tex
    assert r"planner & valid\_seen SR & valid\_seen GC" in "\n".join(tex)
    assert (
        r"llm\_planner & 31.0 & 45.0 & 31.0 & 45.0 & 0.0 & 0.0 & LLM-Planner & 13.53 & 28.28 & 12.92 & 25.35 \\" in tex
    )
    assert r"oracle & 31.0 & 45.0 & 31.0 & 45.0 & 0.0 & 0.0 & --- & --- & --- & --- & --- \\" in tex
    assert r"\end{tabular}" in tex

    tables.write_table("table2", df.iloc[:1], "a plain header\nsecond line", out)  # replaces in place
    assert read_csv(out / "table2.csv").shape[0] == 1
    assert (out / "table2.md").read_text().startswith("> a plain header\n> - second line\n")


def test_write_table_refuses_a_path_as_name(tmp_path):
    with pytest.raises(UsageError, match="not a table name"):
        tables.write_table("../table2", pd.DataFrame(), "h", tmp_path)


# The paper's figures as its text prints them (arXiv 2412.19562): spot values that catch a transcription error.
PAPER_TABLE4_TEXT = {
    "look_at_obj_in_light": 2.07,
    "pick_and_place_simple": 2.48,
    "pick_two_obj_and_place": 5.70,
    "pick_and_place_with_movable_recep": 5.63,
    "pick_clean_then_place_in_recep": 7.25,
    "pick_cool_then_place_in_recep": 10.36,
    "pick_heat_then_place_in_recep": 12.78,
}
LOW_INST_CONFIG = "planner:\n  name: llm_planner\n  kind: llm_planner\n  step_instructions: true\n"


def paper_columns(df: pd.DataFrame, row: str, splits=tables.SPLITS) -> dict[str, float]:
    return {f"{s} {m}": df.loc[row, f"paper {s} {m}"] for s in splits for m in ("SR", "GC")}


def test_table2_sets_the_papers_same_controller_rows_beside_ours(tmp_path):
    all_runs(tmp_path, tables.PLANNERS)
    df, prov = tables.table2(tmp_path)
    valid = {k: v for k, v in tables.PAPER_TABLE2["Hindsight Planner"].items() if k.startswith("valid")}
    assert paper_columns(df, "hindsight") == valid
    assert df.loc["hindsight", "paper valid_seen SR"] == 25.61 and df.loc["hindsight", "paper valid_unseen SR"] == 19.0
    assert df.loc["llm_planner", "paper model"] == "LLM-Planner"
    llm_planner = {"valid_seen SR": 13.53, "valid_seen GC": 28.28, "valid_unseen SR": 12.92, "valid_unseen GC": 25.35}
    assert paper_columns(df, "llm_planner") == llm_planner
    for model in ("HLSM", "Socratic-Planner"):
        row = f"paper: {model}"
        assert paper_columns(df, row) == {k: tables.PAPER_TABLE2[model][k] for k in paper_columns(df, row)}
        assert all(math.isnan(df.loc[row, f"{s} {m}"]) for s in tables.SPLITS for m in ("SR", "GC"))
    assert df.loc["paper: Socratic-Planner", "paper valid_seen GC"] == 25.47
    assert all(math.isnan(v) for v in paper_columns(df, "oracle").values())
    assert "rows named paper: are the paper's only" in str(prov)
    assert "low inst." not in str(prov)


def test_low_inst_llm_planner_has_no_valid_split_figure_and_says_so(tmp_path):
    all_runs(tmp_path, ["hindsight", "open_loop", "oracle"])
    for split in tables.SPLITS:
        write_run(tmp_path, "llm_planner", split, config=LOW_INST_CONFIG)
    df, prov = tables.table2(tmp_path)
    assert df.loc["llm_planner", "paper model"] == "LLM-Planner (low inst.)"
    assert all(math.isnan(v) for v in paper_columns(df, "llm_planner").values())
    assert paper_columns(df, "paper: LLM-Planner")["valid_seen SR"] == 13.53  # the paper's own row stays visible
    text = str(prov)
    assert "reports it on the test splits only" in text
    assert "test_seen SR 18.80 GC 26.77, test_unseen SR 16.42 GC 23.37" in text
    assert "run llm_planner-valid_seen: planner llm_planner" in text and "with step-by-step instructions" in text


def test_one_row_with_and_without_step_instructions_is_refused(tmp_path):
    all_runs(tmp_path, ["hindsight", "open_loop", "oracle"])
    write_run(tmp_path, "llm_planner", "valid_seen", config=LOW_INST_CONFIG)
    write_run(tmp_path, "llm_planner", "valid_unseen", config="planner:\n  step_instructions: false\n")
    with pytest.raises(UsageError) as err:
        tables.table2(tmp_path)
    message = str(err.value)
    assert f"{tmp_path / 'llm_planner-valid_seen'} was run with planner.step_instructions=true" in message
    assert f"but {tmp_path / 'llm_planner-valid_unseen'} without" in message and err.value.exit_code == 2


def test_a_run_config_that_is_not_yaml_is_named(tmp_path):
    write_run(tmp_path, "hindsight", "valid_seen", config="planner: [unclosed\n")
    with pytest.raises(UsageError, match=r"config.yaml is not a run's config .*: run `hplan eval --split valid_seen"):
        tables.load_run(tmp_path, "hindsight", "valid_seen")


def test_table3_paper_figures_and_differences_to_the_base_method(tmp_path):
    for split in tables.SPLITS:
        write_run(tmp_path, "hindsight", split, sr=0.30)
        write_run(tmp_path, "no_adapter", split, sr=0.25)
        write_run(tmp_path, "no_hindsight", split, sr=0.301)
    df, prov = tables.table3(tmp_path)
    for planner, label in tables.ABLATIONS.items():
        assert paper_columns(df, label) == tables.PAPER_TABLE3[planner]
    assert df.loc["Hindsight Planner", "paper valid_seen SR"] == 25.61
    # the paper's text: removing the Adapter drops SR by 2.44 and 4.01, removing hindsight by 2.08 and 2.68
    assert df.loc["w/o Adapter", "paper Δ valid_seen SR"] == -2.44
    assert df.loc["w/o Adapter", "paper Δ valid_unseen SR"] == -4.01
    assert df.loc["w/o hindsight", "paper Δ valid_seen SR"] == -2.08
    assert df.loc["w/o hindsight", "paper Δ valid_unseen SR"] == -2.68
    assert df.loc["w/o Adapter", "Δ valid_seen SR"] == -5.0 and df.loc["w/o hindsight", "Δ valid_unseen SR"] == 0.1
    assert df.loc["Hindsight Planner", "Δ valid_unseen SR"] == 0.0
    tex = tables.write_table("table3", df, prov, tmp_path / "out")[2].read_text()
    assert r"paper $\Delta$ valid\_seen SR" in tex and "& -5.0 &" in tex


def test_table4_paper_column_is_the_papers_table4(tmp_path):
    all_runs(tmp_path, ["hindsight"])
    df, _ = tables.table4({"valid_seen": {}}, tmp_path)
    assert tables.PAPER_TABLE4 == PAPER_TABLE4_TEXT
    assert df["paper"].to_dict() == PAPER_TABLE4_TEXT


def test_table5_paper_figures_per_task_type_in_hplans_names(tmp_path):
    all_runs(tmp_path, tables.ABLATIONS, splits=["valid_seen"])
    df, prov = tables.table5(tmp_path)
    for planner, label in tables.ABLATIONS.items():
        assert df[f"paper {label}"].drop("all").to_dict() == tables.PAPER_TABLE5[planner]
        assert df.loc["all", f"paper {label}"] == tables.PAPER_TABLE3[planner]["valid_seen SR"]
    # the paper's columns run examine, pick, clean, stack, pick two, heat, cool
    assert df.loc["look_at_obj_in_light", "paper Hindsight Planner"] == 40.42
    assert df.loc["pick_and_place_with_movable_recep", "paper Hindsight Planner"] == 9.56
    assert df.loc["pick_heat_then_place_in_recep", "paper w/o hindsight"] == 7.47
    assert df.loc["pick_cool_then_place_in_recep", "paper w/o hindsight"] == 10.31
    assert df.loc["pick_clean_then_place_in_recep", "paper w/o Adapter"] == 8.93
    assert "Examine, Pick, Clean, Stack, Pick Two, Heat, Cool are look_at_obj_in_light" in str(prov)


def test_table5_on_another_split_has_no_paper_figures(tmp_path):
    all_runs(tmp_path, tables.ABLATIONS, splits=["valid_unseen"])
    df, prov = tables.table5(tmp_path, split="valid_unseen")
    assert df.filter(like="paper").isna().all().all()
    assert "the paper reports SR per task type on valid_seen only" in str(prov)


def test_every_table_cites_the_paper_and_its_setting_beside_our_provenance(tmp_path):
    all_runs(tmp_path, [*tables.PLANNERS, "no_adapter", "no_hindsight"])
    made = {
        "table2": tables.table2(tmp_path),
        "table3": tables.table3(tmp_path),
        "table4": tables.table4({"valid_seen": {}}, tmp_path),
        "table5": tables.table5(tmp_path),
    }
    for name, (df, prov) in made.items():
        for path in tables.write_table(name, df, prov, tmp_path / "out"):
            text = path.read_text()
            assert "arXiv:2412.19562" in text and "Hindsight Planner: A Closed-Loop Few-Shot Planner" in text
            assert "paper's setting: GPT-4 Turbo at temperature 0, HLSM's pretrained" in text and "a single run" in text
            assert "not comparable with the paper's GPT-4 Turbo figures" in text  # the offline backend
            assert "LLM: offline in-context backend (no LLM)" in text and "executor: max_steps=1000" in text
            assert "20 episodes, created 2026-12-12T20:00:00Z, git abc1234" in text and "splits: valid_seen" in text
            assert "not found" not in text and "were not found" not in text


def test_an_llm_run_is_not_called_the_offline_backend(tmp_path):
    for planner in tables.ABLATIONS:
        for split in tables.SPLITS:
            write_run(tmp_path, planner, split, llm=GPT4)
    text = str(tables.table3(tmp_path)[1])
    assert "LLM: openai backend, model gpt-4-turbo" in text and "offline" not in text
    assert "symbolic executor stands in for HLSM's controller" in text


# --- intervals, paired marks, pool seeds, failures (issue 12): runs made from episode records --------------------

TYPES = ("pick_and_place_simple", "look_at_obj_in_light")


def records_of(successes: list[bool]) -> list[dict]:
    """Episode records, three annotations per trial, trials of two task types in turn."""
    return [
        episode_record(
            episode_id=f"valid_seen/{TYPES[(i // 3) % 2]}-x/trial_T{i // 3}/{i % 3}",
            trial_id=f"trial_T{i // 3}",
            task_type=TYPES[(i // 3) % 2],
            goal=(int(ok), 1),
            expert_len=40,
            low_steps=50,
        ).to_dict()
        for i, ok in enumerate(successes)
    ]


def write_records_run(eval_dir: Path, planner: str, split: str, successes: list[bool], **extra) -> Path:
    """A run folder as `hplan eval` leaves it: episodes.jsonl, and metrics.json with its figures and intervals
    computed by hplan from those records."""
    from hplan.alfred.metrics import EpisodeScore, summarize
    from hplan.intervals import intervals
    from hplan.records import EpisodeRecord
    from hplan.results import frame

    records = records_of(successes)
    scores = [EpisodeScore(r["task_type"], r["goal"]["satisfied"], 1, 40, 50) for r in records]
    figures = {
        **summarize(scores),
        "ci": intervals(frame([EpisodeRecord.from_dict(r) for r in records])),
        "episodes": len(records),
        "split_episodes": len(records),
    }
    folder = write_run(eval_dir, planner, split, **{**figures, **extra})
    head = {"kind": "header", "stage": "eval", "planner": planner, "split": split, "key": "episode_id",
            "expected": len(records)}  # fmt: skip
    (folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [head, *records]))
    return folder


BASE = [i % 5 < 2 for i in range(90)]  # SR 40 %
WORSE = [ok and i % 15 >= 2 for i, ok in enumerate(BASE)]  # loses 12 episodes, wins none


def ablation_runs(eval_dir: Path, splits=tables.SPLITS) -> None:
    for split in splits:
        write_records_run(eval_dir, "hindsight", split, BASE)
        write_records_run(eval_dir, "no_adapter", split, WORSE)
        write_records_run(eval_dir, "no_hindsight", split, [not ok if i == 0 else ok for i, ok in enumerate(BASE)])


def test_table3_gives_intervals_and_marks_paired_differences(tmp_path):
    ablation_runs(tmp_path)
    df, prov = tables.table3(tmp_path)
    lo, hi = df.loc["Hindsight Planner", ["valid_seen SR lo", "valid_seen SR hi"]]
    assert lo < 40.0 < hi and hi - lo > 10  # 30 trials: wide
    assert df.loc["w/o Adapter", "Δ valid_seen SR"] == round(-1200 / 90, 1)
    assert df.loc["w/o Adapter", "Δ valid_seen SR p"] < 0.001  # 12 discordant pairs, all one way
    assert df.loc["w/o hindsight", "Δ valid_seen SR p"] == 1.0  # one discordant pair
    md = tables.write_table("table3", df, prov, tmp_path / "out")[0].read_text()
    assert f"| Hindsight Planner | 40.0 [{lo:.1f}, {hi:.1f}] |" in md
    assert "| -13.3 [" in md and "] * |" in md and "] ns |" in md
    assert "*: significant at 0.05 (McNemar p < 0.05), ns: not significant" in md
    assert "bootstrap clustered by trial (10,000 resamples" in md
    back = read_csv(tmp_path / "out" / "table3.csv")
    assert back.loc["w/o Adapter", "Δ valid_seen SR p"] < 0.001 and "valid_seen SR lo" in back.columns


def test_table5_marks_each_task_type_against_the_base(tmp_path):
    ablation_runs(tmp_path, splits=["valid_seen"])
    df, prov = tables.table5(tmp_path)
    assert df.loc["all", "w/o Adapter p"] < 0.001 and math.isnan(df.loc["pick_two_obj_and_place", "w/o Adapter p"])
    assert df.loc["look_at_obj_in_light", "Hindsight Planner lo"] <= df.loc["look_at_obj_in_light", "Hindsight Planner"]
    md = tables.write_table("table5", df, prov, tmp_path / "out")[0].read_text()
    assert "* / ns after an ablation's SR" in md
    assert "Hindsight Planner p" not in df.columns


def test_a_run_over_part_of_its_split_says_so(tmp_path):
    ablation_runs(tmp_path)
    write_records_run(tmp_path / "part", "hindsight", "valid_seen", BASE[:60], split_episodes=820)
    for planner in ("no_adapter", "no_hindsight"):
        write_records_run(tmp_path / "part", planner, "valid_seen", BASE[:60])
    for planner in tables.ABLATIONS:
        write_records_run(tmp_path / "part", planner, "valid_unseen", BASE)
    text = str(tables.table3(tmp_path / "part")[1])
    assert "run hindsight-valid_seen: planner hindsight, split valid_seen, 60 of 820 episodes" in text
    assert "note: SUBSET RUNS: hindsight-valid_seen ran fewer episodes than their split holds" in text
    assert "90 of" not in text


def test_table3_over_pool_seeds_pools_episodes_and_gives_the_spread(tmp_path):
    seeds = [tmp_path / f"seed{i}" for i in range(3)]
    for i, folder in enumerate(seeds):
        for split in tables.SPLITS:
            write_records_run(folder, "hindsight", split, [ok if j >= 3 * i else not ok for j, ok in enumerate(BASE)])
            write_records_run(folder, "no_adapter", split, WORSE)
            write_records_run(folder, "no_hindsight", split, BASE)
    df, prov = tables.table3(seeds)
    assert df.loc["w/o Adapter", "valid_seen SR"] == round(100 * sum(WORSE) / 90, 1)
    assert df.loc["w/o Adapter", "valid_seen SR seeds sd"] == 0.0
    sr = [100 * sum(ok if j >= 3 * i else not ok for j, ok in enumerate(BASE)) / 90 for i in range(3)]
    assert sr == pytest.approx([40.0, 40.0 - 100 / 90, 40.0])  # seed i flips the first 3 i episodes
    assert df.loc["Hindsight Planner", "valid_seen SR seeds"] == round(sum(sr) / 3, 1)
    assert df.loc["Hindsight Planner", "valid_seen SR seeds sd"] > 0
    assert df.loc["Hindsight Planner", "valid_seen SR"] == round(sum(sr) / 3, 1)  # pooled: same episodes per seed
    text = str(prov)
    assert "3 pool seeds" in text and "SR (%) per seed, hindsight on valid_seen: " in text
    md = tables.write_table("table3", df, prov, tmp_path / "out")[0].read_text()
    assert " ± " in md and "$\\pm$" in (tmp_path / "out" / "table3.tex").read_text()


def test_failures_table_counts_and_shares_per_planner_and_split(tmp_path):
    counts = {"success": 3, "wrong_object": 1, "failure_budget": 4}
    write_run(tmp_path, "hindsight", "valid_seen", failures=counts)
    write_run(tmp_path, "open_loop", "valid_seen", failures={"success": 1, "stopped_early": 1})
    write_run(tmp_path, "oracle", "valid_seen")  # made before failure categories
    df, prov = tables.failures(tmp_path, splits=["valid_seen"])
    assert df.loc["failure_budget", "hindsight valid_seen"] == 4 and df.loc["all", "hindsight valid_seen"] == 8
    assert df.loc["failure_budget", "hindsight valid_seen share"] == 50.0
    assert df.loc["stopped_early", "open_loop valid_seen share"] == 50.0
    assert "oracle valid_seen" not in df.columns and "oracle-valid_seen have no failure categories" in str(prov)
    md = tables.write_table("failures", df, prov, tmp_path / "out")[0].read_text()
    assert "| failure_budget | 4 (50.0 %) | 0 (0.0 %) |" in md
    assert "wrong_receptacle: the object was meant for another receptacle" in md


def test_adapter_table_first_and_last_step(tmp_path):
    keys = [*tables.PddlArgs.keys(), "all"]
    accuracy = {"episodes": 4, "first": dict.fromkeys(keys, 0.5), "last": dict.fromkeys(keys, 0.75)}
    write_run(tmp_path, "hindsight", "valid_seen", adapter_accuracy=accuracy)
    write_run(tmp_path, "llm_planner", "valid_seen", adapter_accuracy=None)
    df, _ = tables.adapter(tmp_path, splits=["valid_seen"])
    assert list(df.columns) == ["hindsight valid_seen first", "hindsight valid_seen last"]
    assert (
        df.loc["object_target", "hindsight valid_seen first"] == 50.0
        and df.loc["all", "hindsight valid_seen last"] == 75.0
    )
    write_run(tmp_path / "none", "llm_planner", "valid_seen", adapter_accuracy=None)
    with pytest.raises(UsageError, match="no run under .* has Adapter accuracies"):
        tables.adapter(tmp_path / "none", splits=["valid_seen"])


def test_tables_command_reads_one_eval_folder_per_pool_seed(tmp_path):
    from typer.testing import CliRunner

    from hplan.cli import app

    for seed in (0, 1):
        ablation_runs(tmp_path / "eval" / "offline" / f"seed{seed}")
    common = [f"runs_dir={tmp_path}", "--out", str(tmp_path / "out")]
    result = CliRunner().invoke(app, ["tables", "--table", "table3", "--seeds", "0,1", *common])
    assert result.exit_code == 0, result.output
    assert "2 pool seeds" in (tmp_path / "out" / "table3.md").read_text()
    for bad in ("0", "0,x"):
        refused = CliRunner().invoke(app, ["tables", "--table", "table3", "--seeds", bad, *common])
        assert refused.exit_code == 2 and "--seeds" in refused.stderr and len(refused.stderr.splitlines()) == 1


def test_the_tables_command_lists_makes_and_refuses_by_the_registry(tmp_path, monkeypatch):
    """A table registered at run time is listed and made by `hplan tables --table <it>`; an unregistered name
    is refused with the registered ones."""
    from typer.testing import CliRunner

    from hplan.cli import app

    write_run(tmp_path / "eval" / "offline" / "seed0", "hindsight", "valid_seen", sr=0.25)
    monkeypatch.setattr(tables, "TABLES", dict(tables.TABLES))

    def toy(src: tables.Sources) -> tuple[pd.DataFrame, tables.Provenance]:
        run = tables.load_run(src.eval_dir, "hindsight", "valid_seen")
        df = pd.DataFrame({"SR": [tables._pct(run.figures()["SR"])]}, index=["hindsight"])
        return df, tables.Provenance("Toy: the base method's SR", [run], [])

    tables.register("toy", "the base method's SR on valid_seen", ("hindsight",), toy)
    common = [f"runs_dir={tmp_path}", "--out", str(tmp_path / "out")]
    listed = CliRunner().invoke(app, ["tables", "--list"])
    assert listed.exit_code == 0 and all(name in listed.output for name in tables.TABLES)
    assert "the base method's SR on valid_seen" in listed.output
    made = CliRunner().invoke(app, ["tables", "--table", "toy", *common])
    assert made.exit_code == 0, made.output
    assert read_csv(tmp_path / "out" / "toy.csv").loc["hindsight", "SR"] == 25.0
    refused = CliRunner().invoke(app, ["tables", "--table", "table9", *common])
    assert refused.exit_code == 2 and "unknown table 'table9'" in refused.stderr and "toy" in refused.stderr


def test_seeds_with_a_table_that_does_not_pool_them_is_refused(tmp_path):
    from typer.testing import CliRunner

    from hplan.cli import app

    for seed in (0, 1):
        ablation_runs(tmp_path / "eval" / "offline" / f"seed{seed}")
    common = [f"runs_dir={tmp_path}", "--out", str(tmp_path / "out")]
    refused = CliRunner().invoke(app, ["tables", "--table", "table5", "--seeds", "0,1", *common])
    assert refused.exit_code == 2 and "table3 only" in refused.stderr
    assert not (tmp_path / "out" / "table5.md").exists()
