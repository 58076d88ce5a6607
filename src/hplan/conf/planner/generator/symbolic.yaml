# ψ as the planner's own belief: the action succeeds, and the hand and what is open change.
_target_: hplan.planner.beam.SymbolicGenerator
