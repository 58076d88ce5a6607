"""`hplan report` in a real browser (headless Chromium from disk), and what it reads: the request keys of each
planning step, the messages in the response cache, runs made before either was recorded."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import sqlite3
import zlib
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from hplan import results
from hplan.cli import app
from hplan.config import compose
from hplan.llm.backends import Completion, Request
from hplan.llm.cache import ResponseCache, request_key
from hplan.planner.prompt import role_text
from hplan.stages.pipeline import eval_dir, evaluate

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


@pytest.fixture(scope="session")
def runs(base, tmp_path_factory) -> dict[str, Path]:
    """A Hindsight Planner run of 8 valid_seen episodes, and the oracle's (no LLM) on the same ones."""
    out, where = {}, tmp_path_factory.mktemp("report-runs")
    for planner in ("hindsight", "oracle"):
        cfg = compose([*base, f"runs_dir={where}", f"planner={planner}", "eval.limit=8"])
        evaluate(cfg, "valid_seen")
        out[planner] = eval_dir(cfg, "valid_seen")
    return out


def old_copy(run: Path, dest: Path, keys: bool, cache: str | None = None) -> Path:
    """A copy of `run` as an older hplan (or another machine) leaves it: without request keys in its steps
    (`keys` false), or with its config naming another response cache."""
    shutil.copytree(run, dest)
    lines = (dest / "episodes.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    for record in records[1:]:
        for step in record.get("planning", []) if not keys else []:
            step.pop("requests", None)
    (dest / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    if cache is not None:
        config = yaml.safe_load((dest / "config.yaml").read_text())
        config["llm"]["cache_path"] = cache
        (dest / "config.yaml").write_text(yaml.safe_dump(config))
    return dest


def unpacked(page: str) -> str:
    """An episode page with its packed tables of steps unpacked, as its script does."""
    packed = re.findall(r'<div class="packed"><script type="application/octet-stream">([^<]*)</script>', page)
    assert packed, "the page has a packed table of steps"
    return page + "".join(zlib.decompress(base64.b64decode(p)).decode() for p in packed)


def test_each_step_records_the_keys_of_its_calls_in_call_order_and_the_cache_their_messages(runs, base):
    steps = results.load_steps(runs["hindsight"])
    episodes = results.load(runs["hindsight"]).set_index("episode_id")
    per_episode = steps.groupby("episode_id")["requests"].sum().map(len)
    assert (per_episode == episodes.loc[per_episode.index, "llm_calls"]).all()  # every call, in some step
    cache = ResponseCache(compose(base).llm.cache_path, readonly=True)
    found = cache.exchanges([k for keys in steps["requests"] for k in keys])
    assert len(found) == len({k for keys in steps["requests"] for k in keys})
    for keys in steps["requests"]:  # a step asks the Adapter first, then the actors and the critic
        assert found[keys[0]].messages[0] == ("system", role_text("adapter"))
        assert {found[k].messages[0][1] for k in keys[1:]} <= {role_text("actor"), role_text("critic")}
    assert all(e.messages is not None and e.texts for e in found.values())


def test_a_cache_made_before_messages_were_stored_gets_them_from_now_on(tmp_path):
    path = tmp_path / "old.sqlite"
    with sqlite3.connect(path) as db:  # the schema before this change, with one answer
        db.execute(
            "CREATE TABLE responses (key TEXT PRIMARY KEY, model TEXT NOT NULL, texts TEXT NOT NULL, prompt_tokens "
            "INTEGER NOT NULL, completion_tokens INTEGER NOT NULL, cost_usd REAL NOT NULL, paid INTEGER NOT NULL "
            "DEFAULT 1)"
        )
        old = Request("m", (("system", "You plan."), ("user", "Task: a mug.\n\nYour task is: a cup.")))
        db.execute("INSERT INTO responses VALUES (?, 'm', '[\"old answer\"]', 1, 1, 0.0, 1)", (request_key(old),))
    assert ResponseCache(path, readonly=True).exchanges([request_key(old)])[request_key(old)].messages is None
    cache = ResponseCache(path)
    new = Request("m", (("system", "You plan."), ("user", "Task: a mug.\n\nYour task is: a pan.\nAct:")))
    cache.put(new, Completion(["new answer"], 1, 1, 0.0))
    cache.put(old, Completion(["again"], 1, 1, 0.0))  # paid again: its messages are recorded now
    got = cache.exchanges([request_key(new), request_key(old), "0" * 64])
    assert got[request_key(new)].messages == new.messages and got[request_key(new)].texts == ["new answer"]
    assert got[request_key(old)].messages == old.messages and got[request_key(old)].texts == ["old answer"]
    assert "0" * 64 not in got
    with sqlite3.connect(path) as db:  # the shared paragraph and lines are stored once
        assert db.execute("SELECT COUNT(*) FROM lines WHERE text = 'Task: a mug.'").fetchone()[0] == 1


def test_the_report_opens_from_disk_filters_to_a_failed_episode_and_shows_its_steps_and_prompts(runs, tmp_path):
    if not Path(CHROMIUM).is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(f"no Chromium at {CHROMIUM} in CI: .ci/run installs Debian's chromium")
        pytest.skip(f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    missing = old_copy(runs["hindsight"], tmp_path / "elsewhere" / "hindsight-valid_seen", True, str(tmp_path / "no"))
    out = tmp_path / "report"
    result = CliRunner().invoke(
        app, ["report", str(runs["hindsight"]), str(runs["oracle"]), str(missing), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "3 run(s), 8 episode pages" in result.output
    episodes = results.load(runs["hindsight"])
    failed = episodes[episodes["success"] == False]  # noqa: E712  (a nullable boolean column)
    assert len(failed), "the offline backend fails some of 8 episodes"
    steps = results.load_steps(runs["hindsight"])
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(out.joinpath("index.html").as_uri())
        page.select_option("#f-run", "0")
        page.select_option("#f-outcome", "failure")
        assert page.locator("#shown").text_content() == str(len(failed))
        assert page.locator("#episodes tbody tr:not([hidden])").count() == len(failed)
        page.locator("#episodes tbody tr:not([hidden]) td:nth-child(5) a").first.click()
        page.wait_for_selector("body[data-unpacked]", state="attached")  # its tables of steps, unpacked
        episode_id = page.locator("h1").text_content()
        assert episode_id in set(failed["episode_id"])
        section = page.locator("#r0")
        own = steps[steps["episode_id"] == episode_id]
        assert section.locator("tr.step").count() == len(own)
        assert section.locator("tr.step td:nth-child(4)").all_text_contents() == list(own["choice"])
        section.locator(".calls button").first.click()
        first = section.locator(".call").first
        first.locator("summary").click()
        assert role_text("adapter").splitlines()[0] in first.text_content()  # the first call's prompt
        assert len(own.iloc[0]["requests"]) == section.locator(".calls").first.locator(".call").count()
        shot = tmp_path / "episode.png"
        page.screenshot(path=str(shot))
        print(f"screenshot: {shot}")
        assert "hold no request keys" in page.locator("#r1").text_content()  # the oracle asks no LLM
        page.locator("#r2 .calls button").first.click()
        assert "not cached" in page.locator("#r2 .call").first.text_content()  # its cache is not here
        browser.close()


def test_the_pages_give_every_call_of_every_step_word_for_word_as_the_cache_holds_it(runs, base, tmp_path):
    out = tmp_path / "report"
    result = CliRunner().invoke(app, ["report", str(runs["hindsight"]), "--out", str(out)])
    assert result.exit_code == 0, result.output
    script = (out / "lines.js").read_text()
    lines = json.loads(script.removeprefix("const LINES = ").removesuffix(";\n"))  # the report's lines, once each
    steps = results.load_steps(runs["hindsight"])
    cache = ResponseCache(compose(base).llm.cache_path, readonly=True)
    found = cache.exchanges([k for keys in steps["requests"] for k in keys])
    episodes = results.load(runs["hindsight"])["episode_id"]
    for n, episode_id in enumerate(episodes):  # the pages in the order of the run's episodes
        page = (out / "episodes" / f"e{n}.html").read_text()
        packed = re.search(r'id="calls-r0">([^<]*)<', page).group(1)
        calls = json.loads(zlib.decompress(base64.b64decode(packed)))  # as report.js unpacks them
        text = [("\n".join(lines[i] for i in ids)) for ids in calls["p"]]
        own = steps[steps["episode_id"] == episode_id]["requests"]
        assert [[c[0] for c in step] for step in calls["s"]] == [[k[:12] for k in keys] for keys in own]
        for keys, step in zip(own, calls["s"], strict=True):
            for key, (_, role, messages, replies) in zip(keys, step, strict=True):
                shown = tuple((who, "\n\n".join(text[i] for i in parts)) for who, parts in messages)
                assert shown == found[key].messages and role in ("adapter", "actor", "critic")
                assert ["\n".join(lines[i] for i in reply) for reply in replies] == found[key].texts


def test_a_run_made_before_request_keys_were_recorded_is_shown_without_prompts(runs, tmp_path):
    old = old_copy(runs["hindsight"], tmp_path / "old" / "hindsight-valid_seen", keys=False)
    out = tmp_path / "report"
    result = CliRunner().invoke(app, ["report", str(old), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "no request keys in its records" in result.output
    page = next((out / "episodes").glob("*.html")).read_text()
    assert "hold no request keys" in page and "showCalls(this)" not in unpacked(page)


def test_the_report_replaces_an_earlier_report_and_refuses_any_other_folder(runs, tmp_path):
    out = tmp_path / "report"
    for _ in range(2):
        result = CliRunner().invoke(app, ["report", str(runs["oracle"]), "--out", str(out)])
        assert result.exit_code == 0, result.output
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    result = CliRunner().invoke(app, ["report", str(runs["oracle"]), "--out", str(other)])
    assert result.exit_code == 2 and "is not an hplan report" in result.output
    assert (other / "mine.txt").read_text() == "keep"


def test_runs_set_aside_are_not_taken_for_runs(runs, tmp_path):
    from hplan.report import runs_under

    here = tmp_path / "eval"
    kept = shutil.copytree(runs["oracle"], here / runs["oracle"].name)
    shutil.copytree(runs["oracle"], here / f"{kept.name}.old")
    shutil.copytree(runs["oracle"], here / f"{kept.name}.old2")
    assert runs_under(here) == [kept]
