"""Commands that call no model never import litellm, torch or sentence-transformers (seconds to import)."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import sys
from typer.testing import CliRunner
from hplan.cli import app
result = CliRunner().invoke(app, sys.argv[1:])
heavy = [m for m in ("litellm", "torch", "sentence_transformers") if m in sys.modules]
print(result.exit_code, ",".join(heavy) or "none")
"""


def test_replay_and_data_commands_stay_light(alfred_root, tmp_path):
    for args in (["replay", "--limit", "2"], ["data", "stats"], ["data", "check", "--split", "valid_unseen"]):
        argv = [*args, f"data.root={alfred_root}", f"data.cache_dir={tmp_path}", f"runs_dir={tmp_path}"]
        out = subprocess.run([sys.executable, "-c", CODE, *argv], capture_output=True, text=True, check=True)
        assert out.stdout.split() == ["0", "none"], (args, out.stdout, out.stderr)


def test_the_llm_layer_knows_no_benchmark():
    """hplan.llm (backends, cache, server, client) imports nothing of ALFRED, the executor or the planner:
    what is the benchmark's comes to it through the prompts' rendered messages."""
    import ast
    from pathlib import Path

    import hplan.llm

    outside = ("hplan.alfred", "hplan.sim", "hplan.planner", "hplan.pool", "hplan.stages", "hplan.models", "hplan.env")
    for path in Path(hplan.llm.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            assert not [n for n in names if n.startswith(outside)], f"{path.name} imports {names}"
