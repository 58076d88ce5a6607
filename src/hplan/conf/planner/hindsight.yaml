# The Hindsight Planner: Adapter + Actor_gt + Actor_hind + Critic, beam search B = W = U = 2 (the paper's).
defaults:
  - generator: symbolic   # ψ predicts the next state: symbolic (the planner's belief) | llm (planner/generator=llm)
  - _self_
_target_: hplan.planner.beam.HindsightPlanner
name: hindsight
adapter: true
hindsight: true
breadth: 2
width: 2
depth: 2
k_adapter: 5
k_actor: 2
k_critic: 2
max_planning_steps: 30
