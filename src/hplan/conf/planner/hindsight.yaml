# The Hindsight Planner: Adapter + Actor_gt + Actor_hind + Critic, beam search B = W = U = 2 (the paper's).
name: hindsight
kind: hindsight
adapter: true
hindsight: true
breadth: 2
width: 2
depth: 2
k_adapter: 5
k_actor: 2
k_critic: 2
max_planning_steps: 30
generator: symbolic   # ψ predicts the next state: symbolic (the planner's belief) | llm (a prompt)
