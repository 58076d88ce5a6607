"""The symbolic executor against real ALFRED episodes: THOR's rules, ALFRED's effects and budgets."""

from __future__ import annotations

from pathlib import Path

from conftest import first

from hplan.alfred.goals import goal_conditions
from hplan.alfred.rollout import Subgoal
from hplan.config import compose
from hplan.sim.executor import start_episode


def run(episode, cfg, subgoals, executor_cfg=None):
    ex = start_episode(episode.trial, Path(cfg.data.root), executor_cfg or cfg.executor, episode.id)
    feedback = [ex.step(s) for s in subgoals if not ex.done]
    return ex, feedback


def conditions(episode, ex):
    return goal_conditions(episode.trial.task_type, episode.trial.pddl, ex.world)


def test_expert_rollout_succeeds_with_no_failed_action(valid_seen, cfg):
    episode = first(valid_seen, "pick_cool_then_place_in_recep", object_sliced=False)
    ex, feedback = run(episode, cfg, episode.trial.expert)
    assert all(f.success for f in feedback)
    assert ex.end_reason == "stop"
    s, ts = conditions(episode, ex)
    assert s == ts == 3


def test_without_opening_the_fridge_the_put_fails(valid_seen, cfg):
    episode = first(valid_seen, "pick_cool_then_place_in_recep", object_sliced=False)
    expert = list(episode.trial.expert)
    i = next(i for i, s in enumerate(expert) if s.action == "OpenObject" and s.target == "Fridge")
    assert expert[i + 1] == Subgoal("PutObject", "Fridge", expert[i].instance)
    ex, feedback = run(episode, cfg, expert[:i] + expert[i + 1 :])
    put = feedback[i]
    assert not put.success and put.message == "Fridge is closed" and put.cause == "closed"
    assert ex.fails >= 1


def test_clean_without_the_faucet_scores_the_exact_partial_gc(valid_seen, cfg):
    episode = first(valid_seen, "pick_clean_then_place_in_recep", object_sliced=False)
    rollout = [s for s in episode.trial.expert if s.target != "Faucet"]
    ex, feedback = run(episode, cfg, rollout)
    assert all(f.success for f in feedback)
    # the object is in the parent (1 of 3) but was never cleaned (conditions b and c fail)
    assert conditions(episode, ex) == (1, 3)


def test_slicing_without_a_knife_fails_and_counts_as_a_failed_action(valid_seen, cfg):
    episode = first(valid_seen, "pick_cool_then_place_in_recep", object_sliced=True)
    target = episode.trial.pddl["object_target"]
    ex, feedback = run(episode, cfg, [Subgoal("SliceObject", target)])
    assert not feedback[0].success and feedback[0].message == "no Knife in hand"
    assert ex.fails == 1 and ex.steps >= 1


def test_slicing_with_a_knife_makes_slices_in_place(valid_seen, cfg):
    episode = first(valid_seen, "pick_cool_then_place_in_recep", object_sliced=True)
    knife = next(s for s in episode.trial.expert if s.action == "PickupObject")
    sliced = next(s for s in episode.trial.expert if s.action == "SliceObject")
    ex, feedback = run(episode, cfg, [knife, sliced])
    assert all(f.success for f in feedback)
    pieces = [o for o in ex.world.objects.values() if o.type == sliced.target + "Sliced"]
    assert len(pieces) > 1 and sliced.instance not in ex.world.objects


def test_a_pick_while_holding_fails(valid_seen, cfg):
    episode = first(valid_seen, "pick_two_obj_and_place", object_sliced=False)
    picks = [s for s in episode.trial.expert if s.action == "PickupObject"]
    ex, feedback = run(episode, cfg, picks[:2])
    assert feedback[0].success
    assert not feedback[1].success and feedback[1].message == "hand is full"


def test_the_tenth_failed_action_ends_the_episode(valid_seen, cfg):
    """ALFRED's eval loop breaks when `fails >= max_fails` (10): no 11th action is executed."""
    episode = first(valid_seen, "pick_and_place_simple")
    put = Subgoal("PutObject", episode.trial.pddl["parent_target"])  # empty hand: fails every time
    ex = start_episode(episode.trial, Path(cfg.data.root), cfg.executor, episode.id)
    results = [ex.step(put) for _ in range(9)]
    assert not ex.done and all(not f.success for f in results)
    assert not ex.step(put).success and ex.done and ex.end_reason == "max_fails" and ex.fails == 10
    assert ex.step(put).cause == "ended" and ex.fails == 10


def test_max_fails_override_applies(valid_seen, cfg):
    executor_cfg = compose([f"data.root={cfg.data.root}", "executor.max_fails=2"]).executor
    episode = first(valid_seen, "pick_and_place_simple")
    ex, _ = run(episode, cfg, [Subgoal("PutObject", "CounterTop")] * 5, executor_cfg)
    assert ex.fails == 2 and ex.end_reason == "max_fails"


def test_the_step_budget_ends_the_episode(valid_seen, cfg):
    executor_cfg = compose([f"data.root={cfg.data.root}", "executor.max_steps=3"]).executor
    episode = first(valid_seen, "pick_cool_then_place_in_recep")
    ex, feedback = run(episode, cfg, episode.trial.expert, executor_cfg)
    assert ex.end_reason == "max_steps" and ex.steps == 3
    assert not feedback[-1].success


def test_reaching_the_goal_does_not_end_the_episode(valid_seen, cfg):
    episode = first(valid_seen, "pick_and_place_simple", object_sliced=False)
    ex, _ = run(episode, cfg, episode.trial.expert[:-1])  # everything but Stop
    assert conditions(episode, ex) == (1, 1) and not ex.done
    ex.step(next(s for s in episode.trial.expert if s.action == "PickupObject"))  # undo it
    assert conditions(episode, ex) == (0, 1)


def test_objects_in_closed_receptacles_are_unseen_until_opened(valid_seen, cfg):
    for episode in valid_seen:
        ex = start_episode(episode.trial, Path(cfg.data.root), cfg.executor, episode.id)
        fridge = next((o for o in ex.world.objects.values() if o.type == "Fridge"), None)
        inside = ex.world.contents(fridge.id) if fridge else []
        if inside:
            break
    assert not set(inside) & ex.known
    ex.step(Subgoal("OpenObject", "Fridge", fridge.id))
    assert set(inside) <= ex.known


def test_type_level_pickup_explores_then_reports_not_found(valid_seen, cfg):
    episode = first(valid_seen, "pick_and_place_simple")
    ex, feedback = run(episode, cfg, [Subgoal("PickupObject", "TeddyBear")])
    assert not feedback[0].success and feedback[0].message == "TeddyBear not found"
    assert feedback[0].steps > 0 and ex.visited  # it walked the room before giving up


def test_failure_model_is_seeded_and_off_by_default(valid_seen, cfg):
    episode = first(valid_seen, "pick_heat_then_place_in_recep")
    noisy = compose([f"data.root={cfg.data.root}", "executor.interact_failure_prob=0.5"]).executor
    _, a = run(episode, cfg, episode.trial.expert, noisy)
    _, b = run(episode, cfg, episode.trial.expert, noisy)
    assert [f.success for f in a] == [f.success for f in b]
    assert any(f.cause == "failure_model" for f in a)
    _, clean = run(episode, cfg, episode.trial.expert)
    assert not any(f.cause == "failure_model" for f in clean)
