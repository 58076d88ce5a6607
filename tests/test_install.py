"""hplan installed (issue 10): built as a wheel and installed into a fresh venv, it works from any folder, its
config coming from the package and its data and runs going into the workspace; the README's Python API runs."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from hplan.config import CONF_DIR, PROJECT_ROOT

README = PROJECT_ROOT / "README.md"


def user_env(alfred_root: Path) -> dict[str, str]:
    """A user's environment: ALFRED's place, and nothing that would point Python or hplan at the checkout."""
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "HPLAN_HOME", "VIRTUAL_ENV"}}
    return {**env, "HPLAN_ALFRED_ROOT": str(alfred_root)}


def run(args: list[str | Path], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    done = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, f"{args}: {done.stdout}\n{done.stderr}"
    return done


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv holding hplan from its wheel, built from a copy of the checkout's sources (no build files
    land in the checkout). The heavy dependencies (torch, litellm, ...) come from the development venv through
    a .pth file, added after the install so that pip sees a venv without hplan."""
    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"
    shutil.copytree(
        PROJECT_ROOT / "src" / "hplan", source / "src" / "hplan", ignore=shutil.ignore_patterns("__pycache__")
    )
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(PROJECT_ROOT / name, source / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--quiet"]
    run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", tmp / "dist", source],
        tmp,
        {**os.environ},
    )
    (wheel,) = (tmp / "dist").glob("hplan-*.whl")
    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv], tmp, {**os.environ})
    run([*pip, "--python", venv / "bin" / "python", "install", "--no-deps", "--no-index", wheel], tmp, {**os.environ})
    site = venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    (site / "_deps_from_dev_venv.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return venv


def test_wheel_runs_from_any_folder(venv, alfred_root, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    env = user_env(alfred_root)
    where = run(
        [venv / "bin" / "python", "-c", "import hplan.config as c; print(c.__file__, c.CONF_DIR, c.PROJECT_ROOT)"],
        work,
        env,
    )
    module, conf, checkout = where.stdout.split()
    assert Path(module).is_relative_to(venv) and Path(conf).is_relative_to(venv) and checkout == "None"

    run([venv / "bin" / "hplan", "replay", "--split", "valid_seen", "--limit", "5"], work, env)
    run_dir = work / "runs" / "replay" / "valid_seen-expert"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["overall"]["episodes"] == 5 and metrics["overall"]["SR"] == 1.0
    header = json.loads((run_dir / "episodes.jsonl").read_text().splitlines()[0])
    assert header["git_commit"] == "unknown"  # not the commit of whatever repository the venv sits in
    assert list((work / "data" / "cache").glob("index-valid_seen-*"))

    groups = run([venv / "bin" / "hplan", "config", "groups"], work, env).stdout
    planners = next(line for line in groups.splitlines() if line.startswith("planner="))
    assert [o.strip().rstrip("*") for o in planners.split("=", 1)[1].split(",")] == sorted(
        p.stem for p in (CONF_DIR / "planner").glob("*.yaml")
    )
    assert sorted(p.name for p in work.iterdir()) == ["data", "runs"]


def test_readme_python_api_runs(alfred_root, tmp_path):
    """The README's Python API section, run as a user would: from some folder, with $HPLAN_HOME set."""
    section = README.read_text().split("## Python API", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    here, home = tmp_path / "here", tmp_path / "home"
    here.mkdir()
    home.mkdir()
    env = {**os.environ, "HPLAN_ALFRED_ROOT": str(alfred_root), "HPLAN_HOME": str(home)}  # this hplan, in its venv
    done = run([sys.executable, "-c", code], here, env)
    (metrics_path,) = home.glob("runs/eval/**/metrics.json")
    metrics = json.loads(metrics_path.read_text())
    first, *rows = done.stdout.splitlines()
    assert first == f"SR {metrics['overall']['SR']:.2f} on {metrics['episodes']} episodes" and metrics["episodes"] == 5
    assert len(rows) == 5 and all(row.endswith("sub-goals") for row in rows)
    assert list(here.iterdir()) == []
