# Ablation: Actor_gt proposes all W actions; the critic's samples come from the ground-truth pool.
defaults:
  - hindsight
name: no_hindsight
hindsight: false
