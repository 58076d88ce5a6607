"""What metrics.json says beyond the point estimates, from a run's episode records and its split: the 95 %
intervals (hplan.intervals), how many episodes the split has, each episode's failure category and their
counts, and the Adapter's accuracy per PDDL key (hplan.failures)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from hplan.alfred.dataset import Episode
from hplan.alfred.pddl import PddlArgs
from hplan.failures import adapter_accuracy, category, counts
from hplan.intervals import intervals
from hplan.records import EpisodeRecord
from hplan.results import frame


def evidence(records: Sequence[EpisodeRecord], split_episodes: Sequence[Episode]) -> dict[str, Any]:
    """The blocks `hplan eval` adds to metrics.json; `records` are the run's (errored ones included)."""
    trials = {e.id: e.trial for e in split_episodes}
    of = {r.episode_id: category(r, trials[r.episode_id].task_type, trials[r.episode_id].pddl) for r in records}
    done = [r for r in records if not r.errored]
    truth = {r.episode_id: PddlArgs.of_trial(trials[r.episode_id]) for r in done}
    return {
        "ci": intervals(frame(done)),
        "split_episodes": len(split_episodes),
        "failures": counts(list(of.values())),
        "failure_of": of,
        "adapter_accuracy": adapter_accuracy(done, truth),
    }
