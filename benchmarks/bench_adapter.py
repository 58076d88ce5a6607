"""The offline backend's Adapter accuracy per PDDL key on valid_seen and valid_unseen (printed): K = 5
examples retrieved from the 140-sample pool (seed 0) by the instruction, the objects seen at the start."""

from __future__ import annotations

import sys
import tempfile
from collections import Counter
from pathlib import Path

from hplan.alfred.pddl import PddlArgs
from hplan.config import ExecutorConfig, compose
from hplan.planner.offline import OfflineBackend
from hplan.planner.prompt import Prompt, Sample, parse_pddl
from hplan.pool import as_sample, choose, sample_record
from hplan.retrieval import Retriever, load_encoder
from hplan.sim.executor import start_episode
from hplan.stages.pipeline import environment, episodes


def main(splits: list[str]) -> None:
    cfg = compose()
    root, executor = Path(cfg.data.root), ExecutorConfig(**cfg.executor)
    pool = [as_sample(sample_record(e, environment(cfg))) for e in choose(episodes(cfg, "train"), 20, 0)]
    encoder = load_encoder(cfg.encoder.model, cfg.encoder.cache_dir)
    learner = OfflineBackend(encoder).learner
    with tempfile.TemporaryDirectory() as tmp:
        retriever = Retriever(encoder, [s.task for s in pool], range(len(pool)), Path(tmp) / "pool.npy")
        for split in splits:
            eps = episodes(cfg, split)
            correct: Counter = Counter()
            for e, nearest in zip(eps, retriever.query([e.task_desc for e in eps], 5), strict=True):
                seen = tuple(start_episode(e.trial, root, executor, e.id).seen_types())
                prompt = Prompt("adapter", tuple(pool[i] for i in nearest), Sample(e.task_desc, seen))
                pred, truth = parse_pddl(learner.answer(prompt)), PddlArgs.of_trial(e.trial)
                correct.update(k for k in PddlArgs.keys() if getattr(pred, k) == getattr(truth, k))
                correct["all seven"] += pred == truth
            cells = ", ".join(f"{k} {100 * correct[k] / len(eps):.1f}" for k in (*PddlArgs.keys(), "all seven"))
            print(f"adapter accuracy (%) on {split}, {len(eps)} episodes: {cells}")


if __name__ == "__main__":
    main(sys.argv[1:] or ["valid_seen", "valid_unseen"])
