# ALFRED's evaluation budgets (the leaderboard forbids changing them) and the symbolic world's geometry.
max_steps: 1000          # low-level steps (navigation and interactions) before the episode ends
max_fails: 10            # the 10th failed action ends the episode, as in ALFRED's eval loop
grid: 0.25               # metres per MoveAhead: navigation costs one step per grid cell (Manhattan)
view_radius: 2.5         # metres: what the agent sees from where it stands (objects in closed receptacles never)
visible_distance: 1.5    # metres: THOR's VISIBILITY_DISTANCE, used for the lamp condition of look_at tasks
# A seeded failure model for robustness studies (off by default): the probability that an interaction or a
# navigation fails although its preconditions hold.
interact_failure_prob: 0.0
nav_failure_prob: 0.0
seed: 0
