"""Hindsight relabeling: the paper's Algorithm "Hindsight Prompt" (appendix, "More Algorithm").

For every pool sample s, with the ground-truth rollout R, the task renamed from its PDDL arguments
Ĩ = φ(P), and the rollout `traj` the planner collected on s's task with D_gt \\ {s} as its examples:

    Think      <- LLM(Ĩ, traj, R)          (the "think" prompt)
    completion <- LLM(Ĩ, traj, R, Think)   (the "completion" prompt)
    critic     <- LLM(Ĩ, traj, R)          (the "critic_relabel" prompt)

The actor sample is `traj` with the completion appended (the relabeled rollout τ̂, its appended steps shown
as `>OK` like the rest of a transcript), the critic sample `traj` with the critic. Every pool task yields
both, successful rollouts too, as in the algorithm. Each relabeled rollout is also replayed in the executor
and `check` records whether it finishes the task: a recorded field, and with `relabel.require_replay=true`
a filter on the actor samples the planner sees.
"""

from __future__ import annotations

from dataclasses import replace

from hplan.alfred.dataset import Episode
from hplan.alfred.rollout import STOP, Subgoal
from hplan.env import Environment, GoalScore, run_subgoals
from hplan.llm.client import LLM, Calls
from hplan.planner.base import legal
from hplan.planner.prompt import Prompt, Sample, Step, parse_actions, parse_critic, parse_think
from hplan.records import ActorSample, CriticSample, EpisodeRecord, ParseFailure, PoolSample, SampleStep, Usage
from hplan.retrieval import LegalSpaceMapper


def attempt_of(rollout: EpisodeRecord) -> tuple[Step, ...]:
    """The collected rollout's executed sub-goals with their feedback, a final Stop left out: the
    incomplete rollout the relabeling completes."""
    steps = tuple(Step(Subgoal.parse(x.choice), x.feedback) for x in rollout.planning)
    return steps[:-1] if steps and steps[-1].subgoal.action == "Stop" else steps


def replay(env: Environment, episode: Episode, subgoals: list[Subgoal]) -> GoalScore:
    """Does this rollout finish the task when the environment runs it from the episode's start?"""
    world = env.start(episode)
    run_subgoals(world, subgoals)
    return world.score()


async def relabel(
    llm: LLM,
    mapper: LegalSpaceMapper,
    sample: PoolSample,
    rollout: EpisodeRecord,
    episode: Episode,
    env: Environment,
) -> tuple[ActorSample, CriticSample]:
    """The hindsight actor sample and critic sample of one pool sample (`hplan pool`'s record) from the
    rollout collected on its task."""
    pddl = sample.pddl
    truth = tuple(Subgoal.parse(s.subgoal) for s in sample.steps)
    attempt = attempt_of(rollout)
    query = Sample(pddl.task_text(), steps=attempt, truth=truth)
    calls = Calls(llm)
    think = await calls.ask(Prompt("think", (), query), parse_think, "")
    completion = await calls.ask(Prompt("completion", (), replace(query, think=think)), parse_actions, [STOP])
    completion = [legal(mapper, g, tuple(sample.seen)) for g in completion]
    if completion[-1].action != "Stop":
        completion.append(STOP)
    critic = await calls.ask(Prompt("critic_relabel", (), query), parse_critic, "")
    body = [st.subgoal for st in attempt]
    assert rollout.goal is not None, "errored rollouts are not relabeled"
    base = {
        **episode.ids(),
        "task_desc": episode.task_desc,
        "task_renamed": query.task,
        "pddl": pddl,
        "seen": sample.seen,
        "rollout_success": rollout.goal.success,
    }
    as_steps = [SampleStep(str(st.subgoal), st.feedback) for st in attempt]
    return (
        ActorSample(
            id=episode.id + "#hindsight",
            **base,
            think=think,
            completion=[str(g) for g in completion],
            steps=as_steps + [SampleStep(str(g), "OK") for g in completion],
            check=replay(env, episode, body + completion),
            llm=Usage(**calls.meter.as_dict()),
            parse_failures=[ParseFailure(**f) for f in calls.parse_failures],
        ),
        CriticSample(id=episode.id + "#critic", **base, steps=as_steps, critic=critic),
    )
