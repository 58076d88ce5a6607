"""The in-context examples a planner draws on: the ground-truth pool and the hindsight pool, each with a
kNN retriever over its task texts (frozen sentence encoder, Euclidean distance, embeddings cached)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from hplan.planner.prompt import Sample, critic_text
from hplan.pool import as_sample
from hplan.records import ActorSample, CriticSample, HindsightSample, PoolSample
from hplan.retrieval import Encoder, Retriever


@dataclass
class Shelf:
    """One kind of example (e.g. ground-truth actor samples) and its retriever."""

    samples: list[Sample]
    trials: list[str]  # the trial each sample comes from, for leave-one-out
    retriever: Retriever | None

    def nearest(self, text: str, k: int, exclude_trial: str | None = None) -> tuple[Sample, ...]:
        if self.retriever is None or not self.samples:
            return ()
        allowed = len(self.samples) - (self.trials.count(exclude_trial) if exclude_trial else 0)
        k = min(k, allowed)
        if k < 1:
            return ()
        exclude = [exclude_trial] if exclude_trial else None
        return tuple(self.samples[i] for i in self.retriever.query([text], k, exclude)[0])


def shelf(samples: list[Sample], trials: list[str], encoder: Encoder, cache_path: Path) -> Shelf:
    if not samples:
        return Shelf([], [], None)
    return Shelf(samples, trials, Retriever(encoder, [s.task for s in samples], trials, cache_path))


def gt_critic_samples(s: Sample) -> list[Sample]:
    """Critic examples from a ground-truth sample, valued as a critic would value them (b the sub-goals the
    task needs): its first half, a/b, and the whole rollout, b/b. What the critic learns from when no
    hindsight samples exist (collection, no_hindsight)."""
    plan = [st.subgoal for st in s.steps if st.subgoal.action != "Stop"]
    half = len(plan) // 2
    return [
        replace(s, steps=s.steps[:half], critic=critic_text(plan, half, len(plan))),
        replace(s, critic=critic_text(plan, len(plan), len(plan))),
    ]


@dataclass
class Library:
    gt: Shelf
    gt_critic: Shelf
    hind_actor: Shelf
    hind_critic: Shelf

    @property
    def shelves(self) -> tuple[Shelf, ...]:
        return (self.gt, self.gt_critic, self.hind_actor, self.hind_critic)

    def texts(self) -> list[str]:
        """The instructions of every example, once each."""
        return list(dict.fromkeys(s.task for shelf in self.shelves for s in shelf.samples))

    def prepare(self, queries: Sequence[str]) -> None:
        """Encode a run's queries in one batch before its first episode (the encoder memoises them), rather
        than one at a time as episodes start."""
        for shelf in self.shelves:
            if shelf.retriever is not None:
                shelf.retriever.encoder.encode(list(dict.fromkeys(queries)))
                return


def build_library(gt: list[PoolSample], hind: list[HindsightSample], encoder: Encoder, cache_dir: Path) -> Library:
    """Shelves from pool records (gt: `hplan pool`'s samples; hind: `hplan relabel`'s)."""
    gt_samples = [as_sample(r) for r in gt]
    gt_trials = [r.task for r in gt]
    critics = [(c, r.task) for r, s in zip(gt, gt_samples, strict=True) for c in gt_critic_samples(s)]
    hind_actors = [r for r in hind if isinstance(r, ActorSample)]
    hind_critics = [r for r in hind if isinstance(r, CriticSample)]
    return Library(
        gt=shelf(gt_samples, gt_trials, encoder, cache_dir / "emb-gt.npy"),
        gt_critic=shelf([c for c, _ in critics], [t for _, t in critics], encoder, cache_dir / "emb-gt-critic.npy"),
        hind_actor=shelf(
            [as_sample(r, renamed=True) for r in hind_actors],
            [r.task for r in hind_actors],
            encoder,
            cache_dir / "emb-hind-actor.npy",
        ),
        hind_critic=shelf(
            [as_sample(r, renamed=True) for r in hind_critics],
            [r.task for r in hind_critics],
            encoder,
            cache_dir / "emb-hind-critic.npy",
        ),
    )
