"""Scale-out on a real SLURM cluster (issue 14): the one-node cluster of scripts/slurm-up (munged, slurmctld,
slurmd) runs the sharded sweep a user types, through Hydra's submitit launcher and hplan/conf/hydra/launcher/slurm.yaml.
The merged run is byte-identical to the same eval in one process, the two jobs share one response cache without
paying a request twice, and a job killed with scancel part way resumes when the sweep is run again."""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import IO, Any

import pytest
from conftest import GatedServer, hears_ctrl_c

from hplan.config import compose
from hplan.llm.cache import ResponseCache
from hplan.llm.server import Faults
from hplan.planner.offline import VERSION
from hplan.stages import pipeline

pytestmark = [pytest.mark.slow, pytest.mark.slurm]

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
# 10 episodes a shard: once shard 0 has its first record the server holds every request, so the job is
# cancelled with ~9 episodes to go (a cancelled job runs on for a few seconds until SIGKILL). The planner is
# the LLM-Planner baseline: what is tested is the launcher, the shards and the shared cache, and its ~7 calls
# an episode (the hindsight planner's ~90) keep the jobs' litellm work small
SPLIT, LIMIT, SHARDS = "valid_unseen", 20, 2
LATENCY_S = 0.02  # per LLM call: an episode takes 0.14 s or more whatever the machine's speed (polls: 10 ms)
EVENT_S = 900  # the bound on any one wait below: a failure past it, never a pause


def _missing() -> list[str]:
    """What the cluster test needs that this machine lacks."""
    missing = [cmd for cmd in ("munged", "mungekey", "slurmctld", "slurmd", "sbatch") if shutil.which(cmd) is None]
    if importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None:
        missing.append("hydra-submitit-launcher (pip install -e '.[test]')")
    if os.geteuid() != 0:
        missing.append("root (the one-node cluster runs its daemons as root)")
    return missing


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """A one-node cluster started with scripts/slurm-up and stopped with scripts/slurm-down: the environment
    (SLURM_CONF) that points SLURM's commands at it."""
    if missing := _missing():
        reason = f"the SLURM test needs {', '.join(missing)} (apt-get install -y slurm-wlm munge)"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{reason}: .ci/run installs them")
        pytest.skip(reason)
    state = tmp_path_factory.mktemp("slurm")
    up = subprocess.run([SCRIPTS / "slurm-up", state], capture_output=True, text=True, timeout=EVENT_S)
    assert up.returncode == 0, up.stderr
    assert up.stdout.strip() == f"export SLURM_CONF={state / 'slurm.conf'}"
    try:
        yield {**os.environ, "SLURM_CONF": str(state / "slurm.conf")}
    finally:
        down = subprocess.run([SCRIPTS / "slurm-down", state], capture_output=True, text=True, timeout=EVENT_S)
        assert down.returncode == 0, down.stderr


def _hplan(env: dict[str, str], cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """`hplan ARGS` as a user types it, in `cwd`."""
    return subprocess.run(
        [sys.executable, "-m", "hplan", *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=EVENT_S
    )


def _start(env: dict[str, str], cwd: Path, log: IO[str], *args: str, **popen: Any) -> subprocess.Popen[str]:
    """`hplan ARGS` started in `cwd`, its output into `log`."""
    return subprocess.Popen(
        [sys.executable, "-m", "hplan", *args], env=env, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, **popen
    )


def _wait(what: str, done: Callable[[], bool], poll_s: float = 0.2) -> None:
    """Poll for an event; fail, naming it, if it has not happened within EVENT_S."""
    deadline = time.monotonic() + EVENT_S
    while not done():
        assert time.monotonic() < deadline, f"no {what} within {EVENT_S}s"
        time.sleep(poll_s)


def _finished(log: Path) -> int:
    """How many whole records an episodes.jsonl holds (its header and a line being written left out)."""
    return max(log.read_bytes().count(b"\n") - 1, 0) if log.is_file() else 0


def _jobs(env: dict[str, str]) -> list[str]:
    """The ids of the cluster's jobs, array tasks as ARRAY_TASK (e.g. 3_0)."""
    return subprocess.run(
        ["squeue", "-h", "-r", "-o", "%i"], env=env, capture_output=True, text=True, check=True
    ).stdout.split()


def _tasks(env: dict[str, str], job: str) -> list[str] | None:
    """The pids of `job`'s processes on the node: none once they are dead, though SLURM may still be ending
    the job (a cancelled step's slurmstepd retries its exit message for seconds); None when SLURM could not
    say (a busy daemon), to be asked again."""
    queued = subprocess.run(["squeue", "-h", "-r", "-j", job, "-o", "%A"], env=env, capture_output=True, text=True)
    if queued.returncode != 0:
        return None
    if not (number := queued.stdout.split()):
        return []  # the job has left the queue
    listed = subprocess.run(["scontrol", "listpids", number[0]], env=env, capture_output=True, text=True)
    if listed.returncode != 0:
        return [] if "does not exist" in listed.stderr else None  # the node holds nothing of the job any more
    return [line.split()[0] for line in listed.stdout.splitlines()[1:] if line.strip()]


def test_sharded_sweep_on_slurm_matches_one_process_and_resumes_a_cancelled_job(
    cluster, alfred_root, cache_dir, tmp_path
):
    data = [f"data.root={alfred_root}", f"data.cache_dir={cache_dir}", f"encoder.cache_dir={cache_dir / 'encoders'}",
            f"pool.path={tmp_path / 'gt.jsonl'}", "planner=llm_planner"]  # fmt: skip
    # the pool, and the offline answers recorded once (in this process: they are the test's setup), then
    # served over HTTP by a server the test can hold: the kill below lands part way whatever the machine's
    # speed (an event the test controls, not a guess of how long the offline learner takes)
    record = [*data, f"runs_dir={tmp_path / 'record'}", f"llm.cache_path={tmp_path / 'record.sqlite'}"]
    pipeline.make_pool(compose(data))
    pipeline.evaluate(compose([*record, f"eval.limit={LIMIT}", "eval.processes=1"]), SPLIT)
    answers = ResponseCache(tmp_path / "record.sqlite")
    server = GatedServer(answers=answers.answers(), faults=Faults(latency_s=LATENCY_S)).start()
    answers.close()
    http = ["llm=openai_compatible", f"llm.api_base={server.base_url}", f"llm.model=openai/offline-v{VERSION}"]
    try:
        _sweep_and_compare(cluster, tmp_path, [*data, *http], server)
    finally:
        server.gate.set()
        server.stop()


def _sweep_and_compare(cluster: dict[str, str], tmp_path: Path, data: list[str], server: GatedServer) -> None:
    one = [*data, f"runs_dir={tmp_path / 'one'}", f"llm.cache_path={tmp_path / 'one.sqlite'}"]
    # one episode at a time in each job, so that the kill lands between the first and the last record
    runs, cache = tmp_path / "sweep", tmp_path / "sweep.sqlite"
    sharded = [*data, f"runs_dir={runs}", f"llm.cache_path={cache}", f"eval.limit={LIMIT}", "eval.concurrency=1"]
    sweep = ["sweep", "hydra/launcher=slurm", f"eval.num_shards={SHARDS}", "eval.shard=0,1", *sharded]
    shard0, shard1 = (
        pipeline.eval_dir(compose([*sharded, f"eval.num_shards={SHARDS}", f"eval.shard={i}"]), SPLIT) for i in (0, 1)
    )
    with ExitStack() as running:  # the sweep and the one-process eval, killed if the test fails before their end
        sweep_log = running.enter_context((tmp_path / "sweep-1.log").open("w"))
        first = _start(cluster, tmp_path, sweep_log, *sweep, preexec_fn=hears_ctrl_c)
        running.callback(first.kill)
        _wait("first record of shard 0", lambda: _finished(shard0 / "episodes.jsonl") >= 1, poll_s=0.01)
        server.hold()  # both jobs wait on their next answer: shard 0 stops part way
        job = next(j for j in _jobs(cluster) if j.endswith("_0"))  # the sweep's job 0 is eval.shard=0
        subprocess.run(["scancel", job], env=cluster, check=True)
        _wait(f"end of the cancelled job {job}'s processes", lambda: _tasks(cluster, job) == [])
        server.gate.set()  # shard 1 goes on to its end
        # the same eval in one process (its own cache), while the cluster's jobs end and resume
        with (tmp_path / "one.log").open("w") as log:
            alone = _start(cluster, tmp_path, log, "eval", "--split", SPLIT, "--limit", str(LIMIT), *one)
        running.callback(alone.kill)
        _wait("end of shard 1's job", lambda: not _jobs(cluster))
        # without accounting submitit cannot tell a cancelled job from a running one: the sweep waits on it
        # until stopped, as a user stops it with Ctrl-C
        first.send_signal(signal.SIGINT)
        first.wait(timeout=EVENT_S)
        killed_at = _finished(shard0 / "episodes.jsonl")
        assert 1 <= killed_at < LIMIT // SHARDS, f"the kill did not land part way ({killed_at} records)"
        assert first.returncode != 0
        assert _finished(shard1 / "episodes.jsonl") == LIMIT // SHARDS
        kept = (shard0 / "episodes.jsonl").read_bytes()

        started = time.monotonic()
        again = _hplan(cluster, tmp_path, *sweep)
        print(f"sweep rerun: {time.monotonic() - started:.1f}s, resuming shard 0 from {killed_at} records")
        assert again.returncode == 0, again.stderr[-3000:]
        assert _finished(shard0 / "episodes.jsonl") == LIMIT // SHARDS
        assert (shard0 / "episodes.jsonl").read_bytes().startswith(kept)  # resumed after its records, not redone
        merged = _hplan(cluster, tmp_path, "merge", "--split", SPLIT, f"eval.num_shards={SHARDS}", *sharded)
        assert merged.returncode == 0, merged.stderr
        assert alone.wait(timeout=EVENT_S) == 0, (tmp_path / "one.log").read_text()

    for name in ("episodes.jsonl", "metrics.json"):
        whole = (pipeline.eval_dir(compose([*one, f"eval.limit={LIMIT}"]), SPLIT) / name).read_bytes()
        assert (pipeline.eval_dir(compose(sharded), SPLIT) / name).read_bytes() == whole, name

    # both jobs (and the resumed one) recorded into one cache exactly the requests one process asks, each paid once
    shared, alone_cache = ResponseCache(cache), ResponseCache(tmp_path / "one.sqlite")
    try:
        assert set(shared.answers()) == set(alone_cache.answers())
        assert shared.paid_twice() == 0
    finally:
        shared.close()
        alone_cache.close()
