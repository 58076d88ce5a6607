# The toy planner of tests/toy/toy_planner.py, found through `hydra.searchpath`.
_target_: toy_planner.PickFirstPlanner
name: toy
