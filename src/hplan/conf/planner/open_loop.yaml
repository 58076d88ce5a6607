# One plan at the start, never revised.
defaults:
  - llm_planner
name: open_loop
replan: false
